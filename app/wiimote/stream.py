"""What the 3D scene consumes: filtered Wiimote poses delivered on the asyncio loop.

**Frame of** :class:`PoseSample`: the Wiimote's (its IR camera's) pose relative to the beacon, ``T_beacon_wiimote``.
``position_mm`` is the camera centre in the beacon frame (x right, y down, z into the beacon, away from the user;
mm; see :mod:`app.wiimote.beacon`); ``quat_wxyz`` (w first) rotates camera-frame vectors into the beacon frame,
the camera frame being OpenCV's (x right, y down, z = viewing direction). Holding the Wiimote 1.5 m in front
of the beacon and pointing straight at it gives ``position_mm ≈ (0, 0, -1500)`` and ``quat_wxyz ≈ (1, 0, 0, 0)``.
Moving the hand right/down/toward the beacon increases x/y/z; yaw/pitch/roll are rotations about the camera's
y/x/z axes (:class:`app.wiimote.simulated.HandPose`). ``valid`` is False while there is no
pose (fewer than 3 LEDs seen, not yet acquired); the pose fields then repeat the last valid pose (or the
neutral pose before the first), and ``buttons`` stay live.

Usage (the scene helper)::

    sim = SimulatedWiimote()                       # or: WiimoteReader(hid_opener())
    stream = WiimotePoseStream(sim)                # default beacon, calibrated solver, one-model Kalman filter
    stream.start(asyncio.get_running_loop(), on_sample)   # on_sample(PoseSample) runs on the loop
    sim.nudge(dz=10)                               # 10 mm toward the beacon; thread-safe
    stream.latest()                                # newest PoseSample or None
    stream.stop()

Threads: the reader thread decodes, solves and filters every report (~100 Hz); the ONE hand-off into asyncio is
``loop.call_soon_threadsafe`` in :meth:`WiimotePoseStream._publish`, coalesced so the newest sample wins and a
busy loop never builds a queue.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.wiimote import reports as rp
from app.wiimote.beacon import DEFAULT_BEACON, Beacon
from app.wiimote.camera import PAPER_CAMERA, IRCamera
from app.wiimote.device import WiimoteReader
from app.wiimote.imm import PoseIMM
from app.wiimote.kalman import PoseKalman
from app.wiimote.pipeline import PosePipeline
from app.wiimote.pose import Pose, PoseSolver
from app.wiimote.pose_calibrated import CalibratedSolver
from app.wiimote.rotation import matrix_to_quat
from app.wiimote.simulated import SimulatedWiimote

__all__ = ["NEUTRAL_QUAT_WXYZ", "PoseSample", "WiimotePoseStream"]

log = logging.getLogger("telecath.wiimote.stream")
F64 = npt.NDArray[np.float64]
NEUTRAL_QUAT_WXYZ = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True, slots=True, eq=False)
class PoseSample:
    """One filtered Wiimote pose. See the module docstring for the frame.

    ``t_ns`` monotonic ns at which the report was read; ``position_mm`` (3,); ``quat_wxyz`` (4,);
    ``buttons`` pressed button names (``a b one two plus minus home up down left right``);
    ``accel_g`` calibrated accelerometer (Wiimote body axes, g) or ``None``; ``ir_points_px`` the blobs seen
    (OpenCV pixels).
    """

    t_ns: int
    position_mm: F64
    quat_wxyz: F64
    buttons: frozenset[str]
    valid: bool
    accel_g: tuple[float, float, float] | None = None
    ir_points_px: tuple[tuple[float, float], ...] = ()

    def pose_cam_beacon(self) -> Pose:
        """The same pose inverted: the beacon in the Wiimote camera frame (what ``telecath pose`` writes)."""
        from app.wiimote.rotation import quat_to_matrix

        R = quat_to_matrix(self.quat_wxyz)
        return Pose(R, self.position_mm).inverse()


class WiimotePoseStream:
    """Runs a Wiimote's reader thread and delivers :class:`PoseSample` to a callback on the asyncio loop.

    ``device`` is a :class:`WiimoteReader` or a :class:`SimulatedWiimote` (wrapped in a reader of its HID
    transport, so the simulated bytes go through the real driver and decoder).
    """

    def __init__(
        self,
        device: WiimoteReader | SimulatedWiimote,
        beacon: Beacon | None = None,
        solver: PoseSolver | None = None,
        filter: PoseKalman | PoseIMM | str | None = "kalman",
        camera: IRCamera = PAPER_CAMERA,
        sigma_px: float = 0.58,
    ) -> None:
        if isinstance(device, SimulatedWiimote):
            self.simulator: SimulatedWiimote | None = device
            beacon = beacon or device.beacon
            device = WiimoteReader(device.open)
        else:
            self.simulator = None
        self.reader = device
        self.beacon = beacon or DEFAULT_BEACON
        kalman: PoseKalman | PoseIMM | None
        if isinstance(filter, (PoseKalman, PoseIMM)):
            kalman = filter
        else:
            kalman = {"imm": PoseIMM, "kalman": PoseKalman}[filter]() if filter else None
        self.pipeline = PosePipeline(self.beacon, solver or CalibratedSolver(), kalman, camera, sigma_px)
        self._lock = threading.Lock()
        self._latest: PoseSample | None = None
        self._pending = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._callback: Callable[[PoseSample], None] | None = None
        self._half: rp.DataReport | None = None
        self._last_valid: tuple[F64, F64] = (np.array([0.0, 0.0, -1500.0]), NEUTRAL_QUAT_WXYZ.copy())
        self.state = "idle"
        self.samples = 0

    def start(self, loop: asyncio.AbstractEventLoop, callback: Callable[[PoseSample], None] | None = None) -> None:
        """Start reading; ``callback(sample)`` runs on ``loop`` (newest sample wins)."""
        self._loop, self._callback = loop, callback
        self.reader.start(self._on_report, self._on_state)

    def stop(self) -> None:
        self.reader.stop()
        self._loop = None

    def latest(self) -> PoseSample | None:
        with self._lock:
            return self._latest

    # --- reader thread --------------------------------------------------------------------------------------
    def _on_state(self, state: str, detail: str) -> None:
        self.state = state

    def _on_report(self, t_ns: int, report: rp.InputReport) -> None:
        if not isinstance(report, rp.DataReport):
            return
        if report.report_id == 0x3E:
            self._half = report
            return
        accel = report.accel
        slots = report.ir
        if report.report_id == 0x3F and self._half is not None:
            accel = rp.combine_interleaved_accel(self._half, report)
            slots = (self._half.ir or (None,) * 4)[:2] + (report.ir or (None,) * 4)[2:]
            self._half = None
        pts = [(float(p.u), float(p.v)) for p in slots or () if p is not None]
        try:
            res = self.pipeline.process(t_ns, np.array(pts, dtype=float).reshape(-1, 2))
        except Exception:  # a solver blow-up must not kill the reader thread
            log.exception("pose pipeline failed on a frame; dropped")
            return
        cal = self.reader.calibration
        accel_g = cal.calibrate(accel) if (cal is not None and accel is not None) else None
        if res.filtered is not None:
            T = res.filtered.inverse()
            q = matrix_to_quat(T.R)
            if float(q @ self._last_valid[1]) < 0:  # keep the quaternion continuous (q and -q are one rotation)
                q = -q
            self._last_valid = (T.t, q)
        pos, quat = self._last_valid
        sample = PoseSample(
            t_ns, pos.copy(), quat.copy(), report.buttons, res.filtered is not None, accel_g, tuple(pts)
        )
        self._publish(sample)

    def _publish(self, sample: PoseSample) -> None:
        with self._lock:
            self._latest = sample
            self.samples += 1
            loop = self._loop
            if self._pending or loop is None or self._callback is None:
                return
            self._pending = True
        try:
            loop.call_soon_threadsafe(self._deliver)  # the one hand-off into asyncio
        except RuntimeError:  # loop closed
            with self._lock:
                self._pending = False

    # --- asyncio loop ---------------------------------------------------------------------------------------
    def _deliver(self) -> None:
        with self._lock:
            self._pending = False
            sample = self._latest
        if sample is not None and self._callback is not None:
            self._callback(sample)
