"""Choosing the world (frame source + manipulator), the tracker and the stereo reconstructor from the settings.

Sources (``--source``):

- ``sim`` (default): the simulator :class:`app.sim.world.SimWorld` (phantom, catheter, slave manipulator,
  calibrated cameras, ground truth). It renders ``front`` (the 2D experiment's camera, tracked) and, when
  stereo is on, the paper's ``left``/``right`` pair. Rendering cost measured here (640x480, one core):
  about 1.6 ms per frame for ``front`` alone, about 4 ms for all three, so the stereo pair costs ~2.5 ms.
- ``simple``: :class:`~app.surgery_site.simple_world.SimpleWorld`, the foundation's 2D stand-in (fast tests).
- ``camera:INDEX`` / ``video:PATH``: real frames from ``cv2.VideoCapture``
  (:class:`app.surgery_site.capture.VideoCaptureSource`) as camera ``front``. **The manipulator is a
  stand-in**: the simulator's kinematic catheter model (:class:`app.sim.catheter.SimManipulator` on the default
  phantom) takes the commands, obeys the limits and reports depth, rotation and a modelled force, but moves
  nothing physical. Drivers for a real slave robot are out of scope for telecath: a driver implements
  :class:`app.interfaces.Manipulator` and replaces the stand-in in :class:`CameraWorld`.

A world is a :class:`~app.interfaces.SurgeryWorld`: a :class:`~app.interfaces.FrameSource` and a
:class:`~app.interfaces.Manipulator` with the :class:`~app.interfaces.WorldExtras` (``reference_image(camera)``,
``truth()``, ``hello_camera_models()``, ``phantom``, ``mm_per_px``), each of which may answer "not known"
(:class:`~app.interfaces.NoExtras`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import ConfigError
from app.interfaces import (
    Frame,
    ManipulatorLimits,
    ManipulatorState,
    NoExtras,
    Shape3D,
    ShapeReconstructor,
    SurgeryWorld,
    Tracker,
)
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld
from app.vision.dark_tip import DarkTipDetector

__all__ = [
    "SIM_STEREO_CALIBRATION",
    "CameraWorld",
    "SiteSimWorld",
    "WireShapeReconstructor",
    "make_reconstructor",
    "make_tracker",
    "make_world",
    "mm_per_px_of",
]

#: The simulator's stereo calibration (calibrated from its own chessboard views by the stereo helper).
SIM_STEREO_CALIBRATION = Path(__file__).resolve().parents[2] / "calibration" / "sim_stereo.yaml"


def mm_per_px_of(K: npt.ArrayLike, T_camera_world: npt.ArrayLike, target_world_mm: npt.ArrayLike) -> float:
    """Image scale (mm per px) at ``target_world_mm`` for a pinhole camera: depth / focal length."""
    k = np.asarray(K, np.float64).reshape(3, 3)
    t = np.asarray(T_camera_world, np.float64).reshape(4, 4)
    z = float((t[:3, :3] @ np.asarray(target_world_mm, np.float64) + t[:3, 3])[2])
    if not z > 0:
        raise ConfigError("the phantom is behind the camera: cannot compute the image scale")
    return z / float(k[0, 0])


class SiteSimWorld:
    """The simulator as the surgery site sees it: :class:`app.sim.world.SimWorld` plus the extras the site
    reads (``phantom``, ``mm_per_px``, ``truth()`` at the current time, ``hello_camera_models()``).

    An adapter, so it reads the clock (``truth()`` without an argument means "now")."""

    def __init__(self, sim: Any, clock_ns: Any = time.monotonic_ns) -> None:
        self.sim = sim
        self._clock_ns = clock_ns
        front = sim.camera_models()[sim.camera_names[0]]
        centre = np.asarray(sim.tree.bounds_mm()).mean(axis=0) if hasattr(sim.tree, "bounds_mm") else np.zeros(3)
        self.mm_per_px = mm_per_px_of(front.K, front.T_camera_world, centre)

    # FrameSource
    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.sim.camera_names)

    @property
    def fps(self) -> float:
        return float(self.sim.fps)

    def grab(self, now_ns: int) -> Frame:
        return self.sim.grab(now_ns)  # type: ignore[no-any-return]

    def close(self) -> None:
        self.sim.close()

    # Manipulator
    @property
    def limits(self) -> ManipulatorLimits:
        return self.sim.limits  # type: ignore[no-any-return]

    def command(self, insert_mm_s: float, rotate_deg_s: float, now_ns: int, expires_ns: int | None = None) -> None:
        self.sim.command(insert_mm_s, rotate_deg_s, now_ns, expires_ns)

    def stop(self, reason: str, now_ns: int) -> None:
        self.sim.stop(reason, now_ns)

    def update(self, now_ns: int) -> ManipulatorState:
        return self.sim.update(now_ns)  # type: ignore[no-any-return]

    # extras
    @property
    def phantom(self) -> str:
        return str(self.sim.phantom_name)

    def reference_image(self, camera: str = "front") -> npt.NDArray[np.uint8]:
        return self.sim.reference_image(camera)  # type: ignore[no-any-return]

    def hello_camera_models(self) -> dict[str, dict[str, object]]:
        return self.sim.hello_camera_models()  # type: ignore[no-any-return]

    def truth(self, now_ns: int | None = None) -> dict[str, object]:
        return self.sim.truth(self._clock_ns() if now_ns is None else now_ns)  # type: ignore[no-any-return]


class CameraWorld(NoExtras):
    """Real camera frames + the stand-in manipulator (see the module docstring: no robot is driven)."""

    def __init__(self, source: Any, limits: ManipulatorLimits | None = None) -> None:
        from app.sim.catheter import Catheter, SimManipulator
        from app.sim.phantom import default_phantom

        self.source = source
        self.manipulator = SimManipulator(Catheter(default_phantom(), None, 40.0, 0.0), limits)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.source.camera_names)

    @property
    def fps(self) -> float:
        return float(self.source.fps)

    def grab(self, now_ns: int) -> Frame:
        return self.source.grab(now_ns)  # type: ignore[no-any-return]

    def close(self) -> None:
        self.source.close()

    @property
    def limits(self) -> ManipulatorLimits:
        return self.manipulator.limits

    def command(self, insert_mm_s: float, rotate_deg_s: float, now_ns: int, expires_ns: int | None = None) -> None:
        self.manipulator.command(insert_mm_s, rotate_deg_s, now_ns, expires_ns)

    def stop(self, reason: str, now_ns: int) -> None:
        self.manipulator.stop(reason, now_ns)

    def update(self, now_ns: int) -> ManipulatorState:
        return self.manipulator.update(now_ns)


class WireShapeReconstructor:
    """A reconstructor whose shapes fit the wire budget (issue 5: <= 600 B per frame): the centerline is
    resampled to at most ``max_points`` points (80 points = 501 B of SHAPE at the pipeline's 0.05 mm quantum,
    plus 15 B of TIP3D; :mod:`app.stereo.wire`), the tip kept exactly."""

    def __init__(self, inner: ShapeReconstructor, max_points: int = 80) -> None:
        self.inner = inner
        self.max_points = max_points

    def reconstruct(self, left: Any, right: Any) -> Shape3D | None:
        from app.stereo.centerline import resample

        shape = self.inner.reconstruct(left, right)
        if shape is None or len(shape.points_mm) <= self.max_points:
            return shape
        return Shape3D(points_mm=resample(shape.points_mm, self.max_points), tip_mm=shape.tip_mm)


def _sim_cameras(settings: SurgerySettings) -> tuple[str, ...]:
    # Rendering costs ~1.5 ms per camera and frame: the pair only when someone reconstructs it.
    return ("front", "left", "right") if settings.use_stereo else ("front",)


def make_world(settings: SurgerySettings) -> SurgeryWorld:
    """Build the world named by ``settings.source``. Raises :class:`ConfigError` (or :class:`DeviceError` for a
    camera that cannot be opened) if it cannot be built."""
    src = settings.source
    if src == "simple":
        return SimpleWorld(limits=settings.limits, fps=settings.fps, now_ns=time.monotonic_ns())
    if src == "sim":
        from app.sim.world import SimWorld

        sim = SimWorld(cameras=_sim_cameras(settings), seed=settings.seed, limits=settings.limits, fps=settings.fps)
        return SiteSimWorld(sim)
    if src.startswith(("camera:", "video:")):
        from app.surgery_site.capture import VideoCaptureSource

        kind, _, where = src.partition(":")
        if kind == "camera":
            cam = VideoCaptureSource({"front": int(where)}, fps=settings.fps)
        else:  # a recorded phantom video replays at its own rate, over and over, so the site keeps serving
            cam = VideoCaptureSource({"front": where}, loop=True, realtime=True)
        return CameraWorld(cam, settings.limits)
    raise ConfigError(f"--source {src!r} is unknown; choose sim, simple, camera:INDEX or video:PATH")


def make_tracker(settings: SurgerySettings, world: SurgeryWorld) -> Tracker:
    """The 2D tracker for ``world``: the paper's :class:`~app.vision.tracker.PaperTracker` (II.A), its
    compiled kernel warmed up, or the dark-tip detector for ``--tracker simple`` (and, with ``auto``, for the
    simple world it was made for)."""
    mm_per_px = world.mm_per_px
    kind = settings.tracker
    if kind == "auto":
        kind = "simple" if isinstance(world, SimpleWorld) else "paper"
    if kind == "simple":
        return DarkTipDetector(mm_per_px=mm_per_px)
    from app.vision import fastpath
    from app.vision.tracker import PaperTracker

    fastpath.warm_up()  # the compiled tube-end kernel (app/vision/fastpath.py): compiled or loaded once, here
    return PaperTracker(mm_per_px=mm_per_px)


def make_reconstructor(settings: SurgerySettings, world: SurgeryWorld) -> ShapeReconstructor | None:
    """The stereo reconstructor (II.B) when stereo is on and ``world`` has ``left`` and ``right`` cameras;
    otherwise ``None``. The calibration is ``settings.stereo_calibration`` or, for the simulator, the
    simulator's calibration file. Raises :class:`ConfigError` when a camera pair has no calibration."""
    names = set(world.camera_names)
    if not settings.use_stereo or not {"left", "right"} <= names:
        return None
    path = settings.stereo_calibration
    if not path:
        if not isinstance(world, SiteSimWorld):
            raise ConfigError(
                "this source has a left/right pair but no stereo calibration: pass --stereo-calibration PATH "
                "(made by 'telecath calibrate-stereo') or --no-stereo"
            )
        path = str(SIM_STEREO_CALIBRATION)
    from app.stereo.reconstruct import StereoReconstructor

    return WireShapeReconstructor(StereoReconstructor(path))
