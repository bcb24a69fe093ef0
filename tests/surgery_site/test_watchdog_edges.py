"""The watchdog's boundaries, pinned one by one (scripts/mutation counts on these, docs/testing.md): the argument
checks, the coasting window at and around the budget, the deadline, and the exact reasons it gives."""

from __future__ import annotations

import pytest

from app.safety.watchdog import Watchdog

MS = 1_000_000


def test_bad_arguments_say_what_was_wrong() -> None:
    for bad in (0, -5):
        with pytest.raises(ValueError, match=rf"^timeout_ms must be > 0, got {bad}$"):
            Watchdog(bad)
    for bad in (0.0, -0.5):
        with pytest.raises(ValueError, match=r"^coast_budget_mm must be > 0 \(or None: a fixed window\), got "):
            Watchdog(100, coast_budget_mm=bad)
    assert Watchdog(100, coast_budget_mm=0.8).coast_budget_mm == 0.8  # a positive budget is accepted and kept
    assert Watchdog(100).coast_budget_mm is None
    assert Watchdog(1).timeout_ns == MS


def test_the_window_is_the_timeout_up_to_the_budget_speed_then_budget_over_speed() -> None:
    w = Watchdog(100, coast_budget_mm=0.8)
    assert w.window_ns(8.0) == 100 * MS  # exactly at the budget: 8 mm/s x 100 ms = 0.8 mm
    assert w.window_ns(8.000001) < 100 * MS
    assert w.window_ns(16.0) == 50 * MS and w.window_ns(-16.0) == 50 * MS
    assert w.window_ns(1000.0) == int(0.8 / 1000.0 * 1e9)
    assert w.window_ns() == 100 * MS  # no speed given: standing still
    assert isinstance(w.window_ns(16.0), int)


def test_deadline_follows_the_last_command_and_the_speed() -> None:
    w = Watchdog(100, coast_budget_mm=0.8)
    assert w.last_ns is None and w.deadline_ns() is None and w.deadline_ns(16.0) is None
    w.feed(5 * MS)
    assert w.last_ns == 5 * MS
    assert w.deadline_ns() == 105 * MS and w.deadline_ns(16.0) == 55 * MS
    w.feed(7 * MS)
    assert w.deadline_ns(16.0) == 57 * MS


def test_reasons_and_rearming_exactly() -> None:
    w = Watchdog(100, coast_budget_mm=0.8)
    assert w.check(0, moving=True) == "watchdog: moving but no command was ever received"
    assert w.fired_count == 1
    assert w.check(1, moving=True) is None  # once until the next feed
    w.feed(10 * MS)
    assert w.check(60 * MS - 1, moving=True, speed_mm_s=16.0) is None
    assert w.check(60 * MS, moving=True, speed_mm_s=16.0) == (
        "watchdog: no command for 50 ms while moving (limit 50 ms)"
    )
    assert w.fired_count == 2
    w.feed(200 * MS)  # a feed re-arms it
    assert w.check(299 * MS, moving=True) is None
    assert w.check(300 * MS, moving=False) is None  # not moving: nothing to stop, and it stays armed
    assert w.check(300 * MS, moving=True) == "watchdog: no command for 100 ms while moving (limit 100 ms)"
    assert w.check(900 * MS, moving=True) is None and w.fired_count == 3


def test_without_a_speed_the_watchdog_assumes_standing_still() -> None:
    """A small budget (0.05 mm: 50 ms at 1 mm/s) tells "no speed given" (the full window) from any speed."""
    w = Watchdog(100, coast_budget_mm=0.05)
    assert w.window_ns() == 100 * MS and w.window_ns(1.0) == 50 * MS
    w.feed(0)
    assert w.deadline_ns() == 100 * MS and w.deadline_ns(1.0) == 50 * MS
    assert w.check(60 * MS, moving=True) is None  # the 100 ms window, not the 50 ms of 1 mm/s
    assert w.check(100 * MS, moving=True) == "watchdog: no command for 100 ms while moving (limit 100 ms)"


def test_the_shortened_window_is_budget_over_speed_in_whole_nanoseconds() -> None:
    w = Watchdog(100, coast_budget_mm=0.8)
    assert w.window_ns(8.000000004) == 99_999_999  # just above the budget speed: already shortened
    speeds = [8.5 + 0.0137 * i for i in range(2000)]
    assert [w.window_ns(v) for v in speeds] == [int(0.8 / v * 1e9) for v in speeds]
