"""Global motion compensation for the 2D tracker: how far the whole view moved between two frames.

A camera on a table that vibrates (a robot beside it, a pump) moves the whole image by a pixel or so at a few
hertz. The time gradient of :mod:`app.vision.time_gradient` would see every edge of the phantom move and the
tip's velocity would swing with the shake, so the motion flag would be up while the catheter stands still. This
stage measures the view's shift on the *background* and the tracker removes it (aligns the earlier window to the
current one, sub-pixel, and keeps the tip history in a stabilised frame) before the gradient and the velocity.

The shift is measured coarsely by OpenCV's phase correlation (``cv2.phaseCorrelate``, Hanning window) on a few
small patches of the phantom *around* the search window, not on it: the catheter's tip moves, the phantom does
not. The most textured patches are used (a blank lumen has nothing to correlate) and the median of their
shifts is taken, so one patch crossed by the moving catheter or a bubble does not pull it; phase correlation's
sub-pixel centroid is biased on a smooth phantom (measured: 40 % of a 0.5 px shift), so a few Gauss-Newton steps
on the brightness constancy of the same patches refine it to ~0.02 px. Only the patches are transformed (a few
48 x 48 FFTs), not the frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError
from app.vision.preprocess import Roi, Window, crop_grey

__all__ = ["StabilizeSettings", "view_shift"]

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class StabilizeSettings:
    """``enabled``: measure and remove the view's shift (off = the paper's plain gradient). ``patch_px``: side
    of each correlated patch. ``patches``: how many of the most textured candidate patches are correlated.
    ``min_response``: phase-correlation peak below which a patch's shift is not trusted (phase correlation is used
    only when the direct estimate exceeds ``coarse_px``). ``max_shift_px``: larger
    measured shifts are treated as unreliable (0 applied). ``min_texture``: grey-level standard deviation a patch
    needs to be used at all. ``smooth_sigma``: Gaussian blur of the patches (sensor noise out).
    ``iterations``: Gauss-Newton refinements of the coarse phase-correlation shift. ``significance``: an axis
    whose shift is within this many standard errors of zero is left unmoved."""

    enabled: bool = True
    patch_px: int = 48
    patches: int = 4
    min_response: float = 0.08
    coarse_px: float = 0.3
    max_shift_px: float = 6.0
    min_texture: float = 1.5
    smooth_sigma: float = 1.2
    iterations: int = 2
    significance: float = 3.0

    def __post_init__(self) -> None:
        if self.patch_px < 16 or self.patches < 1:
            raise TrackingError("StabilizeSettings: patch_px >= 16 and patches >= 1")


def _candidates(window: Window, roi: Roi, p: int) -> list[tuple[int, int]]:
    """Top-left corners of the patches in a ring around ``window``, inside ``roi``."""
    cx, cy = (window.x0 + window.x1) / 2.0, (window.y0 + window.y1) / 2.0
    r = max(window.width, window.height) / 2.0 + p / 2.0 + 4.0
    out: list[tuple[int, int]] = []
    for k in range(8):
        a = k * np.pi / 4.0
        x0 = round(cx + r * np.cos(a) - p / 2.0)
        y0 = round(cy + r * np.sin(a) - p / 2.0)
        x0 = min(max(x0, roi.x), roi.x + roi.w - p)
        y0 = min(max(y0, roi.y), roi.y + roi.h - p)
        if x0 >= roi.x and y0 >= roi.y and (x0, y0) not in out:
            out.append((x0, y0))
    return out


def _shift_patch(b: npt.NDArray[np.float32], d: tuple[float, float]) -> npt.NDArray[np.float32]:
    m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
    return np.asarray(cv2.warpAffine(b, m, (b.shape[1], b.shape[0]), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE), dtype=np.float32)  # fmt: skip


def view_shift(
    current: Image, previous: Image, window: Window, roi: Roi, settings: StabilizeSettings
) -> tuple[float, float]:
    """The shift ``(dx, dy)`` px of the view from ``previous`` to ``current`` (``current(x) = previous(x - d)``),
    measured on patches of the phantom around ``window``; ``(0, 0)`` when it cannot be measured."""
    p = settings.patch_px
    if roi.w < p or roi.h < p:
        return 0.0, 0.0
    cands = []
    for x0, y0 in _candidates(window, roi, p):
        a = crop_grey(current, x0, y0, x0 + p, y0 + p)
        tex = float(cv2.meanStdDev(a)[1][0, 0])
        if tex >= settings.min_texture:
            cands.append((tex, x0, y0, a))
    cands.sort(key=lambda c: -c[0])
    pairs: list[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]] = []
    for _, x0, y0, a in cands[: settings.patches]:
        b = crop_grey(previous, x0, y0, x0 + p, y0 + p)
        s = settings.smooth_sigma
        pairs.append(
            (
                np.asarray(cv2.GaussianBlur(a.astype(np.float32), (0, 0), s), np.float32),
                np.asarray(cv2.GaussianBlur(b.astype(np.float32), (0, 0), s), np.float32),
            )
        )
    if not pairs:
        return 0.0, 0.0
    # fine: Gauss-Newton on the brightness constancy of all patches together (phase correlation's sub-pixel
    # centroid is biased by tens of percent on a smooth phantom); hand-written, a 2x2 system per iteration
    d = _refine(pairs, (0.0, 0.0), settings)
    if d is None:
        return 0.0, 0.0
    if abs(d[0][0]) > settings.coarse_px or abs(d[0][1]) > settings.coarse_px:
        # a large shift: start from phase correlation (OpenCV), the median over the patches (one patch that
        # disagrees does not pull it), then refine again
        hann = _hann(p)
        coarse = [cv2.phaseCorrelate(b.copy(), a.copy(), hann) for a, b in pairs]  # it windows inputs in place
        good = [c for c, r in coarse if r >= settings.min_response]
        if not good:
            return 0.0, 0.0
        start = (float(np.median([g[0] for g in good])), float(np.median([g[1] for g in good])))
        d = _refine(pairs, start, settings)
        if d is None:
            return 0.0, 0.0
    (dx, dy), (sx, sy) = d
    if abs(dx) > settings.max_shift_px or abs(dy) > settings.max_shift_px:
        return 0.0, 0.0
    # an axis whose shift is within ``significance`` standard errors of 0 is not moved: the camera stands still
    # more often than not, and a noise-made shift would put noise into the gradient
    z = settings.significance
    return (dx if abs(dx) > z * sx else 0.0, dy if abs(dy) > z * sy else 0.0)


def _refine(
    pairs: list[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]],
    d: tuple[float, float],
    settings: StabilizeSettings,
) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """Gauss-Newton from ``d``: ``(shift, standard errors)``, None without texture in two directions."""
    m = 4  # ignore the border, where the warp replicates
    prev = np.stack([b for _, b in pairs])
    cur = np.stack([a for a, _ in pairs])[:, m:-m, m:-m]
    # inverse-compositional: the gradients (and the 2x2 normal matrix) of the earlier patches are computed once
    grads: list[npt.NDArray[np.float32]] = list(np.gradient(prev, axis=(1, 2)))
    gx, gy = grads[1][:, m:-m, m:-m], grads[0][:, m:-m, m:-m]
    hxx, hxy, hyy = float((gx * gx).sum()), float((gx * gy).sum()), float((gy * gy).sum())
    det = hxx * hyy - hxy * hxy
    if det <= 1e-6 * max(hxx * hyy, 1e-12):
        return None  # no texture in two directions: the shift cannot be measured (the docstring; was 0.0, 0.0)
    res2 = 0.0
    for k in range(settings.iterations + 1):
        it = cur - np.stack([_shift_patch(b, d) for b in prev])[:, m:-m, m:-m]
        if k == settings.iterations:
            res2 = float((it * it).sum())  # the last pass only measures the residual
            break
        bx, by = float((gx * it).sum()), float((gy * it).sum())
        d = (d[0] - (hyy * bx - hxy * by) / det, d[1] - (hxx * by - hxy * bx) / det)
    npx = cur.size
    # the shift's standard error from the residual (noise, and whatever moved by itself in the patches) and the
    # texture (H^-1); the blur correlates neighbouring pixels (~4 pi sigma^2 per independent sample)
    var = res2 / max(npx, 1) * 4.0 * np.pi * settings.smooth_sigma**2
    return d, (float(np.sqrt(var * hyy / det)), float(np.sqrt(var * hxx / det)))


_HANN: dict[int, npt.NDArray[np.float32]] = {}


def _hann(n: int) -> npt.NDArray[np.float32]:
    if n not in _HANN:
        _HANN[n] = np.asarray(cv2.createHanningWindow((n, n), cv2.CV_32F), dtype=np.float32)
    return _HANN[n]
