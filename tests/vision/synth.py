"""Hand-made frames for the vision tests: a dark tube (the catheter) on a bright, unevenly lit background with
faint vessel edges and sensor noise, rendered with 4x supersampling so the sub-pixel truth means something.

The truth tip is the end of the tube's centreline (the tube has a round cap of radius width/2 beyond it).
"""

from __future__ import annotations

import cv2
import numpy as np

SS = 4  # supersampling factor


def background(w: int = 640, h: int = 480, vessels: bool = True) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    bg = 200 + 25 * np.cos(xx / w * 2.5) * np.sin(yy / h * 2.0 + 0.5) - 20 * (xx / w)
    if vessels:
        for y0 in (150, 190, 300, 330):  # faint vessel walls
            bg[max(0, y0 - 1) : y0 + 1, :] -= 8
    return bg.astype(np.float32)


def point_at(path: np.ndarray, length: float) -> tuple[float, float]:
    """The point at arc ``length`` along polyline ``path`` (N, 2)."""
    seg = np.diff(path, axis=0)
    sl = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(sl)])
    length = float(np.clip(length, 0, cum[-1]))
    i = int(np.clip(np.searchsorted(cum, length) - 1, 0, len(sl) - 1))
    f = (length - cum[i]) / sl[i] if sl[i] > 0 else 0.0
    p = path[i] + f * seg[i]
    return float(p[0]), float(p[1])


def truncate(path: np.ndarray, length: float) -> np.ndarray:
    seg = np.diff(path, axis=0)
    sl = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(sl)])
    keep = path[cum < length]
    return np.vstack([keep, np.asarray(point_at(path, length))[None, :]])


def render(
    path: np.ndarray,
    length: float,
    *,
    bg: np.ndarray | None = None,
    width: float = 4.0,
    contrast: float = 0.55,
    noise: float = 2.0,
    rng: np.random.Generator | None = None,
    blobs: list[tuple[float, float, float]] | None = None,
) -> tuple[np.ndarray, tuple[float, float]]:
    """Render the tube along ``path`` up to arc ``length``; return (grey uint8 image, truth tip)."""
    base = background() if bg is None else bg
    h, w = base.shape
    cov = np.zeros((h * SS, w * SS), np.uint8)
    if length > 0:
        pts = truncate(np.asarray(path, np.float64), length)
        ipts = np.round((pts + 0.5) * SS - 0.5).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(cov, [ipts], False, 255, thickness=max(1, round(width * SS)), lineType=cv2.LINE_8)
    for bx, by, br in blobs or []:
        cv2.circle(cov, (int((bx + 0.5) * SS), int((by + 0.5) * SS)), int(br * SS), 255, -1)
    alpha = cv2.resize(cov, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    img = base * (1 - contrast * alpha)
    if noise > 0:
        g = rng if rng is not None else np.random.default_rng(0)
        img = img + g.normal(0, noise, img.shape).astype(np.float32)
    tip = point_at(np.asarray(path, np.float64), length) if length > 0 else (float("nan"), float("nan"))
    return np.clip(img + 0.5, 0, 255).astype(np.uint8), tip


# a catheter entering from the left edge, curving down into a "branch"
CURVE = np.array([[-10, 240], [120, 240], [250, 235], [330, 250], [390, 290], [430, 350], [450, 470]], np.float64)
# a straight horizontal bar from the left edge
BAR = np.array([[-10, 240], [650, 240]], np.float64)
