"""The surgery site against real sockets: auth, hello/chart, telemetry at the frame rate, commands, errors,
the watchdog."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection

from app.protocol.messages import PingMsg, StopMsg, dump_message
from tests.wsutil import bearer_ws, command, drive_until_tip_moves, recv_frame, recv_type

TOKEN = "test-link-token-0123456789"


def ws(url: str, token: str | None = TOKEN) -> ClientConnection:
    return bearer_ws(url, token)


@pytest.mark.parametrize("token", [None, "wrong-token-0123456789"])
@pytest.mark.parametrize("path", ["/ws/telemetry", "/ws/control"])
def test_wrong_or_missing_token_is_refused(surgery: Callable[..., Any], token: str | None, path: str) -> None:
    s = surgery()
    with ws(s.ws_url + path, token) as c, pytest.raises(ConnectionClosed) as info:
        c.recv(timeout=5)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1008
    assert "token" in info.value.rcvd.reason


def test_hello_chart_then_telemetry_at_frame_rate(surgery: Callable[..., Any], tmo: Callable[[float], float]) -> None:
    s = surgery()
    with ws(s.ws_url + "/ws/telemetry") as c:
        hello = json.loads(c.recv(timeout=tmo(5)))
        chart = json.loads(c.recv(timeout=tmo(5)))
        assert hello["type"] == "hello" and hello["site"] == "surgery" and hello["image_size"] == [640, 480]
        assert hello["cameras"] == ["front"] and hello["limits"]["max_insert_mm_s"] == 20.0
        assert hello["phantom"] == "simple-2d"
        assert chart["type"] == "chart" and chart["width"] == 640 and len(chart["png_b64"]) > 1000
        frames = [recv_frame(c, tmo(5)) for _ in range(31)]
    ids = [f.frame_id for f in frames]
    assert ids == sorted(ids)
    span_s = (frames[-1].t_capture_ns - frames[0].t_capture_ns) / 1e9
    # never faster than 30 fps (a busy machine can only make it slower: the rate itself is bench/surgery_site.py's)
    assert span_s > 0.8 * (ids[-1] - ids[0]) / 30, f"{ids[-1] - ids[0]} frame intervals took {span_s:.2f} s"
    f = frames[-1]
    assert f.tip_px is not None and f.manip is not None and f.stages is not None and f.force_n is not None
    assert f.t_capture_ns <= f.t_processed_ns <= f.t_sent_ns


def test_command_moves_catheter_and_telemetry_shows_it(
    surgery: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    s = surgery()
    with ws(s.ws_url + "/ws/telemetry") as tel, ws(s.ws_url + "/ws/control") as ctl:
        start = recv_frame(tel, tmo(5))
        frame, seq = drive_until_tip_moves(ctl, tel, start, 20, tmo(5))
        assert frame.manip.depth_mm > start.manip.depth_mm + 3
        assert frame.manip.last_command_seq >= 1 and frame.moving
        truth = s.site.world.truth()
        assert abs(truth["tip_px"][0] - frame.tip_px[0]) < 15  # within a frame of motion
        ctl.send(dump_message(StopMsg(seq=seq + 1)))
        ev = recv_type(tel, "event", tmo(5))
        assert ev["kind"] == "stop"


@pytest.mark.parametrize(
    ("text", "code"),
    [
        ("{not json", "bad_json"),
        ('{"type": "teleport", "v": 1}', "unknown_type"),
        ('{"type": "command", "v": 2, "seq": 1, "insert_mm_s": 1, "rotate_deg_s": 0, "t_client_ns": 0}', "bad_version"),
        ('{"type": "command", "v": 1, "seq": "one", "insert_mm_s": 1, "rotate_deg_s": 0, "t_client_ns": 0}', "invalid"),
        ('{"type": "command", "v": 1, "seq": -1, "insert_mm_s": 1, "rotate_deg_s": 0, "t_client_ns": 0}', "invalid"),
        ('{"type": "command", "v": 1, "seq": 1, "insert_mm_s": 1e9, "rotate_deg_s": 0, "t_client_ns": 0}', "invalid"),
        ('{"type": "command", "v": 1, "seq": 1, "insert_mm_s": 50, "rotate_deg_s": 0, "t_client_ns": 0}', "refused"),
        ('{"type": "hello", "v": 1, "site": "surgery", "image_size": [1, 1], "fps": 1}', "not_allowed"),
        (b"\x01\x01", "binary"),
    ],
)
def test_malformed_control_messages_are_answered_and_link_survives(
    surgery: Callable[..., Any], text: str | bytes, code: str
) -> None:
    s = surgery()
    with ws(s.ws_url + "/ws/control") as ctl:
        first = json.loads(ctl.recv(timeout=5))
        assert first["type"] == "status" and first["state"]["armed"] is True
        for n in (1, 2):
            ctl.send(text)
            err = json.loads(ctl.recv(timeout=5))
            assert err["type"] == "error" and err["code"] == code and err["count"] == n
            assert err["detail"]
        ctl.send(dump_message(PingMsg(id=7, t0_ns=time.monotonic_ns())))
        pong = json.loads(ctl.recv(timeout=5))
        assert pong["type"] == "pong" and pong["id"] == 7 and pong["t1_ns"] <= pong["t2_ns"]
    assert s.site.bad_messages == 2


def test_watchdog_stops_a_moving_catheter(surgery: Callable[..., Any], tmo: Callable[[float], float]) -> None:
    s = surgery(watchdog_ms=150)
    with ws(s.ws_url + "/ws/telemetry") as tel, ws(s.ws_url + "/ws/control") as ctl:
        ctl.send(command(1, 10.0))
        t_sent = time.monotonic()
        ev = recv_type(tel, "event", tmo(5))
        quiet = time.monotonic() - t_sent
        assert ev["kind"] == "watchdog_stop" and "no command" in ev["detail"]
        assert quiet >= 0.14
        state = s.site.world.update(time.monotonic_ns())
        assert state.commanded_insert_mm_s == 0 and "watchdog" in state.stopped_reason
        # Re-armed by the next command; idle at zero speed it does not fire again.
        ctl.send(command(2, 0.0))
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            m = tel.recv(timeout=1)
            assert not (isinstance(m, str) and json.loads(m)["type"] == "event"), m
    assert s.site.watchdog.fired_count == 1


def test_truth_and_health_endpoints(surgery: Callable[..., Any], wait: Callable[..., Any]) -> None:
    s = surgery()
    wait(lambda: s.site.frames > 0, 5, "a first frame")
    truth = httpx.get(s.base_url + "/api/truth", timeout=5).json()
    assert len(truth["tip_px"]) == 2 and truth["depth_mm"] > 0
    health = httpx.get(s.base_url + "/healthz", timeout=5)
    assert health.status_code == 200 and health.json()["ok"] is True
