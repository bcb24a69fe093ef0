"""NTP-style clock offset estimation between two monotonic clocks (docs/delay.md, "Clock sync"). Pure.

The caller stamps the four times of a ping/pong exchange and passes them in:

    t0  local clock when the ping was sent
    t1  remote clock when the ping was received
    t2  remote clock when the pong was sent
    t3  local clock when the pong was received

    offset = ((t1 - t0) + (t2 - t3)) / 2      remote minus local
    delay  = (t3 - t0) - (t2 - t1)            round trip, less the remote's turnaround

Whatever the asymmetry of the two directions, the true offset of that exchange lies within ``offset ± delay/2``
(each direction took between 0 and ``delay``). Hence:

* **minimum-delay filter** (the NTP clock filter, RFC 5905 §10): of the last ``window`` exchanges the one with
  the smallest round trip has the tightest bound, since queueing only ever adds delay;
* **drift tracking**: two crystal clocks drift by tens of ppm. With enough history (``drift_min_span_ns``) a
  weighted least-squares line through the low-delay samples gives the skew (remote rate minus local rate) and
  the offset is extrapolated from the best sample along it, ``offset(t) = offset_best + skew · (t - t_best)``;
* **error bound**: ``delay_best / 2`` plus how far the offset may have wandered since that sample, at the skew's
  uncertainty (its standard error, at least ``drift_floor_ppm``) or, before a fit, at ``assumed_drift_ppm``.

Monotonic clocks of two processes on one machine share their rate (skew ~ 0). API of the first version kept:
``add_sample``, ``offset_ns``, ``error_ns``, ``delay_ns``, ``synced``, ``samples``, ``remote_to_local``,
``local_to_remote``; added ``offset_at``, ``error_at``, ``skew_ppm``, ``reset``.
"""

from __future__ import annotations

