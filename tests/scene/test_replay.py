"""3D replay of a recorded session: the pure timeline, the replay's own viser scene fed from a real SQLite
recording, and the operation site's endpoint through a real uvicorn server."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from app.errors import ConfigError, InputFileError
from app.recording.recorder import Recorder
from app.recording.replay import NoSceneData, ReplayRegistry, ReplaySettings, SceneReplay, load_recording
from app.scene.replay_clock import SPEEDS, ReplayClock, frames_due
from tests.scene.recordings import record_3d_session
from tests.scene.scene_fakes import Viewer, await_for, wait_for
from tests.timeouts import scaled
from tests.wsutil import join

S = 1_000_000_000

# ---------------------------------------------------------------------------------------------- pure timeline


def test_clock_moves_at_the_chosen_speed_and_stops_at_the_end() -> None:
    c = ReplayClock(10 * S)
    assert c.position(5 * S) == 0 and not c.playing  # starts paused at 0
    c.play(100 * S)
    assert c.position(101 * S) == S
    c.set_speed(4, 101 * S)  # no jump when the speed changes
    assert c.position(101 * S) == S
    assert c.position(102 * S) == 5 * S
    c.set_speed(0.25, 102 * S)
    assert c.position(106 * S) == 6 * S
    assert c.position(1000 * S) == 10 * S and c.ended(1000 * S)  # clamped at the end
    c.settle(1000 * S)
    assert not c.playing and c.position(2000 * S) == 10 * S
    c.play(2000 * S)  # play at the end starts again
    assert c.position(2000 * S) == 0 and c.position(2004 * S) == S


def test_clock_pause_and_seek() -> None:
    c = ReplayClock(10 * S)
    c.play(0)
    c.pause(3 * S)
    assert c.position(9 * S) == 3 * S and c.wall_ns_until(4 * S, 9 * S) is None
    c.seek(8 * S, 9 * S)
    assert c.position(20 * S) == 8 * S and not c.playing  # seeking keeps it paused
    c.seek(-5, 20 * S)
    assert c.position(20 * S) == 0
    c.seek(99 * S, 20 * S)
    assert c.position(20 * S) == 10 * S
    c.seek(2 * S, 20 * S)
    c.set_speed(2, 20 * S)
    c.play(20 * S)
    assert c.position(21 * S) == 4 * S  # seeking while playing keeps playing from there
    assert c.wall_ns_until(6 * S, 21 * S) == S + 1 and c.wall_ns_until(3 * S, 21 * S) == 0


def test_clock_refuses_speeds_outside_the_range() -> None:
    assert SPEEDS == (0.25, 0.5, 1.0, 2.0, 4.0)
    c = ReplayClock(S)
    for bad in (0, 3, 8, -1):
        with pytest.raises(ConfigError, match=r"0\.25x"):
            c.set_speed(bad, 0)
    assert c.speed == 1.0
    with pytest.raises(ConfigError):
        ReplayClock(-1)


def test_the_timeline_is_a_pure_core() -> None:
    import subprocess
    import sys

    code = "import sys, app.scene.replay_clock; print([m for m in ('viser', 'fastapi', 'asyncio') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_frames_due() -> None:
    times = [0, 10, 20, 20, 30]
    assert [frames_due(times, p) for p in (-1, 0, 9, 10, 20, 29, 30, 99)] == [0, 1, 1, 2, 4, 4, 5, 5]


# ---------------------------------------------------------------------------------------------- a recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    path = tmp_path_factory.mktemp("rec") / "rec.sqlite"
    tips = record_3d_session(path)
    # A corrupt frame at the end of the session: skipped with a count, the rest replays.
    rec = Recorder(path)
    rec.telemetry("s1", 5 * S + 40 * 33_000_000, 999, None, 0.0, False, b"\x01garbage")
    rec.start_session("no3d", "old", 0)
    rec.close()
    return path, tips


@pytest.fixture
def replay(recording: tuple[Path, np.ndarray]) -> Any:
    r = SceneReplay(load_recording(recording[0], "s1"), ReplaySettings(mesh_voxel_mm=3.0))
    r.start()
    yield r
    r.stop()


def test_load_recording(recording: tuple[Path, np.ndarray], tmp_path: Path) -> None:
    rec = load_recording(recording[0], "s1")
    assert len(rec.frames) == 30 and rec.skipped == 1
    assert rec.times_ns[0] == 0 and rec.duration_ns == 29 * 33_000_000
    assert [f.frame_id for f in rec.frames] == list(range(100, 130))
    assert rec.hello.camera_models.keys() >= {"front", "left"}
    with pytest.raises(NoSceneData, match="recording has no 3D data"):
        load_recording(recording[0], "no3d")
    with pytest.raises(InputFileError, match="no session 'nope'"):
        load_recording(recording[0], "nope")
    with pytest.raises(InputFileError, match="no recording"):
        load_recording(tmp_path / "missing.sqlite", "s1")


def _tip(r: SceneReplay) -> np.ndarray:
    return np.asarray(r.scene.nodes["/catheter/tip"].position, dtype=np.float64)


def test_replay_feeds_the_frames_in_order_at_the_chosen_speed(replay: SceneReplay, recording: Any) -> None:
    tips = recording[1]
    rec = replay.recording
    assert replay.url.startswith("http://127.0.0.1:") and replay.port != 0
    assert httpx.get(replay.url, timeout=10).status_code == 200
    # Paused at 0: exactly the first frame is shown.
    wait_for(lambda: len(replay.fed) == 1, 5, "the first frame")
    wait_for(lambda: np.allclose(_tip(replay), tips[0], atol=0.1), 5, "the first tip in the scene")
    for speed in (2.0, 4.0):
        seeks = replay.seeks_done
        replay.seek(0)
        replay.set_speed(speed)
        wait_for(lambda seeks=seeks: replay.seeks_done > seeks, 5, "the seek to the start")
        assert replay.fed[-1][0] == 100
        replay.fed.clear()
        t_play = time.monotonic_ns()
        replay.play()
        wait_for(lambda: len(replay.fed) >= 29, 5, f"the whole recording at {speed}x")
        fed = list(replay.fed)
        assert [f[0] for f in fed] == list(range(101, 130))  # every frame once, in order
        for _fid, pos, wall in fed:
            lag = (wall - t_play) - pos / speed
            assert lag > -2_000_000, f"frame at {pos} ns handed over {-lag} ns early"
            assert lag < scaled(0.3) * 1e9, f"frame at {pos} ns handed over {lag / 1e6:.0f} ms late"
        span = (fed[-1][2] - t_play) / 1e9
        expected = rec.duration_ns / 1e9 / speed
        print(f"{speed}x: {span:.3f} s for {expected:.3f} s of recording/speed")
        assert expected - 0.005 <= span <= expected + scaled(0.3)
        wait_for(lambda: not replay.clock.playing, 5, "the replay to pause at the end")
        # The scene drew the last frame: tip node at the recorded world tip.
        wait_for(lambda: replay.scene.stats.sent and replay.scene.stats.sent[-1][0] == 129, 5, "the last frame")
        assert np.allclose(_tip(replay), tips[-1], atol=0.1), (_tip(replay), tips[-1])
        # The scene drew them in order (it coalesces to <= 60 Hz: newest frame wins).
        sent = [fid for fid, _t_in, t_sent in replay.scene.stats.sent if t_sent >= t_play]
        assert sent == sorted(set(sent)) and sent[-1] == 129 and len(sent) >= 10, sent
        # The drawn tip path is the recorded one: every point a recorded tip, in recorded order, to the end.
        path = np.asarray(replay.scene._path)
        dist = np.linalg.norm(path[:, None, :] - tips[None, :, :], axis=2)
        assert float(dist.min(axis=1).max()) < 0.1
        order = dist.argmin(axis=1)
        assert list(order) == sorted(set(order)) and order[-1] == len(tips) - 1 and len(order) >= 10


def test_replay_seek_shows_that_moment_and_rebuilds_the_path(replay: SceneReplay, recording: Any) -> None:
    tips = recording[1]
    replay.seek(20 * 0.033)
    wait_for(lambda: np.allclose(_tip(replay), tips[20], atol=0.1), 5, "the tip of frame 20 after a seek")
    assert replay.fed[-1][0] == 120 and not replay.clock.playing
    wait_for(lambda: replay.gui["readout"].value.startswith("0.7 /"), 5, "the time readout")
    assert abs(replay.gui["slider"].value - 0.66) < 0.01
    # The link panel tells the recorded delay and force of that frame (not ages against today's clock).
    wait_for(lambda: "frame 120" in replay.scene.gui["status"].content, 5, "the replay's status line")
    status = replay.scene.gui["status"].content
    assert "delay as recorded 70.0 ms" in status and "0.20 N" in status, status
    assert abs(replay.scene.gui["force"].value - 0.20 / replay.scene.limits.max_force_n * 100) < 0.01
    path = replay.scene._path
    assert 15 <= len(path) <= 21 and np.allclose(path[-1], tips[20], atol=0.1)  # the path up to frame 20
    replay.seek(2 * 0.033)  # backwards: the future path is gone
    wait_for(lambda: np.allclose(_tip(replay), tips[2], atol=0.1), 5, "the tip of frame 2")
    assert len(replay.scene._path) <= 3
    replay.seek(0)  # back to the start: no path at all
    wait_for(lambda: np.allclose(_tip(replay), tips[0], atol=0.1), 5, "the tip of frame 0")
    assert len(replay.scene._path) <= 1 and not replay.scene.nodes["/catheter/path"].visible


def test_replay_controls_from_a_viewer_gui(
    replay: SceneReplay, recording: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A real viser client moves the slider and picks a speed: the replay follows."""
    import msgspec

    tips = recording[1]

    seeks = replay.seeks_done

    async def drive() -> None:
        async with Viewer(replay.port) as v:
            await asyncio.to_thread(wait_for, lambda: replay.scene.server.get_clients(), 5, "the viewer")

            async def send(name: str, value: Any) -> None:
                uuid = replay.gui[name]._impl.uuid
                msg = {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}
                await v._ws.send(msgspec.msgpack.encode(msg))

            # Bad values from a client are refused; the replay keeps serving.
            # (each refusal is awaited before the next update: viser may coalesce two updates of one widget)
            await send("speed", "9x")
            await asyncio.to_thread(wait_for, lambda: "speed '9x' refused" in caplog.text, 5, "the 9x refusal")
            await send("slider", float("nan"))
            await asyncio.to_thread(wait_for, lambda: "seek to nan refused" in caplog.text, 5, "the nan refusal")
            await send("speed", "0.5x")
            await asyncio.to_thread(wait_for, lambda: replay.clock.speed == 0.5, 5, "speed 0.5x")
            assert not replay.stopped.is_set() and replay.seeks_done == seeks
            await send("slider", 25 * 0.033)
            await asyncio.to_thread(
                wait_for, lambda: np.allclose(_tip(replay), tips[25], atol=0.1), 5, "the slider's seek"
            )
            await send("play", True)  # a button press
            await asyncio.to_thread(wait_for, lambda: replay.clock.playing, 5, "play")
            await asyncio.to_thread(wait_for, lambda: replay.gui["play"].label == "Pause", 5, "the Pause label")
            await asyncio.to_thread(wait_for, lambda: replay.fed[-1][0] == 129, 5, "the end at 0.5x")
            await asyncio.to_thread(wait_for, lambda: replay.gui["play"].label == "Play", 5, "the Play label")

            def shown(name: str) -> Any:  # the newest value this viewer received for a widget
                uuid = replay.gui[name]._impl.uuid
                ups = [m["updates"] for m in v.of("GuiUpdateMessage") if m["uuid"] == uuid]
                return next((u[k] for u in reversed(ups) for k in ("value", "label") if k in u), None)

            # The viewer's readout reaches the end.
            await await_for(lambda: shown("readout") == "1.0 / 1.0 s", 5, "the end in the viewer's readout")

    asyncio.run(drive())
    assert "speed '9x' refused" in caplog.text and "seek to nan refused" in caplog.text


