"""Replay/reorder refusal and rate limits."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.errors import SafetyError
from app.safety.guards import CommandRateLimit, RateLimited, ReplayRefused, SequenceGuard, SlewLimit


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
    from app.safety.guards import KeyedRateLimit, RateLimited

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


# ---- boundaries (each pins a rule the surgery site relies on; scripts/mutation checks they bite) -------------


def test_a_fresh_guard_accepts_zero_and_refuses_a_repeat_with_its_code_and_count() -> None:
    g = SequenceGuard()
    assert g.last_seq == -1 and g.refused == 0  # nothing accepted yet
    g.accept(0)
    for _ in range(2):
        with pytest.raises(ReplayRefused, match=r"seq 0 is not above the last accepted 0") as err:
            g.accept(0)
        assert err.value.code == "replayed"
    assert g.refused == 2 and g.last_seq == 0
    g.accept(1)
    assert g.refused == 2 and g.last_seq == 1


def test_default_rate_limit_is_a_burst_of_30_then_120_per_second() -> None:
    rl = CommandRateLimit()
    t = 10**12
    for _ in range(30):
        rl.take(t)
    with pytest.raises(RateLimited, match="more than 120 commands/s") as err:
        rl.take(t)
    assert err.value.code == "rate_limited"
    step = 1_000_000_000 // 120  # one token's worth, rounded down: not quite a whole token yet
    with pytest.raises(RateLimited):
        rl.take(t + step)
    t += step + 1
    rl.take(t)  # now it is
    for _ in range(200):  # a steady 120 Hz master is never refused
        t += 1_000_000_000 // 120 + 1
        rl.take(t)


def test_rate_limit_refills_at_its_rate_up_to_the_burst_only() -> None:
    rl = CommandRateLimit(rate_hz=10, burst=3)
    rl.take(0)
    rl.take(0)
    rl.take(60 * 1_000_000_000)  # a minute idle refills to the burst, no further
    rl.take(60 * 1_000_000_000)
    rl.take(60 * 1_000_000_000)
    with pytest.raises(RateLimited, match="more than 10 commands/s"):
        rl.take(60 * 1_000_000_000)
    rl.take(60 * 1_000_000_000 + 100_000_000)  # 100 ms at 10 Hz: exactly one token back
    with pytest.raises(RateLimited):
        rl.take(60 * 1_000_000_000 + 199_000_000)  # 99 ms later: 0.99 of one


def test_the_first_slew_step_is_limited_to_max_step_however_late_it_comes() -> None:
    with pytest.raises(SafetyError, match=r"speed step \+10.50 exceeds 10.00 allowed \(acceleration limit 100/s²\)"):
        SlewLimit(max_accel=100.0, max_step=10.0).check(10.5, 10**12)
    SlewLimit(max_accel=100.0, max_step=10.0).check(10.0, 10**12)  # exactly max_step is allowed
    SlewLimit(max_accel=100.0, max_step=10.0).check(-10.0, 10**12)


def test_slew_allowance_grows_with_the_time_since_the_last_accepted_command() -> None:
    sl = SlewLimit(max_accel=100.0, max_step=10.0)
    sl.check(10.0, 0)
    sl.check(30.0, 100_000_000)  # 100 ms: 10 + 100 x 0.1 = 20 allowed, a step of exactly 20
    with pytest.raises(SafetyError):
        sl.check(50.5, 200_000_000)  # 20.5 > 20
    sl.check(50.0, 200_000_000)  # the refused command did not move the reference: 50 - 30 = 20
    with pytest.raises(SafetyError):
        sl.check(70.0, 150_000_000)  # time going backwards counts as no time: only max_step
    sl.check(60.0, 150_000_000)


def test_slowing_down_is_always_allowed_and_becomes_the_new_reference() -> None:
    sl = SlewLimit(max_accel=100.0, max_step=10.0)
    sl.check(10.0, 0)
    sl.check(20.0, 0)
    sl.check(5.0, 0)  # slower, same direction: allowed at once
    with pytest.raises(SafetyError):
        sl.check(15.5, 0)  # measured from 5, not from 20
    sl.check(15.0, 0)
    sl.check(0.0, 0)  # a stop from any speed
    with pytest.raises(SafetyError):
        sl.check(-10.5, 0)  # measured from the stop
    sl.check(-10.0, 0)
    with pytest.raises(SafetyError, match=r"speed step \+20.00"):
        sl.check(10.0, 0)  # reversing is not slowing down: the whole step counts


def test_reversing_is_limited_even_to_a_slow_speed() -> None:
    sl = SlewLimit(max_accel=0.0, max_step=10.0)
    sl.check(-10.0, 0)
    with pytest.raises(SafetyError, match=r"speed step \+11.00"):
        sl.check(1.0, 0)  # slower than before, but the other way: a step of 11


def test_slowing_down_below_one_unit_is_allowed_at_once() -> None:
    sl = SlewLimit(max_accel=0.0, max_step=0.125)
    for k in range(1, 6):
        sl.check(k / 8, 0)  # ramp to 0.625 in allowed steps
    sl.check(0.125, 0)  # a step of -0.5, more than max_step, but slowing down
    with pytest.raises(SafetyError):
        sl.check(0.375, 0)  # measured from 0.125


def test_keyed_rate_limit_forgets_a_bucket_only_once_it_has_refilled() -> None:
    from app.safety.guards import KeyedRateLimit

    t0 = 100 * 1_000_000_000
    lim = KeyedRateLimit(rate_hz=2.0, burst=3, what="join", max_keys=1)
    for _ in range(3):
        lim.take("a", t0)
    with pytest.raises(RateLimited, match="too many joins from too many places at once"):
        lim.take("b", t0 + 1_400_000_000)  # "a" has 2.8 of 3 tokens back: still in use, kept
    assert len(lim) == 1
    lim.take("b", t0 + 1_600_000_000)  # "a" is full again (idle): forgotten, room for "b"
    assert len(lim) == 1 and lim.refused == 1


def test_keyed_rate_limit_keeps_ten_thousand_keys_by_default() -> None:
    from app.safety.guards import KeyedRateLimit

    lim = KeyedRateLimit(rate_hz=1.0, burst=1, what="join")
    for k in range(10_000):
        lim.take(f"k{k}", 0)
    with pytest.raises(RateLimited, match="too many joins"):
        lim.take("one more", 0)
    assert len(lim) == 10_000
