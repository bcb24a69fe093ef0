"""The viser scene as an operation-site component, with real viser and real WebSocket viewers on loopback."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from app.protocol.messages import HelloMsg, LinkMsg
from app.scene.frames import matrix_from_quat
from app.scene.manual_wiimote import ManualWiimote
from app.scene.vessels import demo_tree, tube_mesh
from app.viewer.scene import SceneServer, SceneSettings
from app.viewer.scene_gui import NODE_NAMES
from tests.scene.scene_fakes import FakeSite, Viewer, await_for, identity_hello, telemetry


def _scene(**kw: object) -> SceneServer:
    tree = demo_tree()
    return SceneServer(SceneSettings(**kw), phantom=tree, mesh=tube_mesh(tree))  # type: ignore[arg-type]


def _catheter(tree, i):
    return tree.points[tree.path_to(i)]


async def _run_scene_session(camera_path: str) -> None:
    sc = _scene(camera_path=camera_path)
    site = FakeSite(identity_hello())
    await sc.start(site)
    try:
        assert site.subscribers == [sc]
        tree = sc.tree
        async with Viewer(sc.port) as v:
            await await_for(lambda: v.of("ReplayDoneMessage"), 10, "the scene replay")
            created = {m.get("name") for m in v.messages if m["type"].endswith("Message") and "props" in m}
            assert set(NODE_NAMES) <= created, created
            assert len(v.of("MeshMessage", "/phantom")) == 1
            await await_for(lambda: len(sc._clients) == 1, 5, "the viewer to register")
            # Telemetry arrives: the tip node moves to the world tip (left camera = world here).
            shape = _catheter(tree, 40)
            sc.on_telemetry(telemetry(1, tip=tuple(shape[-1]), shape=shape, age_ns=80_000_000, speed_mm_s=10.0), b"")

            def tip_at(p):
                m = v.of("SetPositionMessage", "/catheter/tip")
                return bool(m) and np.allclose(m[-1]["position"], p, atol=1e-4)

            await await_for(lambda: tip_at(shape[-1]), 5, "the tip update")
            # The ghost: 10 mm/s along the tip direction for the frame's age (>= 80 ms) -> ~0.8 mm ahead.
            ghost = await await_for(lambda: v.of("SetPositionMessage", "/catheter/ghost"), 5, "a ghost update")
            ahead = float(np.dot(np.asarray(ghost[-1]["position"]) - shape[-1], tree.tangent(40)))
            assert 0.75 < ahead < 2.0, ahead
            # More frames: the mesh is never re-sent; one spline update per frame at most.
            for k in range(2, 12):
                sh = _catheter(tree, 40 + k)
                sc.on_telemetry(telemetry(k, tip=tuple(sh[-1]), shape=sh), b"")
                await await_for(lambda k=k: sc.stats.sent and sc.stats.sent[-1][0] == k, 5, f"frame {k}")
            await await_for(lambda: tip_at(sh[-1]), 5, "the newest tip")
            assert len(v.of("MeshMessage", "/phantom")) == 1
            # Fly-through: this viewer's camera goes to the tip, looking down the vessel.
            (cid,) = sc.viewer_ids
            sc.set_view_mode(cid, "fly-through")
            if camera_path == "follow":
                # One shared eye node for every flying viewer, and a follower script for this viewer only.
                await await_for(lambda: v.of("RunJavascriptMessage"), 5, "the follower script")
                assert "/flythrough/wiimote" in v.of("RunJavascriptMessage")[-1]["source"]

                def eye_and_forward():
                    ps = v.of("SetPositionMessage", "/flythrough/wiimote")
                    qs = v.of("SetOrientationMessage", "/flythrough/wiimote")
                    if not ps or not qs:
                        return None
                    return np.asarray(ps[-1]["position"]), matrix_from_quat(qs[-1]["wxyz"])[:, 2]
            else:

                def eye_and_forward():
                    ps = [m for m in v.of("SetCameraPositionMessage") if not m["initial"]]
                    ls = [m for m in v.of("SetCameraLookAtMessage") if not m["initial"]]
                    if not ps or not ls:
                        return None
                    e = np.asarray(ps[-1]["position"])
                    d = np.asarray(ls[-1]["look_at"]) - e
                    return e, d / np.linalg.norm(d)

            eye, before = await await_for(eye_and_forward, 5, "a fly-through camera")
            assert np.linalg.norm(eye - sh[-1]) < 10.0 and tree.inside(eye)
            assert float(before @ tree.tangent(51)) > 0.95
            # The simulated Wiimote turns the view: neutral, then 10 degrees to the right = 30 degrees of view.
            wm = ManualWiimote()
            wm.buttons.add("a")
            sc.on_pose(wm.sample(time.monotonic_ns()))
            wm.buttons.clear()
            wm.yaw_deg = 10.0
            sc.on_pose(wm.sample(time.monotonic_ns()))

            def turned():
                _e, d = eye_and_forward()
                ang = np.degrees(np.arccos(np.clip(d @ before, -1, 1)))
                return ang if 25.0 < ang < 31.0 else None

            await await_for(turned, 5, "the view to turn ~30 degrees (smoothed)")
            # Link state and bad input: a hello with broken camera models is ignored, the scene keeps serving.
            sc.on_message(LinkMsg(state="up"))
            sc.on_message(
                HelloMsg(site="surgery", image_size=(640, 480), fps=30.0, camera_models={"left": {"K": [1.0]}})
            )
            n = sc.stats.ticks
            sc.on_telemetry(telemetry(99, tip=(1.0, 2.0, 3.0)), b"")
            await await_for(lambda: sc.stats.ticks > n, 5, "a tick after the bad hello")
            assert sc.stats.last_source == "none"  # no usable camera model -> nothing mapped, nothing broke
            await await_for(lambda: "up" in sc.gui["status"].content, 5, "the link panel")
    finally:
        await sc.stop()
    assert site.subscribers == []


@pytest.mark.parametrize("camera_path", ["follow", "direct"])
def test_scene_builds_updates_and_flies(camera_path: str) -> None:
    asyncio.run(asyncio.wait_for(_run_scene_session(camera_path), 40))


async def _run_handle() -> None:
    sc = _scene()
    site = FakeSite(identity_hello())
    await sc.start(site)
    try:
        # The 3D page has no login: it offers driving only when the host allows it (wiimote_handle).
        assert not sc.gui["handle_on"].visible and not sc.gui["b"].visible
        wm = ManualWiimote()
        sc.on_pose(wm.sample(0))
        wm.buttons.add("b")
        wm.push_mm = 13.0
        sc.on_pose(wm.sample(10_000_000))  # handle off: this pose must send nothing
        sc.enable_handle(True)
        sc.on_pose(wm.sample(20_000_000))  # press edge: neutral here, (0, 0)
        wm.push_mm = 26.0
        sc.on_pose(wm.sample(60_000_000))
        # Sends run on this loop in submission order: a command from the handle-off pose would come first.
        await await_for(lambda: len(site.commands) >= 2, 5, "two wiimote commands")
        (c0, o0), (c1, o1) = site.commands[:2]
        assert o0 == o1 == "wiimote" and (c0.insert_mm_s, c1.insert_mm_s) == (0.0, 20.0), site.commands
    finally:
        await sc.stop()


def test_wiimote_handle_goes_through_the_site_context() -> None:
    asyncio.run(asyncio.wait_for(_run_handle(), 30))


async def _run_simulated_chain() -> None:
    tree = demo_tree()
    sc = SceneServer(SceneSettings(wiimote_handle=True), phantom=tree, mesh=tube_mesh(tree), wiimote="simulated")
    site = FakeSite(identity_hello())
    await sc.start(site)
    try:
        # The GUI panel steers the simulated device; poses come back through HID reports, the decoder, the 4-LED
        # pose solver, the Kalman filter and WiimotePoseStream, on this loop.
        await await_for(lambda: sc._pose is not None and sc._pose.valid, 10, "valid poses from the simulated Wiimote")
        sc.set_neutral()
        sc.gui["yaw_deg"].value = 8.0  # as the slider would
        await await_for(lambda: abs(sc.steering.yaw_deg - 8.0) < 1.0, 10, "the steering to read ~8 degrees of yaw")
        assert abs(sc.steering.pitch_deg) < 1.0
        # The same chain as master handle: hold B, push 10 mm towards the beacon -> (10 - 3) * 2 = 14 mm/s.
        sc.gui["handle_on"].value = True
        sc.gui["b"].value = True
        await await_for(lambda: site.commands, 10, "a first wiimote command")
        sc.gui["push_mm"].value = 10.0
        await await_for(
            lambda: any(abs(c.insert_mm_s - 14.0) < 2.5 for c, _ in site.commands), 10, "~14 mm/s insert commands"
        )
        sc.gui["b"].value = False
        await await_for(lambda: not site.commands[-1][0].deadman, 10, "the release stop")
    finally:
        await sc.stop()


def test_the_simulated_wiimote_chain_steers_the_view_and_drives() -> None:
    asyncio.run(asyncio.wait_for(_run_simulated_chain(), 60))


def test_between_stereo_frames_the_stereo_catheter_is_held_not_replaced_by_the_2d_guess() -> None:
    async def run() -> None:
        from tests.scene.scene_fakes import identity_hello as hello

        tree = demo_tree()
        front = {
            "K": [800, 0, 320, 0, 800, 240, 0, 0, 1.0],
            "dist": [0.0] * 5,
            "size": [640, 480],
            "T_world_camera": [1.0, 0, 0, 60, 0, 1, 0, -30, 0, 0, 1, -400, 0, 0, 0, 1],
        }
        sc = SceneServer(SceneSettings(stereo_hold_s=0.5), phantom=tree, mesh=tube_mesh(tree))
        await sc.start(FakeSite(hello(front=front)))
        try:
            shape = _catheter(tree, 45)
            sc.on_telemetry(telemetry(1, tip=tuple(shape[-1]), shape=shape), b"")
            await await_for(lambda: sc.stats.last_source == "stereo_shape", 5, "the stereo frame")
            sc.on_telemetry(telemetry(2, tip=None, tip_px=(320.0, 240.0)), b"")  # a 2D-only frame in between
            await await_for(lambda: sc.stats.ticks >= 2, 5, "the 2D frame's tick")
            assert sc.stats.last_source == "centerline_2d"  # what the frame itself gave
            assert sc._view.source == "stereo_shape" and np.allclose(sc._view.tip, shape[-1])  # what is drawn
        finally:
            await sc.stop()

    asyncio.run(asyncio.wait_for(run(), 30))