def test_replay_stops_when_idle(recording: Any) -> None:
    r = SceneReplay(load_recording(recording[0], "s1"), ReplaySettings(mesh_voxel_mm=3.0, idle_timeout_s=0.3))
    r.start()
    url = r.url
    assert r.stopped.wait(scaled(10)), "an idle replay did not stop"
    assert r.stop_reason.startswith("idle") and r.scene.server is None
    with pytest.raises(httpx.TransportError):
        httpx.get(url, timeout=2)
    r.stop()  # idempotent


def test_registry_keeps_the_newest(recording: Any) -> None:
    reg = ReplayRegistry(max_alive=2, settings=ReplaySettings(mesh_voxel_mm=3.0))
    a, b, c = (reg.open(recording[0], "s1") for _ in range(3))
    try:
        assert a.stopped.is_set() and a.stop_reason == "replaced by a newer replay"
        assert reg.alive == (b, c) and not b.stopped.is_set()
        with pytest.raises(NoSceneData):
            reg.open(recording[0], "no3d")
        assert reg.alive == (b, c)
    finally:
        reg.stop_all()
    assert b.stopped.is_set() and c.stopped.is_set() and reg.alive == ()


# ---------------------------------------------------------------------------------------------- the endpoint


def test_replay3d_endpoint_auth_errors_and_shutdown(
    surgery: Callable[..., Any], operation: Callable[..., Any], tmp_path: Path
) -> None:
    db = tmp_path / "site.sqlite"
    o = operation(surgery(), db_path=db)
    live = o.site.sessions.registry.sessions()[0].session_id
    # The simple world's hello names a 2D-only phantom ("simple-2d"): its sessions have nothing to show in 3D.
    wait_for(lambda: o.site.sessions.hello is not None, 10, "the surgery site's hello")
    # A second session whose recording has the simulator's hello (recorded after the live one: the newest wins).
    sess, links = o.site.sessions.create("3d session", time.monotonic_ns())
    tokens = {role: link.split("#join=", 1)[1] for role, link in links.items()}
    record_3d_session(db, n=10, sid=sess.session_id, hello_t_ns=2**62)
    api = f"{o.base_url}/api/recordings"

    def post(session: str, secret: str | None) -> httpx.Response:
        headers = {"Authorization": f"Bearer {secret}"} if secret is not None else {}
        return httpx.post(f"{api}/{session}/replay3d", headers=headers, timeout=scaled(30))

    assert post(live, None).status_code == 401
    assert post(live, "not-a-token").status_code == 403
    r = post(sess.session_id, o.tokens["observer"])  # an invitation of another session
    assert r.status_code == 403 and "does not give access" in r.json()["detail"]
    key = o.site.instructor_key
    r = post("nope", key)
    assert r.status_code == 404 and "no session 'nope'" in r.json()["detail"]
    r = post(live, o.tokens["trainee"])
    assert r.status_code == 409 and "recording has no 3D data" in r.json()["detail"], r.text
    urls = []
    for secret in (tokens["observer"], tokens["trainee"], key):  # any role of that session, or the key
        r = post(sess.session_id, secret)
        assert r.status_code == 200, r.text
        urls.append(r.json()["url"])
        # Served through the operation site's own origin (app/operation_site/scene_proxy.py): the ticket
        # becomes a cookie on the replay's path, which then admits its page.
        path = urls[-1].split("?ticket=")[0]
        assert path.startswith("/3d/replay/") and path.endswith("/")
        with httpx.Client(base_url=o.base_url, timeout=10) as site:
            assert site.get(path).status_code == 401  # not without the ticket
            redeemed = site.get(urls[-1])
            assert redeemed.status_code == 303 and redeemed.headers["location"] == path
            assert site.get(path).status_code == 200  # the client kept the cookie
            assert site.get(urls[-1]).status_code == 403  # a ticket works once
    ports = [rp.port for rp in o.app.state.replays.alive]
    assert len(ports) == 3
    o.stop()  # the operation site stops: its replays stop with it
    for port in ports:
        with pytest.raises(httpx.TransportError):
            httpx.get(f"http://127.0.0.1:{port}/", timeout=2)


