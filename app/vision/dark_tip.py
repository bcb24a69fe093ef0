"""A simple dark-tip detector: ``--tracker simple`` (exact for ``--source simple``'s synthetic look; the paper's
tracker is :class:`app.vision.tracker.PaperTracker`).

The catheter's radiopaque tip is the darkest blob in the image: threshold, take the largest dark component's
centroid. The catheter axis near the tip is the direction from the centroid of the darker-than-phantom shaft
pixels around the tip towards the tip; the signed speed along it (positive = advancing) comes from an
exponentially smoothed velocity. Pure apart from its own state; time is the frame's capture time.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError
from app.interfaces import TipObservation

__all__ = ["DarkTipDetector"]


class DarkTipDetector:
    """Implements :class:`app.interfaces.Tracker`.

    ``tip_max``: grey level at or below which a pixel belongs to the tip; ``shaft_max``: the shaft's.
    ``moving_px_s``: speed above which the tip counts as moving. ``smoothing``: EMA weight of the newest
    velocity sample (1 = no smoothing).
    """

    def __init__(
        self,
        tip_max: int = 40,
        shaft_max: int = 100,
        moving_px_s: float = 3.0,
        smoothing: float = 0.5,
        mm_per_px: float | None = None,
        axis_radius_px: int = 24,
    ) -> None:
        self.tip_max = tip_max
        self.shaft_max = shaft_max
        self.moving_px_s = moving_px_s
        self.smoothing = smoothing
        self.mm_per_px = mm_per_px
        self.axis_radius_px = axis_radius_px
        self.reset()

    def reset(self) -> None:
        self._last: tuple[float, float, int] | None = None
        self._vel = (0.0, 0.0)
        self._lost = 0

    def track(self, image: npt.NDArray[np.uint8], t_capture_ns: int) -> TipObservation:
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise TrackingError("the detector takes a uint8 grey (H, W) or BGR (H, W, 3) image")
        grey = image if image.ndim == 2 else np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), np.uint8)
        _, mask = cv2.threshold(grey, self.tip_max, 255, cv2.THRESH_BINARY_INV)
        n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            self._lost += 1
            self._last = None
            return TipObservation(tip_px=None, speed_px_s=0.0, moving=False, lost_frames=self._lost)
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y = float(centroids[best][0]), float(centroids[best][1])
        self._lost = 0
        if self._last is not None and t_capture_ns > self._last[2]:
            dt = (t_capture_ns - self._last[2]) / 1e9
            raw = ((x - self._last[0]) / dt, (y - self._last[1]) / dt)
            a = self.smoothing
            self._vel = (a * raw[0] + (1 - a) * self._vel[0], a * raw[1] + (1 - a) * self._vel[1])
        self._last = (x, y, t_capture_ns)
        axis = self._axis(grey, x, y)
        speed = float(self._vel[0] * axis[0] + self._vel[1] * axis[1]) if axis else math.hypot(*self._vel)
        return TipObservation(
            tip_px=(x, y),
            speed_px_s=speed,
            moving=math.hypot(*self._vel) > self.moving_px_s,
            velocity_px_s=self._vel,
            speed_mm_s=speed * self.mm_per_px if self.mm_per_px else None,
        )

    def _axis(self, grey: npt.NDArray[np.uint8], x: float, y: float) -> tuple[float, float] | None:
        """Unit vector along the catheter at the tip, pointing out of the tip (None if no shaft is seen)."""
        r = self.axis_radius_px
        h, w = grey.shape
        x0, x1 = max(0, int(x) - r), min(w, int(x) + r + 1)
        y0, y1 = max(0, int(y) - r), min(h, int(y) + r + 1)
        roi = grey[y0:y1, x0:x1]
        ys, xs = np.nonzero((roi > self.tip_max) & (roi <= self.shaft_max))
        if len(xs) < 5:
            return None
        dx, dy = x - (x0 + float(xs.mean())), y - (y0 + float(ys.mean()))
        norm = math.hypot(dx, dy)
        return (dx / norm, dy / norm) if norm > 1e-6 else None
