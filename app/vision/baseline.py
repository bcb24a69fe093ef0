"""Baselines for ``bench/tracking.py``: what the paper's neighbourhood-restricted tracker is measured against.

- :class:`DarkBlobTracker`: a whole-frame dark-blob detector, no history. Every frame: the global darkness image
  (same adaptive-threshold filter as the tracker, over the whole frame), the largest dark component, and its
  tip as the component pixel farthest from the component's end nearest the image border (the insertion side).
  Whole-pixel tip, speed from frame-to-frame differences, moving = speed above a threshold.
- :class:`FullFrameGradientTracker`: the paper's pipeline *without* the neighbourhood restriction for the
  gradients: every filter stage (pre-process, time gradient, post-filter) runs on the whole frame and the motion
  flag is the post-filtered gradient area of the whole frame; the tip is still located in the neighbourhood of
  the previous one (cropped from the full-frame result). This is what the search window buys: speed, and a
  motion flag that ignores changes elsewhere (bubbles, glints).

Both implement :class:`app.interfaces.Tracker`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from app.interfaces import TipObservation
from app.vision.acquire import acquire
from app.vision.motion import MotionEstimator, locate_tip
from app.vision.postfilter import postfilter
from app.vision.preprocess import Preprocessed, Roi, Window, check_image, preprocess, to_grey
from app.vision.time_gradient import time_gradient
from app.vision.tracker import TrackerSettings

__all__ = ["DarkBlobTracker", "FullFrameGradientTracker"]

Image = npt.NDArray[np.uint8]


class DarkBlobTracker:
    """Whole-frame dark-blob tip detector (see module docstring). ``threshold``: darkness (grey levels below
    the 31-px local mean) of catheter pixels; ``moving_px_s``: speed for the motion flag."""

    def __init__(self, threshold: int = 50, moving_px_s: float = 3.0) -> None:
        self.threshold = threshold
        self.moving_px_s = moving_px_s
        self.reset()

    def reset(self) -> None:
        self._last: tuple[float, float, int] | None = None
        self._lost = 0

    def track(self, image: Image, t_capture_ns: int) -> TipObservation:
        grey = to_grey(check_image(image))
        smooth = cv2.GaussianBlur(grey, (3, 3), 0)
        bg = cv2.blur(smooth, (31, 31), borderType=cv2.BORDER_REPLICATE)
        mask = (cv2.subtract(bg, smooth) > self.threshold).view(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            self._lost += 1
            self._last = None
            return TipObservation(tip_px=None, speed_px_s=0.0, moving=False, lost_frames=self._lost)
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        ys, xs = np.nonzero(labels == best)
        h, w = grey.shape
        border = np.minimum.reduce([xs, ys, w - 1 - xs, h - 1 - ys])
        k = int(np.argmin(border))
        d2 = (xs - xs[k]) ** 2 + (ys - ys[k]) ** 2
        j = int(np.argmax(d2))
        x, y = float(xs[j]), float(ys[j])
        vx = vy = 0.0
        if self._last is not None and t_capture_ns > self._last[2]:
            dt = (t_capture_ns - self._last[2]) * 1e-9
            vx, vy = (x - self._last[0]) / dt, (y - self._last[1]) / dt
        self._last = (x, y, t_capture_ns)
        self._lost = 0
        speed = math.hypot(vx, vy)
        return TipObservation(tip_px=(x, y), speed_px_s=speed, moving=speed > self.moving_px_s, velocity_px_s=(vx, vy))


class FullFrameGradientTracker:
    """The paper's stages on the whole frame every frame (no search window); see module docstring."""

    def __init__(self, settings: TrackerSettings | None = None) -> None:
        self.settings = settings or TrackerSettings()
        self._motion = MotionEstimator(self.settings.motion)
        self.reset()

    def reset(self) -> None:
        self._prev: Preprocessed | None = None
        self._tip: tuple[float, float] | None = None
        self._axis: tuple[float, float] | None = None
        self._lost = 0
        self._motion.reset()

    def track(self, image: Image, t_capture_ns: int) -> TipObservation:
        s = self.settings
        img = check_image(image)
        h, w = img.shape[:2]
        roi = Roi(0, 0, w, h)
        pre = preprocess(img, Window.of_roi(roi), s.preprocess)
        prev, self._prev = self._prev, pre
        fix = None
        if self._tip is None:
            acq = acquire(img, roi, s.acquire)
            if acq is not None:
                near = Window.around(acq.tip[0], acq.tip[1], s.gradient.base_half_px, roi)
                fix = locate_tip(pre.crop(near), acq.tip, acq.axis, s.tip)
        else:
            # the tip itself is still looked for near the previous one (as the paper's tracker does): this
            # baseline measures what full-frame gradients cost and how they flag motion, not a different locator
            near = Window.around(self._tip[0], self._tip[1], s.gradient.base_half_px, roi)
            fix = locate_tip(pre.crop(near), self._tip, self._axis, s.tip)
        if fix is None:
            self._lost += 1
            self._tip = None
            self._motion.reset()
            return TipObservation(tip_px=None, speed_px_s=0.0, moving=False, lost_frames=self._lost)
        grad = None
        if prev is not None:
            g = time_gradient(pre.dark, prev.dark)
            grad = postfilter(g, pre.binary, prev.binary, s.postfilter)
        est = self._motion.update(t_capture_ns, fix, grad)
        self._tip, self._axis, self._lost = fix.tip, fix.axis, 0
        return TipObservation(
            tip_px=fix.tip,
            speed_px_s=est.speed_px_s,
            moving=est.moving,
            velocity_px_s=est.velocity_px_s,
            speed_mm_s=est.speed_mm_s,
        )
