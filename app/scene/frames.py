"""Rigid transforms and rotations for the 3D scene, stated once.

Conventions (used by every module of :mod:`app.scene`):
- ``T_to_from`` is a 4x4 homogeneous matrix (float64, row-major, mm) that maps a point expressed in frame
  ``from`` into frame ``to``: ``p_to = T_to_from @ [p_from, 1]``. ``T_a_c = T_a_b @ T_b_c``.
- ``R_to_from`` is its 3x3 rotation block.
- Quaternions are ``(w, x, y, z)`` (scalar first, as viser and the Wiimote stream use), unit norm, and
  represent ``R_to_from`` the same way.
- Camera frames follow OpenCV: +x right, +y down, +z forward (viewing direction); viser's
  ``client.camera.wxyz`` is this ``R_world_camera``. :func:`look_rotation` builds it from a forward and an
  up vector.
- The world frame is the surgery site's phantom frame (``T_world_camera`` in :class:`HelloMsg` maps each
  camera into it).

Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from app.errors import CalibrationError

__all__ = [
    "T_from_row_major",
    "Vec3",
    "apply_T",
    "axis_angle_from_quat",
    "cross",
    "invert_T",
    "look_rotation",
    "make_T",
    "matrix_from_quat",
    "normalize",
    "quat_conj",
    "quat_from_axis_angle",
    "quat_from_matrix",
    "quat_mul",
    "rotate_vec",
    "slerp",
]

Vec3 = npt.NDArray[np.float64]
Mat4 = npt.NDArray[np.float64]


def make_T(R: npt.ArrayLike, t: npt.ArrayLike) -> Mat4:
    """Build ``T_to_from`` from ``R_to_from`` (3x3) and the origin of ``from`` in ``to`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def invert_T(T: npt.ArrayLike) -> Mat4:
    """``T_from_to`` from ``T_to_from`` (rigid inverse, no general matrix inversion)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    return make_T(R.T, -R.T @ T[:3, 3])


def apply_T(T: npt.ArrayLike, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Map points (3,) or (N, 3) through ``T`` (4x4); returns the same shape."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    out: npt.NDArray[np.float64] = p @ T[:3, :3].T + T[:3, 3]
    return out


def T_from_row_major(values: Sequence[float]) -> Mat4:
    """Parse the 16 row-major floats of a ``T_world_camera`` from :class:`HelloMsg.camera_models`.

    Raises :class:`CalibrationError` when there are not 16 finite numbers, the last row is not (0, 0, 0, 1),
    or the rotation block is not a rotation (orthonormal, det +1, to 1e-3).
    """
    try:
        T = np.asarray([float(v) for v in values], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"T_world_camera must be 16 numbers, got {values!r}") from exc
    if T.shape != (16,) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"T_world_camera must be 16 finite numbers (row-major 4x4), got {len(T)} values")
    T = T.reshape(4, 4)
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise CalibrationError(f"T_world_camera last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise CalibrationError("T_world_camera rotation block is not a proper rotation; re-run the calibration")
    return T


def normalize(v: npt.ArrayLike, fallback: npt.ArrayLike | None = None) -> Vec3:
    """``v / |v|``; returns ``fallback`` (or raises ValueError if None) when ``|v|`` is ~0 or not finite."""
    a = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if not math.isfinite(n) or n < 1e-12:
        if fallback is None:
            raise ValueError(f"cannot normalise a zero or non-finite vector {a.tolist()}")
        return np.asarray(fallback, dtype=np.float64)
    return a / n


def look_rotation(forward: npt.ArrayLike, up: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """``R_world_camera`` of an OpenCV camera looking along ``forward`` with screen-up close to ``up``.

    Columns are the camera axes in world: x right, y down, z forward. When ``up`` is parallel to ``forward``
    another world axis is used, so the result is always a proper rotation.
    """
    z = normalize(forward)
    u = normalize(up, fallback=(0.0, -1.0, 0.0))
    y = -(u - float(u @ z) * z)
    if np.linalg.norm(y) < 1e-6:
        alt = np.eye(3)[int(np.argmin(np.abs(z)))]
        y = -(alt - float(alt @ z) * z)
    y = normalize(y)
    x = cross(y, z)
    return np.stack([x, y, z], axis=1)


def cross(a: npt.ArrayLike, b: npt.ArrayLike) -> Vec3:
    """3-vector cross product (np.cross costs ~20x more on single vectors)."""
    a0, a1, a2 = np.asarray(a, dtype=np.float64)
    b0, b1, b2 = np.asarray(b, dtype=np.float64)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def quat_mul(a: npt.ArrayLike, b: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Hamilton product ``a ⊗ b`` of two wxyz quaternions (rotation ``b`` first, then ``a``)."""
    w1, x1, y1, z1 = np.asarray(a, dtype=np.float64)
    w2, x2, y2, z2 = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_conj(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Conjugate (= inverse for unit quaternions)."""
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array([w, -x, -y, -z])


def quat_from_axis_angle(axis: npt.ArrayLike, angle_rad: float) -> npt.NDArray[np.float64]:
    a = normalize(axis)
    s = math.sin(angle_rad / 2.0)
    return np.array([math.cos(angle_rad / 2.0), a[0] * s, a[1] * s, a[2] * s])


def axis_angle_from_quat(q: npt.ArrayLike) -> tuple[Vec3, float]:
    """``(axis, angle_rad)`` with angle in [0, π] (the shorter way round)."""
    qq = normalize(q)
    if qq[0] < 0:
        qq = -qq
    angle = 2.0 * math.atan2(float(np.linalg.norm(qq[1:])), float(qq[0]))
    axis = normalize(qq[1:], fallback=(1.0, 0.0, 0.0))
    return axis, angle


def matrix_from_quat(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """3x3 rotation matrix of a wxyz quaternion (normalised first)."""
    w, x, y, z = normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(R: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """wxyz quaternion (w >= 0) of a 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    out: npt.NDArray[np.float64] = q if q[0] >= 0 else -q
    return out


def rotate_vec(q: npt.ArrayLike, v: npt.ArrayLike) -> Vec3:
    """Rotate vector ``v`` by wxyz quaternion ``q``."""
    return matrix_from_quat(q) @ np.asarray(v, dtype=np.float64)


def slerp(a: npt.ArrayLike, b: npt.ArrayLike, t: float) -> npt.NDArray[np.float64]:
    """Spherical interpolation from ``a`` (t=0) to ``b`` (t=1), the shorter way round."""
    qa, qb = normalize(a), normalize(b)
    d = float(qa @ qb)
    if d < 0:
        qb, d = -qb, -d
    if d > 0.9995:
        return normalize(qa + t * (qb - qa))
    theta = math.acos(min(1.0, d))
    s = math.sin(theta)
    return (math.sin((1 - t) * theta) / s) * qa + (math.sin(t * theta) / s) * qb
