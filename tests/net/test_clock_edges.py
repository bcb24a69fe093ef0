"""Clock sync at its edges: which exchanges are possible, which sample is kept, when the drift fit starts, what it
computes (checked against numpy's weighted least squares) and how fast the error bound grows. Fake clocks,
deterministic inputs; scripts/mutation counts on these (docs/testing.md)."""

from __future__ import annotations

import random

import numpy as np
import pytest

from app.net.clock import ClockSync

MS = 1_000_000
S = 1_000_000_000


def exchange(sync: ClockSync, t3: int, offset: int, delay: int) -> None:
    """A symmetric exchange ending at local ``t3``: the remote stamps once, half-way, at local + ``offset``."""
    t0 = t3 - delay
    t1 = t0 + delay // 2 + offset
    assert sync.add_sample(t0, t1, t1, t3) is not None


def test_a_zero_round_trip_is_possible_and_exact() -> None:
    sync = ClockSync()
    s = sync.add_sample(100, 150, 150, 100)
    assert s is not None and (s.offset_ns, s.delay_ns, s.t_local_ns) == (50, 0, 100)
    assert sync.synced and sync.offset_ns == 50 and sync.error_ns == 0 and sync.delay_ns == 0


def test_the_offset_is_rounded_down_to_whole_nanoseconds() -> None:
    sync = ClockSync()
    s = sync.add_sample(0, 1000, 1000, 1)  # (1000 + 999) / 2 = 999.5
    assert s is not None and s.offset_ns == 999 and s.delay_ns == 1
    assert sync.offset_ns == 999 and sync.error_ns == 0 and isinstance(sync.offset_at(10), int)


@pytest.mark.parametrize(
    "stamps",
    [
        (100, 50, 30, 90),  # the pong came back before the ping left (round trip alone is positive)
        (0, 100, 50, 200),  # the remote answered before it was asked
        (0, 0, 100, 50),  # the remote took longer than the whole round trip
    ],
)
def test_each_impossible_exchange_is_counted_and_ignored(stamps: tuple[int, int, int, int]) -> None:
    sync = ClockSync()
    assert sync.add_sample(*stamps) is None and sync.add_sample(*stamps) is None
    assert sync.rejected == 2 and sync.samples == 0 and not sync.synced and sync.error_ns is None
    assert sync.add_sample(1000, 1000, 1000, 1000) is not None and sync.rejected == 2


def test_the_default_window_is_the_last_16_exchanges() -> None:
    sync = ClockSync()
    exchange(sync, 0, 7, 0)  # the best there will be
    for k in range(1, 16):
        exchange(sync, 10 * k, 9, 100)
        assert sync.delay_ns == 0 and sync.offset_ns == 7
    exchange(sync, 160, 9, 100)  # the 17th: the best has left the window
    assert sync.delay_ns == 100 and sync.offset_ns == 9


def test_history_defaults_to_eight_windows_and_must_hold_one() -> None:
    sync = ClockSync(window=4)
    for k in range(100):
        exchange(sync, k * MS, 0, 10)
    assert sync.samples == 32
    assert ClockSync(window=4, history=4).window == 4
    with pytest.raises(ValueError, match=r"^history \(3\) must be >= window \(4\)$"):
        ClockSync(window=4, history=3)
    with pytest.raises(ValueError, match=r"^window must be >= 1, got 0$"):
        ClockSync(window=0)
    one = ClockSync(window=1)
    exchange(one, 0, 5, 0)
    exchange(one, 1, 6, 1000)
    assert one.offset_ns == 6  # a window of one keeps only the latest


@pytest.mark.parametrize(
    ("age_ns", "new_delay", "kept_delay"),
    [
        (20_000_000, 3000, 3000),  # 20 ms at 100 ppm = 2 µs of wander beats half of 3 µs: the new one
        (15_000_000, 4000, 0),  # 1.5 µs of wander is less than half of 4 µs: the old one
    ],
)
def test_an_old_sample_pays_for_how_far_the_clock_may_have_wandered(
    age_ns: int, new_delay: int, kept_delay: int
) -> None:
    sync = ClockSync()
    exchange(sync, 0, 0, 0)
    exchange(sync, age_ns, 0, new_delay)
    assert sync.delay_ns == kept_delay


def test_before_a_fit_the_bound_grows_at_the_assumed_drift() -> None:
    sync = ClockSync()
    exchange(sync, 10 * S, 0, 2000)
    assert sync.error_at(10 * S) == 1000
    assert sync.error_at(11 * S) == 1000 + 100_000  # 100 ppm of one second
    assert sync.error_at(9 * S) == 1000 + 100_000  # either side of the sample
    slow = ClockSync(assumed_drift_ppm=10.0)
    exchange(slow, 0, 0, 2000)
    assert slow.error_at(S) == 1000 + 10_000 and slow.skew_ppm == 0.0


def drifting(sync: ClockSync, times: list[int], skew: float, delay: int = 1000) -> None:
    for t in times:
        exchange(sync, t, 1_000_000 + round(skew * t), delay)


