"""Rolling statistics over a time window, pure (time passed in): medians and p99, jitter, rates.

Used by :mod:`app.net.delay_stats`. A window keeps the samples of the last ``window_ns`` (and at most
``max_samples``); summaries sort a copy, which at telemetry rates (a few hundred samples) costs microseconds.
Samples older than the window are dropped as new ones arrive, not only when the window is read: unread (no
dashboard open) a 10 s window at 30 Hz used to fill up to ``max_samples`` (11 minutes of samples), the
operation site's memory climb in bench/load.py's soak (issue 21; tests/net/test_delay_stats.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

__all__ = ["RateMeter", "RfcJitter", "RollingWindow", "Summary", "percentile"]


def percentile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolated percentile ``q`` in [0, 100] of an already sorted non-empty list."""
    if not sorted_values:
        return math.nan
    pos = (len(sorted_values) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


@dataclass(frozen=True, slots=True)
class Summary:
    """Statistics of one metric over the window (ms for delays). ``count`` 0 means no data (NaNs)."""

    count: int
    median: float
    p99: float
    mean: float
    minimum: float
    maximum: float
    last: float

    def to_dict(self) -> dict[str, float | int | None]:
        def clean(v: float) -> float | None:
            return None if math.isnan(v) else round(v, 4)

        return {
            "count": self.count,
            "median": clean(self.median),
            "p99": clean(self.p99),
            "mean": clean(self.mean),
            "min": clean(self.minimum),
            "max": clean(self.maximum),
            "last": clean(self.last),
        }


_EMPTY = Summary(0, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)


class RollingWindow:
    """Samples ``(t_ns, value)`` of the last ``window_ns`` (before the newest sample's time, or a read's ``now_ns``)."""

    def __init__(self, window_ns: int, max_samples: int = 20_000) -> None:
        self.window_ns = window_ns
        self._d: deque[tuple[int, float]] = deque(maxlen=max_samples)

    def add(self, t_ns: int, value: float) -> None:
        self._d.append((t_ns, value))
        self._trim(t_ns)  # amortised O(1): each sample is dropped once

    def __len__(self) -> int:
        """Samples held (those of the window up to the newest sample)."""
        return len(self._d)

    def _trim(self, now_ns: int) -> None:
        cut = now_ns - self.window_ns
        while self._d and self._d[0][0] < cut:
            self._d.popleft()

    def values(self, now_ns: int) -> list[float]:
        self._trim(now_ns)
        return [v for _, v in self._d]

    def summary(self, now_ns: int) -> Summary:
        vals = self.values(now_ns)
        if not vals:
            return _EMPTY
        last = vals[-1]
        vals.sort()
        return Summary(
            len(vals), percentile(vals, 50), percentile(vals, 99), sum(vals) / len(vals), vals[0], vals[-1], last
        )


class RfcJitter:
    """Interarrival jitter of RFC 3550 §6.4.1: ``J += (|D| - J) / 16`` with
    ``D = (R_i - R_{i-1}) - (S_i - S_{i-1})``; clock offsets cancel, so send and receive times may be on
    different clocks. Value in ms."""

    def __init__(self) -> None:
        self._prev: tuple[int, int] | None = None
        self.jitter_ms = 0.0

    def add(self, t_send_ns: int, t_recv_ns: int) -> float:
        if self._prev is not None:
            d = (t_recv_ns - self._prev[1]) - (t_send_ns - self._prev[0])
            self.jitter_ms += (abs(d) / 1e6 - self.jitter_ms) / 16.0
        self._prev = (t_send_ns, t_recv_ns)
        return self.jitter_ms


class RateMeter:
    """Events with a size (bytes) in the last ``window_ns``: events/s and bytes/s, plus binned history."""

    def __init__(self, window_ns: int, max_events: int = 50_000) -> None:
        self.window_ns = window_ns
        self._d: deque[tuple[int, int]] = deque(maxlen=max_events)
        self.total_events = 0
        self.total_bytes = 0

    def add(self, t_ns: int, nbytes: int) -> None:
        self._d.append((t_ns, nbytes))
        self._trim(t_ns)
        self.total_events += 1
        self.total_bytes += nbytes

    def __len__(self) -> int:
        """Events held (those of the window up to the newest event)."""
        return len(self._d)

    def _trim(self, now_ns: int) -> None:
        cut = now_ns - self.window_ns
        while self._d and self._d[0][0] < cut:
            self._d.popleft()

    def rates(self, now_ns: int, span_ns: int | None = None) -> tuple[float, float]:
        """(events/s, bytes/s) over the last ``span_ns`` (default 2 s, at most the window)."""
        self._trim(now_ns)
        span = min(span_ns or 2_000_000_000, self.window_ns)
        cut = now_ns - span
        n = b = 0
        for t, size in reversed(self._d):
            if t < cut:
                break
            n += 1
            b += size
        return n / (span / 1e9), b / (span / 1e9)

    def binned(self, now_ns: int, bin_ns: int, t0_ns: int) -> tuple[list[float], list[float], list[float]]:
        """History over the window in bins of ``bin_ns``: (bin end times in s since ``t0_ns``, events/s,
        bytes/s). The current, incomplete bin is left out."""
        self._trim(now_ns)
        last_end = now_ns - (now_ns - t0_ns) % bin_ns
        first_end = max(last_end - self.window_ns + bin_ns, t0_ns + bin_ns)
        nbins = max(0, (last_end - first_end) // bin_ns + 1)
        ev = [0.0] * nbins
        by = [0.0] * nbins
        for t, size in self._d:
            i = (t - (first_end - bin_ns)) // bin_ns
            if 0 <= i < nbins:
                ev[i] += 1
                by[i] += size
        scale = 1e9 / bin_ns
        times = [(first_end + i * bin_ns - t0_ns) / 1e9 for i in range(nbins)]
        return times, [e * scale for e in ev], [b * scale for b in by]
