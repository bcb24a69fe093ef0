"""A tracked tool streamed over OpenIGTLink (e.g. a PLUS stylus) as telecath's master handle: pure mapping
from TRANSFORM poses to insert/rotate speed commands, with a dead-man rule (docs/openigtlink.md, "Input").

Rate control, like a joystick: the first pose after engaging is the reference. Then

- ``insert_mm_s = gain_insert * shrink(d, deadband_mm)``, ``d = (p - p_ref) . axis`` the tool's displacement
  in mm along ``axis`` (in the sender's frame; for PLUS the tracker/reference frame),
- ``rotate_deg_s = gain_rotate * shrink(a, deadband_deg)``, ``a`` the twist (deg) of the tool's rotation
  relative to the reference pose about ``axis`` (swing-twist decomposition),

each clamped to ``±max_*`` (``shrink(x, b) = sign(x) * max(|x| - b, 0)``). The dead-man: commands flow only
while transforms from the named device keep arriving at most ``timeout_ns`` apart. When they stop
(:meth:`HandleMapper.poll`) or the client disconnects (:meth:`HandleMapper.release`), the bridge sends one
zero-speed command and the mapper disengages, so the next pose becomes a new reference and the slave never
jumps. Current best practice for position-to-rate tele-operation mappings; the seed papers use a keyboard /
master device and do not prescribe one.

Pure: time is passed in as ``now_ns``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.igtl.frames import quaternion_xyzw_from_matrix

__all__ = ["HandleMapper", "HandleMapping"]


@dataclass(frozen=True, slots=True)
class HandleMapping:
    """Settings of the TRANSFORM -> command mapping. Speeds in mm/s and deg/s, gains per mm / per deg."""

    device_name: str = "TelecathHandle"
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    gain_insert_per_s: float = 1.0  # (mm/s) per mm of displacement beyond the deadband
    deadband_mm: float = 2.0
    max_insert_mm_s: float = 10.0
    gain_rotate_per_s: float = 2.0  # (deg/s) per deg of twist beyond the deadband
    deadband_deg: float = 5.0
    max_rotate_deg_s: float = 90.0
    timeout_ns: int = 250_000_000  # dead-man: no pose for this long -> stop
    min_interval_ns: int = 20_000_000  # at most 50 commands/s per client


def _shrink(x: float, band: float) -> float:
    return math.copysign(max(abs(x) - band, 0.0), x)


def _clamp(x: float, lim: float) -> float:
    return max(-lim, min(lim, x))


class HandleMapper:
    """State of one client's handle: reference pose, last pose time, last command time."""

    def __init__(self, mapping: HandleMapping) -> None:
        self.mapping = mapping
        a = np.asarray(mapping.axis, dtype=np.float64)
        self._axis = a / np.linalg.norm(a)
        self._ref: npt.NDArray[np.float64] | None = None
        self._last_pose_ns = 0
        self._last_cmd_ns: int | None = None

    @property
    def engaged(self) -> bool:
        return self._ref is not None

    def update(self, matrix: npt.ArrayLike, now_ns: int) -> tuple[float, float] | None:
        """A pose arrived. Returns ``(insert_mm_s, rotate_deg_s)`` when a command is due (rate-limited), else
        ``None``. The first pose after engaging only sets the reference and commands zero speed."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            return None
        self._last_pose_ns = now_ns
        if self._ref is None:
            self._ref = m.copy()
            self._last_cmd_ns = now_ns
            return 0.0, 0.0
        if self._last_cmd_ns is not None and now_ns - self._last_cmd_ns < self.mapping.min_interval_ns:
            return None
        self._last_cmd_ns = now_ns
        return self.speeds(m)

    def speeds(self, m: npt.NDArray[np.float64]) -> tuple[float, float]:
        """The commanded speeds for pose ``m`` relative to the reference (engaged only)."""
        assert self._ref is not None
        cfg = self.mapping
        d = float((m[:3, 3] - self._ref[:3, 3]) @ self._axis)
        r_rel = self._ref[:3, :3].T @ m[:3, :3]
        qx, qy, qz, qw = quaternion_xyzw_from_matrix(r_rel)
        # twist about the axis, expressed in the reference tool frame
        axis_ref = self._ref[:3, :3].T @ self._axis
        twist = math.degrees(2.0 * math.atan2(float(np.dot([qx, qy, qz], axis_ref)), qw))
        twist = (twist + 180.0) % 360.0 - 180.0
        insert = _clamp(cfg.gain_insert_per_s * _shrink(d, cfg.deadband_mm), cfg.max_insert_mm_s)
        rotate = _clamp(cfg.gain_rotate_per_s * _shrink(twist, cfg.deadband_deg), cfg.max_rotate_deg_s)
        return insert, rotate

    def poll(self, now_ns: int) -> bool:
        """Dead-man check. True once when poses stopped for longer than the timeout (send a stop)."""
        if self._ref is not None and now_ns - self._last_pose_ns > self.mapping.timeout_ns:
            self._ref = None
            self._last_cmd_ns = None
            return True
        return False

    def release(self) -> bool:
        """The client went away. True if the handle was engaged (send a stop)."""
        was = self._ref is not None
        self._ref = None
        self._last_cmd_ns = None
        return was
