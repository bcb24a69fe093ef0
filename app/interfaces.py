"""Contracts between the surgery site and its parts: frame sources, trackers, shape reconstructors, manipulators.

Pure types only: the simulator (:mod:`app.sim`), real devices (:mod:`app.surgery_site.capture`) and the vision
core (:mod:`app.vision`) implement these; the surgery site only talks to them through these names.

Conventions (stated once, used everywhere):
- Images are ``uint8`` arrays, ``(H, W)`` grey or ``(H, W, 3)`` BGR, pixel origin top-left, x right, y down
  (the paper's Cartesian frame, section II.A).
- Times are integer nanoseconds of the producing process's monotonic clock (``time.monotonic_ns``), passed in;
  pure code never reads a clock.
- Lengths are millimetres, angles degrees unless a name says otherwise (``_rad``).
- 3D points are in the left camera frame (OpenCV: x right, y down, z forward) unless named ``_world``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = [
    "Frame",
    "FrameSource",
    "Manipulator",
    "ManipulatorLimits",
    "ManipulatorState",
    "NoExtras",
    "Shape3D",
    "ShapeReconstructor",
    "SurgeryWorld",
    "TipObservation",
    "Tracker",
    "WorldExtras",
]

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class Frame:
    """One synchronised capture from every camera of a source.

    ``images`` maps a camera name (``"front"`` for the 2D camera, ``"left"``/``"right"`` for the stereo pair)
    to its image. ``t_capture_ns`` is stamped at capture, as close to the sensor as the source allows.
    ``truth`` is ground truth when the source is a simulator (``None`` for real cameras); its keys are
    documented in :mod:`app.sim.truth`.
    """

    frame_id: int
    t_capture_ns: int
    images: Mapping[str, Image]
    truth: Mapping[str, object] | None = None


@runtime_checkable
class FrameSource(Protocol):
    """Something that yields frames: the simulator, ``cv2.VideoCapture`` devices, a video file."""

    @property
    def camera_names(self) -> tuple[str, ...]: ...

    @property
    def fps(self) -> float: ...

    def grab(self, now_ns: int) -> Frame:
        """Return the next frame. Real cameras block until one is captured (and stamp it themselves);
        the simulator renders the world as it is at ``now_ns``. Raises :class:`app.errors.DeviceError`
        when the source has failed or ended."""
        ...

    def close(self) -> None: ...


@dataclass(frozen=True, slots=True)
class TipObservation:
    """What the 2D tracker says about one frame (paper II.A, motion-detection block).

    ``tip_px`` is ``None`` while the tip is lost. ``velocity_px_s`` is the tip velocity in the image;
    ``speed_px_s`` its signed component along the catheter axis (positive = advancing).
    ``speed_mm_s`` is filled when a calibration gives the scale.
    """

    tip_px: tuple[float, float] | None
    speed_px_s: float
    moving: bool
    velocity_px_s: tuple[float, float] = (0.0, 0.0)
    speed_mm_s: float | None = None
    lost_frames: int = 0


@runtime_checkable
class Tracker(Protocol):
    """The 2D tip tracker: one call per frame of one camera, in capture order."""

    def track(self, image: Image, t_capture_ns: int) -> TipObservation: ...

    def reset(self) -> None: ...


@dataclass(frozen=True, slots=True)
class Shape3D:
    """The catheter's 3D centerline, ordered from insertion point to tip, in mm (left camera frame)."""

    points_mm: npt.NDArray[np.float64]  # (N, 3)
    tip_mm: tuple[float, float, float]


@runtime_checkable
class ShapeReconstructor(Protocol):
    """Stereo shape reconstruction (paper II.B): distorted left/right images in, 3D centerline out."""

    def reconstruct(self, left: Image, right: Image) -> Shape3D | None: ...


