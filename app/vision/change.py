"""Did the image change along a tip's move? The check that keeps a fix from sliding along a vessel wall.

A catheter tip that moves from ``a`` to ``b`` changes the image all along the way: advancing, the tube now
covers pixels that were lumen; pulling back, it uncovers them. A tube-end fit that runs off along a vessel wall
nearly as dark as a faint catheter (the wall merges with the tube where the tip touches it) moves the *fix*
without any change of the image there: the wall stood still. This is the paper's own cue, the time gradient
(II.A), taken between the frame the tip was last confirmed in and now, so that a slow move (a fraction of a
pixel a frame, which no single frame-to-frame gradient shows) adds up.

Pure: two darkness windows (:attr:`app.vision.preprocess.Preprocessed.dark`, the earlier one already aligned
to the current view) in, a profile of where they differ along the move out; :func:`reaches` says whether the
change reaches the fix, :func:`front` how far it does. Hand-written: a profile of an absolute difference along
a segment, which no library offers as one call.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError
from app.vision.preprocess import Window

__all__ = ["change_profile", "front", "reaches", "segment_window"]

Image = npt.NDArray[np.uint8]


def segment_window(a: tuple[float, float], b: tuple[float, float], margin: int, bounds: Window) -> Window:
    """The window around the segment ``a``-``b`` (frame px) plus ``margin``, inside ``bounds``."""
    x0 = max(bounds.x0, math.floor(min(a[0], b[0])) - margin)
    y0 = max(bounds.y0, math.floor(min(a[1], b[1])) - margin)
    x1 = min(bounds.x1, math.ceil(max(a[0], b[0])) + margin + 1)
    y1 = min(bounds.y1, math.ceil(max(a[1], b[1])) + margin + 1)
    return Window(x0, y0, max(x1, x0 + 1), max(y1, y0 + 1))


def change_profile(
    now: Image,
    before: Image,
    window: Window,
    a: tuple[float, float],
    b: tuple[float, float],
    level: float,
    end_px: float = 1.0,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Points along ``a`` -> ``b`` (frame px, 1 px apart, ``end_px`` kept off either end, where the tube's rounded
    end is dark before and after): their distances from ``a`` and whether the darkness changed there by at least
    ``level`` grey levels between ``before`` and ``now`` (both on ``window``), within one pixel of the point (the
    path need not be straight to the pixel). Empty when the segment is too short to have interior points."""
    if now.shape != before.shape or now.shape != (window.height, window.width):
        raise TrackingError(f"change_profile: windows {now.shape} / {before.shape} do not match {window}")
    d = math.hypot(b[0] - a[0], b[1] - a[1])
    n = max(0, math.floor(d - 2 * end_px) + 1)
    dist = end_px + np.arange(n, dtype=np.float64)
    if n == 0:
        return dist, np.zeros(0, bool)
    near = cv2.dilate(cv2.absdiff(now, before), np.ones((3, 3), np.uint8))
    t = dist / d
    xs = np.clip(np.rint(a[0] + t * (b[0] - a[0])).astype(int) - window.x0, 0, window.width - 1)
    ys = np.clip(np.rint(a[1] + t * (b[1] - a[1])).astype(int) - window.y0, 0, window.height - 1)
    return dist, near[ys, xs] >= level


def reaches(dist: npt.NDArray[np.float64], changed: npt.NDArray[np.bool_], share: float, tail_px: float = 2.0) -> bool:
    """The change reaches the far end: at least ``share`` of the points in the last ``tail_px`` px of the way
    changed. A tip that moved changed the whole way, right up to its new end; a fix that ran on past the tip along
    something still (a wall) leaves its last stretch unchanged, however far the tip really moved before it."""
    if dist.size == 0:
        return True
    far = dist >= dist[-1] - tail_px
    return bool(np.count_nonzero(changed[far]) >= share * np.count_nonzero(far))


def front(dist: npt.NDArray[np.float64], changed: npt.NDArray[np.bool_], gap: int = 2) -> float:
    """How far from ``a`` the change reaches without a break of ``gap`` unchanged points: where a tip that
    moved part of the way to a fix really is (0.0: nothing changed near ``a``)."""
    reach, miss = 0.0, 0
    for x, c in zip(dist, changed, strict=True):
        if c:
            reach, miss = float(x), 0
        else:
            miss += 1
            if miss >= gap:
                break
    return reach
