"""Compiled (numba) kernels for the 2D tracker's hot path: the catheter's end, and the post-gradient filters.

:func:`app.vision.motion.locate_tip` selects the tube-like component nearest the predicted tip, then walks to
its free end along the catheter axis (PCA of the tube behind the end, refined twice). In numpy that is some 40
small array operations a frame over a few thousand pixels; measured at the 30 fps pace of the surgery site
(caches cold after each 33 ms idle) they cost ~0.2 ms, the largest part of the tracker's time. :func:`tube_end`
does the same arithmetic in one compiled pass. :func:`app.vision.postfilter.postfilter` (threshold, support
mask, despeckling; about a dozen array operations and ~0.25 ms at that pace) is :func:`postfilter_mask`.
``motion._tube_end_numpy`` and ``postfilter._postfilter_numpy`` stay the specification and the fallback;
``tests/vision/test_fastpath.py`` checks that the kernels give the same results (the tube end equal up to
floating-point summation order, the post-filter exactly).

As in :mod:`app.wiimote.fastpath`, the kernels are used only after :func:`warm_up` compiled them (or loaded them from
numba's on-disk cache), so nothing compiles behind a caller's back: the surgery site warms up when it builds
its tracker. ``enabled`` is False when numba is not installed (or set it False to force the reference code).
"""

from __future__ import annotations

import math

import numpy as np

from app.jit import AVAILABLE, njit

__all__ = ["AVAILABLE", "active", "enabled", "postfilter_mask", "refine_shift", "tube_end", "warm_up"]

enabled = AVAILABLE
_ready = False

# cv2.CC_STAT_* columns of connectedComponentsWithStats' stats
_W, _H, _AREA = 2, 3, 4


def active() -> bool:
    """True when the compiled kernels are to be used (numba present, enabled, warmed up)."""
    return enabled and _ready


def warm_up() -> float:
    """Compile (or load from cache) the kernels with the argument types the tracker uses; returns seconds."""
    global _ready
    if not AVAILABLE:
        return 0.0
    import time

    import cv2

    t0 = time.perf_counter()
    binary = np.zeros((20, 30), np.uint8)
    binary[9:12, 2:25] = 1
    _, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    tube_end(binary, labels, stats, 6, 64.0, 24.0, 10.0, 144.0, 1.0, 0.0, True, 100.0)
    tube_end(binary, labels, stats, 6, 64.0, 24.0, 10.0, 144.0, 0.0, 0.0, False, 100.0)
    grad = np.zeros((20, 30), np.int16)
    grad[10, 5:9] = (20, -30, 40, 3)
    postfilter_mask(grad, binary, binary, 5.0, 3.0, 2, 1)
    patch = np.arange(16 * 16, dtype=np.float32) % 7
    offs = np.zeros(1, np.int64)
    size = np.full(1, 16, np.int64)
    refine_shift(patch, patch, np.ones(16 * 16, np.float32), offs, size, size, 0.0, 0.0, 2, 1.2)
    _ready = True
    return time.perf_counter() - t0


@njit(cache=True)
def _principal_axis(
    x: np.ndarray, y: np.ndarray, n: int, like0: float, like1: float, has_like: bool
) -> tuple[bool, float, float]:
    """Mirror of ``motion._principal_axis`` on the first ``n`` entries: (found, ax0, ax1); not found = the
    component has no direction of its own and ``like`` is not given."""
    if n < 3:
        return has_like, like0, like1
    mx = 0.0
    my = 0.0
    for k in range(n):
        mx += x[k]
        my += y[k]
    mx /= n
    my /= n
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    for k in range(n):
        dx = x[k] - mx
        dy = y[k] - my
        sxx += dx * dx
        syy += dy * dy
        sxy += dx * dy
    sxx /= n
    syy /= n
    sxy /= n
    if math.hypot(sxx - syy, 2 * sxy) < 0.5:  # a round blob: no direction of its own
        return has_like, like0, like1
    theta = 0.5 * math.atan2(2 * sxy, sxx - syy)
    a0, a1 = math.cos(theta), math.sin(theta)
    if has_like and a0 * like0 + a1 * like1 < 0:
        a0, a1 = -a0, -a1
    return True, a0, a1


