"""A Wiimote steered by hand without any device or pose solver: the scene's fallback stand-in.

It produces pose samples with the fields and the frame of :class:`app.wiimote.stream.PoseSample`
(``t_ns, position_mm, quat_wxyz, buttons, valid``; the Wiimote's camera in the beacon frame, ``T_beacon_wiimote``,
beacon x right, y up, z toward the user), with the hand pose parametrised as :mod:`app.wiimote.simulated` does:
``R_beacon_cam = N · Ry(yaw) · Rx(pitch) · Rz(roll)``, ``N = diag(1, -1, -1)``; a push moves the camera along
its pointing axis (towards the beacon = +) from a rest position 1.5 m in front of it. The demo normally uses the
real chain (``SimulatedWiimote`` -> HID bytes -> decoder -> pose -> Kalman -> ``WiimotePoseStream``); this is for
tests and for running without :mod:`app.wiimote`.

Pure: the caller passes ``now_ns``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from app.scene.frames import matrix_from_quat, quat_from_axis_angle, quat_from_matrix, quat_mul

__all__ = ["ManualPoseSample", "ManualWiimote"]

REST_DISTANCE_MM = 1500.0
_N_QUAT = np.array([0.0, 1.0, 0.0, 0.0])  # diag(1, -1, -1): a half turn about x


@dataclass(frozen=True, slots=True)
class ManualPoseSample:
    t_ns: int
    position_mm: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    buttons: frozenset[str] = field(default_factory=frozenset)
    valid: bool = True


class ManualWiimote:
    """Hand pose state -> :class:`ManualPoseSample`. Set the attributes, call :meth:`sample`."""

    def __init__(self) -> None:
        self.yaw_deg = 0.0  # nose to the right = +
        self.pitch_deg = 0.0  # nose up = +
        self.roll_deg = 0.0  # clockwise seen from behind = +
        self.push_mm = 0.0  # towards the beacon = +
        self.buttons: set[str] = set()

    def sample(self, now_ns: int) -> ManualPoseSample:
        q_yaw = quat_from_axis_angle((0.0, 1.0, 0.0), math.radians(self.yaw_deg))
        q_pitch = quat_from_axis_angle((1.0, 0.0, 0.0), math.radians(self.pitch_deg))
        q_roll = quat_from_axis_angle((0.0, 0.0, 1.0), math.radians(self.roll_deg))
        q = quat_mul(_N_QUAT, quat_mul(q_yaw, quat_mul(q_pitch, q_roll)))  # R_beacon_cam
        nose = matrix_from_quat(q) @ np.array([0.0, 0.0, 1.0])
        c = np.array([0.0, 0.0, REST_DISTANCE_MM]) + self.push_mm * nose
        q = quat_from_matrix(matrix_from_quat(q))
        return ManualPoseSample(
            t_ns=int(now_ns),
            position_mm=(float(c[0]), float(c[1]), float(c[2])),
            quat_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            buttons=frozenset(self.buttons),
            valid=True,
        )
