"""The simulated surgery site: phantom + catheter + slave manipulator + calibrated cameras.

:class:`SimWorld` is both a :class:`app.interfaces.FrameSource` (``grab`` renders every chosen camera at
``now_ns``) and a :class:`app.interfaces.Manipulator` (``command``/``stop``/``update``), so the surgery site
drives it with the same commands the operation site sends. Every frame carries ground truth
(:mod:`app.sim.truth`). Time is passed in; the world never reads a clock. Thread-safe (one lock), so a camera
thread may ``grab`` while the command loop calls ``command``.

Typical use (the surgery site, the demo)::

    world = SimWorld(cameras=("front",))            # 2D experiment; ("left", "right") for stereo
    world.command(5.0, 0.0, now_ns)                  # insert 5 mm/s
    frame = world.grab(now_ns)                       # frame.images["front"], frame.truth
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import ConfigError
from app.interfaces import Frame, ManipulatorLimits, ManipulatorState
from app.sim.cameras import CameraModel, front_camera, paper_stereo_pair, project_points
from app.sim.catheter import Catheter, CatheterSpec, SimManipulator
from app.sim.phantom import VesselTree, default_phantom
from app.sim.render import CameraRenderer, HardCases, RenderSettings

__all__ = ["CAMERA_NAMES", "SimWorld", "default_cameras"]

CAMERA_NAMES = ("front", "left", "right")
F64 = npt.NDArray[np.float64]
# What a camera draws this frame: tubes (shape, weight) for motion blur, their vessel axes, bubble centres.
_Plan = tuple[list[tuple[F64, float]], list[F64 | None], F64, tuple[float, float]]


def default_cameras(fps: float = 30.0, epipolar_aligned: bool = False) -> dict[str, CameraModel]:
    """The three simulated cameras: ``front`` (2D experiment) and the paper's ``left``/``right`` pair."""
    left, right = paper_stereo_pair(fps=fps, epipolar_aligned=epipolar_aligned)
    return {"front": front_camera(fps), "left": left, "right": right}


