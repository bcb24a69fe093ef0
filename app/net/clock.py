"""NTP-style clock offset estimation between two monotonic clocks (first version; docs/protocol.md, "Clock sync").

Pure: the caller stamps the four times and passes them in. One exchange gives

    t0  local clock when the ping was sent
    t1  remote clock when the ping was received
    t2  remote clock when the pong was sent
    t3  local clock when the pong was received

    offset = ((t1 - t0) + (t2 - t3)) / 2      remote minus local
    delay  = (t3 - t0) - (t2 - t1)            round trip, less the remote's turnaround

The estimate with the smallest round trip of the last ``window`` samples is kept (the classic NTP clock
filter, RFC 5905 section 10): queueing only ever adds delay, so the fastest exchange is the least biased; its
error is bounded by half its round trip.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

__all__ = ["ClockSample", "ClockSync"]


@dataclass(frozen=True, slots=True)
class ClockSample:
    """One exchange reduced to offset (remote minus local) and round-trip delay, both ns; ``t_local_ns`` = t3."""

    offset_ns: int
    delay_ns: int
    t_local_ns: int


class ClockSync:
    """Keeps the minimum-delay sample of the last ``window`` exchanges.

    Before the first sample, :attr:`offset_ns` is 0 and :attr:`error_ns` is ``None`` (unknown).
    """

    def __init__(self, window: int = 16) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self._best: ClockSample | None = None

    def add_sample(self, t0_ns: int, t1_ns: int, t2_ns: int, t3_ns: int) -> ClockSample | None:
        """Add one ping/pong exchange. Returns the sample, or ``None`` when it is impossible (negative round
        trip: the stamps are inconsistent) and was ignored."""
        delay = (t3_ns - t0_ns) - (t2_ns - t1_ns)
        if delay < 0 or t3_ns < t0_ns or t2_ns < t1_ns:
            return None
        sample = ClockSample(offset_ns=((t1_ns - t0_ns) + (t2_ns - t3_ns)) // 2, delay_ns=delay, t_local_ns=t3_ns)
        self._samples.append(sample)
        self._best = min(self._samples, key=lambda s: s.delay_ns)
        return sample

    @property
    def synced(self) -> bool:
        return self._best is not None

    @property
    def offset_ns(self) -> int:
        """Remote clock minus local clock, ns (0 before the first sample)."""
        return self._best.offset_ns if self._best is not None else 0

    @property
    def error_ns(self) -> int | None:
        """Bound on the error of :attr:`offset_ns`: half the round trip of the sample used (None if unsynced)."""
        return self._best.delay_ns // 2 if self._best is not None else None

    @property
    def delay_ns(self) -> int | None:
        """Round trip of the sample used (None if unsynced)."""
        return self._best.delay_ns if self._best is not None else None

    @property
    def samples(self) -> int:
        return len(self._samples)

    def remote_to_local(self, t_ns: int) -> int:
        """Map a remote-clock time onto the local clock."""
        return t_ns - self.offset_ns

    def local_to_remote(self, t_ns: int) -> int:
        """Map a local-clock time onto the remote clock."""
        return t_ns + self.offset_ns
