"""Single-camera calibration by Zhang's method (paper II.B, steps 1-6), with OpenCV as the engine.

Steps, as the paper lists them: (1) views of a planar chessboard; (2) corner detection
(:func:`detect_corners`: ``cv2.findChessboardCorners`` then ``cv2.cornerSubPix``; the sector-based
``findChessboardCornersSB`` as a fallback); (3)-(5) homographies, closed-form initial intrinsics and per-view
extrinsics and (6) maximum-likelihood (Levenberg-Marquardt) refinement of all parameters, which is what
``cv2.calibrateCameraExtended`` does internally.

Distortion model: the paper's eq. (1) with ``k1, k2, p1, p2`` (k3 fixed at 0 unless ``k3=True``), skew
``alpha = 0`` (Table II). Views where the board is not found are listed as rejected; views whose reprojection
error is an outlier (a mis-detected board, a blurred view) are listed, removed, and the camera re-calibrated
without them. Nothing here reads files: callers pass images (or detected corners) in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import CalibrationError
from app.stereo.model import CameraCalibration

__all__ = [
    "CalibrationResult",
    "Detection",
    "board_points",
    "calibrate_camera",
    "calibration_flags",
    "canonical_order",
    "detect_corners",
    "parse_inner",
]

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]

_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
_LM = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-12)


def parse_inner(text: str) -> tuple[int, int]:
    """``"8x6"`` -> ``(8, 6)`` inner corners (columns x rows). Raises :class:`CalibrationError`."""
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise CalibrationError(
            f"--inner must look like 8x6 (inner corners per row x per column), got {text!r}"
        ) from exc
    if cols < 2 or rows < 2:
        raise CalibrationError(f"--inner needs at least 2x2 inner corners, got {text!r}")
    return cols, rows


def board_points(inner: tuple[int, int], square_mm: float) -> F32:
    """The board's inner corners in its own frame (z = 0), row by row, (cols*rows, 3) float32 mm."""
    cols, rows = inner
    if not square_mm > 0:
        raise CalibrationError(f"the square size must be > 0 mm, got {square_mm}")
    g = np.zeros((rows * cols, 3), np.float32)
    g[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_mm
    return g


def canonical_order(corners: F32, inner: tuple[int, int]) -> F32:
    """Fix the 180° ordering ambiguity of the detected corners (the board looks the same rotated by 180°).

    ``findChessboardCorners`` may start the ordering at either end of the board. Two cameras must agree on
    the order for stereo calibration, so make the first corner the one nearest the image's top-left (smallest
    ``x + y``); both views of the same board then order its corners alike.
    """
    c = corners.reshape(-1, 2)
    if c[0].sum() > c[-1].sum():
        c = c[::-1]
    return np.ascontiguousarray(c.reshape(-1, 1, 2), dtype=np.float32)


def detect_corners(image: npt.NDArray[np.uint8], inner: tuple[int, int]) -> F32 | None:
    """Find the chessboard's inner corners to sub-pixel accuracy, (cols*rows, 1, 2) float32, or ``None``."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(grey, inner, flags=flags)
    if found:
        # Window from the corner spacing: large enough to average noise, small enough to stay in one square.
        c = corners.reshape(-1, 2)
        spacing = float(np.median(np.linalg.norm(np.diff(c.reshape(inner[1], inner[0], 2), axis=1), axis=2)))
        win = int(np.clip(spacing * 0.4, 3, 11))
        corners = cv2.cornerSubPix(grey, corners, (win, win), (-1, -1), _SUBPIX)
    else:
        found, corners = cv2.findChessboardCornersSB(grey, inner, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
    return canonical_order(np.asarray(corners, np.float32), inner)


def calibration_flags(k3: bool = False, tangential: bool = True) -> int:
    """The paper's model: k1, k2, p1, p2 (k3 optional; p1, p2 fixed at 0 with ``tangential=False``), zero skew
    (OpenCV's camera model has none)."""
    return (0 if k3 else cv2.CALIB_FIX_K3) | (0 if tangential else cv2.CALIB_ZERO_TANGENT_DIST)


@dataclass(frozen=True, slots=True)
class Detection:
    """The corners found in one view (``corners`` is ``None`` when the board was not found)."""

    name: str
    corners: F32 | None


@dataclass(frozen=True, slots=True, eq=False)
class CalibrationResult:
    """The calibration plus its diagnostics.

    ``used`` names the views in the final solution, ``per_view_rms_px`` their RMS reprojection errors (same
    order), ``rejected`` lists ``(view, reason)``; ``rvecs``/``tvecs`` are the board poses of ``used``.
    """

    camera: CameraCalibration
    used: tuple[str, ...]
    per_view_rms_px: F64
    rejected: tuple[tuple[str, str], ...]
    rvecs: tuple[F64, ...]
    tvecs: tuple[F64, ...]
    corners: tuple[F32, ...]

    @property
    def rms_px(self) -> float:
        return self.camera.rms


def _run(
    obj: Sequence[F32], img: Sequence[F32], size: tuple[int, int], flags: int
) -> tuple[float, F64, F64, list[F64], list[F64], F64, F64]:
    K0 = np.eye(3)
    d0 = np.zeros(5)
    try:
        rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
            list(obj),
            list(img),
            size,
            K0,
            d0,
            flags=flags,
            criteria=_LM,
        )
    except cv2.error as exc:
        raise CalibrationError(f"OpenCV could not calibrate from these views ({exc}); add more varied views") from exc
    f64 = np.float64
    return (
        float(rms),
        np.asarray(K, f64),
        np.asarray(dist, f64).ravel(),
        [np.asarray(r, f64) for r in rvecs],
        [np.asarray(t, f64) for t in tvecs],
        np.asarray(std_in, f64).ravel(),
        np.asarray(per_view, f64).ravel(),
    )


def calibrate_camera(
    detections: Sequence[Detection],
    inner: tuple[int, int],
    square_mm: float,
    size: tuple[int, int],
    *,
    k3: bool = False,
    outlier_factor: float = 3.0,
    outlier_min_px: float = 1.0,
    min_views: int = 3,
    tangential: bool = True,
) -> CalibrationResult:
    """Calibrate one camera from detected corners (Zhang's method; see the module docstring).

    A view is an outlier when its RMS error exceeds ``max(outlier_min_px, outlier_factor * median)``; the
    worst outlier is dropped and the camera re-calibrated, until none is left. Raises
    :class:`CalibrationError` when fewer than ``min_views`` usable views remain.
    """
    obj = board_points(inner, square_mm)
    rejected: list[tuple[str, str]] = []
    names: list[str] = []
    pts: list[F32] = []
    n_expected = inner[0] * inner[1]
    for d in detections:
        if d.corners is None:
            rejected.append((d.name, "board not found"))
        elif d.corners.reshape(-1, 2).shape[0] != n_expected:
            rejected.append((d.name, f"{d.corners.shape[0]} corners, expected {n_expected}"))
        else:
            names.append(d.name)
            pts.append(np.asarray(d.corners, np.float32).reshape(-1, 1, 2))
    flags = calibration_flags(k3, tangential)
    while True:
        if len(pts) < min_views:
            raise CalibrationError(
                f"only {len(pts)} usable chessboard views (need >= {min_views}; rejected: "
                f"{', '.join(f'{n} ({r})' for n, r in rejected) or 'none'}); check --inner matches the board's "
                "inner corners and take more views"
            )
        rms, K, dist, rvecs, tvecs, std_in, per_view = _run([obj] * len(pts), pts, size, flags)
        limit = max(outlier_min_px, outlier_factor * float(np.median(per_view)))
        worst = int(np.argmax(per_view))
        if per_view[worst] <= limit or len(pts) <= min_views:
            break
        rejected.append((names[worst], f"outlier: view RMS {per_view[worst]:.2f} px > {limit:.2f} px"))
        del names[worst], pts[worst]
    dist5 = np.zeros(5)
    dist5[: min(5, dist.size)] = dist[:5]
    cam = CameraCalibration(K=K, dist=dist5, size=size, rms=rms, std=std_in[:9].copy())
    return CalibrationResult(
        camera=cam,
        used=tuple(names),
        per_view_rms_px=per_view,
        rejected=tuple(rejected),
        rvecs=tuple(np.asarray(r, np.float64).ravel() for r in rvecs),
        tvecs=tuple(np.asarray(t, np.float64).ravel() for t in tvecs),
        corners=tuple(pts),
    )