def test_the_drift_fit_needs_eight_exchanges_over_the_minimum_span() -> None:
    times = [0, S, 2 * S, 3 * S, 4 * S, 4_500 * MS, 4_800 * MS, 5 * S]
    sync = ClockSync()
    drifting(sync, [*times[:7], 6 * S], 50e-6)
    assert sync.skew_ppm == pytest.approx(50.0, abs=0.01)  # eight over more than 5 s: fitted
    seven = ClockSync()
    drifting(seven, times[:7], 50e-6)
    assert seven.skew_ppm == 0.0  # seven, however long, are not enough
    exact = ClockSync()
    drifting(exact, times, 50e-6)
    assert exact.skew_ppm == pytest.approx(50.0, abs=0.01)  # exactly the span counts
    short = ClockSync()
    drifting(short, [*times[:7], 5 * S - 1], 50e-6)
    assert short.skew_ppm == 0.0  # a nanosecond short does not
    late = ClockSync()  # the span is the time between the first and the last, wherever they lie
    drifting(late, [1000 * S + t for t in [*times[:7], 5 * S - 1]], 50e-6)
    assert late.skew_ppm == 0.0
    quick = ClockSync(drift_min_span_ns=7 * S // 10)
    drifting(quick, [k * S // 10 for k in range(8)], -20e-6)
    assert quick.skew_ppm == pytest.approx(-20.0, abs=0.05)


def test_a_fit_extrapolates_the_offset_along_the_skew() -> None:
    sync = ClockSync()
    drifting(sync, [k * S for k in range(12)], 40e-6)
    t_last = 11 * S
    for later in (0, S, 10 * S):
        assert sync.offset_at(t_last + later) == pytest.approx(1_000_000 + 40e-6 * (t_last + later), abs=2)
    assert sync.offset_ns == pytest.approx(1_000_000 + 40e-6 * t_last, abs=2)
    t = t_last + 3 * S
    assert sync.local_to_remote(t) == t + sync.offset_at(t)
    # back again to within skew x how far the offset moved since the latest exchange (40 ppm x 120 µs = 5 ns)
    assert sync.remote_to_local(sync.local_to_remote(t)) == pytest.approx(t, abs=6)
    assert sync.remote_to_local(sync.local_to_remote(t_last)) == pytest.approx(t_last, abs=1)


def test_a_perfect_fit_still_allows_the_drift_floor() -> None:
    sync = ClockSync()
    drifting(sync, [k * S for k in range(12)], 40e-6, delay=2000)
    t_last = 11 * S
    assert sync.error_at(t_last) == 1000
    assert sync.error_at(t_last + 2 * S) - sync.error_at(t_last + S) == pytest.approx(500, abs=1)  # 0.5 ppm
    firm = ClockSync(drift_floor_ppm=3.0)
    drifting(firm, [k * S for k in range(12)], 40e-6, delay=2000)
    assert firm.error_at(t_last + 2 * S) - firm.error_at(t_last + S) == pytest.approx(3000, abs=1)


def test_samples_on_one_instant_give_no_fit() -> None:
    sync = ClockSync(window=8, drift_min_span_ns=S)
    for _ in range(5):
        exchange(sync, 0, 0, 100)  # the low-delay half all at one instant: no slope to fit
    for _ in range(3):
        exchange(sync, 10 * S, 5000, 10_000)
    assert sync.skew_ppm == 0.0


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_the_drift_fit_is_weighted_least_squares_on_the_low_delay_half(seed: int) -> None:
    """Skew and its standard error equal numpy.polyfit's on the samples at or below the median delay, each
    weighted by 1/bound² (bound = half its round trip, at least 1 µs); the bound grows at that error."""
    rng = random.Random(seed)
    sync = ClockSync()
    rows: list[tuple[int, int, int]] = []
    for k in range(40):
        t = k * 250 * MS
        delay = rng.choice([1500, 2001, 2600, 4000, 9000, 30_000])
        queued = rng.randint(-40_000, 40_000) if delay > 5000 else 0  # the slow ones are far off: left out
        offset = 1_000_000 + round(30e-6 * t) + queued + rng.randint(-3, 3) * 20_000
        exchange(sync, t, offset, delay)
        rows.append((t, offset - delay % 2, delay))  # an odd round trip rounds the measured offset down
    delays = sorted(d for _, _, d in rows)
    cut = delays[len(delays) // 2]
    pts = [r for r in rows if r[2] <= cut]
    x = np.array([(t - pts[0][0]) / 1e9 for t, _, _ in pts])
    y = np.array([float(o) for _, o, _ in pts])
    w = np.array([1 / max(d / 2, 1000.0) for _, _, d in pts])
    (slope, _), cov = np.polyfit(x, y, 1, w=w, cov=True)
    assert sync.skew_ppm == pytest.approx(slope * 1e-3, rel=1e-9)
    se = float(np.sqrt(cov[0, 0])) * 1e-9
    assert se > 0.5e-6  # above the floor, so the growth below is the fit's own error
    t_last = rows[-1][0]
    growth = sync.error_at(t_last + 1001 * S) - sync.error_at(t_last + S)  # over 1000 s
    assert growth == pytest.approx(se * 1000 * S, abs=2)


def test_reset_forgets_samples_and_skew() -> None:
    sync = ClockSync()
    drifting(sync, [k * S for k in range(12)], 40e-6)
    assert sync.skew_ppm != 0.0
    sync.reset()
    assert sync.samples == 0 and not sync.synced and sync.skew_ppm == 0.0 and sync.offset_ns == 0
    exchange(sync, 100 * S, 0, 2000)
    assert sync.error_at(101 * S) == 1000 + 100_000  # back to the assumed drift: no fit survives a reset