# Pixels this close along the axis are equally far (px): the first of them wins. An axis along a pixel row or column
# comes out of the principal axis as cos(+-pi/2) = +-6e-17 for the other component, its sign set by the summation
# order's rounding of a zero covariance, which would otherwise pick the row's first or last pixel (kernel and numpy
# reference disagreed on a symmetric 13 x 4 blob, hypothesis, 2026-12-25).
TIE_PX = 1e-9


@njit(cache=True)
def _farthest(cx: np.ndarray, cy: np.ndarray, n: int, px: float, py: float, ax0: float, ax1: float) -> int:
    """Index of the pixel farthest along the axis from (px, py): the first within ``TIE_PX`` of the farthest, as
    ``motion._farthest_numpy``."""
    smax = -np.inf
    for k in range(n):
        smax = max(smax, (cx[k] - px) * ax0 + (cy[k] - py) * ax1)
    for k in range(n):
        if (cx[k] - px) * ax0 + (cy[k] - py) * ax1 >= smax - TIE_PX:
            return k
    return 0


@njit(cache=True)
def tube_end(
    binary: np.ndarray,
    labels: np.ndarray,
    stats: np.ndarray,
    min_area: int,
    min_length2: float,
    px: float,
    py: float,
    gate2: float,
    ax0: float,
    ax1: float,
    has_axis: bool,
    axis_px2: float,
) -> tuple[int, float, float, float, float]:
    """The catheter's coarse end in window coordinates: ``(status, ex, ey, ax0, ax1)``; status 1 = found,
    0 = no tube-like component within ``sqrt(gate2)`` of ``(px, py)``, -1 = the component has no axis.
    Mirrors ``motion._tube_end_numpy`` (pixels in row-major order, the first on ties within ``TIE_PX``)."""
    h, w = binary.shape
    n_comp = stats.shape[0]
    ok = np.zeros(n_comp, np.bool_)
    for c in range(1, n_comp):
        cw, ch = stats[c, _W], stats[c, _H]
        ok[c] = stats[c, _AREA] >= min_area and cw * cw + ch * ch >= min_length2
    best = np.inf
    best_label = -1
    for yy in range(h):
        for xx in range(w):
            if binary[yy, xx] != 0:
                lab = labels[yy, xx]
                if ok[lab]:
                    d = (xx - px) ** 2 + (yy - py) ** 2
                    if d < best:
                        best = d
                        best_label = lab
    if best_label < 0 or best > gate2:
        return 0, 0.0, 0.0, 0.0, 0.0
    m = stats[best_label, _AREA]
    cx = np.empty(m, np.float64)
    cy = np.empty(m, np.float64)
    n = 0
    for yy in range(h):
        for xx in range(w):
            if binary[yy, xx] != 0 and labels[yy, xx] == best_label:
                cx[n] = xx
                cy[n] = yy
                n += 1
    if not has_axis:
        found, ax0, ax1 = _principal_axis(cx, cy, n, 0.0, 0.0, False)
        if not found:
            return -1, 0.0, 0.0, 0.0, 0.0
        # point away from the component's centroid, towards the end nearest the prediction
        sx = 0.0
        sy = 0.0
        for k in range(n):
            sx += cx[k]
            sy += cy[k]
        if (px - sx / n) * ax0 + (py - sy / n) * ax1 < 0:
            ax0, ax1 = -ax0, -ax1
    nx = np.empty(n, np.float64)
    ny = np.empty(n, np.float64)
    for _ in range(2):  # coarse end, the local axis from the tube behind it, then the end again along it
        j = _farthest(cx, cy, n, px, py, ax0, ax1)
        ex, ey = cx[j], cy[j]
        q = 0
        for k in range(n):
            if (cx[k] - ex) ** 2 + (cy[k] - ey) ** 2 <= axis_px2:
                nx[q] = cx[k]
                ny[q] = cy[k]
                q += 1
        found, b0, b1 = _principal_axis(nx, ny, q, ax0, ax1, True)
        if not found:
            break
        ax0, ax1 = b0, b1
    j = _farthest(cx, cy, n, px, py, ax0, ax1)
    return 1, cx[j], cy[j], ax0, ax1


