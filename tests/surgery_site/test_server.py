"""The surgery site against real sockets: auth, hello/chart, telemetry at the frame rate, commands, errors,
the watchdog."""

from __future__ import annotations

import contextlib
import fcntl
import json
import struct
import termios
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection

from app.protocol.messages import ControlMsg, PingMsg, StopMsg, dump_message
from tests.wsutil import bearer_ws, command, drive_until_tip_moves, recv_frame, recv_json, recv_type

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


def test_watchdog_holds_a_moving_catheter(surgery: Callable[..., Any], tmo: Callable[[float], float]) -> None:
    s = surgery(watchdog_ms=150)
    with ws(s.ws_url + "/ws/telemetry") as tel, ws(s.ws_url + "/ws/control") as ctl:
        ctl.send(command(1, 10.0))
        t_sent = time.monotonic()
        ev = recv_type(tel, "event", tmo(5))
        quiet = time.monotonic() - t_sent
        assert ev["kind"] == "hold" and "holding: link stalled" in ev["detail"]
        assert quiet >= 0.14
        st = recv_json(tel, lambda d: d["type"] == "status" and d["state"]["holding"], tmo(5))["state"]
        assert st["armed"] and st["holds"] == 1 and st["holds_last_minute"] == 1 and st["hold_ms"] >= 140
        state = s.site.world.update(time.monotonic_ns())
        assert state.commanded_insert_mm_s == 0 and "watchdog" in state.stopped_reason
        # The next fresh command ends the hold (a release here: no motion); idle at zero it does not fire again.
        ctl.send(command(2, 0.0))
        ev = recv_type(tel, "event", tmo(5))
        assert ev["kind"] == "resume" and "hold ended" in ev["detail"] and s.site.supervisor.armed
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            m = tel.recv(timeout=1)
            assert not (isinstance(m, str) and json.loads(m)["type"] == "event"), m
    assert s.site.watchdog.fired_count == 1


def test_truth_and_health_endpoints(surgery: Callable[..., Any], wait: Callable[..., Any]) -> None:
    s = surgery()
    wait(lambda: s.site.frames > 0, 5, "a first frame")
    truth = httpx.get(s.base_url + "/api/truth", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=5).json()
    assert len(truth["tip_px"]) == 2 and truth["depth_mm"] > 0
    health = httpx.get(s.base_url + "/healthz", timeout=5)
    assert health.status_code == 200 and health.json()["ok"] is True


def test_a_stop_with_a_forged_log_line_in_its_reason_stops_and_logs_one_line(
    surgery: Callable[..., Any], caplog: pytest.LogCaptureFixture, tmo: Callable[[float], float]
) -> None:
    """Issue 15, item 7: the reason used to be able to forge a "safety emergency_stop … (disarmed)" line; the stop
    must still be applied (stopping always wins), its reason on one line."""
    import logging

    caplog.set_level(logging.INFO)
    s = surgery()
    forged = "ok\n2026-12-17 10:00:00,000 W app.surgery_site.server: safety emergency_stop: forged (disarmed)"
    with ws(s.ws_url + "/ws/telemetry") as tel, ws(s.ws_url + "/ws/control") as ctl:
        recv_frame(tel, tmo(5))
        ctl.send(json.dumps({"v": 1, "type": "stop", "seq": 0, "reason": forged}))
        ev = recv_type(tel, "event", tmo(5))
    assert ev["kind"] == "stop" and "\n" not in ev["detail"]
    assert not [line for line in caplog.text.splitlines() if line.startswith("2026-12-17 10:00:00")]
    assert not [r for r in caplog.records if "\n" in r.getMessage()]


def unacked_bytes(conn: ClientConnection) -> int:
    """Bytes this connection sent that the peer's kernel has not acknowledged yet (Linux ``TIOCOUTQ``): 0 once
    everything sent sits in the server's receive buffer."""
    out = fcntl.ioctl(conn.socket.fileno(), termios.TIOCOUTQ, b"\0\0\0\0")
    return int(struct.unpack("i", out)[0])


@contextlib.contextmanager
def loop_held(site: Any, timeout: float) -> Iterator[None]:
    """Hold the surgery site's event loop (a callback blocks it on an event) so that what the test sends meanwhile
    waits unread in the socket, as behind a busy loop; released on exit. Synchronised by events, not sleeps."""
    loop = site._capture.loop
    entered, release = threading.Event(), threading.Event()

    def hold() -> None:
        entered.set()
        release.wait(timeout)

    loop.call_soon_threadsafe(hold)
    assert entered.wait(timeout), "the surgery site's loop did not take the hold"
    try:
        yield
    finally:
        release.set()


@pytest.mark.parametrize("urgent", ["stop", "emergency_stop"])
def test_a_stop_behind_queued_commands_is_applied_first(
    surgery: Callable[..., Any], tmo: Callable[[float], float], wait: Callable[..., Any], urgent: str
) -> None:
    """Issue 15, item 1 (the surgery site's side): a stop, or an emergency stop, that arrives behind a backlog of
    commands (the site's loop was busy) is applied before them; the commands ahead of it are moot and never
    applied (applied after the stop they would restart motion), and an ``arm`` ahead of an emergency stop must
    not re-arm the rig after it (ahead of a plain stop it is kept, after the stop: armed and at rest, as sent).
    The backlog reaches the server's socket while its loop is held, so it is read at once: without stops first
    all 100 commands would be applied before the stop."""
    s = surgery()
    site = s.site
    with ws(s.ws_url + "/ws/control") as ctl:
        assert json.loads(ctl.recv(timeout=tmo(5)))["type"] == "status"
        applied0, events0 = site.gate.commands, len(site.stops)
        with loop_held(site, tmo(10)):
            for seq in range(1, 51):
                ctl.send(command(seq, 5.0))
            ctl.send(dump_message(ControlMsg(action="arm")))
            for seq in range(51, 101):
                ctl.send(command(seq, 5.0))
            ctl.send(
                dump_message(StopMsg(seq=0, reason="backlog stop"))
                if urgent == "stop"
                else dump_message(ControlMsg(action="emergency_stop", by="test"))
            )
            ctl.send(dump_message(PingMsg(id=9, t0_ns=0)))
            wait(lambda: unacked_bytes(ctl) == 0, 5, "the backlog in the server's receive buffer")
        while (m := json.loads(ctl.recv(timeout=tmo(5))))["type"] != "pong":  # everything sent has been handled
            assert m["type"] != "error", m
        applied = site.gate.commands - applied0
        kinds = [e.kind for e in site.stops[events0:]]
        print(f"\n{urgent} behind 100 commands and an arm: {site.superseded} overtaken, {applied} applied, {kinds}")
        assert (site.superseded, applied) == (100, 0)
        assert kinds == (["stop", "arm"] if urgent == "stop" else ["emergency_stop"]), kinds
        assert site.world.update(time.monotonic_ns()).commanded_insert_mm_s == 0.0
        assert site.supervisor.armed is (urgent == "stop")  # the arm before an emergency stop did not re-arm
        assert site.status().superseded_commands == 100
