"""Safety rules at their edges: the force limit at exactly the limit and its 0.8 hysteresis, what each stop, hold
and resume says, the hold and lateness boundaries, and the watchdog's own limits. Pure, time passed in;
scripts/mutation counts on these (docs/testing.md)."""

from __future__ import annotations

import pytest

from app.safety.supervisor import DEFAULT_HOLD_LIMIT_MS, Lateness, NotArmed, SafetyEvent, SafetySupervisor
from app.safety.watchdog import Watchdog

MS = 1_000_000
S = 1_000_000_000


def sup(**kw: object) -> SafetySupervisor:
    return SafetySupervisor(Watchdog(100), force_limit_n=1.0, start_armed=True, **kw)  # type: ignore[arg-type]


# ---- force limit -------------------------------------------------------------------------------------------


def test_force_exactly_at_the_limit_stops_insertion_in_both_places() -> None:
    s = sup()
    ins, rot, ev = s.filter_command(10.0, 20.0, True, 1.0, 0)
    assert (ins, rot) == (0.0, 20.0)
    assert ev == SafetyEvent(
        "force_limit", "force 1.00 N at the limit 1.00 N: insertion stopped, retract", 0, disarmed=False
    )
    t = sup()
    t.filter_command(10.0, 0.0, True, 0.5, 0)
    ev = t.tick(10 * MS, moving=True, inserting=True, force_n=1.0)
    assert ev == SafetyEvent(
        "force_limit", "force 1.00 N at the limit 1.00 N: insertion stopped, retract", 10 * MS, disarmed=False
    )
    assert t.force_limited and t.armed
    ins, _, again = t.filter_command(10.0, 0.0, True, 1.0, 20 * MS)
    assert ins == 0.0 and again is None  # reported once, by whichever saw it first
    below = sup()
    assert below.filter_command(10.0, 0.0, True, 0.999, 0) == (10.0, 0.0, None)
    assert below.tick(10 * MS, moving=True, inserting=True, force_n=0.999) is None


def test_the_force_limit_only_stops_insertion() -> None:
    s = sup()
    assert s.filter_command(0.0, 20.0, True, 5.0, 0) == (0.0, 20.0, None)  # rotating against the load: allowed
    assert s.filter_command(-3.0, 0.0, True, 5.0, 1) == (-3.0, 0.0, None)  # backing off: allowed
    assert not s.force_limited
    assert s.tick(2, moving=True, inserting=False, force_n=5.0) is None  # not inserting: nothing to stop
    assert s.tick(3, moving=True, inserting=True, force_n=None) is None  # no load cell: nothing to report


def test_the_limit_releases_only_below_80_percent_or_without_a_reading() -> None:
    """After the limit, no new event until the force has fallen below 0.8 x the limit (or the reading is gone):
    one touch of the wall is one event, not one per command while the force hovers around the limit."""
    s = sup()
    events = []
    for t, force in enumerate([1.0, 0.9, 1.0, 0.8, 1.0, 0.79, 1.0, None, 1.2]):
        ins, _, ev = s.filter_command(10.0, 0.0, True, force, t)
        events.append(ev.kind if ev else None)
        assert ins == (0.0 if force is not None and force >= 1.0 else 10.0)
    assert events == ["force_limit", None, None, None, None, None, "force_limit", None, "force_limit"]
    h = SafetySupervisor(Watchdog(100), force_limit_n=2.0, start_armed=True)
    h.filter_command(10.0, 0.0, True, 2.0, 0)
    h.filter_command(10.0, 0.0, True, 1.7, 1)  # 0.85 of the limit: still limited
    assert h.filter_command(10.0, 0.0, True, 2.0, 2)[2] is None
    h.filter_command(10.0, 0.0, True, 1.5, 3)  # 0.75: released
    assert h.filter_command(10.0, 0.0, True, 2.0, 4)[2] is not None


# ---- arming, stops and what they say -----------------------------------------------------------------------


