"""Scene nodes and GUI panels of :class:`app.viewer.scene.SceneServer` (viser calls only; state lives there).

Node names (what the browser test and the benchmark look for):
``/phantom`` (mesh), ``/catheter/shape`` (spline), ``/catheter/tip``, ``/catheter/ghost``, ``/catheter/path``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import viser

from app.protocol.telemetry import Telemetry
from app.scene.flythrough import CameraPose
from app.scene.frames import look_rotation, quat_from_matrix
from app.scene.manual_wiimote import ManualWiimote
from app.scene.prediction import frame_delay
from app.viewer.camera_sync import CameraSender, follow_js, run_js, unfollow_js
from app.viewer.client_view import ClientView

if TYPE_CHECKING:
    from app.viewer.scene import SceneServer

__all__ = ["NODE_NAMES", "build_gui", "build_scene", "on_client", "overview_pose", "update_catheter", "update_panels"]

NODE_NAMES = (
    "/phantom",
    "/catheter/shape",
    "/catheter/tip",
    "/catheter/ghost",
    "/catheter/path",
    "/flythrough/wiimote",
)
TIP_RADIUS_MM = 2.0  # the fly-through eye sits inside it (back_mm < radius), so it never blocks the view
UP = np.array([0.0, -1.0, 0.0])  # the simulator's world is y-down


def overview_pose(sc: SceneServer) -> CameraPose:
    """A front view of the whole phantom (from the front camera's side, -z), world up = -y."""
    if sc.tree is not None:
        lo, hi = sc.tree.bounds()
    else:
        v = sc.nodes["/phantom"].vertices
        lo, hi = v.min(axis=0).astype(np.float64), v.max(axis=0).astype(np.float64)
    c = (lo + hi) / 2.0
    ext = float(np.max(hi - lo))
    eye = c + np.array([0.1, -0.25, -1.05]) * ext
    R = look_rotation(c - eye, UP)
    return CameraPose(position=eye, look_at=c, up=UP.copy(), wxyz=quat_from_matrix(R))


def build_scene(sc: SceneServer, mesh: tuple[npt.NDArray[np.float32], npt.NDArray[Any]]) -> None:
    scene = sc.server.scene
    verts = np.asarray(mesh[0], dtype=np.float32)
    faces = np.asarray(mesh[1], dtype=np.uint32)
    sc.nodes["/phantom"] = scene.add_mesh_simple(
        "/phantom",
        verts,
        faces,
        color=(220, 110, 110),
        opacity=sc.settings.mesh_opacity,
        side="double",
        cast_shadow=False,
        receive_shadow=False,
    )
    start = sc.tree.points[:2].astype(np.float32) if sc.tree is not None else np.zeros((2, 3), np.float32)
    sc.nodes["/catheter/shape"] = scene.add_spline_catmull_rom(
        "/catheter/shape", points=start, thickness=2.0, color=(235, 235, 245), visible=False
    )
    sc.nodes["/catheter/tip"] = scene.add_icosphere(
        "/catheter/tip", radius=TIP_RADIUS_MM, color=(60, 200, 60), position=tuple(start[-1]), visible=False
    )
    sc.nodes["/catheter/tip2d"] = scene.add_icosphere(
        "/catheter/tip2d", radius=1.2, color=(250, 250, 250), opacity=0.8, visible=False
    )
    sc.nodes["/catheter/ghost"] = scene.add_icosphere(
        "/catheter/ghost", radius=TIP_RADIUS_MM, color=(40, 180, 255), opacity=0.45, visible=False
    )
    # The shared fly-through eyes of the "follow" camera path (invisible frames; browsers copy their pose).
    for name in ("/flythrough/wiimote", "/flythrough/base"):
        sc.nodes[name] = scene.add_frame(name, show_axes=False)
    sc.nodes["/catheter/path"] = scene.add_line_segments(
        "/catheter/path",
        points=np.zeros((1, 2, 3), np.float32),
        colors=(250, 200, 60),
        thickness=0.5,
        visible=False,
    )
    pose = overview_pose(sc)
    ic = sc.server.initial_camera
    ic.position = pose.position
    ic.look_at = pose.look_at
    ic.up = pose.up
    ic.near = 0.5
    ic.far = 5000.0
    sc._force_bucket = -1  # type: ignore[attr-defined]
    sc._last_path_ns = 0  # type: ignore[attr-defined]


def _decimate(points: npt.NDArray[np.float64], n: int) -> npt.NDArray[np.float32]:
    if len(points) <= n:
        return points.astype(np.float32)
    idx = np.unique(np.round(np.linspace(0, len(points) - 1, n)).astype(int))
    return points[idx].astype(np.float32)


def _force_color(force_n: float | None, max_n: float) -> tuple[int, tuple[int, int, int]]:
    if force_n is None or not np.isfinite(force_n):
        return 0, (60, 200, 60)
    x = float(np.clip(force_n / max(max_n, 1e-6), 0.0, 1.0))
    bucket = round(x * 10)
    x = bucket / 10
    # green -> yellow -> red
    r = int(60 + 195 * min(1.0, 2 * x))
    g = int(200 * min(1.0, 2 * (1 - x)) + 20)
    return bucket, (r, min(g, 220), 40)


def update_catheter(sc: SceneServer, frame: Telemetry, now_ns: int) -> None:
    """Push the newest catheter, tip, ghost and (at 5 Hz) path. Called inside ``server.atomic()``."""
    v = sc._view
    if v is None or v.tip is None:
        return
    n = sc.nodes
    tip = n["/catheter/tip"]
    tip.position = tuple(float(x) for x in v.tip)
    if not tip.visible:
        tip.visible = True
    shape = n["/catheter/shape"]
    if v.shape is not None and len(v.shape) >= 2:
        shape.points = _decimate(v.shape, sc.settings.catheter_max_points)
        if not shape.visible:
            shape.visible = True
    bucket, color = _force_color(frame.force_n, sc.limits.max_force_n)
    if bucket != sc._force_bucket:  # type: ignore[attr-defined]
        sc._force_bucket = bucket  # type: ignore[attr-defined]
        tip.color = color
    # The 2D chart's tip in the same frame, beside a stereo catheter (where the front camera is calibrated).
    t2 = n["/catheter/tip2d"]
    if v.source.startswith("stereo") and frame.tip_px is not None:
        v2 = sc._mapper.map_2d(frame)
        if v2.tip is not None and np.all(np.isfinite(v2.tip)):
            t2.position = tuple(float(x) for x in v2.tip)
            if not t2.visible:
                t2.visible = True
    elif t2.visible:
        t2.visible = False
    ghost = n["/catheter/ghost"]
    if sc.predict_enabled:
        g = sc.predicted_tip(now_ns)
        if g is not None:
            ghost.position = tuple(float(x) for x in g)
            if not ghost.visible:
                ghost.visible = True
    elif ghost.visible:
        ghost.visible = False
    if sc._path_dirty and len(sc._path) >= 2 and now_ns - sc._last_path_ns >= 200_000_000:  # type: ignore[attr-defined]
        sc._last_path_ns = now_ns  # type: ignore[attr-defined]
        sc._path_dirty = False
        p = np.asarray(sc._path, dtype=np.float32)
        path = n["/catheter/path"]
        path.points = np.stack([p[:-1], p[1:]], axis=1)
        if not path.visible:
            path.visible = True


def _fmt_ms(ns: int | None) -> str:
    return "–" if ns is None else f"{ns / 1e6:.1f} ms"


def update_panels(sc: SceneServer, now_ns: int) -> None:
    g = sc.gui
    if "status" not in g:
        return
    f = sc._last_frame
    d = frame_delay(f, now_ns) if f is not None else None
    flying = sum(1 for c in sc._clients.values() if c.mode == "fly-through")
    lines = [
        f"**Link** {sc._link} · catheter from `{sc._view.source if sc._view else 'none'}` · {len(sc._clients)} "
        f"viewers ({flying} flying)",
        f"**Delay** capture→here {_fmt_ms(d.link_ns if d else None)} · age {_fmt_ms(d.age_ns if d else None)}"
        + (f" ± {d.offset_error_ns / 1e6:.1f}" if d and d.offset_error_ns is not None else ""),
    ]
    if sc.handle.engaged:
        lines.append(f"**Wiimote handle** {sc.handle.insert_mm_s:+.1f} mm/s · {sc.handle.rotate_deg_s:+.0f} °/s")
    text = "  \n".join(lines)
    if g["status"].content != text:
        g["status"].content = text
    force = f.force_n if f is not None else None
    pct = 0.0 if force is None else float(np.clip(force / max(sc.limits.max_force_n, 1e-6) * 100, 0, 100))
    if abs(g["force"].value - pct) >= 1.0:
        g["force"].value = pct


def build_gui(sc: SceneServer) -> None:
    gui = sc.server.gui
    with gui.add_folder("Link and delays"):
        sc.gui["status"] = gui.add_markdown("**Link** connecting")
        sc.gui["force"] = gui.add_progress_bar(0.0, color="red")
        gui.add_markdown("contact force (bar = max force limit)")
    sc.gui["view_folder"] = gui.add_folder("View")
    with sc.gui["view_folder"]:
        pred = gui.add_checkbox(
            "Predicted tip (ghost)",
            initial_value=sc.predict_enabled,
            hint="tip extrapolated along its velocity by the frame's measured age",
        )

        @pred.on_update
        def _(_: Any) -> None:
            sc.predict_enabled = bool(pred.value)

    manual = ManualWiimote()
    sc.manual = manual
    hand = sc._wiimote_stream is None or sc.simulator is not None  # no sliders when a real Wiimote steers
    allow = sc.settings.wiimote_handle  # the viser page has no login: driving from it is opt-in
    with gui.add_folder("Wiimote (hand-steered)" if hand else "Wiimote", expand_by_default=False):
        gui.add_markdown(
            ("Turn the simulated Wiimote: yaw/pitch steer the fly-through (A sets neutral). " if hand else "")
            + ("Hold B and push/twist to drive the catheter when the handle is on." if allow else "")
        )
        sliders = {}
        if hand:
            sliders = {
                "yaw_deg": gui.add_slider("Yaw °", min=-20, max=20, step=0.5, initial_value=0),
                "pitch_deg": gui.add_slider("Pitch °", min=-20, max=20, step=0.5, initial_value=0),
                "roll_deg": gui.add_slider("Twist °", min=-90, max=90, step=1, initial_value=0),
                "push_mm": gui.add_slider("Push mm", min=-40, max=40, step=1, initial_value=0),
            }
        b = gui.add_checkbox("B held (dead-man)", initial_value=False, visible=allow and hand)
        handle_on = gui.add_checkbox("Wiimote drives the catheter", initial_value=False, visible=allow)
        neutral = gui.add_button("A: set neutral")

    sim = sc.simulator  # the simulated device when the real pose chain runs, else None
    rest = sim.hand_pose() if sim is not None else None

    def emit() -> None:
        if sim is None:
            sc.on_pose(manual.sample(sc._clock()))
            return
        # Steer the simulated device; the pose arrives through HID reports, the solver and the Kalman filter.
        # Push = towards the beacon from the device's rest position (whichever side of the beacon that is).
        sim.set_hand_pose(
            z_mm=rest.z_mm - float(np.sign(rest.z_mm) or 1.0) * manual.push_mm,
            roll_deg=manual.roll_deg,
            pitch_deg=manual.pitch_deg,
            yaw_deg=manual.yaw_deg,
        )
        sim.set_buttons(manual.buttons)

    for attr, s in sliders.items():

        def make(attr: str = attr, s: Any = s) -> None:
            @s.on_update
            def _(_: Any) -> None:
                setattr(manual, attr, float(s.value))
                emit()

        make()

    @b.on_update
    def _(_: Any) -> None:
        if not allow:
            return
        if b.value:
            manual.buttons.add("b")
        else:
            manual.buttons.discard("b")
        emit()

    @handle_on.on_update
    def _(_: Any) -> None:
        if allow:
            sc.enable_handle(bool(handle_on.value))

    @neutral.on_click
    def _(_: Any) -> None:
        if sim is None and hand:
            manual.buttons.add("a")
            emit()
            manual.buttons.discard("a")
            emit()
        else:
            sc.set_neutral()

    sc.gui.update({"b": b, "handle_on": handle_on, "neutral": neutral, **sliders})


def _set_camera(client: viser.ClientHandle, pose: CameraPose) -> None:
    with client.atomic():
        client.camera.position = pose.position
        client.camera.look_at = pose.look_at
        client.camera.up_direction = pose.up
    client.flush()


def on_client(sc: SceneServer, client: viser.ClientHandle) -> None:
    """Per-client state and GUI: view mode, steering source, mouse look sliders, camera reset."""
    cv: ClientView = ClientView(sender=CameraSender(client, sc.settings.camera_path))
    # viser runs connect callbacks concurrently in its thread pool; a folder context admits one at a time.
    with sc._gui_lock, sc.gui["view_folder"]:
        mode = client.gui.add_dropdown("View mode", ("overview", "fly-through"), initial_value="overview")
        steer = client.gui.add_dropdown(
            "Steer with",
            ("wiimote", "mouse"),
            initial_value="wiimote",
            hint="fly-through: the Wiimote's pose, or the look sliders below",
        )
        yaw = client.gui.add_slider("Look yaw °", min=-75, max=75, step=1, initial_value=0)
        pitch = client.gui.add_slider("Look pitch °", min=-60, max=60, step=1, initial_value=0)
        reset = client.gui.add_button("Reset camera")

    def to_overview() -> None:
        _set_camera(client, overview_pose(sc))

    follow = sc.settings.camera_path == "follow"

    def refollow(reset_mouse: bool = False) -> None:
        if follow and cv.mode == "fly-through":
            ahead = sc.settings.flythrough.look_ahead_mm
            run_js(client, follow_js(cv.steer, cv.yaw_deg, cv.pitch_deg, ahead, reset_mouse))

    def apply_mode(value: str) -> None:
        if value == cv.mode:
            return
        cv.mode = value  # type: ignore[assignment]
        cv.sender.forget()
        if cv.mode == "overview":
            if follow:
                run_js(client, unfollow_js())
            to_overview()
        else:
            client.camera.near = 0.3
            client.camera.fov = np.deg2rad(sc.settings.flythrough.fov_deg)
            refollow()
        sc._wake.set()

    cv.apply_mode = apply_mode

    @mode.on_update
    def _(_: Any) -> None:
        apply_mode(mode.value)

    @steer.on_update
    def _(_: Any) -> None:
        cv.steer = steer.value  # type: ignore[assignment]
        refollow()
        sc._wake.set()

    @yaw.on_update
    def _(_: Any) -> None:
        cv.yaw_deg = float(yaw.value)
        refollow()
        sc._wake.set()

    @pitch.on_update
    def _(_: Any) -> None:
        cv.pitch_deg = float(pitch.value)
        refollow()
        sc._wake.set()

    @reset.on_click
    def _(_: Any) -> None:
        cv.sender.forget()
        if cv.mode == "overview":
            to_overview()
        else:
            yaw.value = 0
            pitch.value = 0
            refollow(reset_mouse=True)
        sc._wake.set()

    sc.gui[f"client{client.client_id}"] = {"mode": mode, "steer": steer, "yaw": yaw, "pitch": pitch, "reset": reset}
    sc._clients[client.client_id] = cv
