"""Coordinate frames of the OpenIGTLink bridge (docs/openigtlink.md, "Coordinate frames").

The chain, every step a 4x4 homogeneous transform in mm, named ``T_to_from``::

    p_ras = T_ras_world @ T_world_camera @ p_camera

- ``camera``: telecath's left-camera frame, OpenCV convention (x right, y down, z forward, mm). Telemetry
  ``tip_mm`` and the SHAPE polyline are in this frame (``app.interfaces``).
- ``world``: the phantom's frame (mm). ``T_world_camera`` comes from the surgery site's
  ``HelloMsg.camera_models["left"]["T_world_camera"]`` (16 floats, row-major). Until a hello carries it,
  the bridge uses the identity, i.e. it streams left-camera coordinates.
- ``ras``: what 3D Slicer displays (x Right, y Anterior, z Superior). telecath's world frame is treated as an
  LPS patient frame (the DICOM/ITK convention that Slicer flips on import), so the default is
  ``T_ras_world = diag(-1, -1, 1, 1)`` (:data:`RAS_FROM_LPS`). A user whose phantom is registered to an image
  either passes their own ``T_ras_world`` to the bridge or, in Slicer, drops ``CatheterTip`` and
  ``CatheterShape`` under a linear transform holding that registration.

The tip direction is the unit vector of the last shape segment (insertion first, tip last), taken in the
output (RAS) frame. ``CatheterTip``'s rotation is the shortest-arc rotation taking +z onto that direction,
so the transform's third column is the catheter's distal direction and the first two columns twist as little
as possible between frames. Without a shape (or with a degenerate last segment) the rotation is the identity
and :func:`tip_pose` says so.

Pure: numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import ProtocolError

__all__ = [
    "LPS_FROM_RAS",
    "RAS_FROM_LPS",
    "apply",
    "matrix_from_quaternion_xyzw",
    "quaternion_xyzw_from_matrix",
    "rotation_z_to",
    "t_world_camera_from_hello",
    "tip_direction",
    "tip_pose",
]

Mat4 = npt.NDArray[np.float64]

RAS_FROM_LPS: Mat4 = np.diag([-1.0, -1.0, 1.0, 1.0])
LPS_FROM_RAS: Mat4 = RAS_FROM_LPS.copy()  # the flip is its own inverse


def t_world_camera_from_hello(camera_models: Mapping[str, Any], camera: str = "left") -> Mat4 | None:
    """``T_world_camera`` of ``camera`` from ``HelloMsg.camera_models``; ``None`` when absent.

    Raises :class:`ProtocolError` (``bad_camera_model``) when present but not 16 finite numbers forming a
    rigid transform (orthonormal rotation, last row 0 0 0 1).
    """
    model = camera_models.get(camera)
    if not isinstance(model, Mapping) or "T_world_camera" not in model:
        return None
    try:
        m = np.asarray(model["T_world_camera"], dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(
            f"camera_models[{camera!r}].T_world_camera must be 16 numbers (row-major 4x4)", "bad_camera_model"
        ) from exc
    r = m[:3, :3]
    if (
        not np.all(np.isfinite(m))
        or not np.allclose(m[3], [0, 0, 0, 1])
        or not np.allclose(r @ r.T, np.eye(3), atol=1e-4)
    ):
        raise ProtocolError(
            f"camera_models[{camera!r}].T_world_camera is not a rigid transform (mm, row-major)", "bad_camera_model"
        )
    return m


def apply(t: Mat4, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Apply a 4x4 transform to points (N, 3) or a single point (3,); returns the same shape."""
    p = np.asarray(points, dtype=np.float64)
    return p @ t[:3, :3].T + t[:3, 3]


def tip_direction(points: npt.ArrayLike, min_length_mm: float = 1e-6) -> npt.NDArray[np.float64] | None:
    """Unit vector of the last segment of a (N, 3) polyline (tip last); ``None`` if shorter than 2 points or
    the last non-zero segment is shorter than ``min_length_mm``."""
    p = np.asarray(points, dtype=np.float64)
    for i in range(len(p) - 1, 0, -1):  # skip duplicated tip points from quantisation
        d = p[i] - p[i - 1]
        n = float(np.linalg.norm(d))
        if n > min_length_mm:
            return np.asarray(d / n, dtype=np.float64)
    return None


def _shortest_arc(u: npt.NDArray[np.float64], d: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rodrigues rotation taking unit ``u`` onto unit ``d``; well conditioned while ``u . d`` is not near -1."""
    c = float(d @ u)
    v = np.array([u[1] * d[2] - u[2] * d[1], u[2] * d[0] - u[0] * d[2], u[0] * d[1] - u[1] * d[0]])  # u x d
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.asarray(np.eye(3) + k + k @ k / (1.0 + c), dtype=np.float64)


def rotation_z_to(direction: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The shortest-arc rotation (3, 3) taking +z onto the unit vector ``direction`` (Rodrigues).

    Near ``-z`` (where the shortest arc is undefined and Rodrigues loses precision) it is a half turn about +x
    followed by the shortest arc from -z, which still maps +z exactly onto ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    if 1.0 + float(d @ z) < 1e-3:
        return _shortest_arc(-z, d) @ np.diag([1.0, -1.0, -1.0])
    return _shortest_arc(z, d)


def tip_pose(tip: npt.ArrayLike, shape: npt.ArrayLike | None) -> tuple[Mat4, bool]:
    """The tip pose (4x4, mm) from the tip position and the shape polyline, both in the output frame.

    Returns ``(T, has_direction)``: the translation is ``tip``; the rotation is :func:`rotation_z_to` the last
    shape segment, or the identity with ``has_direction=False`` when the shape gives no direction.
    """
    t = np.eye(4)
    t[:3, 3] = np.asarray(tip, dtype=np.float64)
    d = tip_direction(shape) if shape is not None else None
    if d is None:
        return t, False
    t[:3, :3] = rotation_z_to(d)
    return t, True


def quaternion_xyzw_from_matrix(r: npt.ArrayLike) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (3, 3) (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)[:3, :3]
    tr = float(np.trace(m))
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def matrix_from_quaternion_xyzw(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotation matrix (3, 3) of a quaternion (x, y, z, w); normalises it first. Raises
    :class:`ProtocolError` (``bad_value``) for a zero or non-finite quaternion."""
    v = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if not (math.isfinite(n) and n > 1e-9):
        raise ProtocolError(f"quaternion {tuple(v.tolist())} is zero or not finite", "bad_value")
    x, y, z, w = v / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
