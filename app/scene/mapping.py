"""Telemetry -> the catheter in the world frame (what the 3D scene draws).

Two paths, chosen per frame:

1. **Stereo** (paper 000, II.B): the SHAPE section (a polyline, insertion point first, tip last) and/or TIP3D
   are in the *left camera* frame; ``T_world_camera`` of camera ``"left"`` in the :class:`HelloMsg` maps them
   into the world. The tip direction is the direction of the last ~5 mm of the shape. The pair sees only part
   of the catheter: the unseen part from the insertion point is drawn along the centerline.
2. **2D only** (paper 000, II.A: one camera, image coordinates): the tip pixel is undistorted and
   back-projected through the ``"front"`` camera model into a viewing ray in the world; the centerline point of
   the vessel tree closest to that ray (ties broken towards the previous answer, so a crossing in the image does
   not make the tip jump branches) is the tip, and the centerline path from the insertion point to it is drawn
   as the catheter. Chosen over MANIP depth along the insertion path because depth alone cannot tell which
   branch the catheter took; the ray can, wherever the branches do not overlap in the image.

Neither path can run without its camera model; then the frame maps to nothing (``source == "none"``) and the
scene keeps the last catheter. Pure (uses OpenCV only to undistort one point).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from app.errors import CalibrationError
from app.protocol.telemetry import Telemetry
from app.scene.frames import T_from_row_major, apply_T, normalize
from app.scene.vessels import VesselTree

__all__ = ["CameraInfo", "CatheterView", "TelemetryMapper", "camera_infos"]

F64 = npt.NDArray[np.float64]
Source = Literal["stereo_shape", "stereo_tip", "centerline_2d", "none"]


@dataclass(frozen=True, slots=True, eq=False)
class CameraInfo:
    """One camera model from the hello: ``K`` (3, 3), ``dist`` (5,) or empty, ``size`` (w, h),
    ``T_world_camera`` (4, 4, mm)."""

    name: str
    K: F64
    dist: F64
    size: tuple[int, int]
    T_world_camera: F64


def camera_infos(camera_models: dict[str, dict[str, Any]]) -> dict[str, CameraInfo]:
    """Parse :attr:`HelloMsg.camera_models`. Raises :class:`CalibrationError` naming the camera and field."""
    out: dict[str, CameraInfo] = {}
    for name, m in camera_models.items():
        try:
            K = np.asarray(m["K"], dtype=np.float64).reshape(3, 3)
            dist = np.asarray(m.get("dist", []), dtype=np.float64).reshape(-1)
            size = (int(m["size"][0]), int(m["size"][1]))
            T = T_from_row_major(m["T_world_camera"])
        except CalibrationError as exc:
            raise CalibrationError(f"camera {name!r}: {exc}") from exc
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise CalibrationError(
                f"camera {name!r}: model needs K (9 numbers), size [w, h] and T_world_camera (16): {exc}"
            ) from exc
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"camera {name!r}: K must have positive focal lengths")
        out[name] = CameraInfo(name, K, dist, size, T)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class CatheterView:
    """The catheter in the world (mm): ``tip`` (3,), ``shape`` (N, 3) insertion first, ``tip_dir`` unit (3,)."""

    source: Source
    tip: F64 | None = None
    shape: F64 | None = None
    tip_dir: F64 | None = None
    centerline_index: int | None = None


def _tip_direction(shape: F64, span_mm: float = 5.0) -> F64 | None:
    if len(shape) < 2:
        return None
    tip = shape[-1]
    d = np.linalg.norm(shape - tip, axis=1)
    far = np.nonzero(d >= span_mm)[0]
    ref = shape[far[-1]] if len(far) else shape[0]
    v = tip - ref
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else None


class TelemetryMapper:
    """Maps telemetry frames into a :class:`CatheterView`. Keeps the last 2D answer for continuity."""

    def __init__(self, cameras: dict[str, CameraInfo], tree: VesselTree | None) -> None:
        self.cameras = cameras
        self.tree = tree
        self._prior: int | None = None

    def reset(self) -> None:
        self._prior = None

    def map(self, frame: Telemetry) -> CatheterView:
        """The catheter this frame shows, or ``CatheterView("none")`` (no usable model, or non-finite data)."""
        view = self._map(frame)
        if view.tip is not None and not np.all(np.isfinite(view.tip)):
            return CatheterView("none")  # a NaN/inf coordinate from the wire must not reach the browsers
        return view

    def _map(self, frame: Telemetry) -> CatheterView:
        left = self.cameras.get("left")
        if left is not None and (frame.shape is not None or frame.tip_mm is not None):
            T = left.T_world_camera
            if frame.shape is not None and len(frame.shape.q) >= 2:
                shape = apply_T(T, frame.shape.points_mm)
                tip = apply_T(T, np.asarray(frame.tip_mm)) if frame.tip_mm is not None else shape[-1]
                d = _tip_direction(shape)
                return CatheterView("stereo_shape", tip, self._complete(shape), d, None)
            assert frame.tip_mm is not None
            tip = apply_T(T, np.asarray(frame.tip_mm, dtype=np.float64))
            d = None
            if self.tree is not None:
                i, _ = self.tree.nearest(tip)
                d = self.tree.tangent(i)
            return CatheterView("stereo_tip", tip, None, d, None)
        return self.map_2d(frame)

    def map_2d(self, frame: Telemetry) -> CatheterView:
        """The 2D path alone: the chart's tip pixel lifted onto the centerline through the ``front`` camera
        (also used to show the 2D chart's tip beside a stereo catheter)."""
        front = self.cameras.get("front")
        if front is not None and frame.tip_px is not None and self.tree is not None:
            origin, ray = self.ray(front, frame.tip_px)
            i = self.tree.nearest_to_ray(origin, ray, prior=self._prior)
            self._prior = i
            path = self.tree.path_to(i)
            shape = self.tree.points[path]
            return CatheterView("centerline_2d", self.tree.points[i].copy(), shape, self.tree.tangent(i), i)
        return CatheterView("none")

    def _complete(self, shape: F64) -> F64:
        """The stereo pair sees only part of the catheter (where both cameras look): draw the rest, from the
        insertion point to the first seen point, along the centerline (the catheter must have come that way)."""
        t = self.tree
        if t is None or not np.all(np.isfinite(shape[0])):
            return shape
        i0, dist = t.nearest(shape[0])
        if dist > float(t.radii[i0]) * 1.5 or float(np.linalg.norm(shape[0] - t.insertion_point)) < 5.0:
            return shape  # the seen part does not start in the lumen, or starts at the insertion point
        prefix = t.points[t.path_to(i0)[:-1]]
        return np.concatenate([prefix, shape]) if len(prefix) else shape

    @staticmethod
    def ray(cam: CameraInfo, tip_px: tuple[float, float]) -> tuple[F64, F64]:
        """World viewing ray ``(origin, unit direction)`` through a distorted pixel of ``cam``."""
        import cv2

        pts = np.asarray([[tip_px]], dtype=np.float64)
        dist = cam.dist if cam.dist.size else None
        xn = cv2.undistortPoints(pts, cam.K, dist).reshape(2)
        d_cam = np.array([xn[0], xn[1], 1.0])
        R, o = cam.T_world_camera[:3, :3], cam.T_world_camera[:3, 3]
        return o.copy(), normalize(R @ d_cam)
