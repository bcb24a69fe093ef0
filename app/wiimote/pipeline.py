"""One IR frame in, one pose sample out: correspondence -> pose solver -> Kalman filter (pure, time passed in).

Used by the live stream (:mod:`app.wiimote.stream`), ``telecath pose`` and ``bench/pose.py`` alike, so what is
benchmarked is what runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from app.wiimote.beacon import Beacon
from app.wiimote.camera import PAPER_CAMERA, IRCamera
from app.wiimote.correspondence import CorrespondenceTracker
from app.wiimote.imm import PoseIMM
from app.wiimote.kalman import PoseKalman, cov_beacon_cam_from_information, measurement_cov
from app.wiimote.pose import Pose, PoseSolver, reprojection_error
from app.wiimote.pose_calibrated import CalibratedSolver
from app.wiimote.pose_dual_quaternion import DualQuaternionSolver
from app.wiimote.pose_opencv import OpenCVSolver

__all__ = ["METHODS", "FrameResult", "PosePipeline", "make_solver"]

F64 = npt.NDArray[np.float64]
METHODS = ("calibrated", "dual-quaternion", "sqpnp", "ippe")


def make_solver(method: str) -> PoseSolver:
    if method == "calibrated":
        return CalibratedSolver()
    if method == "dual-quaternion":
        return DualQuaternionSolver()
    if method in ("sqpnp", "ippe"):
        return OpenCVSolver(method)  # type: ignore[arg-type]  # method is one of the two literals here
    raise ValueError(f"unknown pose method {method!r}; choose one of {', '.join(METHODS)}")


@dataclass(frozen=True, slots=True, eq=False)
class FrameResult:
    """``raw`` is this frame's solver pose and ``filtered`` the filter output, both ``T_cam_beacon``
    (``filtered`` is ``raw`` when there is no filter); ``None`` when there is no pose for this frame."""

    t_ns: int
    raw: Pose | None
    filtered: Pose | None
    n_points: int
    mode: str = "none"
    reproj_px: float = float("nan")
    led_index: tuple[int, ...] = field(default=())


class PosePipeline:
    """``process(t_ns, points_px)`` for each frame, in time order. ``sigma_px`` is the pixel noise the filter
    assumes (simulator noise combined with the 1-px quantisation: sqrt(σ² + 1/12)).

    With a Kalman filter, a frame with three LEDs is a partial measurement: its blobs are assigned from the
    predicted pose and fused through their reprojection (:meth:`PoseKalman.update_points`); no 3-point pose is
    solved, so ``raw`` is ``None`` and ``mode`` is ``"partial"``. A frame whose 4-LED fix does not fit
    (reprojection above ``max_reproj_px``) is skipped; only ``lost_after`` such frames in a row reset the
    tracking. Without a filter, three LEDs are solved from the previous pose as before.

    ``point_updates`` (default: on for a planar beacon) fuses tracked 4-LED frames the same way, through their
    reprojection from the prediction: a planar beacon's 4-point pose is two-fold ambiguous, and the update from
    the prediction stays on the prediction's branch (``tests/wiimote/test_imm.py``).
    """

    def __init__(
        self,
        beacon: Beacon,
        solver: PoseSolver,
        kalman: PoseKalman | PoseIMM | None = None,
        camera: IRCamera = PAPER_CAMERA,
        sigma_px: float = 0.58,
        max_reproj_px: float = 5.0,
        hold_s: float = 0.5,
        lost_after: int = 3,
        point_updates: bool | None = None,
    ) -> None:
        self.beacon = beacon
        self.leds = beacon.points
        self.solver = solver
        self.kalman = kalman
        self.camera = camera
        self.sigma_px = sigma_px
        self.max_reproj_px = max_reproj_px
        self.hold_ns = int(hold_s * 1e9)
        self.tracker = CorrespondenceTracker(self.leds, camera)
        self._last: tuple[int, Pose] | None = None
        self.lost_after = lost_after
        self._bad_run = 0
        # a planar beacon's 4-LED pose is two-fold ambiguous: fuse its tracked frames through their reprojection
        # from the prediction (the branch the prediction is on) instead of a per-frame pose that must pick one
        self.point_updates = beacon.planar if point_updates is None else point_updates

    def reset(self) -> None:
        self._last = None
        if self.kalman is not None:
            self.kalman.reset()

    def _predicted(self, t_ns: int) -> Pose | None:
        if self.kalman is not None and self.kalman.initialised:
            p = self.kalman.predicted(t_ns)
            return None if p is None else p.inverse()
        if self._last is not None and t_ns - self._last[0] <= self.hold_ns:
            return self._last[1]
        return None

    def process(self, t_ns: int, points_px: F64) -> FrameResult:
        pts = np.asarray(points_px, dtype=float).reshape(-1, 2)
        n = len(pts)
        predicted = self._predicted(t_ns)
        a = self.tracker.assign(pts, predicted) if n else None
        if a is None or len(a.led_index) < 3:
            return FrameResult(t_ns, None, None, n)
        obj = self.leds[a.led_index]
        leds_seen = tuple(int(i) for i in a.led_index)
        partial = len(obj) == 3 or (self.point_updates and a.mode == "tracked")
        if partial and self.kalman is not None:
            if predicted is None:  # no state to take the partial frame from: never start on 3 points
                return FrameResult(t_ns, None, None, n, a.mode)
            out = self.kalman.update_points(t_ns, a.image_px, obj, self.camera, self.sigma_px)
            if out is None:
                return FrameResult(t_ns, None, None, n, "partial")
            filtered = out.inverse()
            err = reprojection_error(filtered, a.image_px, obj, self.camera)
            return FrameResult(t_ns, None, filtered, n, "partial", err, leds_seen)
        pose = self.solver.solve(a.image_px, obj, self.camera, initial=a.guess)
        if pose is None:
            return FrameResult(t_ns, None, None, n, a.mode)
        info = getattr(self.solver, "last_information", None)
        if info is not None:  # the solver's own fit: no second projection
            err = math.sqrt(max(self.solver.last_energy, 0.0) / len(obj))  # type: ignore[attr-defined]
        else:
            err = reprojection_error(pose, a.image_px, obj, self.camera)
        if not err <= self.max_reproj_px:
            self._bad_run += 1
            if self.kalman is None or self._bad_run >= self.lost_after or not self.kalman.initialised:
                self._last = None  # lost: the next frame with 4 blobs re-acquires
                if self.kalman is not None:
                    self.kalman.reset()
            return FrameResult(t_ns, None, None, n, a.mode, err)
        self._bad_run = 0
        self._last = (t_ns, pose)
        filtered = pose
        if self.kalman is not None:
            meas = pose.inverse()
            if info is not None:
                cov = cov_beacon_cam_from_information(pose, info, self.sigma_px)
            else:
                cov = measurement_cov(meas, obj, self.camera, self.sigma_px)
            filtered = self.kalman.update(t_ns, meas, cov).inverse()
        return FrameResult(t_ns, pose, filtered, n, a.mode, err, leds_seen)
