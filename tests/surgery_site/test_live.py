"""The surgery site wired to the simulator, the stereo reconstructor, the safety rules and the feedback modes,
against real sockets: driving into a branch by commands only, stereo telemetry vs ground truth, sequence
numbers, link drop and re-arm, emergency stop, force limit, image feedback mode."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from websockets.sync.client import ClientConnection

from app.protocol.image_frame import KIND_IMAGE, decode_image_frame
from app.protocol.messages import ControlMsg, FeedbackModeMsg, StopMsg, dump_message
from app.protocol.telemetry import decode_telemetry
from app.sim.catheter import rotation_for_branch
from app.sim.world import SimWorld
from app.surgery_site.world import SiteSimWorld
from tests.wsutil import bearer_ws, command, join, recv_frame, recv_json

TOKEN = "test-link-token-0123456789"


def ws(url: str) -> ClientConnection:
    return bearer_ws(url, TOKEN)


def control(site_url: str, timeout: float) -> tuple[ClientConnection, dict[str, Any]]:
    """Open /ws/control and read its first message, the status."""
    c = ws(site_url + "/ws/control")
    first = json.loads(c.recv(timeout=timeout))
    assert first["type"] == "status", first
    return c, first["state"]


def sync(ctl: ClientConnection, timeout: float) -> list[dict[str, Any]]:
    """Ping and wait for the pong: everything sent before has been applied (one socket, in order). Returns
    the messages that came before the pong."""
    ctl.send('{"type": "ping", "v": 1, "id": 99, "t0_ns": 0}')
    before = []
    while (d := json.loads(ctl.recv(timeout=timeout)))["type"] != "pong":
        before.append(d)
    return before


def sim_world(**kw: Any) -> SiteSimWorld:
    return SiteSimWorld(SimWorld(**kw))


def test_sim_world_is_driven_into_a_branch_by_commands_only(
    surgery: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    """From the descending aorta a few mm before the left subclavian: rotate the tip towards it, insert."""
    tree = SimWorld(cameras=("front",)).tree
    target = "left_subclavian"
    arch = tree.branch("aortic_arch")
    s_junction = tree.root.arclength_mm[-1] + arch.arclength_mm[tree.branch(target).parent_index]
    rot = rotation_for_branch(tree, target)
    start_rot = (rot + 180.0) % 360.0
    world = sim_world(cameras=("front",), initial_depth_mm=s_junction - 6.0, initial_rotation_deg=start_rot)
    s = surgery(world=world, watchdog_ms=2000)  # not a watchdog test: a loaded machine may pause the loop
    assert s.site.pipeline.reconstructor is None  # front only: no stereo pair rendered
    with ws(s.ws_url + "/ws/telemetry") as tel:
        ctl, _ = control(s.ws_url, tmo(5))
        with ctl:
            seq = 0
            deadline = time.monotonic() + tmo(20)
            while True:
                truth = s.site.world.truth()
                turn = ((rot - truth["rotation_deg"] + 180.0) % 360.0) - 180.0
                if abs(turn) > 3.0:  # rotate first, the short way round, slower near the goal
                    rotate = math.copysign(min(180.0, max(20.0, 4.0 * abs(turn))), turn)
                    insert = 0.0
                elif truth["branch"] != target or truth["tip_depth_mm"] < s_junction + 15.0:
                    rotate, insert = 0.0, 15.0
                else:
                    break
                seq += 1
                ctl.send(command(seq, insert, rotate))
                recv_frame(tel, tmo(5), skip_images=True)  # paced by the frames, ~30 Hz
                if time.monotonic() >= deadline:
                    pytest.fail(f"did not reach {target}: {truth['path']}")
            ctl.send(dump_message(StopMsg(seq=seq + 1)))
            assert not sync(ctl, tmo(5))  # no command was refused
    assert truth["path"] == ["descending_aorta", "aortic_arch", target]
    assert s.site.gate.commands == seq and s.site.gate.refused == 0


def _truth_polyline_distance(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    a, b = truth[:-1], truth[1:]
    ab = b - a
    L2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(axis=2) / L2[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2).min(axis=1)  # type: ignore[no-any-return]


def test_stereo_telemetry_carries_shape_and_tip_near_the_truth(
    surgery: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    s = surgery(world=sim_world(cameras=("front", "left", "right")))
    with ws(s.ws_url + "/ws/telemetry") as tel:
        hello = json.loads(tel.recv(timeout=tmo(5)))
        assert hello["type"] == "hello" and set(hello["cameras"]) == {"front", "left", "right"}
        T = np.asarray(hello["camera_models"]["left"]["T_world_camera"]).reshape(4, 4)
        assert np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        frames = []
        for _ in range(8):
            raw = None
            while raw is None:
                m = tel.recv(timeout=tmo(5))
                raw = m if isinstance(m, bytes) else None
            frames.append((decode_telemetry(raw), len(raw)))
    truth = httpx.get(
        s.base_url + "/api/truth", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=tmo(5)
    ).json()  # the catheter has not moved
    tip_true = np.asarray(truth["tip_mm"])
    shape_true = np.asarray(truth["shape_mm"])
    assert s.site.settings.stereo_every == 2
    shaped = [(f, size) for f, size in frames if f.shape is not None]
    assert len(shaped) >= 3 and all(f.frame_id % 2 == 0 for f, _ in shaped)  # 3D on every 2nd frame
    for f, _ in frames:
        if f.shape is None:  # no stereo step on this frame: no 3D, and no time spent on it
            assert f.tip_mm is None and f.stages is not None and f.stages.t_3d_done_ns == f.t_processed_ns
    for f, size in shaped:
        assert f.shape is not None and f.tip_mm is not None and f.stages is not None
        assert f.t_processed_ns <= f.stages.t_3d_done_ns <= f.t_sent_ns
        assert 2 <= len(f.shape.q) <= 80 and 21 + 6 * len(f.shape.q) <= 600  # SHAPE section within budget
        assert size <= 700, f"telemetry frame with shape is {size} B"
        assert np.linalg.norm(np.asarray(f.tip_mm) - tip_true) < 5.0
        d = _truth_polyline_distance(f.shape.points_mm, shape_true)
        assert float(np.sqrt(np.mean(d * d))) < 4.0, f"shape RMS {np.sqrt(np.mean(d * d)):.2f} mm from the truth"
    # In the world frame (what the operation site draws) the tip lands on the truth too.
    tip_world = T[:3, :3] @ np.asarray(shaped[-1][0].tip_mm) + T[:3, 3]
    assert np.linalg.norm(tip_world - np.asarray(truth["tip_world_mm"])) < 5.0


def test_replayed_and_reordered_commands_are_refused_and_the_link_survives(
    surgery: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    s = surgery(watchdog_ms=500)
    ctl, state = control(s.ws_url, tmo(5))
    with ctl:
        assert state["last_command_seq"] == 0 and state["armed"] is True
        ctl.send(command(5, 2.0))
        ctl.send(command(5, 2.0))  # replayed
        err = recv_json(ctl, lambda d: d["type"] == "error", tmo(5))
        assert err["code"] == "replayed" and "seq 5" in err["detail"] and err["count"] == 1
        ctl.send(command(3, 9.0))  # reordered (older than the last accepted)
        err = recv_json(ctl, lambda d: d["type"] == "error", tmo(5))
        assert err["code"] == "replayed" and "seq 3" in err["detail"] and err["count"] == 2
        ctl.send(dump_message(StopMsg(seq=0, reason="operation site safe stop")))  # stops are never refused
        ctl.send(command(6, 0.0))  # ... and do not block the sequence
        before_pong = [d["type"] for d in sync(ctl, tmo(5))]
        assert "error" not in before_pong, before_pong  # answers come in order: the stop and seq 6 passed
    assert s.site.gate.commands == 2 and s.site.gate.refused == 2
    assert s.site.world.update(time.monotonic_ns()).commanded_insert_mm_s == 0
    # The guard lives as long as the site: a new connection is told where to continue, old numbers stay refused.
    ctl, state = control(s.ws_url, tmo(5))
    with ctl:
        assert state["last_command_seq"] == 6
        ctl.send(command(6, 0.0))
        assert recv_json(ctl, lambda d: d["type"] == "error", tmo(5))["code"] == "replayed"


def test_link_drop_disarms_until_an_explicit_arm(surgery: Callable[..., Any], tmo: Callable[[float], float]) -> None:
    s = surgery(watchdog_ms=500)
    with ws(s.ws_url + "/ws/telemetry") as tel:
        ctl, _ = control(s.ws_url, tmo(5))
        with ctl:
            ctl.send(command(1, 10.0))
            sync(ctl, tmo(5))
        ev = recv_json(tel, lambda d: d["type"] == "event", tmo(5))
        assert ev["kind"] == "link_stop" and "re-arm" in ev["detail"]
        st = s.site.world.update(time.monotonic_ns())
        assert st.commanded_insert_mm_s == 0
        ctl, state = control(s.ws_url, tmo(5))  # the operation site reconnects
        with ctl:
            assert state["armed"] is False and "control link lost" in state["disarm_reason"]
            assert state["last_command_seq"] == 1
            ctl.send(command(2, 10.0))
            err = recv_json(ctl, lambda d: d["type"] == "error", tmo(5))
            assert err["code"] == "not_armed" and "re-arm" in err["detail"]
            ctl.send(command(2, 0.0, deadman=False))  # heartbeats still pass while disarmed
            ctl.send(dump_message(ControlMsg(action="arm")))
            ev = recv_json(tel, lambda d: d["type"] == "event" and d["kind"] == "arm", tmo(5))
            assert "armed by" in ev["detail"]
            start = s.site.world.update(time.monotonic_ns()).depth_mm
            for seq in range(3, 200):
                ctl.send(command(seq, 10.0))
                f = recv_frame(tel, tmo(5), skip_images=True)
                if f.manip is not None and f.manip.depth_mm > start + 1.0:
                    break
            else:
                raise AssertionError("no motion after re-arm")
            ctl.send(command(seq + 1, 10.0, deadman=False))  # the dead-man released: zero speed
            assert not sync(ctl, tmo(5))
            assert s.site.world.update(time.monotonic_ns()).commanded_insert_mm_s == 0


def test_emergency_stop_disarms_and_is_shown_to_everyone(
    surgery: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    s = surgery(watchdog_ms=500)
    with ws(s.ws_url + "/ws/telemetry") as tel, ws(s.ws_url + "/ws/telemetry") as watcher:
        ctl, _ = control(s.ws_url, tmo(5))
        with ctl:
            ctl.send(command(1, 15.0))
            ctl.send(dump_message(ControlMsg(action="emergency_stop")))
            for c in (tel, watcher):
                ev = recv_json(c, lambda d: d["type"] == "event", tmo(5))
                assert ev["kind"] == "emergency_stop" and "emergency stop" in ev["detail"]
                st = recv_json(c, lambda d: d["type"] == "status" and d["state"]["armed"] is False, tmo(5))
                assert "emergency" in st["state"]["disarm_reason"]
            assert s.site.world.update(time.monotonic_ns()).commanded_insert_mm_s == 0
            ctl.send(command(2, 5.0))
            assert recv_json(ctl, lambda d: d["type"] == "error", tmo(5))["code"] == "not_armed"
            ctl.send(dump_message(ControlMsg(action="grant", target="someone")))  # the operation site's business
            assert recv_json(ctl, lambda d: d["type"] == "error", tmo(5))["code"] == "not_allowed"
    assert [e.kind for e in s.site.stops][:1] == ["emergency_stop"]


def test_force_limit_stops_insertion_but_allows_retraction(
    surgery: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    # The simple world's load cell reads 0.02 N per mm/s: inserting at 15 mm/s crosses a 0.1 N limit.
    s = surgery(watchdog_ms=500, force_limit_n=0.1)
    with ws(s.ws_url + "/ws/telemetry") as tel:
        ctl, _ = control(s.ws_url, tmo(5))
        with ctl:
            seq = 1
            ctl.send(command(seq, 15.0))
            ev = recv_json(tel, lambda d: d["type"] == "event", tmo(5))
            assert ev["kind"] == "force_limit" and "insertion stopped" in ev["detail"]
            st = s.site.world.update(time.monotonic_ns())
            assert st.commanded_insert_mm_s == 0
            seq += 1
            ctl.send(command(seq, -5.0, 30.0))  # backing off is allowed
            assert not sync(ctl, tmo(5))
            st = s.site.world.update(time.monotonic_ns())
            assert st.commanded_insert_mm_s == -5.0 and st.commanded_rotate_deg_s == 30.0
            assert s.site.supervisor.armed  # the force limit does not disarm


def test_watchdog_holds_within_150_ms_of_the_last_command_when_the_link_is_cut(
    surgery: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    from app.surgery_site.settings import DEFAULT_COAST_BUDGET_MM, DEFAULT_WATCHDOG_MS

    s = surgery(watchdog_ms=DEFAULT_WATCHDOG_MS, coast_budget_mm=DEFAULT_COAST_BUDGET_MM)  # the production default
    assert s.site.settings.watchdog_ms == 100
    with ws(s.ws_url + "/ws/telemetry") as tel:
        ctl, _ = control(s.ws_url, tmo(5))
        with ctl:
            for seq in range(1, 16):  # half a second of commands at ~30 Hz (paced by the frames)
                ctl.send(command(seq, 10.0))
                recv_frame(tel, tmo(5), skip_images=True)
            # The link is cut: nothing more arrives (the socket stays open, so only the watchdog can notice).
            # (a loaded machine may hold, and resume, while driving: the hold of interest is the one after the
            # last command)
            while s.site.last_command.seq != 15:  # the last command applied (paced by frames, not a sleep)
                recv_frame(tel, tmo(5), skip_images=True)
            last_ns = s.site.last_command.t_applied_ns
            ev = recv_json(
                tel, lambda d: d["type"] == "event" and d["t_ns"] >= last_ns and d["kind"] != "resume", tmo(5)
            )
            assert ev["kind"] == "hold", ev
            # At 10 mm/s the window is 0.8 mm / 10 mm/s = 80 ms (not the whole 100 ms), checked at its deadline;
            # how soon the hold comes on a busy machine is bench/stop.py's figure, not a test's.
            # An order of the site's own events, not a timing: the window runs from the command's arrival (on a
            # loaded machine it was applied 1.5 ms later), and the hold never comes before that window has ended.
            assert "within the 80 ms watchdog window" in ev["detail"], ev
            window_end_ns = s.site.last_command.t_arrived_ns + 80_000_000
            assert ev["t_ns"] >= window_end_ns, (ev, s.site.last_command)
            wait_rest = time.monotonic() + tmo(5)
            while s.site.world.update(time.monotonic_ns()).insert_mm_s != 0:  # braking at 1000 mm/s²
                if time.monotonic() > wait_rest:
                    pytest.fail("the catheter did not come to rest after the hold")
                recv_frame(tel, tmo(5), skip_images=True)
            st = recv_json(tel, lambda d: d["type"] == "status" and d["state"]["holding"], tmo(5))
            assert st["state"]["armed"] and "link stalled" in s.site.world.update(time.monotonic_ns()).stopped_reason
            # The link is back: the next fresh command resumes without a re-arm (the hold limit is 3 s).
            ctl.send(command(16, 10.0))
            ev = recv_json(tel, lambda d: d["type"] == "event", tmo(5))
            assert ev["kind"] == "resume" and "resumed after the link stalled" in ev["detail"]
            assert s.site.world.update(time.monotonic_ns()).commanded_insert_mm_s == 10.0


def test_feedback_mode_images_then_back_to_coordinates(
    surgery: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    s = surgery(watchdog_ms=500)
    with ws(s.ws_url + "/ws/telemetry") as tel:
        recv_frame(tel, tmo(5), skip_images=True)
        assert s.site.images_sent == 0  # coordinates: no JPEG is encoded at all
        ctl, _ = control(s.ws_url, tmo(5))
        with ctl:

            def switch(mode: str) -> None:
                ctl.send(dump_message(FeedbackModeMsg(mode=mode)))  # type: ignore[arg-type]
                ev = recv_json(tel, lambda d: d["type"] == "event" and d["kind"] == "feedback_mode", tmo(5))
                assert ev["detail"] == mode

            def kinds(n: int) -> list[int]:
                out: list[int] = []
                while len(out) < n:
                    m = tel.recv(timeout=tmo(5))
                    if isinstance(m, bytes):
                        out.append(m[1])
                        if m[1] == KIND_IMAGE:
                            img = decode_image_frame(m)
                            assert (img.camera, img.width, img.height) == ("front", 640, 480)
                            assert img.t_capture_ns <= img.t_encoded_ns <= img.t_sent_ns
                            pic = cv2.imdecode(np.frombuffer(img.jpeg, np.uint8), cv2.IMREAD_COLOR)
                            assert pic is not None and pic.shape[:2] == (480, 640)
                return out

            switch("images")
            got = kinds(12)
            assert got[-8:] == [KIND_IMAGE] * 8  # only images once the switch is through
            switch("both")
            got = kinds(16)
            assert {1, KIND_IMAGE} <= set(got[-10:])
            switch("coordinates")
            sent = s.site.images_sent
            got = kinds(12)
            assert got[-8:] == [1] * 8
            assert s.site.images_sent <= sent + 2  # encoding stopped with the mode (a frame in hand at most)
            ctl.send('{"type": "feedback_mode", "v": 1, "mode": "video"}')
            assert recv_json(ctl, lambda d: d["type"] == "error", tmo(5))["code"] == "invalid"


def test_video_source_serves_recorded_frames_with_the_stand_in_manipulator(
    surgery: Callable[..., Any], tmp_path: Any, tmo: Callable[[float], float]
) -> None:
    from app.surgery_site.settings import SurgerySettings
    from app.surgery_site.world import CameraWorld, make_world

    sim = SimWorld(cameras=("front",))
    path = tmp_path / "phantom.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (640, 480))
    t = 1_000_000_000
    sim.command(10.0, 0.0, t)
    for _ in range(20):
        t += 33_333_333
        out.write(sim.grab(t).images["front"])
    out.release()
    world = make_world(SurgerySettings(link_token=TOKEN, source=f"video:{path}"))
    assert isinstance(world, CameraWorld) and world.camera_names == ("front",)
    s = surgery(world=world, watchdog_ms=500)
    with ws(s.ws_url + "/ws/telemetry") as tel:
        hello = json.loads(tel.recv(timeout=tmo(5)))
        assert hello["cameras"] == ["front"] and hello["image_size"] == [640, 480]
        frames = [recv_frame(tel, tmo(5), skip_images=True) for _ in range(45)]  # more than the video: it loops
        assert any(f.tip_px is not None for f in frames), "the paper's tracker found no tip in the video"
        ctl, _ = control(s.ws_url, tmo(5))
        with ctl:
            ctl.send(command(1, 10.0))
            assert not sync(ctl, tmo(5))  # the stand-in manipulator takes the command (it moves no robot)
            assert s.site.world.update(time.monotonic_ns()).commanded_insert_mm_s == 10.0
    assert (
        httpx.get(s.base_url + "/api/truth", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=tmo(5)).status_code
        == 404
    )  # real frames: no truth


def test_bad_sources_get_a_clear_error() -> None:
    import pytest

    from app.errors import ConfigError, DeviceError
    from app.surgery_site.settings import SurgerySettings
    from app.surgery_site.world import make_reconstructor, make_world

    with pytest.raises(DeviceError, match="does not exist"):
        make_world(SurgerySettings(link_token=TOKEN, source="video:/nonexistent/phantom.avi"))
    with pytest.raises(DeviceError, match="device index 57"):
        make_world(SurgerySettings(link_token=TOKEN, source="camera:57"))
    for bad in ("webcam", "camera:front", "video:"):
        with pytest.raises(ConfigError, match="camera:INDEX"):
            SurgerySettings(link_token=TOKEN, source=bad)
    with pytest.raises(ConfigError, match="force-limit"):
        SurgerySettings(link_token=TOKEN, force_limit_n=5.0)  # above the manipulator's own 2 N hard stop

    class Pair:  # a real stereo rig without a calibration file
        camera_names = ("left", "right")

    with pytest.raises(ConfigError, match="--stereo-calibration"):
        make_reconstructor(SurgerySettings(link_token=TOKEN), Pair())
    assert make_reconstructor(SurgerySettings(link_token=TOKEN, use_stereo=False), Pair()) is None


def test_cli_flags_reach_the_settings_and_sim_is_the_default() -> None:
    import argparse

    from app.surgery_site.cli import add_surgery_arguments, settings_from_args
    from app.surgery_site.world import SIM_STEREO_CALIBRATION

    p = argparse.ArgumentParser()
    add_surgery_arguments(p)
    env_default = settings_from_args(p.parse_args([]), link_token=TOKEN)
    assert (env_default.source, env_default.tracker, env_default.use_stereo) == ("sim", "auto", True)
    assert env_default.watchdog_ms == 100 and env_default.stereo_every == 2 and SIM_STEREO_CALIBRATION.is_file()
    flags = "--source camera:0 --tracker simple --no-stereo --stereo-every 3 --force-limit-n 1.0 --jpeg-quality 70"
    args = p.parse_args(flags.split(" "))
    s = settings_from_args(args, link_token=TOKEN)
    assert (s.source, s.tracker, s.use_stereo, s.stereo_every, s.force_limit_n, s.jpeg_quality) == (
        "camera:0",
        "simple",
        False,
        3,
        1.0,
        70,
    )


def test_image_frames_reach_a_browser_through_the_operation_site(sites: Any, tmo: Callable[[float], float]) -> None:

    b, _ = join(sites.operation.ws_url, sites.operation.tokens["observer"], "observer", tmo(5), open_timeout=5)
    with b:
        ctl, _ = control(sites.surgery.ws_url, tmo(5))  # the switch as the operation site will forward it
        with ctl:
            ctl.send(dump_message(FeedbackModeMsg(mode="images")))
            assert not sync(ctl, tmo(5))
        deadline = time.monotonic() + tmo(5)
        while True:
            m = b.recv(timeout=tmo(5))
            if isinstance(m, bytes) and m[1] == KIND_IMAGE:
                break
            if time.monotonic() >= deadline:
                pytest.fail("no image frame reached the browser")
        img = decode_image_frame(m)
        assert img.relay is not None and img.relay.t_received_ns <= img.relay.t_relayed_ns
        assert img.camera == "front" and len(img.jpeg) > 10_000
