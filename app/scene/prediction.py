"""Delay compensation by prediction: where the tip is *now*, given where it was when captured.

The operation site sees the tip as it was at ``t_capture`` (surgery clock). With the clock offset carried in the
RELAY section (``t_operation = t_surgery + offset_ns``) the age of the frame on the operation site's clock is
``now - (t_capture + offset)`` (:func:`app.protocol.telemetry.capture_on_operation_clock`; unknown until the
clocks are synchronised): the one-way delay (capture, tracking, network) plus the time the frame has spent
on this site. The ghost tip is the tip extrapolated along its velocity by that age, a first-order (constant
velocity) predictor, the simplest of the predictive displays used against teleoperation delay
(Bejczy, Kim & Venema 1990). The horizon is capped: beyond a few hundred ms a straight-line guess is worse than
none.

Velocity, in order of preference:
1. ``speed_mm_s`` from telemetry (along the catheter axis, + = advancing) times the catheter's tip direction
   (the last segment of its world shape);
2. a finite difference of recent world tips over their capture times (:class:`VelocityEstimator`).

Pure: times are passed in (ns).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.protocol.telemetry import Telemetry, capture_on_operation_clock

__all__ = ["DEFAULT_MAX_HORIZON_S", "FrameDelay", "VelocityEstimator", "frame_delay", "predict_tip"]

F64 = npt.NDArray[np.float64]
DEFAULT_MAX_HORIZON_S = 0.5


@dataclass(frozen=True, slots=True)
class FrameDelay:
    """How old a frame is on the operation site's clock (ns).

    ``link_ns``: capture -> received here (one-way delay incl. tracking), ``None`` without a RELAY section.
    ``age_ns``: capture -> ``now`` (what prediction compensates), ``None`` without RELAY.
    ``offset_error_ns``: uncertainty of both (half the clock-sync round trip).
    """

    link_ns: int | None
    age_ns: int | None
    offset_error_ns: int | None


def frame_delay(frame: Telemetry, now_ns: int) -> FrameDelay:
    """Delays of ``frame`` at operation-site time ``now_ns`` (same clock as ``relay.t_received_ns``)."""
    r = frame.relay
    t_capture_here = capture_on_operation_clock(frame)
    if r is None or t_capture_here is None:
        return FrameDelay(None, None, None)
    return FrameDelay(r.t_received_ns - t_capture_here, now_ns - t_capture_here, r.offset_error_ns)


def predict_tip(
    tip_mm: npt.ArrayLike,
    velocity_mm_s: npt.ArrayLike | None,
    delay_s: float | None,
    max_horizon_s: float = DEFAULT_MAX_HORIZON_S,
) -> F64:
    """The tip extrapolated along ``velocity_mm_s`` by ``delay_s`` (capped to ``[0, max_horizon_s]``).

    Returns the tip itself when the velocity or the delay is unknown (the ghost then sits on the tip).
    """
    tip = np.asarray(tip_mm, dtype=np.float64)
    if velocity_mm_s is None or delay_s is None or not math.isfinite(delay_s):
        return tip.copy()
    v = np.asarray(velocity_mm_s, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        return tip.copy()
    h = min(max(delay_s, 0.0), max_horizon_s)
    return tip + v * h


class VelocityEstimator:
    """World-frame tip velocity (mm/s) from telemetry.

    Call :meth:`update` once per frame with the world tip, the frame's capture time, and optionally the
    telemetry's signed axial speed and the tip direction; read :attr:`velocity`.
    The finite difference spans ``window_s`` of capture time, so 30 Hz tracking jitter averages out.
    """

    def __init__(self, window_s: float = 0.2) -> None:
        self._window_ns = int(window_s * 1e9)
        self._hist: deque[tuple[int, F64]] = deque(maxlen=64)
        self.velocity: F64 | None = None

    def reset(self) -> None:
        self._hist.clear()
        self.velocity = None

    def update(
        self,
        tip_mm: npt.ArrayLike,
        t_capture_ns: int,
        speed_mm_s: float | None = None,
        tip_direction: npt.ArrayLike | None = None,
    ) -> F64 | None:
        tip = np.asarray(tip_mm, dtype=np.float64)
        if self._hist and t_capture_ns <= self._hist[-1][0]:
            self._hist.clear()  # clock went back (a new session): start over
        self._hist.append((t_capture_ns, tip))
        while len(self._hist) > 2 and t_capture_ns - self._hist[1][0] >= self._window_ns:
            self._hist.popleft()
        if speed_mm_s is not None and math.isfinite(speed_mm_s) and tip_direction is not None:
            d = np.asarray(tip_direction, dtype=np.float64)
            n = float(np.linalg.norm(d))
            if n > 1e-9:
                self.velocity = d / n * float(speed_mm_s)
                return self.velocity
        if len(self._hist) >= 2:
            t0, p0 = self._hist[0]
            dt = (t_capture_ns - t0) * 1e-9
            if dt > 0:
                self.velocity = (tip - p0) / dt
                return self.velocity
        self.velocity = None
        return None