import math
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
    """Offset of a remote clock from the local one, from ping/pong exchanges.

    Before the first sample :attr:`offset_ns` is 0 and :attr:`error_ns` is ``None`` (unknown).
    ``window`` exchanges compete for the minimum delay; ``history`` exchanges (default 8 x window) feed the
    drift fit, which needs them to span ``drift_min_span_ns``.
    """

    def __init__(
        self,
        window: int = 16,
        *,
        history: int | None = None,
        drift_min_span_ns: int = 5_000_000_000,
        assumed_drift_ppm: float = 100.0,
        drift_floor_ppm: float = 0.5,
    ) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        hist = history if history is not None else 8 * window
        if hist < window:
            raise ValueError(f"history ({hist}) must be >= window ({window})")
        self.window = window
        self._samples: deque[ClockSample] = deque(maxlen=hist)
        self._best: ClockSample | None = None
        self._skew = 0.0  # remote rate minus local rate (dimensionless, 1e-6 = 1 ppm)
        self._skew_err: float | None = None  # standard error of the skew; None before a fit
        self._drift_min_span_ns = drift_min_span_ns
        self._assumed_drift = assumed_drift_ppm * 1e-6
        self._drift_floor = drift_floor_ppm * 1e-6
        self.rejected = 0

    def reset(self) -> None:
        """Forget every sample (the remote restarted: its clock may be a different one)."""
        self._samples.clear()
        self._best = None
        self._skew, self._skew_err = 0.0, None

    def add_sample(self, t0_ns: int, t1_ns: int, t2_ns: int, t3_ns: int) -> ClockSample | None:
        """Add one ping/pong exchange. Returns the sample, or ``None`` when it is impossible (negative round
        trip: the stamps are inconsistent) and was ignored."""
        delay = (t3_ns - t0_ns) - (t2_ns - t1_ns)
        if delay < 0 or t3_ns < t0_ns or t2_ns < t1_ns:
            self.rejected += 1
            return None
        sample = ClockSample(offset_ns=((t1_ns - t0_ns) + (t2_ns - t3_ns)) // 2, delay_ns=delay, t_local_ns=t3_ns)
        self._samples.append(sample)
        self._fit_drift()
        recent = list(self._samples)[-self.window :]
        # The tightest bound now, counting how far each candidate may have drifted since it was taken.
        now = sample.t_local_ns
        self._best = min(recent, key=lambda s: s.delay_ns / 2 + self._drift_bound() * (now - s.t_local_ns))
        return sample

    def _drift_bound(self) -> float:
        if self._skew_err is None:
            return self._assumed_drift
        return max(self._skew_err, self._drift_floor)

    def _fit_drift(self) -> None:
        """Weighted least squares of offset on local time over the low-delay half of the history."""
        s = list(self._samples)
        if len(s) < 8 or s[-1].t_local_ns - s[0].t_local_ns < self._drift_min_span_ns:
            return
        delays = sorted(x.delay_ns for x in s)
        cut = delays[len(delays) // 2]
        pts = [x for x in s if x.delay_ns <= cut]  # at least len(s) // 2 + 1 >= 5 of the >= 8 samples
        t_ref = pts[0].t_local_ns
        # weight 1/bound^2: a sample's offset is known within delay/2
        w = [1.0 / max(x.delay_ns / 2, 1000.0) ** 2 for x in pts]
        xs = [(x.t_local_ns - t_ref) / 1e9 for x in pts]  # s
        ys = [float(x.offset_ns) for x in pts]  # ns
        sw = sum(w)
        mx = sum(wi * xi for wi, xi in zip(w, xs, strict=True)) / sw
        my = sum(wi * yi for wi, yi in zip(w, ys, strict=True)) / sw
        sxx = sum(wi * (xi - mx) ** 2 for wi, xi in zip(w, xs, strict=True))
        if sxx <= 0:
            return
        slope = sum(wi * (xi - mx) * (yi - my) for wi, xi, yi in zip(w, xs, ys, strict=True)) / sxx  # ns/s
        resid = sum(wi * (yi - my - slope * (xi - mx)) ** 2 for wi, xi, yi in zip(w, xs, ys, strict=True))
        dof = len(pts) - 2  # >= 3 (see pts)
        se = math.sqrt(resid / dof / sxx)  # ns/s
        self._skew = slope * 1e-9
        self._skew_err = se * 1e-9

    # ---- answers --------------------------------------------------------------------------------------------
    @property
    def synced(self) -> bool:
        return self._best is not None

    @property
    def samples(self) -> int:
        return len(self._samples)

    @property
    def skew_ppm(self) -> float:
        """Estimated rate of the remote clock minus the local one, ppm (0 until the drift fit has data)."""
        return self._skew * 1e6

    def offset_at(self, t_local_ns: int) -> int:
        """Remote minus local at local time ``t_local_ns``, ns (0 before the first sample)."""
        b = self._best
        if b is None:
            return 0
        return b.offset_ns + round(self._skew * (t_local_ns - b.t_local_ns))

    def error_at(self, t_local_ns: int) -> int | None:
        """Bound on the error of :meth:`offset_at` (None if unsynced)."""
        b = self._best
        if b is None:
            return None
        return b.delay_ns // 2 + math.ceil(self._drift_bound() * abs(t_local_ns - b.t_local_ns))

    def _latest(self) -> int:
        return self._samples[-1].t_local_ns if self._samples else 0

    @property
    def offset_ns(self) -> int:
        """Remote clock minus local clock, ns, as of the latest exchange (0 before the first sample)."""
        return self.offset_at(self._latest())

    @property
    def error_ns(self) -> int | None:
        """Bound on the error of :attr:`offset_ns`: half the round trip of the sample used, plus the drift
        allowance since it was taken (None if unsynced)."""
        return self.error_at(self._latest())

    @property
    def delay_ns(self) -> int | None:
        """Round trip of the sample used (None if unsynced)."""
        return self._best.delay_ns if self._best is not None else None

    def remote_to_local(self, t_ns: int) -> int:
        """Map a remote-clock time onto the local clock."""
        return t_ns - self.offset_at(t_ns - self.offset_ns)

    def local_to_remote(self, t_ns: int) -> int:
        """Map a local-clock time onto the remote clock."""
        return t_ns + self.offset_at(t_ns)
