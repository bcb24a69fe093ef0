"""Safety rules: dead-man, watchdog disarm and re-arm, link drop, force limit, emergency stop."""

from __future__ import annotations

import pytest

from app.surgery_site.safety import NotArmed, SafetySupervisor
from app.surgery_site.watchdog import Watchdog

MS = 1_000_000


def sup() -> SafetySupervisor:
    return SafetySupervisor(Watchdog(100), force_limit_n=1.0, start_armed=True)


def test_a_fresh_supervisor_is_disarmed() -> None:
    s = SafetySupervisor(Watchdog(100), force_limit_n=1.0)
    with pytest.raises(NotArmed, match="press Arm"):
        s.filter_command(5.0, 0.0, True, None, 0)
    s.arm(1, "instructor")
    assert s.filter_command(5.0, 0.0, True, None, 2)[:2] == (5.0, 0.0)


def test_deadman_released_means_zero() -> None:
    s = sup()
    assert s.filter_command(10.0, 30.0, False, None, 0)[:2] == (0.0, 0.0)
    assert s.filter_command(10.0, 30.0, True, None, 0)[:2] == (10.0, 30.0)


def test_watchdog_disarms_and_needs_rearm() -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 0)
    assert s.tick(50 * MS, moving=True, inserting=True, force_n=None) is None
    ev = s.tick(101 * MS, moving=True, inserting=True, force_n=None)
    assert ev is not None and ev.disarmed and "watchdog" in ev.reason
    with pytest.raises(NotArmed, match="re-arm"):
        s.filter_command(10.0, 0.0, True, None, 120 * MS)
    assert s.filter_command(0.0, 0.0, True, None, 130 * MS)[:2] == (0.0, 0.0)  # heartbeats still accepted
    s.arm(140 * MS, "instructor")
    assert s.filter_command(10.0, 0.0, True, None, 150 * MS)[:2] == (10.0, 0.0)


def test_link_drop_and_emergency_stop_disarm() -> None:
    for stop in (lambda s: s.link_down(0, "closed"), lambda s: s.emergency_stop(0, "dr. i")):
        s = sup()
        ev = stop(s)
        assert ev.disarmed and not s.armed
        with pytest.raises(NotArmed):
            s.filter_command(0.0, 5.0, True, None, 1)


def test_force_limit_stops_insertion_only() -> None:
    s = sup()
    ins, rot, ev = s.filter_command(10.0, 20.0, True, 1.2, 0)
    assert (ins, rot) == (0.0, 20.0) and ev is not None and ev.kind == "force_limit" and not ev.disarmed
    assert s.filter_command(-5.0, 0.0, True, 1.2, 1)[:2] == (-5.0, 0.0)  # retraction allowed
    assert s.filter_command(10.0, 0.0, True, 0.5, 2)[:2] == (10.0, 0.0)  # force fell: insertion again
    assert s.armed


def test_tick_reports_force_while_inserting() -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, 0.2, 0)
    ev = s.tick(10 * MS, moving=True, inserting=True, force_n=1.5)
    assert ev is not None and ev.kind == "force_limit"
    assert s.tick(20 * MS, moving=True, inserting=True, force_n=1.5) is None  # reported once
