"""Read and write calibrations as OpenCV FileStorage YAML, so OpenCV programs (C++ or Python) can read them.

Keys (the names of OpenCV's ``calibration.cpp`` sample, plus the stereo ones of ``stereo_calib.cpp``)::

    image_width, image_height          int
    camera_matrix                      3x3 double
    distortion_coefficients            1x5 double (k1, k2, p1, p2, k3)
    rms                                double (px; may be absent)
    std_intrinsics                     1x9 double (fx, fy, cx, cy, k1, k2, p1, p2, k3; optional)

A stereo file holds ``left_camera_matrix``, ``left_distortion_coefficients``, ``right_...`` and
``R, T, E, F, R1, R2, P1, P2, Q`` (plus ``image_width``, ``image_height``, ``rms``).

Every problem (missing file, unparsable YAML, missing key, wrong matrix shape, non-finite values) raises
:class:`app.errors.CalibrationError` naming the file and the key, and what to do.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import CalibrationError
from app.stereo.model import CameraCalibration, StereoCalibration

__all__ = ["read_camera", "read_stereo", "write_camera", "write_stereo"]

F64 = npt.NDArray[np.float64]

_STEREO_MATS: dict[str, tuple[int, int]] = {
    "R": (3, 3),
    "T": (3, 1),
    "E": (3, 3),
    "F": (3, 3),
    "R1": (3, 3),
    "R2": (3, 3),
    "P1": (3, 4),
    "P2": (3, 4),
    "Q": (4, 4),
}


class _Reader:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise CalibrationError(
                f"calibration file {self.path} does not exist; run `telecath calibrate` (or calibrate-stereo) "
                "to make one, or pass one of the files in calibration/"
            )
        try:
            self.fs = cv2.FileStorage(str(self.path), cv2.FILE_STORAGE_READ)
            ok = self.fs.isOpened()
        except Exception as exc:  # cv2.error, or SystemError wrapping it for parse errors
            raise CalibrationError(
                f"calibration file {self.path} is not readable OpenCV FileStorage YAML ({exc}); "
                "re-create it with `telecath calibrate`"
            ) from exc
        if not ok:
            raise CalibrationError(f"calibration file {self.path} could not be opened as OpenCV FileStorage")
        try:
            root = self.fs.root()
            is_map = root.isMap()
        except Exception:
            is_map = False
        if not is_map:
            raise CalibrationError(f"calibration file {self.path} is empty or not a YAML mapping of named entries")

    def node(self, key: str, required: bool = True) -> cv2.FileNode | None:
        node = self.fs.getNode(key)
        if node.isNone():
            if required:
                raise CalibrationError(f"calibration file {self.path} has no '{key}' entry; it is incomplete")
            return None
        return node

    def mat(self, key: str, shape: tuple[int, int], required: bool = True) -> F64 | None:
        node = self.node(key, required)
        if node is None:
            return None
        m = node.mat() if node.isMap() else None
        if m is None:
            raise CalibrationError(
                f"calibration file {self.path}: '{key}' must be an !!opencv-matrix of shape {shape[0]}x{shape[1]}"
            )
        m = np.asarray(m, dtype=np.float64)
        if m.size != shape[0] * shape[1]:
            raise CalibrationError(
                f"calibration file {self.path}: '{key}' is {m.shape[0]}x{m.shape[1] if m.ndim > 1 else 1}, "
                f"expected {shape[0]}x{shape[1]}"
            )
        out: F64 = np.asarray(m, np.float64).reshape(shape)
        if not np.all(np.isfinite(out)):
            raise CalibrationError(f"calibration file {self.path}: '{key}' has non-finite values")
        return out

    def dist(self, key: str) -> F64:
        node = self.node(key)
        assert node is not None
        m = node.mat() if node.isMap() else None
        if m is None or np.asarray(m).size not in (4, 5, 8, 12, 14):
            raise CalibrationError(
                f"calibration file {self.path}: '{key}' must be an !!opencv-matrix of 4, 5, 8, 12 or 14 "
                "coefficients (k1, k2, p1, p2[, k3, ...])"
            )
        d = np.asarray(m, dtype=np.float64).ravel()
        if not np.all(np.isfinite(d)):
            raise CalibrationError(f"calibration file {self.path}: '{key}' has non-finite values")
        if d.size == 4:
            d = np.append(d, 0.0)
        return d

    def number(self, key: str, required: bool = True) -> float | None:
        node = self.node(key, required)
        if node is None:
            return None
        if not (node.isReal() or node.isInt()):
            raise CalibrationError(f"calibration file {self.path}: '{key}' must be a number")
        return float(node.real())

    def size(self) -> tuple[int, int]:
        w, h = self.number("image_width"), self.number("image_height")
        assert w is not None and h is not None
        if not (w >= 1 and h >= 1 and w == int(w) and h == int(h)):
            raise CalibrationError(f"calibration file {self.path}: image size {w}x{h} is not a positive integer size")
        return int(w), int(h)

    def camera(self, prefix: str, size: tuple[int, int]) -> CameraCalibration:
        K = self.mat(f"{prefix}camera_matrix", (3, 3))
        assert K is not None
        if not (K[0, 0] > 0 and K[1, 1] > 0 and abs(K[2, 2] - 1.0) < 1e-9 and np.allclose(K[2, :2], 0.0)):
            raise CalibrationError(
                f"calibration file {self.path}: '{prefix}camera_matrix' is not a camera matrix "
                "[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
            )
        rms = self.number(f"{prefix}rms", required=False)
        std_node = self.node(f"{prefix}std_intrinsics", required=False)
        std = np.zeros(0)
        if std_node is not None:
            m = std_node.mat() if std_node.isMap() else None
            if m is not None:
                std = np.asarray(m, dtype=np.float64).ravel()
        return CameraCalibration(
            K=K, dist=self.dist(f"{prefix}distortion_coefficients"), size=size, rms=_nan(rms), std=std
        )

    def close(self) -> None:
        self.fs.release()


def _nan(v: float | None) -> float:
    return float("nan") if v is None else float(v)


def read_camera(path: str | Path) -> CameraCalibration:
    """Read one camera's calibration (as written by :func:`write_camera` or OpenCV's calibration sample)."""
    r = _Reader(path)
    try:
        return r.camera("", r.size())
    finally:
        r.close()


def read_stereo(path: str | Path) -> StereoCalibration:
    """Read a stereo calibration written by :func:`write_stereo`. Raises :class:`CalibrationError`."""
    r = _Reader(path)
    try:
        size = r.size()
        left, right = r.camera("left_", size), r.camera("right_", size)
        m = {k: r.mat(k, shape) for k, shape in _STEREO_MATS.items()}
        rms = _nan(r.number("rms", required=False))
    finally:
        r.close()
    R = m["R"]
    assert R is not None
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise CalibrationError(f"calibration file {path}: 'R' is not a rotation matrix")
    return StereoCalibration(left=left, right=right, rms=rms, **m)  # type: ignore[arg-type]


def _open_write(path: str | Path) -> cv2.FileStorage:
    p = Path(path)
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CalibrationError(f"cannot write calibration file {p}; check the folder exists and is writable")
    return fs


def _write_camera(fs: cv2.FileStorage, prefix: str, cam: CameraCalibration) -> None:
    fs.write(f"{prefix}camera_matrix", np.asarray(cam.K, dtype=np.float64))
    fs.write(f"{prefix}distortion_coefficients", np.asarray(cam.dist, dtype=np.float64).reshape(1, -1))
    if not math.isnan(cam.rms):
        fs.write(f"{prefix}rms", float(cam.rms))
    if cam.std.size:
        fs.write(f"{prefix}std_intrinsics", np.asarray(cam.std, dtype=np.float64).reshape(1, -1))


def write_camera(path: str | Path, cam: CameraCalibration, comment: str = "") -> None:
    """Write one camera's calibration as OpenCV FileStorage YAML."""
    fs = _open_write(path)
    try:
        if comment:
            fs.writeComment(comment)
        fs.write("image_width", int(cam.size[0]))
        fs.write("image_height", int(cam.size[1]))
        _write_camera(fs, "", cam)
    finally:
        fs.release()


def write_stereo(path: str | Path, st: StereoCalibration, comment: str = "") -> None:
    """Write a stereo calibration (both cameras, extrinsics, rectification) as OpenCV FileStorage YAML."""
    fs = _open_write(path)
    try:
        if comment:
            fs.writeComment(comment)
        fs.write("image_width", int(st.size[0]))
        fs.write("image_height", int(st.size[1]))
        if not math.isnan(st.rms):
            fs.write("rms", float(st.rms))
        _write_camera(fs, "left_", st.left)
        _write_camera(fs, "right_", st.right)
        for k, shape in _STEREO_MATS.items():
            fs.write(k, np.asarray(getattr(st, k), dtype=np.float64).reshape(shape))
    finally:
        fs.release()
