"""The operation site's 3D view (paper 000, Fig. 2 and III.C: the catheter rebuilt from coordinates in a virtual
environment; paper 001, section 4: a fly-through camera at the tip, steered by the Wiimote).

:class:`SceneServer` is an operation-site :class:`~app.ports.Component` and
:class:`~app.ports.TelemetrySubscriber`. It owns a ``viser.ViserServer`` on its own
loopback port (its own thread and loop, started and stopped with the site) showing, in the surgery site's world
frame (mm, y down):

- the phantom's vessel tree, a semi-transparent surface sent once per client (viser keeps it in its persistent
  broadcast buffer, so a late joiner gets it once and telemetry never re-sends it);
- the live catheter (a tube-thick spline) and its tip, coloured by contact force; the ghost of the predicted
  tip (:mod:`app.scene.prediction`); the tip path so far;
- GUI panels: link state, delays, force gauge, per-client view mode (overview / fly-through) with camera
  reset and mouse look sliders, prediction on/off, and the hand-steered Wiimote of the demo.

Threads: ``on_telemetry`` (operation-site loop) only stores the frame in a one-slot mailbox and wakes the
scene worker thread; the worker maps, predicts and sends one batched scene update per frame (``atomic()`` +
``flush()``), then the fly-through cameras (:mod:`app.viewer.camera_sync`). Newest frame wins.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel

from app.errors import CalibrationError, ConfigError, PhantomError, SafetyError
from app.interfaces import ManipulatorLimits
from app.protocol.messages import CommandMsg, HelloMsg, LinkMsg, StatusMsg
from app.protocol.telemetry import Telemetry
from app.scene.flythrough import FlyThroughCamera, FlyThroughConfig, WiimoteSteering
from app.scene.handle import HandleConfig, PoseLike, WiimoteHandle, button_pressed
from app.scene.mapping import CatheterView, TelemetryMapper, camera_infos
from app.scene.prediction import DEFAULT_MAX_HORIZON_S, VelocityEstimator, frame_delay, predict_tip
from app.scene.vessels import VesselTree, tree_from_phantom, tube_mesh
from app.viewer.camera_sync import CameraPath
from app.viewer.client_view import ClientView, ViewMode

__all__ = ["SceneServer", "SceneSettings", "SceneStats"]

# The hosting process lowers the GIL switch interval for these threads: app.serving.GIL_SWITCH_INTERVAL_S.

log = logging.getLogger("telecath.scene")
F64 = npt.NDArray[np.float64]
Mesh = tuple[npt.NDArray[np.float32], npt.NDArray[Any]]


@dataclass(frozen=True, slots=True)
class SceneSettings:
    """Settings of the 3D view (built once by the operation site's ``main()``)."""

    host: str = "127.0.0.1"
    port: int = 0  # 0 = any free port; read SceneServer.port
    mesh_path: str | None = None  # a user's STL/OBJ/PLY in the world frame (mm) instead of the phantom's
    mesh_opacity: float = 0.3
    mesh_voxel_mm: float = 1.5  # marching-cubes grid of the phantom's display mesh (1.5 mm: ~38k triangles)
    max_update_hz: float = 60.0  # scene ticks at most this often (telemetry is 30-60 Hz)
    camera_path: CameraPath = "follow"  # see app/viewer/camera_sync.py and docs/scene.md
    camera_hz: float = 60.0  # fly-through camera pushes per client at most this often
    predict: bool = True
    max_horizon_s: float = DEFAULT_MAX_HORIZON_S
    stereo_hold_s: float = 0.5  # keep the last stereo catheter this long when frames in between are 2D-only
    catheter_max_points: int = 200
    path_max_points: int = 3000
    flythrough: FlyThroughConfig = field(default_factory=FlyThroughConfig)
    handle: HandleConfig = field(default_factory=HandleConfig)
    label: str = "telecath 3D"
    # Show "Wiimote drives the catheter" (and the hand-steered B) in the 3D page. The viser port has no login,
    # so anyone who can open it could then drive: off unless the host asks (trusted network, --wiimote-handle).
    wiimote_handle: bool = False
    gui_hz: float = 4.0


@dataclass
class SceneStats:
    """Counters and timings the benchmark and the tests read (worker-thread writes, anyone reads)."""

    frames_in: int = 0
    ticks: int = 0
    camera_sends: int = 0
    camera_skips: int = 0
    tick_ms: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    camera_ms: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    # (frame_id, t_arrival_ns, t_sent_ns): when telemetry arrived and when its scene update was flushed.
    sent: deque[tuple[int, int, int]] = field(default_factory=lambda: deque(maxlen=20000))
    last_source: str = "none"
    commands: int = 0


class SceneServer:
    """The viser 3D view as an operation-site component. See the module docstring.

    ``phantom``: the simulator's phantom (``app.sim.phantom.VesselTree``) or a :class:`VesselTree`; default: the
    simulator's default phantom. ``mesh``: ``(vertices, faces)`` in world mm to show instead of the phantom's
    marching-cubes mesh. ``wiimote``: a pose stream with ``start(loop, callback)`` / ``stop()`` (the real
    :class:`app.wiimote.stream.WiimotePoseStream` on a real Wiimote), or ``"simulated"`` for the whole simulated
    chain (``SimulatedWiimote`` -> HID reports -> decoder -> pose -> Kalman -> stream) steered from the GUI's
    Wiimote panel, or None: the GUI panel then emits poses itself (:mod:`app.scene.manual_wiimote`).
    """

    name = "scene"

    def __init__(
        self,
        settings: SceneSettings | None = None,
        *,
        phantom: object | None = None,
        mesh: Mesh | None = None,
        wiimote: Any | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.settings = settings or SceneSettings()
        self._phantom_in = phantom
        self._mesh_in = mesh
        self._wiimote_stream = wiimote
        self.simulator: Any = None  # app.wiimote.simulated.SimulatedWiimote when wiimote == "simulated"
        self._clock = clock_ns
        self.stats = SceneStats()
        self.tree: VesselTree | None = None
        self.server: Any = None  # viser.ViserServer once started
        self._ctx: Any = None
        self._site_loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self._gui_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._slot: tuple[Telemetry, int] | None = None
        self._hello: HelloMsg | None = None
        self._hello_dirty = False
        self._link = "connecting"
        self._status: dict[str, Any] = {}
        self._mapper = TelemetryMapper({}, None)
        self._vel = VelocityEstimator()
        self._path: list[F64] = []
        self._path_dirty = False
        self._view: CatheterView | None = None
        self._last_frame: Telemetry | None = None
        self._clients: dict[int, ClientView] = {}
        self._fly: dict[tuple[str, float, float], FlyThroughCamera] = {}
        self._follow_sent: dict[str, Any] = {}
        self._stereo_at = 0
        self.steering = WiimoteSteering(self.settings.handle.pose_is_beacon_in_device)
        self.handle = WiimoteHandle(self.settings.handle)
        self._handle_enabled = False
        self._pose: PoseLike | None = None
        self._neutral_was_down = False
        self._last_gui_ns = 0
        self.nodes: dict[str, Any] = {}
        self.gui: dict[str, Any] = {}
        self.manual: Any = None
        self.predict_enabled = self.settings.predict

    # ------------------------------------------------------------------ lifecycle

    @property
    def port(self) -> int:
        if self.server is None:
            raise RuntimeError("SceneServer.port is known after start()")
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.settings.host}:{self.port}/"

    async def start(self, ctx: Any) -> None:
        """Start the viser server and the worker; subscribe to telemetry. Called by the operation site."""
        self._ctx = ctx
        self._site_loop = asyncio.get_running_loop()
        if isinstance(self._wiimote_stream, str):
            if self._wiimote_stream != "simulated":
                raise ConfigError(f"wiimote must be a pose stream, 'simulated' or None, got {self._wiimote_stream!r}")
            from app.wiimote.simulated import SimulatedWiimote
            from app.wiimote.stream import WiimotePoseStream

            self.simulator = SimulatedWiimote()
            self._wiimote_stream = WiimotePoseStream(self.simulator)
        await asyncio.to_thread(self._start_blocking)
        ctx.subscribe(self)
        hello = ctx.latest_hello()
        if hello is not None:
            self.on_message(hello)
        if self._wiimote_stream is not None:
            self._wiimote_stream.start(self._site_loop, self.on_pose)

    def _start_blocking(self) -> None:
        import viser

        self.tree, mesh = self._load_geometry()
        s = self.settings
        server = viser.ViserServer(host=s.host, port=s.port, label=s.label, verbose=False)
        self.server = server
        server.gui.configure_theme(show_share_button=False, dark_mode=True)
        server.scene.set_up_direction("-y")
        self._mapper = TelemetryMapper({}, self.tree)
        from app.viewer import scene_gui

        scene_gui.build_scene(self, mesh)
        scene_gui.build_gui(self)
        server.on_client_connect(lambda client: scene_gui.on_client(self, client))
        server.on_client_disconnect(self._on_disconnect)
        self._stop.clear()
        self._worker = threading.Thread(target=self._run, name="telecath-scene", daemon=True)
        self._worker.start()
        log.info("scene: viser 3D view on %s", f"http://{s.host}:{server.get_port()}/")

    @property
    def viewer_ids(self) -> tuple[int, ...]:
        """viser client ids of the connected viewers."""
        return tuple(self._clients)

    def set_view_mode(self, client_id: int, mode: ViewMode) -> None:
        """Switch one viewer between "overview" and "fly-through", as its View-mode dropdown does."""
        if mode not in ("overview", "fly-through"):
            raise ConfigError(f"view mode must be 'overview' or 'fly-through', got {mode!r}")
        cv = self._clients.get(client_id)
        if cv is None or cv.apply_mode is None:
            raise ConfigError(f"no viewer with id {client_id}; connected: {self.viewer_ids}")
        cv.apply_mode(mode)
        widgets = self.gui.get(f"client{client_id}")
        if widgets is not None and widgets["mode"].value != mode:
            widgets["mode"].value = mode

    def _on_disconnect(self, client: Any) -> None:
        self._clients.pop(client.client_id, None)
        self.gui.pop(f"client{client.client_id}", None)

    async def stop(self) -> None:
        if self._ctx is not None:
            self._ctx.unsubscribe(self)
        if self._wiimote_stream is not None:
            try:
                self._wiimote_stream.stop()
            except Exception:
                log.exception("scene: wiimote stream stop failed")
        self._stop.set()
        self._wake.set()
        if self._worker is not None:
            await asyncio.to_thread(self._worker.join, 5.0)
            self._worker = None
        if self.server is not None:
            server, self.server = self.server, None
            await asyncio.to_thread(server.stop)

    def _load_geometry(self) -> tuple[VesselTree | None, Mesh]:
        ph = self._phantom_in
        if ph is None:
            from app.sim.phantom import default_phantom

            ph = default_phantom()
        tree = ph if isinstance(ph, VesselTree) else None
        if tree is None:
            try:
                tree = tree_from_phantom(ph)
            except PhantomError as exc:
                log.warning("scene: %s", exc)
        mesh = self._mesh_in
        if mesh is None and self.settings.mesh_path:
            mesh = _load_mesh_file(self.settings.mesh_path)
        if mesh is None and not isinstance(ph, VesselTree):
            from app.sim.mesh import phantom_mesh

            mesh = phantom_mesh(ph, self.settings.mesh_voxel_mm)  # type: ignore[arg-type]
        if mesh is None:
            if tree is None:
                raise PhantomError("no phantom geometry: pass a phantom with centerlines or a mesh")
            mesh = tube_mesh(tree)
        return tree, mesh

    # ------------------------------------------------------------------ subscriber (site loop: never block)

    def on_telemetry(self, frame: Telemetry, raw: bytes) -> None:
        t = self._clock()
        with self._lock:
            self._slot = (frame, t)
            self.stats.frames_in += 1
            if self._link != "up":
                self._link = "up"  # frames flow: the link is up even if its LinkMsg came before we subscribed
        self._wake.set()

    def on_message(self, msg: BaseModel) -> None:
        with self._lock:
            if isinstance(msg, HelloMsg):
                self._hello = msg
                self._hello_dirty = True
            elif isinstance(msg, LinkMsg):
                self._link = msg.state
            elif isinstance(msg, StatusMsg):
                self._status = msg.state.model_dump()
        self._wake.set()

    # ------------------------------------------------------------------ Wiimote (site loop or device thread)

    def on_pose(self, sample: PoseLike) -> None:
        """A (Kalman-filtered) Wiimote pose sample: steers the fly-through, and drives the handle when enabled.

        Button A (or the GUI's "set neutral") takes the neutral orientation for steering; B is the handle's
        dead-man.
        """
        a_down = button_pressed(sample.buttons, "a")
        with self._lock:
            self._pose = sample
            if sample.valid and sample.quat_wxyz is not None:
                if a_down and not self._neutral_was_down:
                    self.steering.set_neutral(sample.quat_wxyz)
                self.steering.update(sample.quat_wxyz)
            self._neutral_was_down = a_down
            cmd = self.handle.update(sample) if self._handle_enabled else None
        if cmd is not None:
            self._submit_command(cmd)
        self._wake.set()

    def set_neutral(self) -> None:
        with self._lock:
            if self._pose is not None and self._pose.quat_wxyz is not None:
                self.steering.set_neutral(self._pose.quat_wxyz)
            else:
                self.steering.clear_neutral()
        self._wake.set()

    def enable_handle(self, on: bool) -> None:
        with self._lock:
            self._handle_enabled = on
        if not on:
            self._submit_command(
                CommandMsg(
                    seq=0,
                    insert_mm_s=0.0,
                    rotate_deg_s=0.0,
                    t_client_ns=self._clock(),
                    source="wiimote",
                    deadman=False,
                )
            )

    def _submit_command(self, cmd: CommandMsg) -> None:
        ctx, loop = self._ctx, self._site_loop
        if ctx is None or loop is None:
            return
        self.stats.commands += 1

        async def send() -> None:
            try:
                await ctx.send_command(cmd, origin="wiimote")
            except SafetyError as exc:
                log.warning("scene: wiimote command refused: %s", exc)

        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            loop.create_task(send())
        else:
            asyncio.run_coroutine_threadsafe(send(), loop)

    @property
    def limits(self) -> ManipulatorLimits:
        return self.settings.handle.limits

    # ------------------------------------------------------------------ worker thread

    def _run(self) -> None:
        period = 1.0 / max(1.0, self.settings.max_update_hz)
        last = 0.0
        while not self._stop.is_set():
            manual_held = self._manual_deadman_held()
            self._wake.wait(timeout=0.02 if manual_held else 0.25)
            self._wake.clear()
            if self._stop.is_set():
                break
            # At most max_update_hz ticks; a wake inside the period waits for its end (newest frame wins).
            dt = time.monotonic() - last
            if dt < period:
                self._stop.wait(period - dt)
            last = time.monotonic()
            try:
                self.tick()
                if manual_held:
                    # The GUI-only Wiimote has no stream: re-send its pose so the handle keeps commanding
                    # (the surgery site's watchdog wants a command at least every heartbeat).
                    self.on_pose(self.manual.sample(self._clock()))
            except Exception:
                log.exception("scene: tick failed")

    def _manual_deadman_held(self) -> bool:
        m = self.manual
        return self._wiimote_stream is None and m is not None and self._handle_enabled and "b" in m.buttons

    def tick(self, now_ns: int | None = None) -> None:
        """One scene update: newest telemetry -> nodes, then GUI text (rate-limited), then fly-through cameras.
        Runs on the worker thread (tests may call it directly)."""
        if self.server is None:
            return
        t0 = time.perf_counter_ns()
        with self._lock:
            slot, self._slot = self._slot, None
            hello = self._hello if self._hello_dirty else None
            self._hello_dirty = False
        if hello is not None:
            self._apply_hello(hello)
        now = self._clock() if now_ns is None else now_ns
        from app.viewer import scene_gui

        if slot is not None:
            frame, t_arr = slot
            self._last_frame = frame
            view = self._mapper.map(frame)
            held = False
            self.stats.last_source = view.source
            # The surgery site reconstructs the stereo shape every few frames only: between them, keep the last
            # stereo catheter (up to stereo_hold_s) rather than flip to the 2D centerline guess each frame.
            if view.source.startswith("stereo"):
                self._stereo_at = now
            elif (
                view.source == "centerline_2d"
                and self._view is not None
                and self._view.source.startswith("stereo")
                and now - self._stereo_at < self.settings.stereo_hold_s * 1e9
            ):
                view, held = self._view, True
            if view.tip is not None and not held:
                self._view = view
                self._vel.update(view.tip, frame.t_capture_ns, frame.speed_mm_s, view.tip_dir)
                if not self._path or float(np.linalg.norm(self._path[-1] - view.tip)) >= 0.5:
                    self._path.append(view.tip.copy())
                    if len(self._path) > self.settings.path_max_points:
                        del self._path[: len(self._path) - self.settings.path_max_points]
                    self._path_dirty = True
            with self.server.atomic():
                scene_gui.update_catheter(self, frame, now)
                follow_sent = self._update_follow_nodes(now)
            self.server.flush()
            self.stats.sent.append((frame.frame_id, t_arr, self._clock()))
            self.stats.ticks += 1
            self.stats.tick_ms.append((time.perf_counter_ns() - t0) / 1e6)
        else:
            with self.server.atomic():
                follow_sent = self._update_follow_nodes(now)
            if follow_sent:
                self.server.flush()
        if now - self._last_gui_ns >= 1e9 / self.settings.gui_hz:
            self._last_gui_ns = now
            scene_gui.update_panels(self, now)
        if self.settings.camera_path != "follow":
            t1 = time.perf_counter_ns()
            if self._push_cameras(now):
                self.stats.camera_ms.append((time.perf_counter_ns() - t1) / 1e6)

    def _apply_hello(self, hello: HelloMsg) -> None:
        try:
            cams = camera_infos(hello.camera_models)
        except CalibrationError as exc:
            log.warning("scene: ignoring camera models in hello: %s", exc)
            cams = {}
        self._mapper = TelemetryMapper(cams, self.tree)
        self._vel.reset()

    # ------------------------------------------------------------------ fly-through cameras

    def predicted_tip(self, now_ns: int) -> F64 | None:
        """The ghost: the newest tip extrapolated by the newest frame's age (None without a tip)."""
        v, f = self._view, self._last_frame
        if v is None or v.tip is None or f is None:
            return None
        age = frame_delay(f, now_ns).age_ns
        return predict_tip(v.tip, self._vel.velocity, None if age is None else age * 1e-9, self.settings.max_horizon_s)

    def _fly_pose(self, key: tuple[str, float, float], yaw: float, pitch: float, now_ns: int) -> Any:
        """The smoothed camera of view ``key`` (one smoothing state per key) turned by ``yaw``/``pitch``."""
        v = self._view
        assert v is not None and v.tip is not None
        tip_dir = v.tip_dir if v.tip_dir is not None else np.array([1.0, 0.0, 0.0])
        cam = self._fly.get(key)
        if cam is None:
            cam = self._fly[key] = FlyThroughCamera(self.settings.flythrough, self.tree)
        return cam.update(v.tip, tip_dir, yaw, pitch, now_ns)

    def _update_follow_nodes(self, now_ns: int) -> bool:
        """``follow`` path: move the shared eye nodes (call inside ``server.atomic()``). True if any moved."""
        if self.settings.camera_path != "follow" or self._view is None or self._view.tip is None:
            return False
        if not any(c.mode == "fly-through" for c in list(self._clients.values())):
            return False
        t0 = time.perf_counter_ns()
        with self._lock:
            g = self.settings.flythrough.wiimote_gain
            wy, wp = g * self.steering.yaw_deg, g * self.steering.pitch_deg
        moved = False
        views = [("/flythrough/wiimote", ("wiimote", wy, wp))]
        if any(c.mode == "fly-through" and c.steer == "mouse" for c in list(self._clients.values())):
            views.append(("/flythrough/base", ("mouse", 0.0, 0.0)))
        for name, (steer, yaw, pitch) in views:
            pose = self._fly_pose(("follow", 0.0, 0.0 if steer == "wiimote" else 1.0), yaw, pitch, now_ns)
            if pose.close_to(self._follow_sent.get(name)):
                continue
            node = self.nodes[name]
            node.position = tuple(float(x) for x in pose.position)
            node.wxyz = tuple(float(x) for x in pose.wxyz)
            self._follow_sent[name] = pose
            moved = True
        if moved:
            self.stats.camera_sends += 1
            self.stats.camera_ms.append((time.perf_counter_ns() - t0) / 1e6)
        return moved

    def _push_cameras(self, now_ns: int) -> bool:
        """Send each fly-through client its camera (rate-limited, change-gated). True if any client is flying."""
        v = self._view
        flying = [(cid, cv) for cid, cv in list(self._clients.items()) if cv.mode == "fly-through"]
        if not flying or v is None or v.tip is None:
            return False
        with self._lock:
            g = self.settings.flythrough.wiimote_gain
            wy, wp = g * self.steering.yaw_deg, g * self.steering.pitch_deg
        min_gap = 1e9 / max(1.0, self.settings.camera_hz) * 0.8
        poses: dict[tuple[str, float, float], Any] = {}
        used: set[tuple[str, float, float]] = set()
        for _cid, cv in flying:
            if cv.sender is None or now_ns - cv.last_push_ns < min_gap:
                continue
            key = (cv.steer, round(cv.yaw_deg, 1), round(cv.pitch_deg, 1))
            used.add(key)
            pose = poses.get(key)
            if pose is None:
                yaw, pitch = key[1], key[2]
                if cv.steer == "wiimote":
                    yaw, pitch = yaw + wy, pitch + wp
                pose = poses[key] = self._fly_pose(key, yaw, pitch, now_ns)
            if cv.sender.send(pose):
                self.stats.camera_sends += 1
            else:
                self.stats.camera_skips += 1
            cv.last_push_ns = now_ns
        for key in [k for k in self._fly if k[0] != "follow" and k not in used]:
            del self._fly[key]
        return True


def _load_mesh_file(path: str) -> Mesh:
    """A user's surface mesh (STL/OBJ/PLY via trimesh), world frame, mm. Raises PhantomError if unusable."""
    p = Path(path)
    if not p.is_file():
        raise PhantomError(f"mesh file {p} does not exist; pass an STL/OBJ/PLY in the world frame (mm)")
    try:
        import trimesh

        m = trimesh.load(p, force="mesh")
    except Exception as exc:
        raise PhantomError(f"mesh file {p} could not be read as STL/OBJ/PLY: {exc}") from exc
    v = np.asarray(m.vertices, dtype=np.float32)
    f = np.asarray(m.faces, dtype=np.uint32)
    if v.ndim != 2 or v.shape[1] != 3 or len(f) == 0 or not np.all(np.isfinite(v)):
        raise PhantomError(f"mesh file {p} has no usable triangles")
    return v, f
