"""The fly-through camera: a virtual endoscope at the catheter tip looking down the vessel, steered by the
Wiimote (paper 001, section 4: "a virtual fly-through camera attached to the catheter tip ... steered by the
controller on basis of a segmented vessel tree").

- **Base view**: the eye sits ``back_mm`` behind the tip along the catheter's tip direction and looks
  ``look_ahead_mm`` beyond it, so the tip and the lumen ahead are in view.
- **Steering**: the Wiimote's orientation relative to a *neutral* orientation (taken when the user presses the
  neutral button) turns the view: yaw about the view's up axis, pitch about its right axis, each clamped to
  ``max_yaw_deg`` / ``max_pitch_deg``. :class:`WiimoteSteering` turns pose samples into (yaw, pitch). A mouse
  fallback adds its own per-client (yaw, pitch) offset (the scene's look sliders).
- **Smoothing**: the eye position and the view direction follow their targets with a first-order low-pass of
  time constant ``tau_s`` (on top of the Wiimote stream's own Kalman filter), time passed in.
- **Lumen**: when a :class:`VesselTree` is known and the tip is inside it, the eye is clamped to stay
  ``lumen_margin_mm`` inside the wall, after smoothing as well (smoothing cuts corners on bends).

Poses are in the world frame (mm). Camera orientation follows OpenCV (``R_world_camera``, z forward, y down),
the convention of viser's ``client.camera.wxyz``. Pure: no viser, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.scene.frames import (
    look_rotation,
    matrix_from_quat,
    normalize,
    quat_from_matrix,
)
from app.scene.vessels import VesselTree

__all__ = ["CameraPose", "FlyThroughCamera", "FlyThroughConfig", "WiimoteSteering", "steer_direction"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class FlyThroughConfig:
    back_mm: float = 1.0  # inside the drawn tip sphere: the view starts at the tip (paper 001, section 4)
    look_ahead_mm: float = 25.0
    max_yaw_deg: float = 75.0
    max_pitch_deg: float = 60.0
    tau_s: float = 0.10
    lumen_margin_mm: float = 1.0
    world_up: tuple[float, float, float] = (0.0, -1.0, 0.0)  # the simulator's world: y down
    fov_deg: float = 70.0
    # View degrees per degree of Wiimote rotation: its IR camera loses the beacon beyond about ±20 degrees
    # (42 degree field of view, docs/reference/wiimote.md), so a small turn of the hand must look far.
    wiimote_gain: float = 3.0


@dataclass(frozen=True, slots=True)
class CameraPose:
    """A camera in the world: ``position`` (eye), ``look_at``, screen ``up``, and ``wxyz`` = ``R_world_camera``
    (OpenCV). All mm / unit vectors, float64 (3,) or (4,)."""

    position: F64
    look_at: F64
    up: F64
    wxyz: F64

    @property
    def forward(self) -> F64:
        return normalize(self.look_at - self.position)

    def close_to(self, other: CameraPose | None, pos_mm: float = 0.02, angle_deg: float = 0.05) -> bool:
        """True when moving from ``other`` to this pose would not be visible (change gating)."""
        if other is None:
            return False
        if float(np.linalg.norm(self.position - other.position)) > pos_mm:
            return False
        c = float(np.clip(self.forward @ other.forward, -1.0, 1.0))
        if math.degrees(math.acos(c)) > angle_deg:
            return False
        cu = float(np.clip(self.up @ other.up, -1.0, 1.0))
        return math.degrees(math.acos(cu)) <= angle_deg


def steer_direction(forward: npt.ArrayLike, up: npt.ArrayLike, yaw_deg: float, pitch_deg: float) -> tuple[F64, F64]:
    """Turn a view ``(forward, up)`` by ``yaw`` (positive = to the right) and ``pitch`` (positive = up).

    Returns the new ``(forward, up)``, both unit and orthogonal.
    """
    R = look_rotation(forward, up)  # columns: right, down, forward
    right, u, fwd = R[:, 0], -R[:, 1], R[:, 2]
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    f1 = math.cos(y) * fwd + math.sin(y) * right  # yaw about the screen-up axis
    f2 = math.cos(p) * f1 + math.sin(p) * u  # then pitch about the yawed right axis
    up2 = math.cos(p) * u - math.sin(p) * f1
    return normalize(f2), normalize(up2)


class WiimoteSteering:
    """Yaw/pitch of the Wiimote relative to a neutral orientation.

    By default the samples are :class:`app.wiimote.stream.PoseSample`: the Wiimote (its IR camera, OpenCV axes:
    x right, y down, z = pointing direction) in the beacon frame, ``T_beacon_wiimote``; the device's rotation
    since neutral, in the neutral device frame, is then ``R_dev = R0ᵀ · R``. With
    ``pose_is_beacon_in_device=True`` the samples are the inverse (``T_wiimote_beacon``, what ``telecath pose``
    writes) and ``R_dev = R0 · Rᵀ``.

    Pointing the Wiimote to the right (its nose towards +x) is positive yaw; raising the nose (towards -y) is
    positive pitch. Before :meth:`set_neutral` the first sample becomes the neutral.
    """

    def __init__(self, pose_is_beacon_in_device: bool = False) -> None:
        self._beacon_in_device = pose_is_beacon_in_device
        self._R0: F64 | None = None
        self.yaw_deg = 0.0
        self.pitch_deg = 0.0

    @property
    def has_neutral(self) -> bool:
        return self._R0 is not None

    def set_neutral(self, quat_wxyz: npt.ArrayLike) -> None:
        self._R0 = matrix_from_quat(quat_wxyz)
        self.yaw_deg = self.pitch_deg = 0.0

    def clear_neutral(self) -> None:
        self._R0 = None
        self.yaw_deg = self.pitch_deg = 0.0

    def device_rotation(self, quat_wxyz: npt.ArrayLike) -> F64:
        """``R_dev``: the device's rotation since neutral, in the neutral device frame (3x3)."""
        R = matrix_from_quat(quat_wxyz)
        if self._R0 is None:
            self._R0 = R
        return self._R0 @ R.T if self._beacon_in_device else self._R0.T @ R

    def update(self, quat_wxyz: npt.ArrayLike) -> tuple[float, float]:
        """Feed one (filtered) orientation; returns and stores ``(yaw_deg, pitch_deg)``."""
        nose = self.device_rotation(quat_wxyz) @ np.array([0.0, 0.0, 1.0])
        self.yaw_deg = math.degrees(math.atan2(nose[0], nose[2]))
        self.pitch_deg = math.degrees(math.atan2(-nose[1], math.hypot(nose[0], nose[2])))
        return self.yaw_deg, self.pitch_deg