class SimWorld:
    """A simulated phantom with a catheter, a manipulator and cameras (see module docstring)."""

    def __init__(
        self,
        cameras: Iterable[str] = CAMERA_NAMES,
        phantom: VesselTree | None = None,
        *,
        seed: int = 0,
        limits: ManipulatorLimits | None = None,
        catheter: CatheterSpec | None = None,
        hard: HardCases | None = None,
        render: RenderSettings | None = None,
        initial_depth_mm: float = 40.0,
        initial_rotation_deg: float = 0.0,
        fps: float = 30.0,
        camera_models: Mapping[str, CameraModel] | None = None,
    ) -> None:
        names = tuple(cameras)
        models = dict(camera_models) if camera_models else default_cameras(fps, bool(hard and hard.epipolar_aligned))
        unknown = [n for n in names if n not in models]
        if unknown or not names:
            raise ConfigError(f"unknown camera(s) {unknown or names}; choose from {', '.join(models)}")
        self._names = names
        self._models = {n: models[n] for n in names}
        self._fps = float(fps)
        self.tree = phantom or default_phantom()
        self.hard = hard or HardCases()
        self.settings = render or RenderSettings()
        self.catheter = Catheter(self.tree, catheter, initial_depth_mm, initial_rotation_deg)
        self.manipulator = SimManipulator(self.catheter, limits)
        self._renderers = {
            n: CameraRenderer(self._models[n], self.tree, self.settings, seed + i) for i, n in enumerate(names)
        }
        self._rng = np.random.default_rng(seed)
        self._seed = seed
        self._lock = threading.RLock()
        self._render_lock = threading.Lock()  # renderers and their noise generator: one grab at a time
        self._frame_id = 0
        self._t0_ns: int | None = None
        self._bubbles = self._make_bubbles(np.random.default_rng(seed + 17), self.hard.bubbles)

    @classmethod
    def from_settings(cls, settings: Any) -> SimWorld:
        """The world the surgery site builds for ``--source sim`` (duck-typed ``SurgerySettings``).

        Renders ``front`` only, or ``front, left, right`` when ``settings.use_stereo``; ``settings.phantom``
        may name a phantom file (JSON/STL/OBJ) or be empty for the default EVE-like arch.
        """
        from app.sim.phantom import phantom_by_name

        phantom = phantom_by_name(str(getattr(settings, "phantom", "") or ""))
        cams = CAMERA_NAMES if getattr(settings, "use_stereo", False) else ("front",)
        return cls(cams, phantom, limits=getattr(settings, "limits", None), fps=float(getattr(settings, "fps", 30.0)))

    # --------------------------------------------------------------------------------- FrameSource
    @property
    def camera_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def phantom_name(self) -> str:
        return self.tree.name

    @property
    def phantom(self) -> str:
        """The phantom's name (what ``HelloMsg.phantom`` carries)."""
        return self.tree.name

    @property
    def mm_per_px(self) -> float:
        """Image scale of the first camera at the phantom's mid-plane (world origin), mm per pixel."""
        cam = self._models[self._names[0]]
        z = float(cam.T_camera_world[2, 3])
        return z / float(cam.K[0, 0])

    def camera_models(self) -> dict[str, CameraModel]:
        """Camera name -> its exact model (the truth the calibration should recover)."""
        return dict(self._models)

    def hello_camera_models(self) -> dict[str, dict[str, object]]:
        """``HelloMsg.camera_models`` for these cameras."""
        return {n: m.to_hello() for n, m in self._models.items()}

    @property
    def image_size(self) -> tuple[int, int]:
        return self._models[self._names[0]].size

    def grab(self, now_ns: int) -> Frame:
        """Advance the manipulator to ``now_ns`` and render every camera. Never blocks on a device.

        The world lock is held only while the state and truth are computed, not while rendering, so
        ``command``/``stop`` from another thread wait microseconds, not a frame's rendering time.
        """
        with self._lock:
            truth, plans = self._truth(now_ns)
            self._frame_id += 1
            frame_id = self._frame_id
            truth["frame_id"] = frame_id
        with self._render_lock:
            images = {name: self._render(name, plans[name]) for name in self._names}
        return Frame(frame_id, int(now_ns), images, truth)

    def close(self) -> None:
        """Nothing to release (kept for the interface)."""

    def reference_image(self, camera: str | None = None) -> npt.NDArray[np.uint8]:
        """The phantom without catheter as ``camera`` sees it (for the Canny navigation chart, seed 000 II.A)."""
        name = camera or self._names[0]
        r = self._renderer(name)
        return r.render([], self.catheter.spec.radius_mm, np.random.default_rng(12345))

    def truth(self, now_ns: int | None = None) -> dict[str, object]:
        """Ground truth at ``now_ns`` (default: the last time the world was advanced to), without rendering
        (keys in :mod:`app.sim.truth`)."""
        with self._lock:
            if now_ns is None:
                now_ns = self.manipulator.state().t_ns
            t, _plans = self._truth(now_ns)
            t["frame_id"] = self._frame_id
            return t

    # --------------------------------------------------------------------------------- Manipulator
    @property
    def limits(self) -> ManipulatorLimits:
        return self.manipulator.limits

    def command(self, insert_mm_s: float, rotate_deg_s: float, now_ns: int, expires_ns: int | None = None) -> None:
        with self._lock:
            self._start(now_ns)
            self.manipulator.command(insert_mm_s, rotate_deg_s, now_ns, expires_ns)

    def stop(self, reason: str, now_ns: int) -> None:
        with self._lock:
            self._start(now_ns)
            self.manipulator.stop(reason, now_ns)

    def update(self, now_ns: int) -> ManipulatorState:
        with self._lock:
            self._start(now_ns)
            return self.manipulator.update(now_ns)

    # --------------------------------------------------------------------------------- internals
    def _start(self, now_ns: int) -> None:
        if self._t0_ns is None:
            self._t0_ns = int(now_ns)

    def _renderer(self, name: str) -> CameraRenderer:
        if name not in self._renderers:
            raise ConfigError(f"camera {name!r} is not rendered by this world; it has {', '.join(self._names)}")
        return self._renderers[name]

    def _make_bubbles(self, rng: np.random.Generator, n: int) -> list[tuple[int, float, F64, float]]:
        out = []
        for _ in range(n):
            bi = int(rng.integers(0, len(self.tree.branches)))
            b = self.tree.branches[bi]
            s0 = float(rng.uniform(0, b.arclength_mm[-1]))
            direction = rng.normal(size=3)
            out.append((bi, s0, direction / np.linalg.norm(direction), float(rng.uniform(-3.0, 3.0))))
        return out

    def _bubble_positions(self, t_s: float) -> F64:
        pts = []
        for bi, s0, direction, speed in self._bubbles:
            b = self.tree.branches[bi]
            s_b = b.arclength_mm
            s = (s0 + speed * t_s) % s_b[-1]
            c = np.array([np.interp(s, s_b, b.points_mm[:, k]) for k in range(3)])
            r = float(np.interp(s, s_b, b.radii_mm))
            pts.append(c + direction * 0.5 * r * math.sin(0.7 * t_s + s0))
        return np.array(pts).reshape(-1, 3)

    def _shape_at(self, dt_s: float, st: ManipulatorState) -> tuple[F64, F64]:
        """Shape ``dt_s`` seconds before the current state (extrapolated back along the same path)."""
        speed = st.extra.get("tip_speed_mm_s", 0.0)
        d = self.catheter.depth_mm - float(speed) * dt_s  # type: ignore[arg-type]
        return self.catheter.shape_with_axis(d, st.rotation_deg - st.rotate_deg_s * dt_s)

    def _truth(self, now_ns: int) -> tuple[dict[str, object], dict[str, _Plan]]:
        self._start(now_ns)
        st = self.manipulator.update(now_ns)
        shape, axis = self.catheter.shape_with_axis()
        tip = shape[-1]
        speed = float(st.extra["tip_speed_mm_s"])  # type: ignore[arg-type]
        truth: dict[str, object] = {
            "t_ns": int(now_ns),
            "phantom": self.tree.name,
            "depth_mm": st.depth_mm,
            "tip_depth_mm": self.catheter.depth_mm,
            "rotation_deg": st.rotation_deg,
            "insert_mm_s": st.insert_mm_s,
            "rotate_deg_s": st.rotate_deg_s,
            "commanded_insert_mm_s": st.commanded_insert_mm_s,
            "commanded_rotate_deg_s": st.commanded_rotate_deg_s,
            "speed_mm_s": speed,
            "moving": abs(speed) > 0.05 or abs(st.rotate_deg_s) > 0.5,
            "force_n": st.force_n,
            "branch": st.extra["branch"],
            "path": st.extra["path"],
            "dead_end": st.extra["dead_end"],
            "stopped_reason": st.stopped_reason,
            "tip_world_mm": tip.copy(),
            "shape_world_mm": shape,
        }
        t_s = (int(now_ns) - (self._t0_ns if self._t0_ns is not None else int(now_ns))) * 1e-9
        cams: dict[str, dict[str, object]] = {}
        plans: dict[str, _Plan] = {}
        for name in self._names:
            cam = self._models[name]
            offset_s = self.hard.timing_offset_ms * 1e-3 if name == "right" else 0.0
            if offset_s:
                c_shape, c_axis = self._shape_at(offset_s, st)
            else:
                c_shape, c_axis = shape, axis
            px, z = project_points(cam, c_shape)
            pc = cam.world_to_camera(c_shape)
            w, h = cam.size
            shift = self.settings.shake_offset(t_s - offset_s, self._seed + self._names.index(name))
            if shift != (0.0, 0.0):
                px = px + np.array(shift)  # the shaken view: the truth moves with the image
            tip_px = px[-1]
            bubbles = self._bubble_positions(t_s - offset_s) if self._bubbles else np.zeros((0, 3))
            bpx = project_points(cam, bubbles)[0] if len(bubbles) else np.zeros((0, 2))
            cams[name] = {
                "t_capture_ns": int(now_ns - round(offset_s * 1e9)),
                "tip_px": tip_px.copy(),
                "shape_px": px,
                "tip_cam_mm": pc[-1].copy(),
                "shape_cam_mm": pc,
                "depth_cam_mm": float(z[-1]),
                "tip_visible": bool(z[-1] > 0 and 0 <= tip_px[0] < w and 0 <= tip_px[1] < h),
                "model": cam.to_hello(),
                "distractors_px": bpx,
            }
            tubes: list[tuple[F64, float]] = [(c_shape, 1.0)]
            axes: list[F64 | None] = [c_axis]
            exposure = self.settings.exposure_ms * 1e-3
            if self.settings.motion_blur and truth["moving"]:
                early, early_axis = self._shape_at(offset_s + exposure, st)
                tubes = [(c_shape, 0.5), (early, 0.5)]
                axes = [c_axis, early_axis]
            plans[name] = (tubes, axes, bubbles, shift)
        truth["cameras"] = cams
        if "left" in self._models:
            left = self._models["left"]
            truth["tip_mm"] = left.world_to_camera(tip[None])[0]
            truth["shape_mm"] = left.world_to_camera(shape)
        return truth, plans

    def _render(self, name: str, plan: _Plan) -> npt.NDArray[np.uint8]:
        tubes, axes, bubbles, shift = plan
        m = self.hard.refraction_magnification if self.hard.refraction else 1.0
        return self._renderers[name].render(
            tubes,
            self.catheter.spec.radius_mm,
            self._rng,
            bubbles if len(bubbles) else None,
            axes=axes,
            refraction_m=m,
            shift_px=shift,
        )
