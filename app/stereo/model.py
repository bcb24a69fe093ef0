"""Calibration data types: one camera's intrinsics and a calibrated stereo pair (paper II.B, Tables I/II).

Conventions (OpenCV):
- ``K`` is the 3x3 camera matrix ``[[f_u, alpha, c_u], [0, f_v, c_v], [0, 0, 1]]`` in pixels (paper's ``A``).
- ``dist`` is ``(k1, k2, p1, p2[, k3])``. The paper's eq. (1) expands to OpenCV's Brown-Conrady model:
  ``u(1 + k1 r² + k2 r⁴ + 2 p1 v + 2 p2 u) + p2 r²`` = ``u(1 + k1 r² + k2 r⁴) + 2 p1 u v + p2 (r² + 2 u²)``,
  so OpenCV's ``distCoeffs`` are the paper's coefficients, in normalised image coordinates.
- Stereo extrinsics follow ``cv2.stereoCalibrate``: ``x_right = R @ x_left + T`` (mm), i.e. ``T_right_left``.
- ``R1, R2, P1, P2, Q`` follow ``cv2.stereoRectify``: rectified pixels of the left view are
  ``P1 @ R1 @ x_left``; ``Q`` maps ``(x, y, disparity, 1)`` of the rectified left view to homogeneous 3D in the
  *rectified* left frame; :func:`app.stereo.triangulate.triangulate_rectified` rotates it back to the left
  camera frame with ``R1.T``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

__all__ = [
    "CameraCalibration",
    "StereoCalibration",
    "paper_camera",
]

F64 = npt.NDArray[np.float64]


def _arr(value: npt.ArrayLike, shape: tuple[int, ...]) -> F64:
    a = np.array(value, dtype=np.float64)
    return a.reshape(shape)


@dataclass(frozen=True, slots=True, eq=False)
class CameraCalibration:
    """Intrinsics of one camera.

    ``size`` is ``(width, height)`` in pixels. ``rms`` is the RMS reprojection error of the calibration that
    produced it (px; ``nan`` when typed in, e.g. from the paper). ``std`` holds the standard deviations of
    ``fx, fy, cx, cy, k1, k2, p1, p2, k3`` when known (``cv2.calibrateCameraExtended``), else empty.
    """

    K: F64
    dist: F64
    size: tuple[int, int]
    rms: float = float("nan")
    std: F64 = field(default_factory=lambda: np.zeros(0))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])


@dataclass(frozen=True, slots=True, eq=False)
class StereoCalibration:
    """A calibrated, rectified stereo pair (see the module docstring for the conventions).

    ``R1, R2`` (3x3), ``P1, P2`` (3x4), ``Q`` (4x4) come from ``cv2.stereoRectify`` at the cameras' image
    size (see :func:`app.stereo.stereo_calibration.rectify`).
    """

    left: CameraCalibration
    right: CameraCalibration
    R: F64
    T: F64
    E: F64
    F: F64
    R1: F64
    R2: F64
    P1: F64
    P2: F64
    Q: F64
    rms: float = float("nan")

    @property
    def size(self) -> tuple[int, int]:
        return self.left.size

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def focal_rect_px(self) -> float:
        """Focal length of the rectified views (the ``f`` of ``Z = f·b/d``)."""
        return float(self.P1[0, 0])


# Paper Tables I and II (640x480 cameras; the principal points 319.5/239.5 are the image centre).
_PAPER = {
    "left": ((991.74, 991.74, 0.0, 319.5, 239.5), (-0.197, 0.628, 0.0, 0.0)),
    "right": ((1028.0, 1028.0, 0.0, 319.5, 239.5), (-0.2443, 0.8192, 0.0, 0.0)),
}


def paper_camera(side: str) -> CameraCalibration:
    """The paper's calibration of its ``"left"`` or ``"right"`` camera (Tables I and II), 640x480."""
    if side not in _PAPER:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    (fu, fv, alpha, cu, cv), (k1, k2, p1, p2) = _PAPER[side]
    K = _arr([[fu, alpha, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]], (3, 3))
    return CameraCalibration(K=K, dist=_arr([k1, k2, p1, p2, 0.0], (5,)), size=(640, 480), rms=0.7197)
