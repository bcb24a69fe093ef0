"""The simple simulated phantom: a catheter advancing along one 2D vessel path, moving only under commands.

Stands in for the camera + EVE phantom + slave manipulator of the paper (section II.A, Fig. 2) until the full
simulator (:mod:`app.sim`) is used. It is both a :class:`~app.interfaces.FrameSource` (640x480 grey frames,
camera ``"front"``) and a :class:`~app.interfaces.Manipulator` (insert along the path, rotate about the axis),
with the speed, acceleration and stopping-deceleration limits of :class:`~app.interfaces.ManipulatorLimits`
(:func:`app.speed_ramp.ramp`) and the drive's own command timeout (:mod:`app.command_timeout`).

Rendering (chosen to look like the paper's camera images: a light vessel lumen on a mid-grey phantom, a dark
catheter whose radiopaque tip is darkest): background 150, lumen 205 with walls 110, shaft 70, tip disc 15.
Thread-safe: :meth:`grab` runs on the capture thread, :meth:`command`/:meth:`update` on the server's loop.
"""

from __future__ import annotations

import math
import threading
from dataclasses import replace
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from app.command_timeout import EXPIRED_REASON, Setpoint, advance
from app.errors import DeviceError, SafetyError
from app.interfaces import Frame, ManipulatorLimits, ManipulatorState

__all__ = ["PATH_CONTROL_PX", "SimpleWorld", "vessel_path_px"]

WIDTH, HEIGHT = 640, 480
# The vessel's centerline (control points, px); interpolated by Catmull-Rom and resampled every 1 px.
PATH_CONTROL_PX = (
    (-10.0, 250.0),
    (60.0, 250.0),
    (160.0, 240.0),
    (250.0, 200.0),
    (330.0, 150.0),
    (420.0, 160.0),
    (480.0, 235.0),
    (505.0, 325.0),
    (560.0, 395.0),
    (630.0, 420.0),
)
BRANCHES_PX = (
    ((330.0, 150.0), (360.0, 90.0), (400.0, 30.0)),
    ((480.0, 235.0), (550.0, 215.0), (630.0, 190.0)),
    ((160.0, 240.0), (190.0, 320.0), (210.0, 440.0)),
)
BACKGROUND, LUMEN, WALL, SHAFT, TIP = 150, 205, 110, 70, 15
LUMEN_WIDTH_PX, SHAFT_WIDTH_PX, TIP_RADIUS_PX = 26, 4, 5


def _catmull_rom(ctrl: npt.NDArray[np.float64], per_segment: int = 64) -> npt.NDArray[np.float64]:
    pts = np.vstack([ctrl[0], ctrl, ctrl[-1]])
    t = np.linspace(0.0, 1.0, per_segment, endpoint=False)[:, None]
    out = []
    for i in range(1, len(pts) - 2):
        p0, p1, p2, p3 = pts[i - 1], pts[i], pts[i + 1], pts[i + 2]
        out.append(
            0.5
            * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3)
        )
    out.append(ctrl[-1:])
    return np.vstack(out)


def vessel_path_px(step_px: float = 1.0) -> npt.NDArray[np.float64]:
    """The vessel centerline resampled every ``step_px`` of arc length, (N, 2) px, insertion end first."""
    dense = _catmull_rom(np.asarray(PATH_CONTROL_PX, dtype=np.float64))
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    targets = np.arange(0.0, s[-1], step_px)
    return np.column_stack([np.interp(targets, s, dense[:, 0]), np.interp(targets, s, dense[:, 1])])