class FlyThroughCamera:
    """Smoothed fly-through camera state for one view (one client, or a group of clients steered alike).

    Call :meth:`update` each scene tick with the tip, its direction, the steering angles and ``now_ns``;
    it returns the :class:`CameraPose` to show.
    """

    def __init__(self, config: FlyThroughConfig | None = None, tree: VesselTree | None = None) -> None:
        self.config = config or FlyThroughConfig()
        self.tree = tree
        self._eye: F64 | None = None
        self._fwd: F64 | None = None
        self._t_ns: int | None = None
        self.pose: CameraPose | None = None

    def reset(self) -> None:
        self._eye = self._fwd = None
        self._t_ns = None
        self.pose = None

    def target(
        self, tip_mm: npt.ArrayLike, tip_dir: npt.ArrayLike, yaw_deg: float = 0.0, pitch_deg: float = 0.0
    ) -> tuple[F64, F64]:
        """Unsmoothed eye and forward direction for this tip (lumen-clamped when the tip is in the lumen)."""
        c = self.config
        tip = np.asarray(tip_mm, dtype=np.float64)
        d = normalize(tip_dir, fallback=(1.0, 0.0, 0.0))
        yaw = float(np.clip(yaw_deg, -c.max_yaw_deg, c.max_yaw_deg))
        pitch = float(np.clip(pitch_deg, -c.max_pitch_deg, c.max_pitch_deg))
        fwd, _ = steer_direction(d, c.world_up, yaw, pitch)
        eye = tip - c.back_mm * d
        return self._clamp(eye, tip), fwd

    def _clamp(self, eye: F64, tip: F64) -> F64:
        t = self.tree
        if t is None or not t.inside(tip):
            return eye
        return t.clamp_inside(eye, self.config.lumen_margin_mm)

    def update(
        self,
        tip_mm: npt.ArrayLike,
        tip_dir: npt.ArrayLike,
        yaw_deg: float,
        pitch_deg: float,
        now_ns: int,
    ) -> CameraPose:
        c = self.config
        eye_t, fwd_t = self.target(tip_mm, tip_dir, yaw_deg, pitch_deg)
        if self._eye is None or self._fwd is None or self._t_ns is None or c.tau_s <= 0:
            eye, fwd = eye_t, fwd_t
        else:
            dt = max(0.0, (now_ns - self._t_ns) * 1e-9)
            a = 1.0 - math.exp(-dt / c.tau_s)
            eye = self._eye + a * (eye_t - self._eye)
            fwd = normalize(self._fwd + a * (fwd_t - self._fwd), fallback=fwd_t)
            eye = self._clamp(eye, np.asarray(tip_mm, dtype=np.float64))
        self._eye, self._fwd, self._t_ns = eye, fwd, now_ns
        # Keep the horizon level with the world up, unless looking (nearly) straight up or down: then keep the
        # previous screen-up so the view does not spin.
        level = abs(float(fwd @ normalize(c.world_up))) < 0.98
        R = look_rotation(fwd, c.world_up if level or self.pose is None else self.pose.up)
        up = -R[:, 1]
        self.pose = CameraPose(position=eye, look_at=eye + fwd * c.look_ahead_mm, up=up, wxyz=quat_from_matrix(R))
        return self.pose
