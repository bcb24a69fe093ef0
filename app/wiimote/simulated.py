"""A simulated Wiimote that speaks byte-exact HID reports, so the real decoder and driver run unchanged.

The hand (the Wiimote) has a pose in front of a simulated 4-LED beacon; every 10 ms (100 Hz) the LEDs are
projected with the paper's intrinsics (:data:`app.wiimote.camera.PAPER_CAMERA`), Gaussian pixel noise is
added, coordinates are quantised to the sensor's integers with x mirrored (x = 1023 - u), blobs off the
1024x768 sensor drop out (an LED at the edge of the view disappears), and the visible blobs are put in
slots in no particular order (the order is reshuffled whenever the set of visible LEDs changes, or every frame
with ``shuffle="per_frame"``). With ``dropout`` = p, in a share p of the frames that see all four LEDs one LED
(chosen at random) is not reported, as an occluding hand or a flickering LED does. The accelerometer reports
gravity through the EEPROM calibration block it also serves to memory reads. Output reports from the host are
answered like the device does: acks (0x22), status (0x20, after which continuous reporting pauses until the host
re-sends 0x12), memory reads (0x21).

Hand pose: the Wiimote's IR camera position in the beacon frame (x right, y down, z into the beacon; the user
is at negative z, e.g. ``z_mm = -1500``) and ``roll/pitch/yaw`` in degrees relative to the neutral pose (camera
looking straight at the beacon, axes parallel to the beacon's): ``R_beacon_cam = Ry(yaw) @ Rx(pitch) @ Rz(roll)``
(yaw about the camera's y axis, pitch about its x axis, roll about its optical axis).

:class:`SimulatedWiimote` is the pure core (``now_ns`` passed in). :meth:`SimulatedWiimote.open` returns a
:class:`SimulatedHid`, an hidapi-like transport (``write``/``read``/``close``) that paces the reports in real
time for :class:`app.wiimote.device.WiimoteReader`. It is thread-safe: the scene can steer it live
(:meth:`set_hand_pose`, :meth:`nudge`, :meth:`press`) while the reader thread reads.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.errors import DeviceError, ProtocolError
from app.wiimote import reports as rp
from app.wiimote.beacon import DEFAULT_BEACON, Beacon
from app.wiimote.camera import PAPER_CAMERA, IRCamera
from app.wiimote.pose import Pose
from app.wiimote.rotation import exp_so3

__all__ = ["SIM_CALIBRATION", "HandPose", "SimulatedHid", "SimulatedWiimote", "robot_sweep"]

F64 = npt.NDArray[np.float64]
PERIOD_NS = 10_000_000  # 100 Hz
NEUTRAL = np.eye(3)
# The calibration block of a real Wiimote (xwiimote doc/eeprom.dump, EEPROM 0x0016).
SIM_CALIBRATION = bytes([0x84, 0x82, 0x86, 0x30, 0x9F, 0x9D, 0x9F, 0x02, 0x40, 0x2E])


@dataclass(frozen=True, slots=True)
class HandPose:
    """The Wiimote in the beacon frame: camera position (mm) and roll/pitch/yaw (deg) about neutral."""

    x_mm: float = 0.0
    y_mm: float = 0.0
    z_mm: float = -1500.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    def pose(self) -> Pose:
        """``T_beacon_cam``."""
        d = math.radians
        R = (
            NEUTRAL
            @ exp_so3(np.array([0.0, d(self.yaw_deg), 0.0]))
            @ exp_so3(np.array([d(self.pitch_deg), 0.0, 0.0]))
            @ exp_so3(np.array([0.0, 0.0, d(self.roll_deg)]))
        )
        return Pose(R, np.array([self.x_mm, self.y_mm, self.z_mm]))


def robot_sweep(t_s: float) -> HandPose:
    """A robot-arm-like scripted trajectory: 12 stations 1-2 m from the beacon, 1.2 s hold + 0.8 s smooth move.

    Mimics the paper's Scorbot evaluation (section 3): known poses, held still while measured.
    """
    stations = [
        HandPose(0, 0, -1500, 0, 0, 0),
        HandPose(150, 0, -1500, 0, 0, 0),
        HandPose(150, 100, -1200, 0, 5, 0),
        HandPose(-150, 100, -1000, 10, 0, -5),
        HandPose(-150, -100, -1300, 0, -5, 5),
        HandPose(0, -100, -1700, -10, 0, 0),
        HandPose(100, 50, -2000, 0, 3, 3),
        HandPose(-100, 50, -1800, 5, -3, -3),
        HandPose(0, 0, -1100, 0, 8, 0),
        HandPose(0, 0, -1100, 0, 0, 8),
        HandPose(50, -50, -1400, 15, 0, 0),
        HandPose(0, 0, -1500, 0, 0, 0),
    ]
    hold, move = 1.2, 0.8
    seg = hold + move
    k = int(t_s // seg) % len(stations)
    a, b = stations[k], stations[(k + 1) % len(stations)]
    tau = t_s - (t_s // seg) * seg
    if tau <= hold:
        return a
    s = (tau - hold) / move
    s = s * s * (3 - 2 * s)  # smoothstep: zero velocity at both ends, like a robot's trapezoid
    return HandPose(*(fa + s * (fb - fa) for fa, fb in zip(_vals(a), _vals(b), strict=True)))


def _vals(h: HandPose) -> tuple[float, ...]:
    return (h.x_mm, h.y_mm, h.z_mm, h.roll_deg, h.pitch_deg, h.yaw_deg)


class SimulatedWiimote:
    """The pure simulated device. See the module docstring."""

    def __init__(
        self,
        beacon: Beacon = DEFAULT_BEACON,
        camera: IRCamera = PAPER_CAMERA,
        *,
        noise_px: float = 0.5,
        seed: int = 0,
        trajectory: Callable[[float], HandPose] | None = None,
        shuffle: Literal["on_change", "per_frame"] = "on_change",
        dropout: float = 0.0,
    ) -> None:
        if not 0.0 <= dropout <= 1.0:
            raise ValueError(f"dropout is a probability per frame, 0..1, got {dropout}")
        self.beacon = beacon
        self.camera = camera
        self.noise_px = noise_px
        self.shuffle = shuffle
        self.dropout = dropout
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._trajectory = trajectory
        self._traj_t0: int | None = None
        self._hand = HandPose()
        self._buttons: set[str] = set()
        self._mode = 0x30
        self._continuous = False
        self._paused = False
        self._ir_enable = [False, False]
        self._regs: dict[int, int] = {}
        self._leds = (False, False, False, False)
        self._eeprom = bytearray(0x1700)
        self._eeprom[0x16:0x20] = SIM_CALIBRATION
        self._eeprom[0x20:0x2A] = SIM_CALIBRATION
        self._slot_of: dict[int, int] = {}
        self._visible: frozenset[int] = frozenset()
        self.last_truth: Pose | None = None
        self.last_points_px: F64 = np.zeros((0, 2))
        self.connected = True

    # --- steering (thread-safe) -----------------------------------------------------------------------------
    def set_hand_pose(
        self,
        x_mm: float | None = None,
        y_mm: float | None = None,
        z_mm: float | None = None,
        roll_deg: float | None = None,
        pitch_deg: float | None = None,
        yaw_deg: float | None = None,
    ) -> HandPose:
        """Set (some of) the live hand pose; stops a scripted trajectory. Returns the new pose."""
        with self._lock:
            self._trajectory = None
            cur = self._hand
            new = {
                k: v
                for k, v in dict(
                    x_mm=x_mm, y_mm=y_mm, z_mm=z_mm, roll_deg=roll_deg, pitch_deg=pitch_deg, yaw_deg=yaw_deg
                ).items()
                if v is not None
            }
            self._hand = replace(cur, **new)
            return self._hand

    def nudge(
        self,
        dx: float = 0.0,
        dy: float = 0.0,
        dz: float = 0.0,
        droll: float = 0.0,
        dpitch: float = 0.0,
        dyaw: float = 0.0,
    ) -> HandPose:
        """Move the live hand by mm (beacon axes) and degrees; for keyboard steering. Returns the new pose."""
        with self._lock:
            h = self._hand
            return self.set_hand_pose(
                h.x_mm + dx, h.y_mm + dy, h.z_mm + dz, h.roll_deg + droll, h.pitch_deg + dpitch, h.yaw_deg + dyaw
            )

    def set_trajectory(self, trajectory: Callable[[float], HandPose] | None, t0_ns: int | None = None) -> None:
        """Follow ``trajectory(t_s)`` instead of the live pose; ``t_s`` counts from ``t0_ns`` (default: the
        first time the device is asked for a pose, so a live run starts at the beginning of the script)."""
        with self._lock:
            self._trajectory = trajectory
            self._traj_t0 = t0_ns

    def hand_pose(self, now_ns: int | None = None) -> HandPose:
        with self._lock:
            if self._trajectory is not None and now_ns is not None:
                if self._traj_t0 is None:
                    self._traj_t0 = now_ns
                return self._trajectory((now_ns - self._traj_t0) * 1e-9)
            return self._hand

    def press(self, *names: str) -> None:
        rp.buttons_to_bytes(names)  # validates the names
        with self._lock:
            self._buttons.update(names)

    def release(self, *names: str) -> None:
        with self._lock:
            self._buttons.difference_update(names or tuple(self._buttons))

    def set_buttons(self, names: Iterable[str]) -> None:
        names = set(names)
        rp.buttons_to_bytes(names)
        with self._lock:
            self._buttons = names

    @property
    def buttons(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._buttons)

    # --- the device side -------------------------------------------------------------------------------------
    @property
    def ir_mode(self) -> int | None:
        """The IR register mode (1/3/5) once the camera was fully initialised (0x08 written), else None."""
        with self._lock:
            if all(self._ir_enable) and self._regs.get(rp.IR_REG_CONTROL) == 0x08:
                return self._regs.get(rp.IR_REG_MODE)
            return None

    @property
    def reporting_mode(self) -> int:
        return self._mode

    def handle_output(self, data: bytes) -> list[bytes]:
        """Answer one output report from the host with the input reports the device would send."""
        try:
            out = rp.decode_output(data)
        except ProtocolError:
            return [rp.encode_ack(data[0] if data else 0, error=0x03, buttons=self.buttons)]
        with self._lock:
            b = frozenset(self._buttons)
            if isinstance(out, rp.Leds):
                self._leds = out.leds
                return []
            if isinstance(out, rp.ReportMode):
                self._mode, self._continuous, self._paused = out.mode, out.continuous, False
                return []
            if isinstance(out, rp.IrEnable):
                self._ir_enable[out.which - 1] = out.enabled
                return [rp.encode_ack(out.report_id, 0, b)] if out.ack else []
            if isinstance(out, rp.StatusRequest):
                self._paused = True
                return [rp.encode_status(b, ir=self.ir_mode is not None, leds=self._leds)]
            if isinstance(out, rp.WriteMemory):
                if out.registers:
                    for i, v in enumerate(out.data):
                        self._regs[(out.address + i) & 0xFFFFFF] = v
                elif out.address + len(out.data) <= len(self._eeprom):
                    self._eeprom[out.address : out.address + len(out.data)] = out.data
                else:
                    return [rp.encode_ack(0x16, 0x08, b)]
                return [rp.encode_ack(0x16, 0, b)]
            # ReadMemory
            if out.registers:
                mem = bytes(self._regs.get(out.address + i, 0) for i in range(out.size))
            elif out.address + out.size <= len(self._eeprom):
                mem = bytes(self._eeprom[out.address : out.address + out.size])
            else:
                return [rp.encode_read_reply(out.address & 0xFFFF, b"", error=8, buttons=b)]
            return [
                rp.encode_read_reply((out.address + off) & 0xFFFF, mem[off : off + 16], buttons=b)
                for off in range(0, len(mem), 16)
            ]

    def truth(self, now_ns: int) -> Pose:
        """The true ``T_beacon_cam`` at ``now_ns``."""
        return self.hand_pose(now_ns).pose()

    def observe(self, now_ns: int) -> tuple[list[rp.IRPoint | None], Pose]:
        """The four IR slots the sensor reports at ``now_ns`` and the true pose they came from."""
        T_bc = self.truth(now_ns)
        T_cb = T_bc.inverse()
        X = T_cb.transform(self.beacon.points)
        uv = self.camera.project(X)
        with self._lock:
            uv = uv + self._rng.normal(0.0, self.noise_px, uv.shape) if self.noise_px > 0 else uv
            vis = self.camera.in_view(uv)
            if self.dropout > 0 and self._rng.random() < self.dropout and vis.sum() == 4:
                vis[int(self._rng.integers(4))] = False  # one LED not seen this frame (occluded, flicker)
            visible = frozenset(int(i) for i in np.flatnonzero(vis))
            if visible != self._visible or self.shuffle == "per_frame":
                slots = self._rng.permutation(4)
                self._slot_of = {led: int(slots[j]) for j, led in enumerate(sorted(visible))}
                self._visible = visible
            out: list[rp.IRPoint | None] = [None] * 4
            for led in visible:
                xr = int(np.clip(round(1023 - uv[led, 0]), 0, 1023))
                yr = int(np.clip(round(uv[led, 1]), 0, 767))
                size = int(np.clip(round(9000.0 / X[led, 2]), 1, 15))
                out[self._slot_of[led]] = rp.IRPoint(
                    xr, yr, size, (xr // 8, yr // 8, xr // 8 + 1, yr // 8 + 1), min(255, size * 16)
                )
            self.last_truth = T_bc
            self.last_points_px = np.array([[1023 - p.x, p.y] for p in out if p is not None], dtype=float)
        return out, T_bc

    def accel_raw(self, pose_beacon_cam: Pose) -> rp.Accel:
        """Gravity seen by the accelerometer. Beacon y is down, so the specific force is -y (1 g up); Wiimote body
        axes from camera axes: x_body = -x_cam, y_body = z_cam (pointing direction), z_body = -y_cam (wiibrew)."""
        f_cam = pose_beacon_cam.R.T @ np.array([0.0, -1.0, 0.0])
        g = np.array([-f_cam[0], f_cam[2], -f_cam[1]])
        cal = rp.AccelCalibration.from_bytes(SIM_CALIBRATION)
        raw = [int(np.clip(round(cal.zero[i] + g[i] * (cal.one[i] - cal.zero[i])), 0, 1023)) for i in range(3)]
        return rp.Accel(*raw)

    def tick(self, now_ns: int) -> list[bytes]:
        """The data report(s) of one 10 ms period (two for the interleaved 0x3E/0x3F mode; none when paused)."""
        with self._lock:
            if not self._continuous or self._paused:
                return []
            mode, ir_mode, b = self._mode, self.ir_mode, frozenset(self._buttons)
        slots, T_bc = self.observe(now_ns)
        want = {
            0x33: rp.IR_MODE_EXTENDED,
            0x36: rp.IR_MODE_BASIC,
            0x37: rp.IR_MODE_BASIC,
            0x3E: rp.IR_MODE_FULL,
            0x3F: rp.IR_MODE_FULL,
        }.get(mode)
        if want is None or ir_mode != want:
            slots = [None] * 4
        acc = self.accel_raw(T_bc)
        if mode in (0x3E, 0x3F):
            return [rp.encode_data(0x3E, b, acc, slots), rp.encode_data(0x3F, b, acc, slots)]
        return [rp.encode_data(mode, b, acc, slots)]

    def open(self) -> SimulatedHid:
        """An hidapi-like transport onto this device (what :class:`WiimoteReader` opens)."""
        if not self.connected:
            raise DeviceError("simulated Wiimote is disconnected; call reconnect()")
        return SimulatedHid(self)

    def disconnect(self) -> None:
        """Make every open transport fail (as if the Wiimote went out of range) until :meth:`reconnect`."""
        self.connected = False

    def reconnect(self) -> None:
        self.connected = True


class SimulatedHid:
    """hidapi-like transport onto a :class:`SimulatedWiimote`, pacing data reports at 100 Hz of real time."""

    def __init__(self, sim: SimulatedWiimote, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.sim = sim
        self._clock = clock
        self._pending: deque[bytes] = deque()
        self._next_ns = clock()
        self._cond = threading.Condition()
        self._closed = False

    def write(self, data: bytes | list[int]) -> int:
        if self._closed or not self.sim.connected:
            raise OSError("simulated Wiimote: write failed (disconnected)")
        replies = self.sim.handle_output(bytes(data))
        with self._cond:
            self._pending.extend(replies)
            self._cond.notify_all()
        return len(data)

    def read(self, max_len: int = 22, timeout_ms: int = 100) -> bytes:
        """Next input report, or ``b""`` after ``timeout_ms`` (like hidapi's ``read`` with a timeout)."""
        deadline = self._clock() + timeout_ms * 1_000_000
        with self._cond:
            while True:
                if self._closed or not self.sim.connected:
                    raise OSError("simulated Wiimote: read failed (disconnected)")
                if self._pending:
                    return self._pending.popleft()[:max_len]
                now = self._clock()
                if now >= self._next_ns:
                    t = self._next_ns
                    self._next_ns = max(self._next_ns + PERIOD_NS, now - 5 * PERIOD_NS)
                    reps = self.sim.tick(t)
                    if reps:
                        self._pending.extend(reps[1:])
                        return reps[0][:max_len]
                    continue
                wait_ns = min(self._next_ns, deadline) - now
                if now >= deadline:
                    return b""
                self._cond.wait(wait_ns * 1e-9)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
