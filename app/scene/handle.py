"""The Wiimote as master handle: hand motion -> the same :class:`CommandMsg` the keyboard and gamepad send.

Mapping (all relative to the *neutral* pose captured at the moment the dead-man button is pressed):

=================  ==========================================================================================
dead-man (B)       must be held for any motion (``CommandMsg.deadman`` True while held). Press: the current
                   pose becomes neutral, command (0, 0). Release, or tracking lost while held: one (0, 0)
                   command with ``deadman=False``, then nothing.
push / pull        displacement of the Wiimote along its pointing axis (towards the screen/beacon = +):
                   ``insert_mm_s = insert_gain · (d - deadband)``, sign kept, 0 inside the deadband.
twist              roll about the pointing axis (clockwise seen from behind = +):
                   ``rotate_deg_s = rotate_gain · (angle - deadband)``.
limits             both speeds saturate at :class:`ManipulatorLimits` ``max_insert_mm_s`` /
                   ``max_rotate_deg_s`` (a handle at full deflection asks for full speed, never more).
rate               at most one command per ``min_interval_s`` while held (the surgery site's watchdog also
                   needs one at least every heartbeat: at 100 Hz pose samples this is met while held).
=================  ==========================================================================================

Defaults: 2 mm/s per mm beyond a 3 mm deadband (13 mm push = 20 mm/s, the default limit), 4 deg/s per degree
beyond a 5 degree deadband (50 degrees of twist = 180 deg/s).

The pose samples follow :mod:`app.wiimote.stream` (``PoseSample(t_ns, position_mm, quat_wxyz, buttons, valid)``).
``pose_is_beacon_in_device`` states what they hold (see :class:`app.scene.flythrough.WiimoteSteering`).
Pure: time comes from the samples.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from app.interfaces import ManipulatorLimits
from app.protocol.messages import CommandMsg
from app.scene.frames import matrix_from_quat, quat_from_matrix

__all__ = ["HandleConfig", "PoseLike", "WiimoteHandle", "button_pressed"]

F64 = npt.NDArray[np.float64]

# Core-button bits as the Wiimote sends them (byte 0 << 8 | byte 1), docs: shared/reference/wiimote.md.
BUTTON_BITS = {
    "left": 0x0100,
    "right": 0x0200,
    "down": 0x0400,
    "up": 0x0800,
    "plus": 0x1000,
    "two": 0x0001,
    "one": 0x0002,
    "b": 0x0004,
    "a": 0x0008,
    "minus": 0x0010,
    "home": 0x0080,
}


class PoseLike(Protocol):
    t_ns: int
    position_mm: Any
    quat_wxyz: Any
    buttons: Any
    valid: bool


def button_pressed(buttons: Any, name: str) -> bool:
    """Is button ``name`` ("b", "a", "home", ...) down in ``buttons``?

    Accepts what a pose stream may carry: a collection of names (any case), a mapping name -> bool, an object
    with a boolean attribute of that name, or the raw core-button word (byte 0 << 8 | byte 1).
    """
    key = name.lower()
    if buttons is None:
        return False
    if isinstance(buttons, bool):
        return False
    if isinstance(buttons, int):
        return bool(buttons & BUTTON_BITS[key])
    if isinstance(buttons, dict):
        return any(bool(v) for k, v in buttons.items() if str(k).lower() == key)
    if isinstance(buttons, (set, frozenset, list, tuple)):
        return any(str(b).lower() == key for b in buttons)
    val = getattr(buttons, key, None)
    if val is None:
        val = getattr(buttons, key.upper(), None)
    return bool(val)


@dataclass(frozen=True, slots=True)
class HandleConfig:
    insert_gain_mm_s_per_mm: float = 2.0
    insert_deadband_mm: float = 3.0
    rotate_gain_deg_s_per_deg: float = 4.0
    rotate_deadband_deg: float = 5.0
    deadman_button: str = "b"
    min_interval_s: float = 0.02
    pose_is_beacon_in_device: bool = False
    limits: ManipulatorLimits = field(default_factory=ManipulatorLimits)


def _deadband(x: float, band: float) -> float:
    if abs(x) <= band:
        return 0.0
    return math.copysign(abs(x) - band, x)


class WiimoteHandle:
    """Turns pose samples into :class:`CommandMsg` (or None). Feed every sample to :meth:`update`."""

    def __init__(self, config: HandleConfig | None = None, seq_start: int = 0) -> None:
        self.config = config or HandleConfig()
        self._seq = seq_start
        self._held = False
        self._c0: F64 | None = None  # device position at neutral, in the fixed frame
        self._R0: F64 | None = None  # R_fixed_device at neutral
        self._last_sent_ns: int | None = None
        self.insert_mm_s = 0.0
        self.rotate_deg_s = 0.0

    @property
    def engaged(self) -> bool:
        return self._held

    def _device_in_fixed(self, sample: PoseLike) -> tuple[F64, F64]:
        """``(R_fixed_device, device position in fixed)`` whatever the samples hold."""
        R = matrix_from_quat(sample.quat_wxyz)
        t = np.asarray(sample.position_mm, dtype=np.float64)
        if self.config.pose_is_beacon_in_device:
            # Samples are T_device_beacon: invert to get the device in the beacon (fixed) frame.
            return R.T, -R.T @ t
        return R, t

    def _msg(self, insert: float, rotate: float, t_ns: int, deadman: bool = True) -> CommandMsg:
        self._seq = (self._seq + 1) % (2**32)
        self.insert_mm_s, self.rotate_deg_s = insert, rotate
        self._last_sent_ns = t_ns
        return CommandMsg(
            seq=self._seq,
            insert_mm_s=insert,
            rotate_deg_s=rotate,
            t_client_ns=int(t_ns),
            source="wiimote",
            deadman=deadman,
        )

    def update(self, sample: PoseLike) -> CommandMsg | None:
        """The command this sample calls for, or None (dead-man up, or within the rate limit)."""
        c = self.config
        down = button_pressed(sample.buttons, c.deadman_button)
        usable = bool(sample.valid) and sample.quat_wxyz is not None and sample.position_mm is not None
        if not down or not usable:
            if self._held:
                self._held = False
                self._c0 = self._R0 = None
                return self._msg(0.0, 0.0, sample.t_ns, deadman=False)
            return None
        R, pos = self._device_in_fixed(sample)
        if not self._held:
            self._held = True
            self._R0, self._c0 = R, pos
            return self._msg(0.0, 0.0, sample.t_ns)
        assert self._R0 is not None and self._c0 is not None
        if self._last_sent_ns is not None and sample.t_ns - self._last_sent_ns < c.min_interval_s * 1e9:
            return None
        axis = self._R0 @ np.array([0.0, 0.0, 1.0])  # the neutral pointing direction, fixed frame
        d = float((pos - self._c0) @ axis)
        R_rel = self._R0.T @ R  # rotation since neutral, in the neutral device frame
        q = quat_from_matrix(R_rel)
        twist = math.degrees(2.0 * math.atan2(q[3], q[0]))  # twist part about the device's z (pointing) axis
        twist = (twist + 180.0) % 360.0 - 180.0
        lim = c.limits
        insert = float(
            np.clip(
                c.insert_gain_mm_s_per_mm * _deadband(d, c.insert_deadband_mm),
                -lim.max_insert_mm_s,
                lim.max_insert_mm_s,
            )
        )
        rotate = float(
            np.clip(
                c.rotate_gain_deg_s_per_deg * _deadband(twist, c.rotate_deadband_deg),
                -lim.max_rotate_deg_s,
                lim.max_rotate_deg_s,
            )
        )
        return self._msg(insert, rotate, sample.t_ns)

    def run(self, samples: Any, send: Callable[[CommandMsg], None]) -> None:
        """Feed an iterable of samples, calling ``send`` for each command (for scripts and tests)."""
        for s in samples:
            m = self.update(s)
            if m is not None:
                send(m)
