"""Stereo calibration and rectification (paper II.B, Fig. 5 and eq. 2).

:func:`calibrate_stereo` calibrates both cameras by Zhang's method (:mod:`app.stereo.calibration`), then the
pair's extrinsics ``R, T`` (``x_right = R x_left + T``) and the essential and fundamental matrices ``E, F``
with ``cv2.stereoCalibrateExtended`` (intrinsics held fixed: the per-camera solutions are better conditioned),
then :func:`rectify` (``cv2.stereoRectify``, Bouguet's method: each view rotated by half the relative
rotation so both image planes are coplanar and rows are epipolar lines). The paper's Loop-Zhang decomposition
``U = Us·Ur·Up`` is in :mod:`app.stereo.loop_zhang`; :func:`compare_rectifications` measures both.

Rectification here is a map on *distorted* pixels: :func:`rectify_maps` builds ``cv2.remap`` tables for whole
images, :func:`rectify_points` maps a few pixels (what the sparse method needs, far cheaper than remapping).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import CalibrationError
from app.stereo.calibration import CalibrationResult, Detection, board_points, calibrate_camera, calibration_flags
from app.stereo.model import CameraCalibration, StereoCalibration

__all__ = [
    "RectifyMaps",
    "StereoResult",
    "calibrate_stereo",
    "epipolar_errors",
    "rectify",
    "rectify_maps",
    "rectify_points",
    "rectifying_homographies",
    "remap_pair",
]

F64 = npt.NDArray[np.float64]
#: p1, p2 within this many standard deviations of 0 in both cameras' own calibrations are fixed at 0.
TANGENTIAL_SIGMAS = 3.0
_LM = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-12)
_UNDISTORT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 40, 1e-10)


@dataclass(frozen=True, slots=True, eq=False)
class StereoResult:
    """A stereo calibration and its diagnostics: the two mono results, the pairs used and their errors."""

    stereo: StereoCalibration
    left: CalibrationResult
    right: CalibrationResult
    used: tuple[str, ...]
    per_pair_rms_px: F64
    rejected: tuple[tuple[str, str], ...]


def rectify(
    left: CameraCalibration,
    right: CameraCalibration,
    R: F64,
    T: F64,
    E: F64 | None = None,
    F: F64 | None = None,
    *,
    rms: float = float("nan"),
    alpha: float = -1.0,
    zero_disparity: bool = False,
) -> StereoCalibration:
    """Rectify a calibrated pair with ``cv2.stereoRectify`` at the cameras' size.

    The paper's cameras converge (~20° apart), so by default each rectified view keeps its own principal
    point (no ``CALIB_ZERO_DISPARITY``): the scene stays near the centre of both views and disparities stay
    small; ``Q`` carries the offset. ``alpha=-1`` is OpenCV's default scaling, which keeps the rectified focal
    length near the cameras' (``alpha=0`` zooms to valid pixels only; with the paper's lens model that is a
    ~4x zoom), 1 keeps every source pixel. ``E``/``F`` are derived from ``R, T`` when not given.
    """
    if left.size != right.size:
        raise CalibrationError(f"the two cameras have different image sizes {left.size} and {right.size}")
    R = np.asarray(R, np.float64).reshape(3, 3)
    T = np.asarray(T, np.float64).reshape(3, 1)
    if E is None:
        tx = np.array([[0, -T[2, 0], T[1, 0]], [T[2, 0], 0, -T[0, 0]], [-T[1, 0], T[0, 0], 0]])
        E = tx @ R
    if F is None:
        F = np.linalg.inv(right.K).T @ E @ np.linalg.inv(left.K)
        F = F / F[2, 2] if abs(F[2, 2]) > 1e-12 else F
    R1, R2, P1, P2, Q, _roi1, _roi2 = cv2.stereoRectify(
        left.K,
        left.dist,
        right.K,
        right.dist,
        left.size,
        R,
        T,
        flags=cv2.CALIB_ZERO_DISPARITY if zero_disparity else 0,
        alpha=alpha,
    )
    f64 = np.float64
    return StereoCalibration(
        left=left,
        right=right,
        R=R,
        T=T,
        E=np.asarray(E, f64),
        F=np.asarray(F, f64),
        R1=np.asarray(R1, f64),
        R2=np.asarray(R2, f64),
        P1=np.asarray(P1, f64),
        P2=np.asarray(P2, f64),
        Q=np.asarray(Q, f64),
        rms=rms,
    )


def calibrate_stereo(
    left: Sequence[Detection],
    right: Sequence[Detection],
    inner: tuple[int, int],
    square_mm: float,
    size: tuple[int, int],
    *,
    k3: bool = False,
    alpha: float = -1.0,
    outlier_factor: float = 3.0,
    outlier_min_px: float = 1.0,
    tangential: bool | None = None,
) -> StereoResult:
    """Calibrate a stereo pair from paired views (``left[i]`` and ``right[i]`` show the board at one pose).

    Each camera is calibrated alone (views where it missed the board are rejected for it), then the pairs
    that both cameras kept refine both cameras and give ``R, T, E, F``; a pair whose stereo RMS error is an
    outlier is dropped and the pair re-calibrated. Raises :class:`CalibrationError` when fewer than 3 pairs remain.

    ``tangential``: estimate the paper's tangential terms ``p1, p2`` in the joint refinement (``True``), fix
    them at 0 (``False``), or ``None`` (default): fix them when neither camera's own calibration finds them
    significant (both within ``TANGENTIAL_SIGMAS`` standard deviations of 0). With ~24 views ``p1, p2`` trade
    off against the principal point and the relative rotation: on the tuning rigs of bench/stereo_matrix.py
    (lenses without decentering) estimating them anyway left 0.5-1.4 mm of 3D error where fixing them left
    0.1-0.6 mm.
    """
    if len(left) != len(right):
        raise CalibrationError(
            f"{len(left)} left views but {len(right)} right views; the two folders must hold the same poses, "
            "in the same (sorted) order"
        )
    mono_l = calibrate_camera(
        left, inner, square_mm, size, k3=k3, outlier_factor=outlier_factor, outlier_min_px=outlier_min_px
    )
    mono_r = calibrate_camera(
        right, inner, square_mm, size, k3=k3, outlier_factor=outlier_factor, outlier_min_px=outlier_min_px
    )
    corners_l = dict(zip(mono_l.used, mono_l.corners, strict=True))
    corners_r = dict(zip(mono_r.used, mono_r.corners, strict=True))
    names: list[str] = []
    pl: list[npt.NDArray[np.float32]] = []
    pr: list[npt.NDArray[np.float32]] = []
    rejected: list[tuple[str, str]] = []
    for dl, dr in zip(left, right, strict=True):
        pair = f"{dl.name}|{dr.name}"
        if dl.name in corners_l and dr.name in corners_r:
            names.append(pair)
            pl.append(corners_l[dl.name])
            pr.append(corners_r[dr.name])
        else:
            rejected.append((pair, "rejected by the " + ("left" if dl.name not in corners_l else "right") + " camera"))
    obj = board_points(inner, square_mm)
    # Joint refinement: the per-camera solutions start it; both views of every pose then constrain all
    # parameters together (on the simulator this halves the principal-point error of 20 views, and the 3D
    # shape error with it, compared with holding the intrinsics fixed).
    if tangential is None:
        tangential = any(
            abs(float(m.camera.dist[2 + i])) > TANGENTIAL_SIGMAS * float(m.camera.std[6 + i])
            for m in (mono_l, mono_r)
            for i in (0, 1)
            if m.camera.std.size >= 8
        )
    if not tangential:  # the starting intrinsics too: the joint refinement stays near them
        kw = {"k3": k3, "outlier_factor": outlier_factor, "outlier_min_px": outlier_min_px, "tangential": False}
        mono_l = calibrate_camera(left, inner, square_mm, size, **kw)  # type: ignore[arg-type]
        mono_r = calibrate_camera(right, inner, square_mm, size, **kw)  # type: ignore[arg-type]
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | calibration_flags(k3, tangential)
    while True:
        if len(names) < 3:
            raise CalibrationError(f"only {len(names)} view pairs usable by both cameras (need >= 3); take more views")
        try:
            res = cv2.stereoCalibrateExtended(
                [obj] * len(names),
                pl,
                pr,
                # Copies: OpenCV writes the refined intrinsics into these arrays in place.
                mono_l.camera.K.copy(),
                mono_l.camera.dist.copy(),
                mono_r.camera.K.copy(),
                mono_r.camera.dist.copy(),
                size,
                np.eye(3),
                np.zeros((3, 1)),
                flags=flags,
                criteria=_LM,
            )
        except cv2.error as exc:
            raise CalibrationError(f"OpenCV stereo calibration failed ({exc}); add more varied view pairs") from exc
        rms, K1, D1, K2, D2, R, T, E, F, _rv, _tv, per_view = res
        per_pair = np.asarray(per_view, np.float64).reshape(len(names), -1).mean(axis=1)
        limit = max(outlier_min_px, outlier_factor * float(np.median(per_pair)))
        worst = int(np.argmax(per_pair))
        if per_pair[worst] <= limit or len(names) <= 3:
            break
        rejected.append((names[worst], f"outlier: pair RMS {per_pair[worst]:.2f} px > {limit:.2f} px"))
        del names[worst], pl[worst], pr[worst]
    # Intrinsics from the joint solution; the standard deviations stay those of the per-camera solutions (an
    # upper bound: the joint solution has more constraints).
    cam_l = replace(mono_l.camera, K=np.asarray(K1, np.float64), dist=_dist5(D1))
    cam_r = replace(mono_r.camera, K=np.asarray(K2, np.float64), dist=_dist5(D2))
    f64 = np.float64
    st = rectify(
        cam_l,
        cam_r,
        np.asarray(R, f64),
        np.asarray(T, f64),
        np.asarray(E, f64),
        np.asarray(F, f64),
        rms=float(rms),
        alpha=alpha,
    )
    return StereoResult(
        stereo=st, left=mono_l, right=mono_r, used=tuple(names), per_pair_rms_px=per_pair, rejected=tuple(rejected)
    )


def _dist5(d: npt.ArrayLike) -> F64:
    out = np.zeros(5)
    v = np.asarray(d, np.float64).ravel()[:5]
    out[: v.size] = v
    return out


@dataclass(frozen=True, slots=True, eq=False)
class RectifyMaps:
    """``cv2.remap`` tables (fixed-point ``CV_16SC2`` + interpolation table) for both views."""

    left: tuple[npt.NDArray[np.int16], npt.NDArray[np.uint16]]
    right: tuple[npt.NDArray[np.int16], npt.NDArray[np.uint16]]
    size: tuple[int, int]


def rectify_maps(st: StereoCalibration) -> RectifyMaps:
    """Remap tables taking distorted camera images to the rectified pair (OpenCV's rectification)."""
    ml = cv2.initUndistortRectifyMap(st.left.K, st.left.dist, st.R1, st.P1, st.size, cv2.CV_16SC2)
    mr = cv2.initUndistortRectifyMap(st.right.K, st.right.dist, st.R2, st.P2, st.size, cv2.CV_16SC2)
    return RectifyMaps(
        left=(np.asarray(ml[0], np.int16), np.asarray(ml[1], np.uint16)),
        right=(np.asarray(mr[0], np.int16), np.asarray(mr[1], np.uint16)),
        size=st.size,
    )


def remap_pair(
    maps: RectifyMaps, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8]
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
    """Rectify a distorted image pair (bilinear). Pixels outside the source repeat the nearest edge pixel, so
    the border of the rectified view is neither a dark structure nor a bright frame whose edge the adaptive
    segmentation (darker than the local mean) would take for a thin dark line."""
    rl = cv2.remap(left, maps.left[0], maps.left[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    rr = cv2.remap(right, maps.right[0], maps.right[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(rl, np.uint8), np.asarray(rr, np.uint8)


def rectify_points(st: StereoCalibration, side: str, pts_px: npt.ArrayLike) -> F64:
    """Map distorted pixels ``(N, 2)`` of the ``"left"`` or ``"right"`` camera to rectified pixels ``(N, 2)``."""
    p = np.asarray(pts_px, np.float64).reshape(-1, 1, 2)
    if len(p) == 0:
        return np.zeros((0, 2))
    cam, Rr, P = (st.left, st.R1, st.P1) if side == "left" else (st.right, st.R2, st.P2)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x: only this variant takes the iteration criteria
        out = cv2.undistortPointsIter(p, cam.K, cam.dist, Rr, P, _UNDISTORT)
    else:  # OpenCV 5: undistortPoints took them over (undistortPointsIter is gone)
        out = cv2.undistortPoints(p, cam.K, cam.dist, R=Rr, P=P, criteria=_UNDISTORT)  # type: ignore[call-overload, unused-ignore]
    return np.asarray(out, np.float64).reshape(-1, 2)


def rectifying_homographies(st: StereoCalibration) -> tuple[F64, F64]:
    """OpenCV's rectification as homographies on *undistorted* pixels: ``H = P[:, :3] @ R_rect @ inv(K)``."""
    h1 = st.P1[:, :3] @ st.R1 @ np.linalg.inv(st.left.K)
    h2 = st.P2[:, :3] @ st.R2 @ np.linalg.inv(st.right.K)
    return h1 / h1[2, 2], h2 / h2[2, 2]


def epipolar_errors(st: StereoCalibration, left_px: npt.ArrayLike, right_px: npt.ArrayLike) -> F64:
    """Row differences ``|y_left - y_right|`` (px) of matched distorted pixels after rectification."""
    return np.abs(rectify_points(st, "left", left_px)[:, 1] - rectify_points(st, "right", right_px)[:, 1])