def test_every_stop_says_why_and_disarms() -> None:
    s = sup()
    assert s.arm(5, "dr. i") == SafetyEvent("arm", "armed by dr. i", 5, disarmed=False)
    assert s.link_down(6, "closed") == SafetyEvent("stop", "control link lost: closed; re-arm to move", 6, True)
    assert not s.armed and s.disarm_reason == "control link lost: closed; re-arm to move"
    assert sup().link_down(7) == SafetyEvent("stop", "control link lost; re-arm to move", 7, True)
    e = sup()
    assert e.emergency_stop(8, "dr. i") == SafetyEvent("emergency_stop", "emergency stop by dr. i", 8, True)
    with pytest.raises(
        NotArmed, match=r"^manipulator disarmed \(emergency stop by dr\. i\); the instructor must re-arm"
    ):
        e.filter_command(0.0, 1.0, True, None, 9)
    assert e.filter_command(0.0, 0.0, True, None, 10) == (0.0, 0.0, None)  # a heartbeat is fine
    assert e.filter_command(5.0, 5.0, False, None, 11) == (0.0, 0.0, None)  # released: nothing to refuse
    fresh = SafetySupervisor(Watchdog(100), force_limit_n=1.0)
    assert not fresh.armed and fresh.disarm_reason == "not armed since the surgery site started; press Arm"
    assert sup().disarm_reason == ""


def test_arming_feeds_the_watchdog_and_ends_a_hold() -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 0)
    assert s.tick(100 * MS, moving=True, inserting=True, force_n=None).kind == "hold"  # type: ignore[union-attr]
    s.arm(150 * MS, "dr. i")
    assert not s.holding and s.hold_ms(200 * MS) == 0.0
    assert s.tick(249 * MS, moving=True, inserting=True, force_n=None) is None  # fed at the arm
    assert s.tick(250 * MS, moving=True, inserting=True, force_n=None) is not None


def test_a_stop_during_a_hold_ends_the_hold() -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 0)
    s.tick(100 * MS, moving=True, inserting=True, force_n=None)
    assert s.holding
    s.emergency_stop(120 * MS, "dr. i")
    assert not s.holding and s.hold_ms(130 * MS) == 0.0
    assert s.tick(10 * S, moving=False, inserting=False, force_n=None) is None  # no hold to time out


# ---- hold and resume ---------------------------------------------------------------------------------------


def test_a_hold_says_how_long_since_the_last_fresh_command_and_the_window() -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 20 * MS)
    ev = s.tick(130 * MS, moving=True, inserting=True, force_n=None)
    assert ev == SafetyEvent(
        "hold",
        "holding: link stalled 110 ms (no fresh command within the 100 ms watchdog window); stopping, still "
        "armed: the next fresh command resumes",
        130 * MS,
        disarmed=False,
    )
    assert s.holding and s.holds == 1 and s.hold_ms(150 * MS) == 130.0
    assert s.tick(140 * MS, moving=True, inserting=True, force_n=None) is None  # one hold per stall
    assert s.holds == 1


def test_moving_without_any_command_holds_from_now() -> None:
    s = sup()
    ev = s.tick(50 * MS, moving=True, inserting=False, force_n=None)
    assert ev is not None and ev.kind == "hold" and "link stalled 0 ms" in ev.reason
    assert s.hold_ms(80 * MS) == 30.0


def test_a_disarmed_site_that_moves_is_stopped_not_held() -> None:
    s = SafetySupervisor(Watchdog(100), force_limit_n=1.0)
    s.filter_command(0.0, 0.0, True, None, 0)
    ev = s.tick(100 * MS, moving=True, inserting=False, force_n=None)
    assert ev == SafetyEvent(
        "stop", "watchdog: no command for 100 ms while moving (limit 100 ms); re-arm to move", 100 * MS, True
    )
    assert not s.holding and s.holds == 0