class SimpleWorld:
    """Frame source + manipulator over one vessel path (see module docstring).

    ``mm_per_px`` is the image scale; the catheter starts ``start_depth_mm`` deep with its tip in the image.
    """

    phantom = "simple-2d"

    def __init__(
        self,
        limits: ManipulatorLimits | None = None,
        fps: float = 30.0,
        mm_per_px: float = 0.25,
        start_depth_mm: float = 15.0,
        now_ns: int = 0,
    ) -> None:
        self._path = vessel_path_px()
        self.mm_per_px = mm_per_px
        path_mm = (len(self._path) - 1) * mm_per_px
        base = limits or ManipulatorLimits()
        # The path is the physical end of travel: never let the depth limit exceed it.
        self._limits = replace(base, max_depth_mm=min(base.max_depth_mm, path_mm - 2.0))
        self._fps = float(fps)
        self._lock = threading.Lock()
        self._t_ns = now_ns
        self._depth = min(max(start_depth_mm, self._limits.min_depth_mm), self._limits.max_depth_mm)
        self._rot = 0.0
        self._v_ins = 0.0
        self._v_rot = 0.0
        self._cmd_ins = 0.0
        self._cmd_rot = 0.0
        self._expires_ns: int | None = None  # the setpoint's expiry (app/command_timeout.py)
        self._stopped_reason: str | None = None
        self._frame_id = 0
        self._closed = False
        self._reference = self._render_reference()
        self._truth: dict[str, Any] = {}

    # ---- FrameSource -------------------------------------------------------------------------------------
    @property
    def camera_names(self) -> tuple[str, ...]:
        return ("front",)

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) px."""
        return (WIDTH, HEIGHT)

    def grab(self, now_ns: int) -> Frame:
        """Render the world as it is at ``now_ns`` (advancing the manipulator to then)."""
        with self._lock:
            if self._closed:
                raise DeviceError("the simple world was closed; create a new one")
            state = self._advance(now_ns)
            shaft = self._shaft_px(state.depth_mm)
            img = self._reference.copy()
            pts = np.rint(shaft).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, SHAFT, SHAFT_WIDTH_PX, cv2.LINE_AA)
            tip = shaft[-1]
            cv2.circle(img, (round(tip[0]), round(tip[1])), TIP_RADIUS_PX, TIP, -1, cv2.LINE_AA)
            self._frame_id += 1
            truth = {
                "t_ns": now_ns,
                "frame_id": self._frame_id,
                "tip_px": [float(tip[0]), float(tip[1])],
                "depth_mm": state.depth_mm,
                "rotation_deg": state.rotation_deg,
                "insert_mm_s": state.insert_mm_s,
                "rotate_deg_s": state.rotate_deg_s,
                "mm_per_px": self.mm_per_px,
            }
            self._truth = truth
            return Frame(frame_id=self._frame_id, t_capture_ns=now_ns, images={"front": img}, truth=truth)

    def close(self) -> None:
        with self._lock:
            self._closed = True

    # ---- extras the sites use -----------------------------------------------------------------------------
    def reference_image(self, camera: str = "front") -> npt.NDArray[np.uint8]:
        """The phantom without the catheter (the navigation chart is made from it), (480, 640) uint8."""
        if camera != "front":
            raise DeviceError(f"camera {camera!r} does not exist; this world has only 'front'")
        return self._reference.copy()

    def hello_camera_models(self) -> dict[str, dict[str, object]]:
        """No camera model: the simple world is a 2D stand-in."""
        return {}

    def truth(self) -> dict[str, Any]:
        """Ground truth of the last grabbed frame (empty before the first)."""
        with self._lock:
            return dict(self._truth)

    def tip_px_at(self, depth_mm: float) -> tuple[float, float]:
        """Where the tip is drawn for a given depth (for tests and benchmarks)."""
        tip = self._shaft_px(depth_mm)[-1]
        return (float(tip[0]), float(tip[1]))

    # ---- Manipulator ------------------------------------------------------------------------------------------
    @property
    def limits(self) -> ManipulatorLimits:
        return self._limits

    def command(self, insert_mm_s: float, rotate_deg_s: float, now_ns: int, expires_ns: int | None = None) -> None:
        lim = self._limits
        if not (math.isfinite(insert_mm_s) and math.isfinite(rotate_deg_s)):
            raise SafetyError(f"command speeds must be finite, got insert={insert_mm_s} rotate={rotate_deg_s}")
        if abs(insert_mm_s) > lim.max_insert_mm_s:
            raise SafetyError(
                f"insert {insert_mm_s:g} mm/s exceeds the limit of ±{lim.max_insert_mm_s:g} mm/s; send a slower command"
            )
        if abs(rotate_deg_s) > lim.max_rotate_deg_s:
            raise SafetyError(
                f"rotate {rotate_deg_s:g} deg/s exceeds the limit of ±{lim.max_rotate_deg_s:g} deg/s; "
                "send a slower command"
            )
        with self._lock:
            self._advance(now_ns)
            self._cmd_ins, self._cmd_rot = float(insert_mm_s), float(rotate_deg_s)
            self._expires_ns = expires_ns
            self._stopped_reason = None

    def stop(self, reason: str, now_ns: int) -> None:
        with self._lock:
            self._advance(now_ns)
            self._cmd_ins = self._cmd_rot = 0.0
            self._expires_ns = None
            self._stopped_reason = reason

    def update(self, now_ns: int) -> ManipulatorState:
        with self._lock:
            return self._advance(now_ns)

    # ---- internals (lock held) --------------------------------------------------------------------------------
    def _advance(self, now_ns: int) -> ManipulatorState:
        lim = self._limits
        t0 = self._t_ns
        self._t_ns = max(self._t_ns, now_ns)  # calls from two threads may arrive slightly out of order
        if self._t_ns > t0:
            ins, rot = Setpoint(self._cmd_ins, self._expires_ns), Setpoint(self._cmd_rot, self._expires_ns)
            self._v_ins, dist = advance(
                self._v_ins, ins, lim.max_insert_accel_mm_s2, lim.max_stop_decel_mm_s2, t0, self._t_ns
            )
            depth = self._depth + dist
            if depth <= lim.min_depth_mm or depth >= lim.max_depth_mm:
                depth = min(max(depth, lim.min_depth_mm), lim.max_depth_mm)
                self._v_ins = 0.0
            self._depth = depth
            self._v_rot, turn = advance(
                self._v_rot, rot, lim.max_rotate_accel_deg_s2, lim.max_stop_decel_deg_s2, t0, self._t_ns
            )
            self._rot = (self._rot + turn + 180.0) % 360.0 - 180.0
            if self._stopped_reason is None and (ins.expired(self._t_ns) or rot.expired(self._t_ns)):
                self._stopped_reason = EXPIRED_REASON
        at_end = self._depth >= lim.max_depth_mm and self._cmd_ins > 0
        # A toy load cell: viscous friction plus a push against the end of the vessel.
        force = 0.02 * abs(self._v_ins) + (0.5 if at_end else 0.0)
        return ManipulatorState(
            t_ns=self._t_ns,
            depth_mm=self._depth,
            rotation_deg=self._rot,
            insert_mm_s=self._v_ins,
            rotate_deg_s=self._v_rot,
            commanded_insert_mm_s=self._cmd_ins,
            commanded_rotate_deg_s=self._cmd_rot,
            force_n=force,
            stopped_reason=self._stopped_reason,
            command_expires_ns=self._expires_ns,
        )

    def _shaft_px(self, depth_mm: float) -> npt.NDArray[np.float64]:
        n = len(self._path)
        s = min(max(depth_mm / self.mm_per_px, 0.0), n - 1.0)
        i = int(s)
        frac = s - i
        head = self._path[: i + 1]
        if frac > 0 and i + 1 < n:
            head = np.vstack([head, self._path[i] + frac * (self._path[i + 1] - self._path[i])])
        return head

    def _render_reference(self) -> npt.NDArray[np.uint8]:
        img = np.full((HEIGHT, WIDTH), BACKGROUND, dtype=np.uint8)
        rng = np.random.default_rng(7)  # fixed texture, so every run draws the same phantom
        img = np.clip(img.astype(np.int16) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)
        img = cv2.GaussianBlur(img, (5, 5), 0)
        lines = [np.rint(self._path).astype(np.int32).reshape(-1, 1, 2)]
        for branch in BRANCHES_PX:
            dense = _catmull_rom(np.asarray(branch, dtype=np.float64))
            lines.append(np.rint(dense).astype(np.int32).reshape(-1, 1, 2))
        for width, value in ((LUMEN_WIDTH_PX + 4, WALL), (LUMEN_WIDTH_PX, LUMEN)):
            for pts in lines:
                cv2.polylines(img, [pts], False, value, width, cv2.LINE_AA)
        return img
