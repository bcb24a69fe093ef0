"""Command guards: sequence numbers against replay and reordering, and rate / acceleration limits.

Pure: time is passed in. The surgery site keeps one :class:`SequenceGuard` for its whole lifetime, across
reconnections, and tells each new control connection the last sequence it accepted (so an operation site
that restarted continues above it, while a replayed old command is refused).
"""

from __future__ import annotations

from dataclasses import dataclass

from app.errors import SafetyError

__all__ = ["CommandRateLimit", "KeyedRateLimit", "RateLimited", "ReplayRefused", "SequenceGuard", "SlewLimit"]


class ReplayRefused(SafetyError):
    """A command's sequence number is not above the last accepted one (replayed or reordered)."""

    code = "replayed"


class RateLimited(SafetyError):
    """Commands arrive faster than the allowed rate."""

    code = "rate_limited"


class SequenceGuard:
    """Accept strictly increasing sequence numbers only."""

    def __init__(self, last_seq: int = -1) -> None:
        self.last_seq = last_seq
        self.refused = 0

    def accept(self, seq: int) -> None:
        if seq <= self.last_seq:
            self.refused += 1
            raise ReplayRefused(
                f"command seq {seq} is not above the last accepted {self.last_seq}: replayed or reordered, refused"
            )
        self.last_seq = seq


@dataclass(slots=True)
class CommandRateLimit:
    """Token bucket: ``rate_hz`` sustained, ``burst`` at once. A master sends about 30 Hz."""

    rate_hz: float = 120.0
    burst: float = 30.0
    _tokens: float = -1.0
    _t_ns: int = 0

    def take(self, now_ns: int) -> None:
        if self._tokens < 0:
            self._tokens, self._t_ns = self.burst, now_ns
        self._tokens = min(self.burst, self._tokens + (now_ns - self._t_ns) * 1e-9 * self.rate_hz)
        self._t_ns = now_ns
        if self._tokens < 1.0:
            raise RateLimited(f"more than {self.rate_hz:.0f} commands/s; slow the master down")
        self._tokens -= 1.0


class KeyedRateLimit:
    """One token bucket per key (an invitation, an address): ``rate_hz`` sustained, ``burst`` at once. A refused
    attempt uses up no token. At most ``max_keys`` buckets are kept; beyond that, full (idle) ones are forgotten,
    and if none is idle the key is refused (a flood of distinct keys must not grow memory)."""

    def __init__(self, rate_hz: float, burst: float, what: str, max_keys: int = 10_000) -> None:
        self.rate_hz, self.burst, self.what, self.max_keys = rate_hz, burst, what, max_keys
        self._buckets: dict[str, CommandRateLimit] = {}
        self.refused = 0

    def __len__(self) -> int:
        """How many keys have a bucket now."""
        return len(self._buckets)

    def take(self, key: str, now_ns: int) -> None:
        bucket = self._buckets.get(key)
        if bucket is None:
            if len(self._buckets) >= self.max_keys:
                self._forget_idle(now_ns)
            if len(self._buckets) >= self.max_keys:
                self.refused += 1
                raise RateLimited(f"too many {self.what}s from too many places at once; try again in a minute")
            bucket = self._buckets[key] = CommandRateLimit(self.rate_hz, self.burst)
        try:
            bucket.take(now_ns)
        except RateLimited:
            self.refused += 1
            raise RateLimited(
                f"more than {self.burst:g} {self.what}s at once or {self.rate_hz:g}/s; try again in a few seconds"
            ) from None

    def _forget_idle(self, now_ns: int) -> None:
        for key, b in list(self._buckets.items()):
            if b._tokens + (now_ns - b._t_ns) * 1e-9 * b.rate_hz >= b.burst:
                del self._buckets[key]


@dataclass(slots=True)
class SlewLimit:
    """Refuse a speed step larger than ``max_accel`` allows since the last accepted command.

    A stop (target 0) is always allowed: decelerating is what the manipulator does safely by itself.
    """

    max_accel: float  # units/s^2
    max_step: float  # a step allowed regardless of the time since the last command (keyboard on/off)
    _last: float = 0.0
    _t_ns: int | None = None

    def check(self, value: float, now_ns: int) -> None:
        if value == 0.0 or (abs(value) <= abs(self._last) and value * self._last >= 0):
            self._last, self._t_ns = value, now_ns
            return
        dt = 0.0 if self._t_ns is None else max(0.0, (now_ns - self._t_ns) * 1e-9)
        allowed = self.max_step + self.max_accel * dt
        if abs(value - self._last) > allowed:
            raise SafetyError(
                f"speed step {value - self._last:+.2f} exceeds {allowed:.2f} allowed "
                f"(acceleration limit {self.max_accel:g}/s²); ramp the handle more gently"
            )
        self._last, self._t_ns = value, now_ns
