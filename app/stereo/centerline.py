"""Smooth, ordered 3D centerline from triangulated samples (paper II.B, the catheter's 3D coordinates).

Triangulated samples are noisy along the viewing direction (depth error grows as ``Z²/(f·b)`` per pixel of
disparity) and unreliable where the catheter runs along the epipolar lines. :func:`smooth_centerline` fits a
weighted local-linear regression (Gaussian kernel) of x, y, z against the sample's position along the curve
(its left-image arc length, which is monotonic and well measured), so badly conditioned samples get low weight
and their neighbours carry the shape through; then :func:`resample` spaces the result evenly in 3D.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["arclength", "resample", "smooth_centerline"]

F64 = npt.NDArray[np.float64]


def arclength(points: npt.ArrayLike) -> F64:
    """Cumulative arc length (N,) of a polyline (N, D), starting at 0."""
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def resample(points: npt.ArrayLike, n: int) -> F64:
    """``n`` points evenly spaced along the polyline (first and last points kept)."""
    p = np.asarray(points, np.float64)
    if len(p) < 2 or n < 2:
        return p.copy()
    s = arclength(p)
    if s[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, p[:, k]) for k in range(p.shape[1])], axis=1)


def smooth_centerline(
    param: npt.ArrayLike,
    points: npt.ArrayLike,
    weights: npt.ArrayLike,
    bandwidth: float,
    n_out: int = 64,
) -> F64:
    """Smooth (N, 3) samples at curve parameters ``param`` (N,) with ``weights`` (N,) >= 0; return ``n_out``
    points evenly spaced in 3D from the smallest to the largest parameter. Needs >= 2 weighted samples."""
    s = np.asarray(param, np.float64)
    p: F64 = np.asarray(points, np.float64)
    w = np.asarray(weights, np.float64)
    ok = np.isfinite(s) & np.all(np.isfinite(p), axis=1) & (w > 0)
    s, p, w = s[ok], p[ok], w[ok]
    if len(s) < 2:
        return np.array(p, np.float64)
    # Evaluate on a grid finer than the output, then resample evenly in 3D.
    grid = np.linspace(s.min(), s.max(), max(2 * n_out, 32))
    k = w[None, :] * np.exp(-0.5 * ((grid[:, None] - s[None, :]) / bandwidth) ** 2)  # (G, N)
    sw = k.sum(axis=1, keepdims=True)
    sw = np.maximum(sw, 1e-300)
    m_s = (k @ s)[:, None] / sw  # weighted means of s and p per grid point
    m_p = (k @ p) / sw
    ds = s[None, :] - m_s  # (G, N)
    var = np.maximum((k * ds * ds).sum(axis=1, keepdims=True), 1e-12)
    cov = (k * ds) @ p  # (G, 3): sum k (s - m_s) p  (sum k (s - m_s) is 0, so no centring of p needed)
    slope = cov / var
    fit = m_p + slope * (grid[:, None] - m_s)
    # Where the kernel holds (almost) a single sample the slope is meaningless: fall back to the mean.
    eff = sw[:, 0] ** 2 / np.maximum((k * k).sum(axis=1), 1e-300)
    fit[eff < 2.0] = m_p[eff < 2.0]
    return resample(fit, n_out)
