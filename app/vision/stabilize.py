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
from app.vision import fastpath
from app.vision.preprocess import Roi, Window, crop_grey

__all__ = ["StabilizeSettings", "anchor_patches", "view_shift"]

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
    whose shift is within this many standard errors of zero is left unmoved. ``grid_px``: the ring patches' corners
    and the window pair's rectangle snap to this grid (the window's own pixels only are weighted), so while the tip
    moves by less than a grid step the earlier frame's smoothed patches are the ones already made (0: exact
    positions, every patch of the earlier frame smoothed anew when the window moved). ``still_after``/
    ``still_every``: once the measured shift has been (0, 0) for ``still_after`` frames in a row (a camera standing
    still) the frames in between take (0, 0) and only every ``still_every``-th frame is checked, against the last
    frame measured (whose smoothed patches are kept) on the ring and anchor patches; a move found there is
    measured on the frame pair as usual, and the first non-zero shift goes back to every frame (0 = measure every
    frame). On the tuning seeds' default look and with the shake of 1 px this left every tip and flag unchanged
    (``bench/tracking.py``)."""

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
    use_window: bool = True
    exclude_px: int = 3
    anchors: int = 6
    anchor_every: int = 90
    grid_px: int = 8
    still_after: int = 10
    still_every: int = 3

    def __post_init__(self) -> None:
        if self.patch_px < 16 or self.patches < 1:
            raise TrackingError("StabilizeSettings: patch_px >= 16 and patches >= 1")


_RING = [(float(np.cos(k * np.pi / 4.0)), float(np.sin(k * np.pi / 4.0))) for k in range(8)]


def _candidates(window: Window, roi: Roi, p: int, grid: int = 0) -> list[tuple[int, int]]:
    """Top-left corners of the patches in a ring around ``window``, inside ``roi`` (on a ``grid``-px grid)."""
    cx, cy = (window.x0 + window.x1) / 2.0, (window.y0 + window.y1) / 2.0
    r = max(window.width, window.height) / 2.0 + p / 2.0 + 4.0
    out: list[tuple[int, int]] = []
    for c, sn in _RING:
        x0 = round(cx + r * c - p / 2.0)
        y0 = round(cy + r * sn - p / 2.0)
        if grid > 1:
            x0, y0 = grid * round(x0 / grid), grid * round(y0 / grid)
        x0 = min(max(x0, roi.x), roi.x + roi.w - p)
        y0 = min(max(y0, roi.y), roi.y + roi.h - p)
        if x0 >= roi.x and y0 >= roi.y and (x0, y0) not in out:
            out.append((x0, y0))
    return out


def _snapped(window: Window, roi: Roi, grid: int) -> Window:
    """``window`` grown outwards to the ``grid`` (inside ``roi``); itself when ``grid`` <= 1."""
    if grid <= 1:
        return window
    x0, y0 = max(roi.x, window.x0 // grid * grid), max(roi.y, window.y0 // grid * grid)
    x1 = min(roi.x + roi.w, -(-window.x1 // grid) * grid)
    y1 = min(roi.y + roi.h, -(-window.y1 // grid) * grid)
    return Window(x0, y0, x1, y1)


def _shift_patch(b: npt.NDArray[np.float32], d: tuple[float, float]) -> npt.NDArray[np.float32]:
    m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
    return np.asarray(cv2.warpAffine(b, m, (b.shape[1], b.shape[0]), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE), dtype=np.float32)  # fmt: skip


def view_shift(
    current: Image,
    previous: Image,
    window: Window,
    roi: Roi,
    settings: StabilizeSettings,
    exclude: Image | None = None,
    anchors: list[tuple[int, int]] | None = None,
    cache: PatchCache | None = None,
    frames: tuple[int, int] = (0, 0),
) -> tuple[float, float]:
    """The shift ``(dx, dy)`` px of the view from ``previous`` to ``current`` (``current(x) = previous(x - d)``),
    measured on patches of the phantom around ``window`` and, with ``exclude`` (uint8 window-sized, non-zero on
    the catheter), on ``window`` itself minus the catheter (the very pixels the time gradient differences, so the
    shift that matters for it is measured there); ``(0, 0)`` when it cannot be measured. ``cache`` with
    ``frames`` (the two frames' indexes): smoothed patches are kept, so a frame's patches serve again when it is
    the earlier frame of the next call (same result, half the work)."""
    p = settings.patch_px
    s = settings.smooth_sigma
    if cache is None:
        cache = PatchCache()
        frames = (0, 1)

    if roi.w < p or roi.h < p:
        return 0.0, 0.0
    fc, fp = frames
    corners = _candidates(window, roi, p, settings.grid_px)
    pw = _snapped(window, roi, settings.grid_px)
    # one grey conversion of the box around the ring and the window per frame (the patches are views of it;
    # cvtColor is per pixel, so this is the same grey as converting each patch)
    bx0 = min([pw.x0] + [x for x, _ in corners])
    by0 = min([pw.y0] + [y for _, y in corners])
    bx1 = max([pw.x1] + [x + p for x, _ in corners])
    by1 = max([pw.y1] + [y + p for _, y in corners])
    boxes: dict[int, Image] = {fc: crop_grey(current, bx0, by0, bx1, by1)}

    def smooth(image: Image, frame: int, x0: int, y0: int, x1: int, y1: int) -> npt.NDArray[np.float32]:
        if bx0 <= x0 and by0 <= y0 and x1 <= bx1 and y1 <= by1:
            box = boxes.get(frame)
            if box is None and not cache.has(frame, x0, y0, x1, y1):
                box = boxes[frame] = crop_grey(image, bx0, by0, bx1, by1)
            grey = None if box is None else box[y0 - by0 : y1 - by0, x0 - bx0 : x1 - bx0]
            return cache.smoothed(image, frame, x0, y0, x1, y1, s, grey)
        return cache.smoothed(image, frame, x0, y0, x1, y1, s)

    cands = []
    grey_now = boxes[fc]
    for x0, y0 in corners:
        tex = float(cv2.meanStdDev(grey_now[y0 - by0 : y0 - by0 + p, x0 - bx0 : x0 - bx0 + p])[1][0, 0])
        if tex >= settings.min_texture:
            cands.append((tex, x0, y0))
    cands.sort(key=lambda c: -c[0])
    pairs: list[_Pair] = []
    for _, x0, y0 in cands[: settings.patches]:
        pairs.append((smooth(current, fc, x0, y0, x0 + p, y0 + p), smooth(previous, fp, x0, y0, x0 + p, y0 + p), None))
    n_ring = len(pairs)
    keep_out = 8  # anchors overlapping the window (where the tip moves) are not used
    used = [
        (x0, y0)
        for x0, y0 in anchors or ()
        if not (
            x0 + p > window.x0 - keep_out
            and x0 < window.x1 + keep_out
            and y0 + p > window.y0 - keep_out
            and y0 < window.y1 + keep_out
        )
    ]
    cache.prefetch(current, fc, used, p, s)
    cache.prefetch(previous, fp, used, p, s)
    for x0, y0 in used:
        pairs.append((smooth(current, fc, x0, y0, x0 + p, y0 + p), smooth(previous, fp, x0, y0, x0 + p, y0 + p), None))
    if exclude is not None and settings.use_window and window.width >= 16 and window.height >= 16:
        r = settings.exclude_px
        cat = cv2.dilate((exclude > 0).view(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        weight = (cat == 0).astype(np.float32)
        if float(weight.mean()) >= 0.2:
            if pw != window:  # the snapped rectangle: only the window's own pixels count
                full = np.zeros((pw.height, pw.width), np.float32)
                full[window.y0 - pw.y0 : window.y1 - pw.y0, window.x0 - pw.x0 : window.x1 - pw.x0] = weight
                weight = full
            wx0, wy0, wx1, wy1 = pw.x0, pw.y0, pw.x1, pw.y1
            pairs.append((smooth(current, fc, wx0, wy0, wx1, wy1), smooth(previous, fp, wx0, wy0, wx1, wy1), weight))
    if not pairs:
        return 0.0, 0.0
    # fine: Gauss-Newton on the brightness constancy of all patches together (phase correlation's sub-pixel
    # centroid is biased by tens of percent on a smooth phantom); hand-written, a 2x2 system per iteration
    d = _refine(pairs, (0.0, 0.0), settings)
    if d is None:
        return 0.0, 0.0
    if (abs(d[0][0]) > settings.coarse_px or abs(d[0][1]) > settings.coarse_px) and n_ring:
        # a large shift: start from phase correlation (OpenCV), the median over the patches (one patch that
        # disagrees does not pull it), then refine again
        hann = _hann(p)
        coarse = [cv2.phaseCorrelate(b.copy(), a.copy(), hann) for a, b, _ in pairs[:n_ring]]  # windows in place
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


def anchor_patches(image: Image, roi: Roi, settings: StabilizeSettings) -> list[tuple[int, int]]:
    """Top-left corners of the ``settings.anchors`` patches of ``roi`` with the most structure in *both*
    directions (the smaller eigenvalue of the structure tensor, Shi-Tomasi, ``cv2.cornerMinEigenVal``): the
    whole view's shift is measured on them too, so a search window with edges in one direction only (a straight
    vessel) still gets its shift along that vessel from elsewhere in the view."""
    p = settings.patch_px
    if settings.anchors <= 0 or roi.w < 2 * p or roi.h < 2 * p:
        return []
    grey = crop_grey(image, roi.x, roi.y, roi.x + roi.w, roi.y + roi.h)
    small = cv2.resize(grey, (roi.w // 2, roi.h // 2), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), 1.0)
    eig = np.asarray(cv2.cornerMinEigenVal(small, 5, ksize=3), dtype=np.float32)
    q = p // 2
    score = cv2.blur(eig, (q, q))  # mean corner strength over each patch (at half resolution)
    out: list[tuple[int, int]] = []
    taken = np.zeros_like(score, np.uint8)
    hh, ww = score.shape
    for _ in range(settings.anchors):
        masked = np.where(taken > 0, -1.0, score)
        masked[: q // 2, :] = -1.0
        masked[hh - q // 2 :, :] = -1.0
        masked[:, : q // 2] = -1.0
        masked[:, ww - q // 2 :] = -1.0
        j = int(np.argmax(masked))
        cy, cx = divmod(j, ww)
        if masked[cy, cx] <= 0:
            break
        x0 = min(max(roi.x + 2 * cx - p // 2, roi.x), roi.x + roi.w - p)
        y0 = min(max(roi.y + 2 * cy - p // 2, roi.y), roi.y + roi.h - p)
        out.append((int(x0), int(y0)))
        taken[max(0, cy - q) : cy + q + 1, max(0, cx - q) : cx + q + 1] = 1  # patches do not overlap
    return out


class PatchCache:
    """Smoothed grey patches by (frame index, rectangle), for the last two frames a tracker measured on."""

    def __init__(self) -> None:
        self._frames: dict[int, dict[tuple[int, int, int, int], npt.NDArray[np.float32]]] = {}

    def prefetch(self, image: Image, frame: int, corners: list[tuple[int, int]], p: int, sigma: float) -> None:
        """Make the ``p`` x ``p`` patches at ``corners`` of ``image`` that are not kept yet, with one grey
        conversion for all of them (the crops stacked; cvtColor is per pixel: the same grey)."""
        got = self._frames.get(frame, {})
        miss = [(x0, y0) for x0, y0 in corners if (x0, y0, x0 + p, y0 + p) not in got]
        if len(miss) < 2 or image.ndim != 3:
            return
        stack = crop_grey(np.concatenate([image[y0 : y0 + p, x0 : x0 + p] for x0, y0 in miss]), 0, 0, p, p * len(miss))
        for k, (x0, y0) in enumerate(miss):
            self.smoothed(image, frame, x0, y0, x0 + p, y0 + p, sigma, stack[k * p : (k + 1) * p])

    def has(self, frame: int, x0: int, y0: int, x1: int, y1: int) -> bool:
        return (x0, y0, x1, y1) in self._frames.get(frame, {})

    def smoothed(
        self, image: Image, frame: int, x0: int, y0: int, x1: int, y1: int, sigma: float, grey: Image | None = None
    ) -> npt.NDArray[np.float32]:
        """``_smooth`` of the grey crop ``[y0:y1, x0:x1]`` of ``image`` (frame ``frame``; ``grey``: that crop,
        when the caller has it)."""
        got = self._frames.get(frame)
        if got is None:
            if len(self._frames) >= 2:
                del self._frames[min(self._frames)]
            got = self._frames[frame] = {}
        key = (x0, y0, x1, y1)
        out = got.get(key)
        if out is None:  # _smooth copies to float32, so a view of a larger grey box will do
            out = got[key] = _smooth(crop_grey(image, x0, y0, x1, y1) if grey is None else grey, sigma)
        return out


_Pair = tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], "npt.NDArray[np.float32] | None"]


def _smooth(a: Image, sigma: float) -> npt.NDArray[np.float32]:
    return np.asarray(cv2.GaussianBlur(a.astype(np.float32), (0, 0), sigma), dtype=np.float32)


def _refine(
    pairs: list[_Pair],
    d: tuple[float, float],
    settings: StabilizeSettings,
) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """Gauss-Newton from ``d``: ``(shift, standard errors)``, None without texture in two directions. Each pair is
    (current, previous, optional per-pixel 0/1 weight) of any size. The compiled kernel
    (:func:`app.vision.fastpath.refine_shift`, all patches in one pass) once warmed up, else the reference."""
    if not fastpath.active():
        return _refine_numpy(pairs, d, settings)
    sizes = [a.size for a, _, _ in pairs]
    offs = np.zeros(len(pairs), np.int64)
    np.cumsum(sizes[:-1], out=offs[1:])
    cur = np.concatenate([a.ravel() for a, _, _ in pairs])
    prev = np.concatenate([b.ravel() for _, b, _ in pairs])
    wgt = np.concatenate([_ones(a.size) if w is None else w.ravel() for a, _, w in pairs])
    hs = np.array([a.shape[0] for a, _, _ in pairs], np.int64)
    ws = np.array([a.shape[1] for a, _, _ in pairs], np.int64)
    ok, dx, dy, sx, sy = fastpath.refine_shift(
        cur, prev, wgt.astype(np.float32, copy=False), offs, hs, ws, float(d[0]), float(d[1]),
        settings.iterations, float(settings.smooth_sigma),
    )  # fmt: skip
    if not ok:
        return None
    return (dx, dy), (sx, sy)


def _refine_numpy(
    pairs: list[_Pair],
    d: tuple[float, float],
    settings: StabilizeSettings,
) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The reference code of :func:`_refine` (and of :func:`app.vision.fastpath.refine_shift`)."""
    m = 4  # ignore the border, where the warp replicates
    prep = []
    hxx = hxy = hyy = 0.0
    for a, b, wgt in pairs:
        # inverse-compositional: the gradients (and the 2x2 normal matrix) of the earlier patch are computed once
        gy, gx = (np.asarray(g, dtype=np.float32) for g in np.gradient(b))
        gx, gy = gx[m:-m, m:-m], gy[m:-m, m:-m]
        w = None if wgt is None else wgt[m:-m, m:-m]
        if w is not None:
            gx, gy = gx * w, gy * w  # w is 0/1: weighting the gradients weights the normal equations
        hxx += float((gx * gx).sum())
        hxy += float((gx * gy).sum())
        hyy += float((gy * gy).sum())
        prep.append((a[m:-m, m:-m], b, gx, gy, w))
    det = hxx * hyy - hxy * hxy
    if det <= 1e-6 * max(hxx * hyy, 1e-12):
        return None  # no texture in two directions: the shift cannot be measured
    res2 = 0.0
    npx = 0
    for k in range(settings.iterations + 1):
        bx = by = 0.0
        res2 = 0.0
        npx = 0
        for cur, prev, gx, gy, w in prep:
            it = cur - _shift_patch(prev, d)[m:-m, m:-m]
            if w is not None:
                it = it * w
                npx += int(w.sum())
            else:
                npx += it.size
            if k == settings.iterations:
                res2 += float((it * it).sum())  # the last pass only measures the residual
                continue
            bx += float((gx * it).sum())
            by += float((gy * it).sum())
        if k == settings.iterations:
            break
        step = (-(hyy * bx - hxy * by) / det, -(hxx * by - hxy * bx) / det)
        d = (d[0] + step[0], d[1] + step[1])
        if abs(step[0]) < 1e-3 and abs(step[1]) < 1e-3:
            # converged: measure the residual at this shift
            res2 = 0.0
            for cur, prev, _, _, w in prep:
                it = cur - _shift_patch(prev, d)[m:-m, m:-m]
                if w is not None:
                    it = it * w
                res2 += float((it * it).sum())
            break
    # the shift's standard error from the residual (noise, and whatever moved by itself in the patches) and the
    # texture (H^-1); the blur correlates neighbouring pixels (~4 pi sigma^2 per independent sample)
    var = res2 / max(npx, 1) * 4.0 * np.pi * settings.smooth_sigma**2
    return d, (float(np.sqrt(var * hyy / det)), float(np.sqrt(var * hxx / det)))


_ONES: dict[int, npt.NDArray[np.float32]] = {}


def _ones(n: int) -> npt.NDArray[np.float32]:
    if n not in _ONES:
        _ONES[n] = np.ones(n, np.float32)
    return _ONES[n]


_HANN: dict[int, npt.NDArray[np.float32]] = {}


def _hann(n: int) -> npt.NDArray[np.float32]:
    if n not in _HANN:
        _HANN[n] = np.asarray(cv2.createHanningWindow((n, n), cv2.CV_32F), dtype=np.float32)
    return _HANN[n]
