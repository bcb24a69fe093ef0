"""Trainee metrics of a recorded session (pure; inputs are the recorded rows).

- time to each target branch: first time the tip comes within ``radius_px`` of the branch's polyline (its
  distal half as the chart camera sees it, :mod:`app.sessions.targets`), counted from the first frame;
- path length: sum of tip steps in px (steps over ``max_step_px`` are tracking jumps and are not counted),
  and in mm of insertion travel when the manipulator depth is recorded;
- force events: maximal runs of frames with force above ``force_threshold_n``; their number and the peak;
- retractions: runs in which the insertion depth decreases by more than ``retract_mm`` (else negative axial
  speed in px/s when no depth is recorded);
- time under delay: total time the recorded feedback delay exceeded ``delay_threshold_ms``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["MetricSettings", "TraineeMetrics", "compute_metrics"]


@dataclass(frozen=True, slots=True)
class MetricSettings:
    radius_px: float = 12.0
    max_step_px: float = 40.0
    force_threshold_n: float = 0.5
    retract_mm: float = 2.0
    retract_speed_px_s: float = 3.0
    delay_threshold_ms: float = 100.0


@dataclass(frozen=True, slots=True)
class TraineeMetrics:
    frames: int
    duration_s: float
    time_to_branch_s: dict[str, float | None]
    path_length_px: float
    insertion_travel_mm: float | None
    force_events: int
    peak_force_n: float | None
    retractions: int
    time_under_delay_s: float

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Maximal runs of True as (start, stop) index pairs."""
    if mask.size == 0:
        return []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def _distance_to_polyline(p: npt.NDArray[np.float64], line: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Distance of each point (N, 2) to a polyline (M, 2)."""
    if len(line) == 1:
        return np.asarray(np.linalg.norm(p - line[0], axis=1), dtype=np.float64)
    a, b = line[:-1], line[1:]
    ab = b - a
    denom = np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(2) / denom[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.asarray(np.linalg.norm(p[:, None, :] - closest, axis=2).min(axis=1), dtype=np.float64)


def compute_metrics(
    t_ns: Sequence[int],
    tip_px: Sequence[tuple[float, float] | None],
    speed_px_s: Sequence[float],
    force_n: Sequence[float | None],
    depth_mm: Sequence[float | None],
    delay_ms: Sequence[float | None],
    targets_px: Mapping[str, Sequence[tuple[float, float]]] | None = None,
    settings: MetricSettings | None = None,
) -> TraineeMetrics:
    """Metrics over one session's frames (all sequences of the same length, in time order)."""
    s = settings or MetricSettings()
    n = len(t_ns)
    if not all(len(x) == n for x in (tip_px, speed_px_s, force_n, depth_mm, delay_ms)):
        raise ValueError("all metric inputs must have one value per frame")
    if n == 0:
        return TraineeMetrics(0, 0.0, dict.fromkeys(targets_px or {}), 0.0, None, 0, None, 0, 0.0)
    t = (np.asarray(t_ns, dtype=np.int64) - int(t_ns[0])) * 1e-9
    dt = np.diff(t, append=t[-1])
    valid = np.array([p is not None for p in tip_px])
    xy = np.array([p if p is not None else (np.nan, np.nan) for p in tip_px], dtype=np.float64)

    path = 0.0
    vi = np.flatnonzero(valid)
    if len(vi) > 1:
        steps = np.linalg.norm(np.diff(xy[vi], axis=0), axis=1)
        path = float(steps[steps <= s.max_step_px].sum())

    time_to_branch: dict[str, float | None] = {}
    for name, line in (targets_px or {}).items():
        time_to_branch[name] = None
        if len(line) and len(vi):
            d = _distance_to_polyline(xy[vi], np.asarray(line, dtype=np.float64))
            hit = np.flatnonzero(d <= s.radius_px)
            if len(hit):
                time_to_branch[name] = float(t[vi[hit[0]]])

    f = np.array([np.nan if v is None else v for v in force_n], dtype=np.float64)
    force_runs = _runs(np.nan_to_num(f, nan=-np.inf) > s.force_threshold_n)
    peak = float(np.nanmax(f)) if np.any(np.isfinite(f)) else None

    dep = np.array([np.nan if v is None else v for v in depth_mm], dtype=np.float64)
    travel: float | None = None
    retractions = 0
    if np.any(np.isfinite(dep)):
        d_ok = dep[np.isfinite(dep)]
        travel = float(np.abs(np.diff(d_ok)).sum()) if len(d_ok) > 1 else 0.0
        # A retraction: depth falls by more than retract_mm below its high; it ends when depth climbs
        # retract_mm above the low it reached (hysteresis, so jitter does not count twice).
        high = low = float(d_ok[0])
        retracting = False
        for v in d_ok[1:]:
            if not retracting:
                high = max(high, v)
                if high - v > s.retract_mm:
                    retractions += 1
                    retracting, low = True, v
            else:
                low = min(low, v)
                if v - low > s.retract_mm:
                    retracting, high = False, v
    else:
        retractions = len(_runs(np.asarray(speed_px_s, dtype=np.float64) < -s.retract_speed_px_s))

    dl = np.array([np.nan if v is None else v for v in delay_ms], dtype=np.float64)
    under = float(dt[np.nan_to_num(dl, nan=-np.inf) > s.delay_threshold_ms].sum())
    return TraineeMetrics(
        frames=n,
        duration_s=float(t[-1]),
        time_to_branch_s=time_to_branch,
        path_length_px=path,
        insertion_travel_mm=travel,
        force_events=len(force_runs),
        peak_force_n=peak,
        retractions=retractions,
        time_under_delay_s=under,
    )