def test_replay3d_endpoint_without_a_recording(surgery: Callable[..., Any], operation: Callable[..., Any]) -> None:
    o = operation(surgery())
    sid = o.site.sessions.registry.sessions()[0].session_id
    r = httpx.post(
        f"{o.base_url}/api/recordings/{sid}/replay3d",
        headers={"Authorization": f"Bearer {o.tokens['trainee']}"},
        timeout=10,
    )
    assert r.status_code == 404 and "not recording" in r.json()["detail"]


@pytest.mark.slow
def test_replay3d_of_a_live_simulated_session(
    surgery: Callable[..., Any], operation: Callable[..., Any], tmp_path: Path
) -> None:
    """End to end: a session recorded from the simulator (its real hello and relayed frames) replays in 3D,
    and its tip (the recorded 2D tip lifted onto the centerline through the recorded front camera) lies near the
    simulator's ground truth."""
    from app.sim.world import SimWorld
    from app.surgery_site.world import SiteSimWorld

    world = SiteSimWorld(SimWorld(cameras=("front",), seed=3))
    o = operation(surgery(world=world, use_stereo=False), db_path=tmp_path / "live.sqlite")
    sid = o.site.sessions.registry.sessions()[0].session_id
    watcher, _ = join(o.ws_url, o.tokens["observer"], "watcher", scaled(10))  # sessions record while joined
    wait_for(lambda: o.site.sessions.hello is not None and o.site.recorder.frames_written > 12, 30, "a recording")
    watcher.close()
    r = httpx.post(
        f"{o.base_url}/api/recordings/{sid}/replay3d",
        headers={"Authorization": f"Bearer {o.tokens['observer']}"},
        timeout=scaled(30),
    )
    assert r.status_code == 200, r.text
    assert r.json()["frames"] > 12
    replay_id = r.json()["url"].split("/3d/replay/", 1)[1].split("/", 1)[0]
    port = o.app.state.replays.get(replay_id).port  # viser's own loopback port, under /3d/replay/<id>/

    async def last_tip() -> np.ndarray:
        import msgspec

        async with Viewer(port) as v:  # a viser client of the replay drags its time slider to the end
            (slider,) = await await_for(
                lambda: [m for m in v.of("GuiSliderMessage") if m["props"]["label"] == "Time (s)"], 20, "the slider"
            )
            end = slider["props"]["max"]
            msg = {"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": {"value": end}}
            await v._ws.send(msgspec.msgpack.encode(msg))

            def readout_at_end() -> bool:
                ups = [m["updates"].get("value") for m in v.of("GuiUpdateMessage")]
                return any(isinstance(u, str) and u.startswith(f"{end:.1f} /") for u in ups)

            await await_for(readout_at_end, 20, "the readout at the end")
            m = await await_for(lambda: v.of("SetPositionMessage", "/catheter/tip"), 20, "the replayed tip")
            return np.asarray(m[-1]["position"], dtype=np.float64)

    tip = asyncio.run(last_tip())
    truth = np.asarray(world.truth()["tip_world_mm"])  # nobody drove: the tip has not moved since
    err = float(np.linalg.norm(tip - truth))
    print(f"replayed last 2D tip lifted onto the centerline vs the simulator's truth: {err:.1f} mm")
    assert err < 20.0, (tip, truth)
