"""Clock sync (pure, fake clocks): recovers a known offset under asymmetric synthetic delays, its error bound
always holds, it tracks drift, and it ignores impossible exchanges."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.net.clock import ClockSync

MS = 1_000_000


def _exchange(sync: ClockSync, t_local: int, remote_of, fwd: int, back: int, turnaround: int = 20_000) -> None:  # type: ignore[no-untyped-def]
    t0 = t_local
    t1 = remote_of(t0 + fwd)
    t2 = t1 + turnaround
    t3 = t0 + fwd + turnaround + back
    sync.add_sample(t0, t1, t2, t3)


def test_recovers_known_offset_under_asymmetric_queueing() -> None:
    """Both directions take 1 ms at best; one direction queues heavily (0-40 ms), the other lightly."""
    offset = 123_456_789
    rng = random.Random(7)
    sync = ClockSync()
    t = 10_000 * MS
    for _ in range(40):
        fwd = 1 * MS + int(rng.expovariate(1 / (10 * MS))) if rng.random() < 0.8 else 1 * MS
        back = 1 * MS + int(rng.expovariate(1 / (0.3 * MS)))
        _exchange(sync, t, lambda x: x + offset, fwd, back)
        t += 500 * MS
        assert sync.error_ns is not None
        assert abs(sync.offset_ns - offset) <= sync.error_ns  # the bound always holds
    assert abs(sync.offset_ns - offset) < 0.2 * MS
    assert sync.error_ns < 1.3 * MS  # about half the best round trip (2 ms)


def test_fixed_asymmetry_is_inside_the_bound() -> None:
    """A constant asymmetry (5 ms out, 1 ms back) cannot be seen by any two-way method; the bound covers it."""
    offset = -987_654_321
    sync = ClockSync()
    for i in range(20):
        _exchange(sync, i * 100 * MS, lambda x: x + offset, 5 * MS, 1 * MS)
    assert abs(sync.offset_ns - offset) == pytest.approx(2 * MS, abs=0.05 * MS)
    assert sync.error_ns is not None and abs(sync.offset_ns - offset) <= sync.error_ns


def test_tracks_drift_and_keeps_the_bound() -> None:
    skew = 40e-6  # the remote clock runs 40 ppm fast
    base = 5_000 * MS
    rng = random.Random(3)
    sync = ClockSync(drift_min_span_ns=5_000 * MS)
    t = 0
    for _ in range(240):  # 2 minutes at 0.5 s
        fwd = 200_000 + int(rng.expovariate(1 / 300_000))
        back = 200_000 + int(rng.expovariate(1 / 300_000))
        _exchange(sync, t, lambda x: x + base + round(skew * x), fwd, back)
        t += 500 * MS
    assert sync.skew_ppm == pytest.approx(40.0, abs=3.0)
    now = t + 2_000 * MS  # two seconds after the last exchange
    true = base + round(skew * now)
    err = sync.error_at(now)
    assert err is not None and abs(sync.offset_at(now) - true) <= err < 1 * MS
    assert abs(sync.remote_to_local(sync.local_to_remote(now)) - now) < 1000


def test_unsynced_and_impossible_samples() -> None:
    sync = ClockSync()
    assert not sync.synced and sync.offset_ns == 0 and sync.error_ns is None and sync.delay_ns is None
    assert sync.add_sample(100, 50, 40, 200) is None  # t2 < t1
    assert sync.add_sample(100, 150, 160, 105) is None  # negative round trip
    assert sync.rejected == 2 and sync.samples == 0
    assert sync.add_sample(0, 1000, 1100, 300) is not None
    assert sync.synced and sync.delay_ns == 200 and sync.error_ns == 100
    sync.reset()
    assert not sync.synced
    with pytest.raises(ValueError):
        ClockSync(window=0)


@settings(deadline=None)  # a loaded 2-core CI must not turn slowness into failures
@given(
    st.integers(-(10**12), 10**12),
    st.lists(st.tuples(st.integers(0, 50 * MS), st.integers(0, 50 * MS), st.integers(0, MS)), min_size=1, max_size=30),
)
def test_bound_holds_for_any_delays(offset: int, exchanges: list[tuple[int, int, int]]) -> None:
    sync = ClockSync(window=8)
    t = 0
    for fwd, back, turn in exchanges:
        _exchange(sync, t, lambda x: x + offset, fwd, back, turn)
        t += 100 * MS
        assert sync.error_ns is not None and abs(sync.offset_ns - offset) <= sync.error_ns + 1
