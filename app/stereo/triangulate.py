"""Triangulation on rectified views (paper II.B, last equations): ``Z = f·b/d``.

After rectification both views act as parallel cameras with the same focal length ``f`` and principal point,
offset by the baseline ``b`` along x. A left pixel ``(u1, v)`` and its match ``(u2, v)`` on the same row have
disparity ``d = u1 - u2`` and::

    X = b (u1 - u0) / d,   Y = b (v - v0) / d,   Z = f b / d

(the paper's formulas with zero skew, ``θ = 90°``, square pixels ``k = l``). ``cv2.stereoRectify``'s ``Q``
is exactly this map in homogeneous form, ``Q (u1, v, d, 1)^T = (X, Y, Z, W)``; the result is in the rectified
left frame, so :func:`triangulate_rectified` rotates it back to the left camera frame with ``R1^T``.
Without ``CALIB_ZERO_DISPARITY`` the two rectified principal points differ (converging cameras); ``Q``
then uses ``d - (c_x1 - c_x2)`` as the disparity of the formulas above, so ``d`` itself may be negative.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.stereo.model import StereoCalibration

__all__ = ["disparity_for_depth", "triangulate_rectified"]

F64 = npt.NDArray[np.float64]


def triangulate_rectified(st: StereoCalibration, x: npt.ArrayLike, y: npt.ArrayLike, d: npt.ArrayLike) -> F64:
    """3D points (N, 3) mm in the left camera frame from rectified left pixels ``(x, y)`` and disparities ``d``.

    Disparities at or beyond infinity (``W <= 0``: ``d`` at most the principal-point offset) give ``nan`` rows.
    """
    xa, ya, da = (np.asarray(v, np.float64).ravel() for v in (x, y, d))
    h = np.stack([xa, ya, da, np.ones_like(xa)], axis=1) @ st.Q.T
    with np.errstate(divide="ignore", invalid="ignore"):
        p = h[:, :3] / h[:, 3:4]
    p[~(h[:, 3] > abs(st.Q[3, 2]) * 1e-6)] = np.nan  # W = (d - offset) / b: at least 1e-6 px
    return np.asarray(p @ st.R1, np.float64)  # row-vector form of R1^T @ p


def disparity_for_depth(st: StereoCalibration, z_mm: float) -> float:
    """The disparity (px) of a point at depth ``z_mm`` in the rectified frame: ``f·b/Z``, plus any offset."""
    # Q[3, 2] = -1/Tx (= 1/b), Q[2, 3] = f, Q[3, 3] = (cx1 - cx2)/Tx.
    return float((st.Q[2, 3] / z_mm - st.Q[3, 3]) / st.Q[3, 2])
