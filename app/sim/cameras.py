"""Pinhole cameras with OpenCV's distortion model, and the paper's stereo pair (seed 000, Tables I and II).

``T_camera_world`` maps world points (mm) into the camera frame (OpenCV: x right, y down, z forward):
``X_cam = R @ X_world + t`` with ``R, t = T[:3, :3], T[:3, 3]``. Distortion is OpenCV's
``(k1, k2, p1, p2, k3)``; the paper's equation (1) is the same radial+tangential family with four parameters.

:func:`project_points` is our own implementation (the renderer and the ground truth use it); a test checks it
against ``cv2.projectPoints`` to 0.01 px. Vision code must not import it to score itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "CameraModel",
    "distort_normalized",
    "front_camera",
    "look_at",
    "paper_stereo_pair",
    "project_points",
    "random_verging_rig",
    "undistort_normalized",
]

F64 = npt.NDArray[np.float64]

#: The arch region the stereo pair looks at (world mm).
ARCH_TARGET_MM = (0.0, -10.0, 0.0)


@dataclass(frozen=True, slots=True, eq=False)
class CameraModel:
    """One calibrated camera. ``K`` (3, 3) px, ``dist`` (5,), ``size`` (w, h) px, ``T_camera_world`` (4, 4)."""

    name: str
    K: F64
    dist: F64
    size: tuple[int, int]
    T_camera_world: F64
    fps: float = 30.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def T_world_camera(self) -> F64:
        R, t = self.T_camera_world[:3, :3], self.T_camera_world[:3, 3]
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ t
        return T

    @property
    def center_world_mm(self) -> F64:
        return self.T_world_camera[:3, 3]

    def to_opencv(self) -> tuple[F64, F64, F64, F64]:
        """``(rvec (3,1), tvec (3,1), K, dist)`` for ``cv2.projectPoints(X_world, rvec, tvec, K, dist)``."""
        import cv2

        rvec, _ = cv2.Rodrigues(self.T_camera_world[:3, :3])
        r: F64 = np.asarray(rvec, dtype=np.float64).reshape(3, 1)
        return r, self.T_camera_world[:3, 3].reshape(3, 1).copy(), self.K.copy(), self.dist.copy()

    def to_hello(self) -> dict[str, Any]:
        """The dict :class:`app.protocol.messages.HelloMsg` ``camera_models`` documents."""
        return {
            "K": [float(v) for v in self.K.reshape(-1)],
            "dist": [float(v) for v in self.dist.reshape(-1)],
            "size": [int(self.size[0]), int(self.size[1])],
            "T_world_camera": [float(v) for v in self.T_world_camera.reshape(-1)],
        }

    @classmethod
    def from_hello(cls, name: str, d: dict[str, Any], fps: float = 30.0) -> CameraModel:
        T_wc = np.asarray(d["T_world_camera"], dtype=np.float64).reshape(4, 4)
        T = np.eye(4)
        T[:3, :3] = T_wc[:3, :3].T
        T[:3, 3] = -T_wc[:3, :3].T @ T_wc[:3, 3]
        return cls(
            name,
            np.asarray(d["K"], dtype=np.float64).reshape(3, 3),
            np.asarray(d["dist"], dtype=np.float64).reshape(-1),
            (int(d["size"][0]), int(d["size"][1])),
            T,
            fps,
        )

    def world_to_camera(self, points_world_mm: F64) -> F64:
        p = np.asarray(points_world_mm, dtype=np.float64).reshape(-1, 3)
        return p @ self.T_camera_world[:3, :3].T + self.T_camera_world[:3, 3]

    def with_pose(self, T_camera_world: F64) -> CameraModel:
        return replace(self, T_camera_world=np.asarray(T_camera_world, dtype=np.float64))


def distort_normalized(xn: F64, yn: F64, dist: F64) -> tuple[F64, F64]:
    """OpenCV's model on normalised coordinates ``x = X/Z, y = Y/Z``."""
    k1, k2, p1, p2, k3 = (float(v) for v in np.concatenate([np.ravel(dist), np.zeros(5)])[:5])
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return xd, yd


def undistort_normalized(xd: F64, yd: F64, dist: F64, iterations: int = 20) -> tuple[F64, F64]:
    """Invert :func:`distort_normalized` by fixed-point iteration (converges for the lenses used here)."""
    xn, yn = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
    for _ in range(iterations):
        xe, ye = distort_normalized(xn, yn, dist)
        xn = xn + (xd - xe)
        yn = yn + (yd - ye)
    return xn, yn


