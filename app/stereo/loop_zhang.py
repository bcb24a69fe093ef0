"""The paper's rectification: Loop & Zhang's decomposition ``U = Us · Ur · Up`` (paper II.B, eq. 2).

C. Loop and Z. Zhang, "Computing rectifying homographies for stereo vision", CVPR 1999. From the fundamental
matrix ``F`` (``x_right^T F x_left = 0`` on *undistorted* pixels) it builds a homography per view:

- ``Up`` (projective) sends the epipole to infinity: its last row ``w = (c_a, c_b, 1)`` is a line through the
  epipole, chosen (one parameter, ``z``) to make both views as nearly affine as possible over the image;
- ``Ur`` (similarity) turns the now-parallel epipolar lines horizontal and aligns rows across the views;
- ``Us`` (shear) restores the perpendicularity and aspect ratio of the image's midlines (least distortion).

The rectified pair must satisfy ``F ∝ U2^T [i]_x U1``. Instead of the paper's closed form for ``Ur`` we solve
``F = w2 v1^T - v2 w1^T`` for the second rows ``v1, v2`` by least squares (same result, no division by
``F33``, and the residual checks that ``w1, w2`` are consistent); ``Ur``'s first row then follows as in the
paper. A common scale and offsets fit the rectified images into the original size.

:func:`distortion_metrics` measures a rectifying homography on the image's frame: midline orthogonality,
aspect ratio and area change (1, 1, 1 for none); :func:`compare_rectifications` applies it to this method and to
OpenCV's (``cv2.stereoRectify``), which also rotates in 3D and so usually distorts less.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize_scalar

from app.errors import CalibrationError
from app.stereo.model import StereoCalibration

__all__ = [
    "LoopZhang",
    "RectificationDistortion",
    "compare_rectifications",
    "distortion_metrics",
    "loop_zhang",
    "loop_zhang_maps",
]

F64 = npt.NDArray[np.float64]


def _cross(e: F64) -> F64:
    return np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])


def _null(m: F64) -> F64:
    _, _, vt = np.linalg.svd(m)
    return np.asarray(vt[-1], np.float64)


@dataclass(frozen=True, slots=True, eq=False)
class LoopZhang:
    """The rectifying homographies of both views and their factors (``H = S @ Hr @ Hp``, then fit)."""

    H1: F64
    H2: F64
    Hp1: F64
    Hp2: F64
    Hr1: F64
    Hr2: F64
    Hs1: F64
    Hs2: F64
    residual: float  # relative residual of F = w2 v1^T - v2 w1^T (0 when exact)


def _pp_matrices(w: int, h: int) -> tuple[F64, F64]:
    ppt = (w * h / 12.0) * np.diag([w * w - 1.0, h * h - 1.0, 0.0])
    pc = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    return ppt, np.outer(pc, pc)


def _shear(H: F64, w: int, h: int) -> F64:
    """Loop-Zhang's shear: keep the transformed midlines perpendicular and their length ratio ``w/h``."""
    mid = np.array([[(w - 1) / 2, 0], [w - 1, (h - 1) / 2], [(w - 1) / 2, h - 1], [0, (h - 1) / 2]], np.float64)
    m = cv2.perspectiveTransform(mid.reshape(-1, 1, 2), H).reshape(-1, 2)
    x = m[1] - m[3]
    y = m[2] - m[0]
    den = h * w * (x[1] * y[0] - x[0] * y[1])
    a = (h * h * x[1] ** 2 + w * w * y[1] ** 2) / den
    b = (h * h * x[0] * x[1] + w * w * y[0] * y[1]) / (-den)
    if a < 0:
        a, b = -a, -b
    return np.array([[a, b, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def loop_zhang(F: npt.ArrayLike, size: tuple[int, int]) -> LoopZhang:
    """Rectifying homographies for undistorted pixels of both views (see the module docstring)."""
    Fm = np.asarray(F, np.float64).reshape(3, 3)
    w, h = size
    e1 = _null(Fm)  # left epipole: F e1 = 0
    ex = _cross(e1)
    ppt, pcc = _pp_matrices(w, h)
    A1, B1 = (ex.T @ ppt @ ex)[:2, :2], (ex.T @ pcc @ ex)[:2, :2]
    A2, B2 = (Fm.T @ ppt @ Fm)[:2, :2], (Fm.T @ pcc @ Fm)[:2, :2]

    def cost(t: float) -> float:
        z = np.array([np.cos(t), np.sin(t)])
        with np.errstate(divide="ignore", invalid="ignore"):
            c = float(z @ A1 @ z / (z @ B1 @ z) + z @ A2 @ z / (z @ B2 @ z))
        return c if np.isfinite(c) else float("inf")  # z along a degenerate direction (w through the origin)

    grid = np.linspace(0.0, np.pi, 181)
    t0 = float(grid[int(np.argmin([cost(t) for t in grid]))])
    t = float(minimize_scalar(cost, bounds=(t0 - np.pi / 180, t0 + np.pi / 180), method="bounded").x)
    z = np.array([np.cos(t), np.sin(t), 0.0])
    w1, w2 = ex @ z, Fm @ z
    if abs(w1[2]) < 1e-15 or abs(w2[2]) < 1e-15:
        raise CalibrationError("Loop-Zhang rectification is degenerate for this F (epipole line through origin)")
    w1, w2 = w1 / w1[2], w2 / w2[2]
    Hp1 = np.array([[1.0, 0, 0], [0, 1.0, 0], [w1[0], w1[1], 1.0]])
    Hp2 = np.array([[1.0, 0, 0], [0, 1.0, 0], [w2[0], w2[1], 1.0]])

    # F = w2 v1^T - v2 w1^T, linear in (v1, v2); the min-norm solution fixes the free vertical offset.
    Fn = Fm / np.linalg.norm(Fm)
    A = np.zeros((9, 6))
    for i in range(3):
        for j in range(3):
            A[3 * i + j, j] = w2[i]
            A[3 * i + j, 3 + i] = -w1[j]
    sol, *_ = np.linalg.lstsq(A, Fn.ravel(), rcond=None)
    residual = float(np.linalg.norm(A @ sol - Fn.ravel()))
    v1, v2 = np.asarray(sol[:3], np.float64), np.asarray(sol[3:], np.float64)

    def similarity(v: F64, wv: F64) -> F64:
        # Paper's U_r with (b1, b2, b3) = v and (c1, c2) = w: rows u = (b2 - b3 c2, b3 c1 - b1, 0) and v.
        return np.array(
            [
                [v[1] - v[2] * wv[1], v[2] * wv[0] - v[0], 0.0],
                [v[0] - v[2] * wv[0], v[1] - v[2] * wv[1], v[2]],
                [0.0, 0.0, 1.0],
            ]
        )

    Hr1, Hr2 = similarity(v1, w1), similarity(v2, w2)
    G1, G2 = Hr1 @ Hp1, Hr2 @ Hp2
    # Same orientation as the input: x right, y down (a 180° turn of both keeps rows aligned).
    c = np.array([[(w - 1) / 2, (h - 1) / 2], [(w - 1) / 2, h - 1.0], [w - 1.0, (h - 1) / 2]]).reshape(-1, 1, 2)
    m = cv2.perspectiveTransform(c, G1).reshape(-1, 2)
    if m[1, 1] < m[0, 1]:
        flip = np.diag([-1.0, -1.0, 1.0])
        Hr1, Hr2 = flip @ Hr1, flip @ Hr2
        G1, G2 = Hr1 @ Hp1, Hr2 @ Hp2
    Hs1, Hs2 = _shear(G1, w, h), _shear(G2, w, h)
    H1, H2 = Hs1 @ G1, Hs2 @ G2
    # Fit: one scale for both (rows stay aligned), area of the left view preserved, tops at y = 0.
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64).reshape(-1, 1, 2)
    q1 = cv2.perspectiveTransform(corners, H1).reshape(-1, 2)
    q2 = cv2.perspectiveTransform(corners, H2).reshape(-1, 2)
    s = float(np.sqrt(w * h / abs(cv2.contourArea(q1.astype(np.float32)))))
    y0 = min(q1[:, 1].min(), q2[:, 1].min()) * s
    S1 = np.array([[s, 0, -q1[:, 0].min() * s], [0, s, -y0], [0, 0, 1.0]])
    S2 = np.array([[s, 0, -q2[:, 0].min() * s], [0, s, -y0], [0, 0, 1.0]])
    H1, H2 = S1 @ H1, S2 @ H2
    return LoopZhang(
        H1=H1 / H1[2, 2], H2=H2 / H2[2, 2], Hp1=Hp1, Hp2=Hp2, Hr1=Hr1, Hr2=Hr2, Hs1=Hs1, Hs2=Hs2, residual=residual
    )


Map = tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]


def loop_zhang_maps(st: StereoCalibration, lz: LoopZhang) -> tuple[Map, Map]:
    """``cv2.remap`` tables (float) for distorted images: undistort, then apply ``H`` (``R = K^-1 H K``)."""
    out: list[Map] = []
    for cam, H in ((st.left, lz.H1), (st.right, lz.H2)):
        Rm = np.linalg.inv(cam.K) @ H @ cam.K
        mx, my = cv2.initUndistortRectifyMap(cam.K, cam.dist, Rm, cam.K, cam.size, cv2.CV_32FC1)
        out.append((np.asarray(mx, np.float32), np.asarray(my, np.float32)))
    return out[0], out[1]


@dataclass(frozen=True, slots=True)
class RectificationDistortion:
    """How a rectifying homography distorts the image frame (all 1.0 / 0.0 for an identity).

    ``skew_deg``: departure of the transformed midlines from 90°; ``aspect``: their length ratio divided by
    ``w/h``; ``area``: area of the transformed frame over the original's.
    """

    skew_deg: float
    aspect: float
    area: float


def distortion_metrics(H: npt.ArrayLike, size: tuple[int, int]) -> RectificationDistortion:
    """Measure a homography on undistorted pixels over an image of ``size`` (see :class:`RectificationDistortion`)."""
    Hm = np.asarray(H, np.float64)
    w, h = size
    mid = np.array([[(w - 1) / 2, 0], [w - 1, (h - 1) / 2], [(w - 1) / 2, h - 1], [0, (h - 1) / 2]], np.float64)
    m = cv2.perspectiveTransform(mid.reshape(-1, 1, 2), Hm).reshape(-1, 2)
    x, y = m[1] - m[3], m[2] - m[0]
    ang = np.degrees(np.arccos(abs(x @ y) / (np.linalg.norm(x) * np.linalg.norm(y))))
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64).reshape(-1, 1, 2)
    q = cv2.perspectiveTransform(corners, Hm).reshape(-1, 2).astype(np.float32)
    area = abs(cv2.contourArea(q)) / ((w - 1) * (h - 1))
    aspect = (np.linalg.norm(x) / np.linalg.norm(y)) / ((w - 1) / (h - 1))
    return RectificationDistortion(skew_deg=float(90.0 - ang), aspect=float(aspect), area=float(area))


def compare_rectifications(st: StereoCalibration) -> dict[str, dict[str, RectificationDistortion]]:
    """Distortion of OpenCV's and Loop-Zhang's rectification, per view: ``{"opencv": {"left": ..}, ...}``."""
    from app.stereo.stereo_calibration import rectifying_homographies

    h1, h2 = rectifying_homographies(st)
    lz = loop_zhang(st.F, st.size)
    return {
        "opencv": {"left": distortion_metrics(h1, st.size), "right": distortion_metrics(h2, st.size)},
        "loop_zhang": {"left": distortion_metrics(lz.H1, st.size), "right": distortion_metrics(lz.H2, st.size)},
    }