@njit(cache=True)
def postfilter_mask(
    gradient: np.ndarray,
    support_now: np.ndarray,
    support_before: np.ndarray,
    noise_level: float,
    noise_sigmas: float,
    support_dilate: int,
    min_neighbours: int,
) -> tuple[np.ndarray, int, float, float]:
    """Mirror of ``postfilter._postfilter_numpy`` (``open=False``): ``(mask, area, advance, retreat)``.
    Exact: the median is an order statistic, the sums add integers, the box filters count."""
    h, w = gradient.shape
    mag = np.empty((h, w), np.int32)
    support = np.empty((h, w), np.bool_)
    n_on = 0
    for y in range(h):
        for x in range(w):
            g = gradient[y, x]
            mag[y, x] = -g if g < 0 else g
            s = support_now[y, x] != 0 or support_before[y, x] != 0
            support[y, x] = s
            if s:
                n_on += 1
    level = noise_level
    if noise_sigmas > 0 and n_on >= 20:
        on = np.empty(n_on, np.float64)
        k = 0
        for y in range(h):
            for x in range(w):
                if support[y, x]:
                    on[k] = mag[y, x]
                    k += 1
        on.sort()
        med = on[n_on // 2] if n_on % 2 == 1 else (on[n_on // 2 - 1] + on[n_on // 2]) / 2
        level = max(level, noise_sigmas * 1.4826 * med)
    r = support_dilate
    mask = np.zeros((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            if mag[y, x] > level:
                near = r == 0 and support[y, x]
                if r > 0:
                    for yy in range(max(0, y - r), min(h, y + r + 1)):
                        for xx in range(max(0, x - r), min(w, x + r + 1)):
                            if support[yy, xx]:
                                near = True
                                break
                        if near:
                            break
                if near:
                    mask[y, x] = 1
    if min_neighbours > 0:
        kept = np.zeros((h, w), np.uint8)
        for y in range(h):
            for x in range(w):
                if mask[y, x]:
                    c = 0
                    for yy in range(max(0, y - 1), min(h, y + 2)):
                        for xx in range(max(0, x - 1), min(w, x + 2)):
                            c += mask[yy, xx]
                    if c > min_neighbours:  # self + neighbours, as the numpy code's 3x3 count
                        kept[y, x] = 1
        mask = kept
    area = 0
    adv = 0.0
    ret = 0.0
    for y in range(h):
        for x in range(w):
            if mask[y, x]:
                area += 1
                g = gradient[y, x]
                if g > 0:
                    adv += g
                elif g < 0:
                    ret -= g
    return mask, area, adv, ret


@njit(cache=True)
def _warp_q(d: float) -> int:
    """The offset (1/32 px) at which cv2.warpAffine's fixed-point linear warp samples for a shift ``d``:
    ``dst(x) = src(x - d)`` reads ``src`` at ``x + q/32`` (``AB_BITS`` 10, ``INTER_BITS`` 5, rounded as
    ``saturate_cast<int>``)."""
    return (int(np.rint(-d * 1024.0)) + 16) >> 5


@njit(cache=True, fastmath=True)
def _gn_pass(
    cur: np.ndarray, prev: np.ndarray, wgt: np.ndarray, gx: np.ndarray, gy: np.ndarray,
    offs: np.ndarray, hs: np.ndarray, ws: np.ndarray, m: int, dx: float, dy: float,
) -> tuple[float, float, float, float]:  # fmt: skip
    """One pass over all patches, the earlier one warped by (dx, dy) as ``stabilize._shift_patch`` does
    (bilinear, 1/32-px steps, replicated border): (bx, by, residual^2, weighted pixels). A translation samples
    every pixel at the same fraction, so the four weights are the same for the whole patch; while the columns'
    samples stay inside the patch (shifts under ``m`` px) a row is one vectorisable loop without clamping."""
    qx = _warp_q(dx)
    qy = _warp_q(dy)
    one = np.float32(1.0)
    tx = np.float32((qx & 31) / 32.0)
    ty = np.float32((qy & 31) / 32.0)
    w00 = (one - ty) * (one - tx)
    w01 = (one - ty) * tx
    w10 = ty * (one - tx)
    w11 = ty * tx
    sx = qx >> 5
    sy = qy >> 5
    inside = -m <= sx <= m - 1
    bx = 0.0
    by = 0.0
    res2 = 0.0
    npx = 0.0
    for k in range(offs.shape[0]):
        o, h, w = offs[k], hs[k], ws[k]
        n = w - 2 * m
        for i in range(m, h - m):
            r0 = o + min(max(i + sy, 0), h - 1) * w
            r1 = o + min(max(i + sy + 1, 0), h - 1) * w
            base = o + i * w + m
            fbx = np.float32(0.0)
            fby = np.float32(0.0)
            fr2 = np.float32(0.0)
            fnp = np.float32(0.0)
            if inside:
                a = cur[base : base + n]
                ww = wgt[base : base + n]
                ggx = gx[base : base + n]
                ggy = gy[base : base + n]
                p00 = prev[r0 + m + sx : r0 + m + sx + n]
                p01 = prev[r0 + m + sx + 1 : r0 + m + sx + 1 + n]
                p10 = prev[r1 + m + sx : r1 + m + sx + n]
                p11 = prev[r1 + m + sx + 1 : r1 + m + sx + 1 + n]
                for j in range(n):
                    v = p00[j] * w00 + p01[j] * w01 + p10[j] * w10 + p11[j] * w11
                    it = (a[j] - v) * ww[j]
                    fnp += ww[j]
                    fr2 += it * it
                    fbx += ggx[j] * it
                    fby += ggy[j] * it
            else:
                for j in range(n):
                    x0 = min(max(m + j + sx, 0), w - 1)
                    x1 = min(max(m + j + sx + 1, 0), w - 1)
                    v = prev[r0 + x0] * w00 + prev[r0 + x1] * w01 + prev[r1 + x0] * w10 + prev[r1 + x1] * w11
                    it = (cur[base + j] - v) * wgt[base + j]
                    fnp += wgt[base + j]
                    fr2 += it * it
                    fbx += gx[base + j] * it
                    fby += gy[base + j] * it
            bx += float(fbx)
            by += float(fby)
            res2 += float(fr2)
            npx += float(fnp)
    return bx, by, res2, npx


@njit(cache=True, fastmath=True)
def refine_shift(
    cur: np.ndarray, prev: np.ndarray, wgt: np.ndarray, offs: np.ndarray, hs: np.ndarray, ws: np.ndarray,
    dx: float, dy: float, iterations: int, smooth_sigma: float,
) -> tuple[bool, float, float, float, float]:  # fmt: skip
    """Mirror of ``stabilize._refine_numpy`` on patches stacked flat (patch k: ``hs[k] x ws[k]`` float32 at
    ``offs[k]`` of ``cur``/``prev``/``wgt``; an unweighted patch has weight 1): ``(ok, dx, dy, sx, sy)``.
    Equal up to floating-point summation order (``tests/vision/test_stabilize.py``)."""
    m = 4
    n = cur.shape[0]
    gx = np.zeros(n, np.float32)
    gy = np.zeros(n, np.float32)
    hxx = 0.0
    hxy = 0.0
    hyy = 0.0
    half = np.float32(0.5)
    for k in range(offs.shape[0]):
        o, h, w = offs[k], hs[k], ws[k]
        for i in range(m, h - m):
            base = o + i * w
            fxx = np.float32(0.0)
            fxy = np.float32(0.0)
            fyy = np.float32(0.0)
            for j in range(base + m, base + w - m):
                # np.gradient's central differences in float32, weighted as the reference does
                ax = ((prev[j + 1] - prev[j - 1]) * half) * wgt[j]
                ay = ((prev[j + w] - prev[j - w]) * half) * wgt[j]
                gx[j] = ax
                gy[j] = ay
                fxx += ax * ax
                fxy += ax * ay
                fyy += ay * ay
            hxx += float(fxx)
            hxy += float(fxy)
            hyy += float(fyy)
    det = hxx * hyy - hxy * hxy
    if det <= 1e-6 * max(hxx * hyy, 1e-12):
        return False, 0.0, 0.0, 0.0, 0.0
    res2 = 0.0
    npx = 0.0
    for k in range(iterations + 1):
        bx, by, r2, npx = _gn_pass(cur, prev, wgt, gx, gy, offs, hs, ws, m, dx, dy)
        if k == iterations:
            res2 = r2
            break
        sx = -(hyy * bx - hxy * by) / det
        sy = -(hxx * by - hxy * bx) / det
        dx += sx
        dy += sy
        if abs(sx) < 1e-3 and abs(sy) < 1e-3:
            _, _, res2, _ = _gn_pass(cur, prev, wgt, gx, gy, offs, hs, ws, m, dx, dy)
            break
    var = res2 / max(npx, 1.0) * 4.0 * math.pi * smooth_sigma**2
    return True, dx, dy, math.sqrt(var * hyy / det), math.sqrt(var * hxx / det)