def project_points(cam: CameraModel, points_world_mm: F64) -> tuple[F64, F64]:
    """Project world points: returns ``(pixels (N, 2) distorted, origin top-left; depth z_cam (N,) mm)``."""
    pc = cam.world_to_camera(points_world_mm)
    z = pc[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    xd, yd = distort_normalized(pc[:, 0] / zs, pc[:, 1] / zs, cam.dist)
    K = cam.K
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return np.stack([u, v], axis=1), z


def look_at(eye_mm: F64, target_mm: F64, down: tuple[float, float, float] = (0.0, 1.0, 0.0)) -> F64:
    """``T_camera_world`` of a camera at ``eye`` looking at ``target``, image y as close to ``down`` as possible."""
    eye = np.asarray(eye_mm, dtype=np.float64)
    z = np.asarray(target_mm, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(down, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def _K(f: float, cx: float = 319.5, cy: float = 239.5) -> F64:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def _orbit(target: tuple[float, float, float], distance: float, azimuth_deg: float, elevation_deg: float) -> F64:
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    offset = np.array([math.sin(az) * math.cos(el), -math.sin(el), -math.cos(az) * math.cos(el)]) * distance
    return look_at(np.asarray(target) + offset, np.asarray(target))


def paper_stereo_pair(
    distance_mm: float = 500.0,
    separation_deg: float = 20.0,
    epipolar_aligned: bool = False,
    fps: float = 30.0,
) -> tuple[CameraModel, CameraModel]:
    """The paper's two non-parallel cameras (Table I distortion, Table II intrinsics), 640x480 at ``fps``.

    They sit ``distance_mm`` from the arch, ``separation_deg`` apart in azimuth (left camera on the viewer's
    left). By default the right camera is also 4 degrees lower, so epipolar lines are tilted by about 10
    degrees; ``epipolar_aligned=True`` (a hard case) puts both at the same height, so the horizontal top of
    the arch lies along epipolar lines.
    """
    half = separation_deg / 2.0
    el = 0.0 if epipolar_aligned else 2.0
    left = CameraModel(
        "left",
        _K(991.74),
        np.array([-0.197, 0.628, 0.0, 0.0, 0.0]),
        (640, 480),
        _orbit(ARCH_TARGET_MM, distance_mm, -half, el),
        fps,
        {"source": "seed 000 Tables I/II, left camera"},
    )
    right = CameraModel(
        "right",
        _K(1028.0),
        np.array([-0.2443, 0.8192, 0.0, 0.0, 0.0]),
        (640, 480),
        _orbit(ARCH_TARGET_MM, distance_mm, half, -el),
        fps,
        {"source": "seed 000 Tables I/II, right camera"},
    )
    return left, right


def front_camera(fps: float = 30.0) -> CameraModel:
    """The single camera of the 2D experiment (seed 000, II.A): sees the whole phantom from the front.

    The paper gives no parameters for it; we use f = 800 px, mild barrel distortion, 640x480, 520 mm away.
    """
    return CameraModel(
        "front",
        _K(800.0),
        np.array([-0.12, 0.18, 0.0, 0.0, 0.0]),
        (640, 480),
        look_at(np.array([0.0, 15.0, -520.0]), np.array([0.0, 15.0, 0.0])),
        fps,
        {"source": "telecath choice (the paper does not list the 2D camera)"},
    )


def random_verging_rig(seed: int, fps: float = 30.0) -> tuple[CameraModel, CameraModel, dict[str, float]]:
    """A randomized non-parallel stereo rig the project was not tuned on (issue 17 item 3, the benches' matrix):
    vergence 12-22 degrees, distance 450-600 mm, the cameras' heights, roll, focal lengths (850-1100 px),
    principal points (+-12 px) and radial distortion drawn per camera. Returns ``(left, right, description)``."""
    rng = np.random.default_rng(seed)
    sep = float(rng.uniform(12.0, 22.0))
    dist = float(rng.uniform(450.0, 600.0))
    el = float(rng.uniform(-3.0, 3.0))
    desc: dict[str, float] = {"vergence_deg": sep, "distance_mm": dist, "elevation_deg": el}
    cams = []
    for side, sign in (("left", -1.0), ("right", 1.0)):
        f = float(rng.uniform(850.0, 1100.0))
        cx, cy = 319.5 + float(rng.uniform(-12, 12)), 239.5 + float(rng.uniform(-12, 12))
        k1, k2 = float(rng.uniform(-0.25, 0.0)), float(rng.uniform(0.0, 0.6))
        roll = math.radians(float(rng.uniform(-3.0, 3.0)))
        T = _orbit(ARCH_TARGET_MM, dist, sign * sep / 2.0, sign * el / 2.0)
        Rz = np.array([[math.cos(roll), -math.sin(roll), 0, 0], [math.sin(roll), math.cos(roll), 0, 0],
                       [0, 0, 1, 0], [0, 0, 0, 1.0]])  # fmt: skip
        cams.append(
            CameraModel(
                side,
                _K(f, cx, cy),
                np.array([k1, k2, 0.0, 0.0, 0.0]),
                (640, 480),
                Rz @ T,
                fps,
                {"source": f"random_verging_rig(seed={seed})"},
            )
        )
        desc[f"{side}_f_px"] = f
    T_rl = cams[1].T_camera_world @ cams[0].T_world_camera
    desc["baseline_mm"] = float(np.linalg.norm(T_rl[:3, 3]))
    return cams[0], cams[1], desc