@pytest.mark.parametrize(
    ("insert", "rotate", "deadman", "verb"),
    [
        (10.0, 0.0, True, "resumed"),
        (0.0, -5.0, True, "resumed"),
        (0.0, 0.0, True, "hold ended"),
        (10.0, 5.0, False, "hold ended"),
    ],
)
def test_the_first_fresh_command_after_a_hold_says_whether_it_moves(
    insert: float, rotate: float, deadman: bool, verb: str
) -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 0)
    s.tick(100 * MS, moving=True, inserting=True, force_n=None)
    _, _, ev = s.filter_command(insert, rotate, deadman, None, 250 * MS)
    assert ev == SafetyEvent("resume", f"{verb} after the link stalled 250 ms", 250 * MS, disarmed=False)
    assert not s.holding
    assert s.filter_command(insert, rotate, deadman, None, 260 * MS)[2] is None  # only the first


def test_the_default_hold_limit_is_three_seconds() -> None:
    assert DEFAULT_HOLD_LIMIT_MS == 3000
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 0)
    s.tick(100 * MS, moving=True, inserting=True, force_n=None)
    assert s.tick(3000 * MS, moving=False, inserting=False, force_n=None) is None
    ev = s.tick(3000 * MS + 1, moving=False, inserting=False, force_n=None)
    assert ev is not None and ev.kind == "hold_timeout" and ev.disarmed
    assert ev.reason == "holding for 3000 ms, longer than the hold limit of 3000 ms: disarmed; re-arm to move"
    assert not sup().is_late(3000 * MS, 0) and sup().is_late(3000 * MS + 1, 0)


def test_holds_per_minute_counts_the_last_sixty_seconds_inclusive() -> None:
    s = sup()
    s.filter_command(10.0, 0.0, True, None, 0)
    s.tick(100 * MS, moving=True, inserting=True, force_n=None)
    assert s.holds_per_minute(100 * MS + 60 * S) == 1
    assert s.holds_per_minute(100 * MS + 60 * S + 1) == 0


# ---- lateness ----------------------------------------------------------------------------------------------


def test_lateness_boundaries() -> None:
    s = SafetySupervisor(Watchdog(100), force_limit_n=1.0, hold_limit_ms=1000)
    assert not s.is_late(1000 * MS, 0)  # at the cap: on time
    assert s.is_late(50 * MS, 1) is False and s.last_late_by_ns == 0
    assert not s.is_late(150 * MS, 2) and s.last_late_by_ns == 100 * MS  # the window exactly: on time
    assert s.is_late(150 * MS + 1, 3) and s.last_late_by_ns == 100 * MS + 1
    assert not s.is_late(None, 4) and s.last_late_by_ns is None  # unknown age: on time, and unknown


def test_the_usual_age_is_the_least_of_the_last_ten_seconds_inclusive() -> None:
    late = Lateness()
    assert late.usual_ns is None
    assert late.late_by(10 * MS, 0) == 0
    assert late.late_by(50 * MS, 10 * S) == 40 * MS and late.usual_ns == 10 * MS  # 10 s ago: still in the span
    assert late.late_by(60 * MS, 10 * S + 1) == 10 * MS and late.usual_ns == 50 * MS  # now it is not
    short = Lateness(span_ns=S)
    short.late_by(10 * MS, 0)
    assert short.late_by(30 * MS, S + 1) == 0


# ---- the watchdog ------------------------------------------------------------------------------------------


