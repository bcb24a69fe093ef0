"""Safety rules: dead-man, watchdog hold and resume, hold limit, lateness, link drop, force limit, e-stop."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.safety.supervisor import Lateness, NotArmed, SafetySupervisor
from app.safety.watchdog import Watchdog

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


def test_watchdog_holds_armed_and_the_next_fresh_command_resumes() -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 0)
    assert s.tick(50 * MS, moving=True, inserting=True, force_n=None) is None
    ev = s.tick(101 * MS, moving=True, inserting=True, force_n=None)
    assert ev is not None and ev.kind == "hold" and not ev.disarmed and "link stalled 101 ms" in ev.reason
    assert s.armed and s.holding and s.holds == 1 and s.hold_ms(180 * MS) == 180.0
    assert s.tick(120 * MS, moving=False, inserting=False, force_n=None) is None  # stopping: nothing more
    ins, rot, resumed = s.filter_command(10.0, 0.0, True, None, 180 * MS)
    assert (ins, rot) == (10.0, 0.0) and resumed is not None and resumed.kind == "resume"
    assert "resumed after the link stalled 180 ms" in resumed.reason and not s.holding
    assert s.holds_per_minute(200 * MS) == 1 and s.holds_per_minute(61_000 * MS) == 0


def test_a_release_ends_a_hold_without_moving() -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 0)
    assert s.tick(110 * MS, moving=True, inserting=True, force_n=None) is not None
    ins, rot, ev = s.filter_command(10.0, 0.0, False, None, 200 * MS)
    assert (ins, rot) == (0.0, 0.0) and ev is not None and ev.kind == "resume" and "hold ended" in ev.reason


def test_a_hold_longer_than_the_limit_disarms_and_needs_rearm() -> None:
    s = SafetySupervisor(Watchdog(100), force_limit_n=1.0, start_armed=True, hold_limit_ms=1000)
    s.filter_command(10.0, 0.0, True, None, 0)
    assert s.tick(110 * MS, moving=True, inserting=True, force_n=None).kind == "hold"  # type: ignore[union-attr]
    assert s.tick(1000 * MS, moving=False, inserting=False, force_n=None) is None  # at the limit: still holding
    ev = s.tick(1001 * MS, moving=False, inserting=False, force_n=None)
    assert ev is not None and ev.kind == "hold_timeout" and ev.disarmed and not s.armed and not s.holding
    assert "1001 ms" in ev.reason and "hold limit of 1000 ms" in ev.reason
    with pytest.raises(NotArmed, match="re-arm"):
        s.filter_command(10.0, 0.0, True, None, 1020 * MS)
    assert s.filter_command(0.0, 0.0, True, None, 1030 * MS)[:2] == (0.0, 0.0)  # heartbeats still accepted
    s.arm(1040 * MS, "instructor")
    assert s.filter_command(10.0, 0.0, True, None, 1050 * MS)[:2] == (10.0, 0.0)


def test_lateness_is_relative_to_the_links_usual_age() -> None:
    """A long route's commands (80 ms old) are on time; the ones held back more than the window beyond the
    least age of the last 10 s are late; older than the hold limit is late whatever the link."""
    s = sup()
    assert not s.is_late(None, 0)
    assert not s.is_late(80 * MS, 0) and not s.is_late(85 * MS, 33 * MS)
    assert s.is_late(181 * MS, 66 * MS) and s.last_late_by_ns == 101 * MS
    assert not s.is_late(180 * MS, 99 * MS) and s.lateness.usual_ns == 80 * MS
    assert not s.is_late(200 * MS, 20_000 * MS) and s.lateness.usual_ns == 200 * MS  # the span moved on
    s2 = SafetySupervisor(Watchdog(100), force_limit_n=1.0, max_late_ms=250, hold_limit_ms=1000)
    assert not s2.is_late(10 * MS, 0) and not s2.is_late(260 * MS, 1 * MS) and s2.is_late(261 * MS, 2 * MS)
    assert SafetySupervisor(Watchdog(100), 1.0, hold_limit_ms=1000).is_late(1001 * MS, 0)  # no history: the cap


@given(st.lists(st.tuples(st.integers(0, 3_000), st.integers(0, 500)), min_size=1, max_size=80))
def test_lateness_is_age_minus_the_least_age_of_the_span(steps: list[tuple[int, int]]) -> None:
    late, t, seen = Lateness(span_ns=2_000 * MS), 0, []
    for gap_ms, age_ms in steps:
        t += gap_ms * MS
        seen.append((t, age_ms * MS))
        usual = min(a for (ta, a) in seen if ta >= t - 2_000 * MS)
        assert late.late_by(age_ms * MS, t) == age_ms * MS - usual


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