@dataclass(frozen=True, slots=True)
class ManipulatorLimits:
    """Safety limits of the slave manipulator; commands beyond them are refused, not clipped silently.

    ``max_insert_accel_mm_s2`` / ``max_rotate_accel_deg_s2`` limit speeding up; every slow-down (a stop, a
    hold, a released dead-man, a slower command) uses the much higher ``max_stop_decel_*``: 1000 mm/s² stops
    10 mm/s in 10 ms over 0.05 mm (docs/security.md, "Hold or disarm"; :func:`app.speed_ramp.ramp`)."""

    max_insert_mm_s: float = 20.0
    max_rotate_deg_s: float = 180.0
    max_insert_accel_mm_s2: float = 100.0
    max_rotate_accel_deg_s2: float = 720.0
    max_stop_decel_mm_s2: float = 1000.0
    max_stop_decel_deg_s2: float = 7200.0
    min_depth_mm: float = 0.0
    max_depth_mm: float = 600.0
    max_force_n: float = 2.0


@dataclass(frozen=True, slots=True)
class ManipulatorState:
    """The manipulator as it is at ``t_ns``: commanded vs actual motion, and the load cell.

    ``commanded_*``: the setpoint last given; from ``command_expires_ns`` on (the drive's own command timeout,
    :mod:`app.command_timeout`) it no longer drives and the axes brake to rest."""

    t_ns: int
    depth_mm: float
    rotation_deg: float
    insert_mm_s: float
    rotate_deg_s: float
    commanded_insert_mm_s: float
    commanded_rotate_deg_s: float
    force_n: float | None = None
    stopped_reason: str | None = None
    extra: Mapping[str, object] = field(default_factory=dict)
    command_expires_ns: int | None = None


@runtime_checkable
class Manipulator(Protocol):
    """The slave manipulator (insert / rotate). Time is passed in; the caller calls :meth:`update` often."""

    @property
    def limits(self) -> ManipulatorLimits: ...

    def command(self, insert_mm_s: float, rotate_deg_s: float, now_ns: int, expires_ns: int | None = None) -> None:
        """Set target speeds. Raises :class:`app.errors.SafetyError` when beyond :attr:`limits`.

        ``expires_ns``: the drive's own command timeout (:mod:`app.command_timeout`): from then on, unless a
        newer command came, the drive brakes to rest at its stopping deceleration by itself, computed from the
        timestamps (a late :meth:`update` applies it after the fact), so no stall of the host can make it coast
        further. A driver for a real robot hands it to the drive's firmware watchdog. ``None``: no expiry."""
        ...

    def stop(self, reason: str, now_ns: int) -> None:
        """Bring both axes to zero target speed (decelerating within the acceleration limits)."""
        ...

    def update(self, now_ns: int) -> ManipulatorState:
        """Advance the axes to ``now_ns`` and return the state."""
        ...


class WorldExtras(Protocol):
    """What a world may tell the surgery site beyond frames and motion. Each member answers "not known" with
    ``""``, ``None`` or ``{}``; :class:`NoExtras` answers so for all of them (a real camera, a robot driver)."""

    @property
    def phantom(self) -> str:
        """The phantom's name or file for the operation site (``HelloMsg.phantom``); ``""``: the settings' one."""
        ...

    @property
    def mm_per_px(self) -> float | None:
        """Image scale at the phantom, for speeds in mm/s; None if not known."""
        ...

    def reference_image(self, camera: str) -> Image | None:
        """The phantom without the catheter (the navigation chart is made from it); None: use a grabbed frame."""
        ...

    def hello_camera_models(self) -> Mapping[str, Mapping[str, object]]:
        """Per camera ``HelloMsg.camera_models`` entries (K, dist, size, T_world_camera); ``{}`` if not known."""
        ...

    def truth(self) -> Mapping[str, object] | None:
        """Ground truth now (the simulators); None for a real source."""
        ...


class NoExtras:
    """The "not known" answers of :class:`WorldExtras`, to inherit by worlds that know none of them."""

    phantom = ""
    mm_per_px: float | None = None

    def reference_image(self, camera: str) -> Image | None:
        return None

    def hello_camera_models(self) -> Mapping[str, Mapping[str, object]]:
        return {}

    def truth(self) -> Mapping[str, object] | None:
        return None


class SurgeryWorld(FrameSource, Manipulator, WorldExtras, Protocol):
    """What the surgery site drives: a :class:`FrameSource` and a :class:`Manipulator` in one object, with the
    :class:`WorldExtras` (the simulators, the simple world, a camera with the stand-in manipulator)."""