def test_watchdog_limits_and_reasons() -> None:
    with pytest.raises(ValueError, match=r"^timeout_ms must be > 0, got 0$"):
        Watchdog(0)
    with pytest.raises(ValueError, match=r"^timeout_ms must be > 0, got -5$"):
        Watchdog(-5)
    w = Watchdog(1)
    assert w.timeout_ns == 1 * MS and w.last_ns is None
    assert w.check(0, moving=True) == "watchdog: moving but no command was ever received"
    assert w.check(1, moving=True) is None and w.fired_count == 1  # once
    w.feed(10 * MS)
    assert w.last_ns == 10 * MS
    assert w.check(11 * MS - 1, moving=True) is None
    assert w.check(11 * MS, moving=True) == "watchdog: no command for 1 ms while moving (limit 1 ms)"
    assert w.fired_count == 2
    idle = Watchdog(100)
    idle.feed(0)
    assert idle.check(10 * S, moving=False) is None and idle.fired_count == 0
    assert idle.check(10 * S, moving=True) is not None and idle.fired_count == 1


# ---- what the status reports, and long stalls to the millisecond --------------------------------------------


def test_status_fields_stay_booleans_and_an_arm_clears_the_reason() -> None:
    """``holding``, ``force_limited`` and ``disarm_reason`` go out in the surgery site's status as they are."""
    s = SafetySupervisor(Watchdog(100), force_limit_n=1.0)
    assert s.force_limited is False and s.holding is False
    s.arm(0, "dr. i")
    assert s.disarm_reason == "" and s.armed is True
    s.filter_command(10.0, 0.0, True, 1.0, 1)
    assert s.force_limited is True
    s.filter_command(10.0, 0.0, True, 0.1, 2)
    assert s.force_limited is False
    s.tick(200 * MS, moving=True, inserting=True, force_n=None)
    assert s.holding is True
    s.filter_command(10.0, 0.0, True, None, 210 * MS)
    assert s.holding is False


def test_a_slow_insertion_is_stopped_at_the_limit_too() -> None:
    assert sup().filter_command(0.5, 0.0, True, 1.0, 0)[0] == 0.0


def test_each_hold_is_counted() -> None:
    s = sup()
    for k in range(3):
        s.filter_command(10.0, 0.0, True, None, k * S)
        assert s.tick(k * S + 100 * MS, moving=True, inserting=True, force_n=None) is not None
    assert s.holds == 3 and s.holds_per_minute(3 * S) == 3


def test_long_stalls_are_reported_to_the_millisecond() -> None:
    """Stalls, windows and limits of a thousand seconds keep every millisecond in what they say."""
    base = 5_000 * S
    s = SafetySupervisor(Watchdog(1_000_000), force_limit_n=1.0, start_armed=True, hold_limit_ms=2_000_000)
    s.filter_command(10.0, 0.0, True, None, base)
    hold = s.tick(base + 1_000_000 * MS, moving=True, inserting=True, force_n=None)
    assert (
        hold is not None and "link stalled 1000000 ms (no fresh command within the 1000000 ms watchdog" in hold.reason
    )
    _, _, resumed = s.filter_command(10.0, 0.0, True, None, base + 1_500_000 * MS)
    assert resumed is not None and resumed.reason == "resumed after the link stalled 1500000 ms"
    assert s.tick(base + 1_500_001 * MS, moving=True, inserting=True, force_n=None) is None  # fed: no hold
    s.tick(base + 2_500_001 * MS, moving=True, inserting=True, force_n=None)  # quiet 1000000 ms: hold again
    assert s.holding and s.hold_ms(base + 2_500_001 * MS) == 1_000_001.0  # since the last fresh command
    assert s.tick(base + 3_500_000 * MS, moving=False, inserting=False, force_n=None) is None  # at the limit
    end = s.tick(base + 3_500_001 * MS + 1, moving=False, inserting=False, force_n=None)
    assert end == SafetyEvent(
        "hold_timeout",
        "holding for 2000001 ms, longer than the hold limit of 2000000 ms: disarmed; re-arm to move",
        base + 3_500_001 * MS + 1,
        disarmed=True,
    )
    w = Watchdog(1_000_000)
    w.feed(base)
    assert w.check(base + 1_000_001 * MS, moving=True) == (
        "watchdog: no command for 1000001 ms while moving (limit 1000000 ms)"
    )
