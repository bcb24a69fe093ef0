"""Replay/reorder refusal and rate limits."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.errors import SafetyError
from app.sessions.guards import CommandRateLimit, RateLimited, ReplayRefused, SequenceGuard, SlewLimit


@given(st.lists(st.integers(0, 2**32 - 1), max_size=60))
def test_sequence_guard_accepts_exactly_the_strictly_increasing_prefix_maxima(seqs: list[int]) -> None:
    g = SequenceGuard()
    best = -1
    for s in seqs:
        if s > best:
            g.accept(s)
            best = s
        else:
            with pytest.raises(ReplayRefused, match="replayed or reordered"):
                g.accept(s)
    assert g.last_seq == best


def test_guard_continues_across_connections() -> None:
    g = SequenceGuard()
    g.accept(10)
    g2 = SequenceGuard(last_seq=g.last_seq)  # the surgery site tells the new link where it stands
    with pytest.raises(ReplayRefused):
        g2.accept(10)
    g2.accept(11)


def test_rate_limit() -> None:
    rl = CommandRateLimit(rate_hz=10, burst=3)
    t = 0
    for _ in range(3):
        rl.take(t)
    with pytest.raises(RateLimited):
        rl.take(t)
    rl.take(t + 100_000_000)  # 100 ms later one token is back


def test_slew_limit() -> None:
    sl = SlewLimit(max_accel=100.0, max_step=10.0)
    sl.check(10.0, 0)  # a key press: one allowed step
    with pytest.raises(SafetyError, match="acceleration limit"):
        sl.check(25.0, 1_000_000)  # +15 within 1 ms
    sl.check(20.0, 1_000_000)
    sl.check(0.0, 1_000_001)  # stopping is always allowed


def test_keyed_rate_limit_per_key_and_bounded_memory() -> None:
    """Joins per invitation and per address (issue 15, item 4): ``burst`` at once per key, then ``rate_hz``; a
    refused attempt uses up no token; the buckets kept are bounded."""
    from app.sessions.guards import KeyedRateLimit, RateLimited

    lim = KeyedRateLimit(rate_hz=1.0, burst=3, what="join", max_keys=4)
    for _ in range(3):
        lim.take("a", 0)
    with pytest.raises(RateLimited, match="more than 3 joins at once"):
        lim.take("a", 0)
    lim.take("b", 0)  # another key has its own bucket
    with pytest.raises(RateLimited):
        lim.take("a", 500_000_000)  # half a token
    lim.take("a", 1_000_000_000)  # refused attempts did not use it up
    lim.take("c", 0)
    lim.take("d", 0)
    with pytest.raises(RateLimited, match="too many places"):
        lim.take("e", 0)  # 4 buckets, none idle
    lim.take("e", 10**12)  # later the idle ones are forgotten
    assert lim.refused == 3
