"""The operation site against a real surgery site: relay with RELAY section, commands forwarded, browser
clock sync, malformed input answered, reconnection after a surgery-site restart, slow browsers isolated."""

from __future__ import annotations

import base64
import json
import os
import socket
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from websockets.sync.client import ClientConnection

from app.interfaces import Frame, Shape3D
from app.protocol.messages import JoinMsg, PingMsg, dump_message
from app.protocol.telemetry import decode_telemetry
from app.surgery_site.simple_world import SimpleWorld
from tests.wsutil import command, drive_until_tip_moves, open_joined, recv_frame, recv_json


def browser_ws(served: Any, role: str = "instructor") -> ClientConnection:
    """A browser stand-in that has joined the site's test session (a context manager; reads nothing yet)."""
    return open_joined(served.ws_url, served.tokens[role], f"test-{role}")


def test_browser_gets_state_and_relayed_frames(sites: Any, tmo: Callable[[float], float]) -> None:
    with browser_ws(sites.operation) as b:
        first = [json.loads(b.recv(timeout=tmo(5))) for _ in range(3)]
        assert [m["type"] for m in first] == ["link", "hello", "chart"]
        assert first[0]["state"] == "up"
        f = recv_frame(b, tmo(5))
        r = f.relay
        assert r is not None and r.offset_error_ns >= 0
        assert f.t_sent_ns <= r.t_received_ns - r.offset_ns + 2 * r.offset_error_ns + 1_000_000
        assert r.t_received_ns <= r.t_relayed_ns
        # Same machine, same monotonic clock: the estimated offset is ~0 within its error bound (plus slack).
        assert abs(r.offset_ns) <= r.offset_error_ns + 2_000_000


def test_command_from_browser_moves_catheter(sites: Any, tmo: Callable[[float], float]) -> None:
    world = sites.surgery.site.world
    with browser_ws(sites.operation) as b:
        start = recv_frame(b, tmo(5))
        frame, _ = drive_until_tip_moves(b, b, start, 20, tmo(5))
        assert frame.manip.depth_mm > start.manip.depth_mm + 3
        assert world.truth()["depth_mm"] > start.manip.depth_mm + 3
    assert sites.operation.site.commands_forwarded >= 1


def test_forwarded_commands_carry_the_surgery_clock_not_the_browsers_stamp(
    sites: Any, tmo: Callable[[float], float], wait: Callable[..., Any]
) -> None:
    """The surgery site's freshness rule reads ``t_forwarded_ns``: the operation site sets it (its synced
    estimate of the surgery clock) over whatever a browser sent; an ancient stamp from a browser would have the
    command dropped as late, a future one would make every command look fresh."""
    gate = sites.surgery.site.gate
    wait(lambda: sites.operation.site.link.clock.synced, 10, "the site link's clock sync")
    with browser_ws(sites.operation) as b:
        recv_frame(b, tmo(5))
        for seq, stamp in enumerate((1, 2**62), start=1):
            n = gate.commands
            msg = json.loads(command(seq, 2.0))
            b.send(json.dumps(msg | {"t_forwarded_ns": stamp}))
            wait(lambda n=n: gate.commands > n, 5, "the command to be applied")
            # One machine, one monotonic clock: the age is the loopback hop (within the offset's error bound).
            err = sites.operation.site.link.clock.error_ns or 0
            age = gate.last_age_ns
            assert age is not None and -err - 1_000_000 <= age < 50_000_000, (age, err)
        b.send(command(3, 0.0, deadman=False))
    assert gate.late == 0


def test_browser_ping_pong_uses_operation_clock(sites: Any, tmo: Callable[[float], float]) -> None:
    with browser_ws(sites.operation) as b:
        t0 = time.monotonic_ns()
        b.send(dump_message(PingMsg(id=3, t0_ns=t0)))
        pong = recv_json(b, lambda d: d["type"] == "pong", tmo(5))
        t3 = time.monotonic_ns()
        assert pong["id"] == 3 and pong["t0_ns"] == t0
        assert t0 <= pong["t1_ns"] <= pong["t2_ns"] <= t3  # one process: one monotonic clock


def test_malformed_browser_messages_answered_and_socket_kept(sites: Any, tmo: Callable[[float], float]) -> None:
    bad = [
        "[]",
        '{"type": "nope"}',
        '{"type": "command", "v": 1, "seq": 1, "insert_mm_s": "fast", "rotate_deg_s": 0, "t_client_ns": 0}',
        '{"type": "hello", "v": 1, "site": "surgery", "image_size": [1, 1], "fps": 1}',
        b"\x00" * 50,
    ]
    codes = []
    with browser_ws(sites.operation) as b:
        for n, text in enumerate(bad, 1):
            b.send(text)
            err = recv_json(b, lambda d: d["type"] == "error", tmo(5))
            assert err["count"] == n and err["detail"]
            codes.append(err["code"])
        assert recv_frame(b, tmo(5)) is not None  # the stream goes on
    assert codes == ["bad_json", "unknown_type", "invalid", "not_allowed", "binary"]
    assert sites.operation.site.link.up


def test_reconnects_after_surgery_site_restart(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    s1 = surgery()
    port = s1.port
    o = operation(s1)
    wait(lambda: o.site.link.up, 10, "the link to come up")
    with browser_ws(o) as b:
        recv_frame(b, tmo(5))
        s1.stop()
        recv_json(b, lambda d: d["type"] == "link" and d["state"] == "down", tmo(5))
        s2 = surgery(port=port)
        recv_json(b, lambda d: d["type"] == "link" and d["state"] == "up", tmo(10))
        f = recv_frame(b, tmo(5))
        assert f.relay is not None
    assert o.site.link.connects == 2
    s2.stop()


class BigShapeWorld(SimpleWorld):
    """The simple world with (tiny) stereo images, so the pipeline sends a large SHAPE section every frame."""

    def grab(self, now_ns: int) -> Frame:
        f = super().grab(now_ns)
        tiny = np.zeros((2, 2), np.uint8)
        return Frame(f.frame_id, f.t_capture_ns, {**f.images, "left": tiny, "right": tiny}, f.truth)


class BigShape:
    """A fake reconstructor returning 4000 points (24 kB per frame at the wire's int16 quantisation)."""

    def reconstruct(self, left: Any, right: Any) -> Shape3D:
        pts = np.column_stack([np.linspace(0, 100, 4000), np.zeros(4000), np.full(4000, 300.0)])
        return Shape3D(points_mm=pts, tip_mm=(100.0, 0.0, 300.0))


def _masked_text_frame(text: str) -> bytes:
    """One client-to-server WebSocket text frame (RFC 6455: clients mask)."""
    payload = text.encode()
    mask = os.urandom(4)
    n = len(payload)
    head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + n.to_bytes(2, "big"))
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def _stalled_client(port: int, token: str) -> socket.socket:
    """A WebSocket client that completes the handshake, joins, and then never reads (tiny receive buffer)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    assert b"101" in s.recv(12)
    s.sendall(_masked_text_frame(dump_message(JoinMsg(token=token, name="stalled"))))
    return s


def test_stalled_browser_does_not_delay_another(
    serve: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    from app.surgery_site.server import create_app
    from app.surgery_site.settings import SurgerySettings
    from app.surgery_site.world import make_tracker

    # 90 fps x 24 kB fills the stalled socket's kernel buffers (up to 4 MB here) within a few seconds.
    # Every frame carries the big shape (the stereo step runs on every 2nd frame by default).
    settings = SurgerySettings(link_token="test-link-token-0123456789", port=0, fps=90, stereo_every=1)
    world = BigShapeWorld(fps=90, now_ns=time.monotonic_ns())
    s = serve(create_app(settings, world, make_tracker(settings, world), BigShape()))
    o = operation(s)
    wait(lambda: o.site.link.up, 10, "the link to come up")
    stalled = _stalled_client(o.port, o.tokens["observer"])

    def stalled_dropped() -> int:
        return max((c.dropped_frames for c in o.site.fanout.clients), default=0)

    try:
        with browser_ws(o) as b:
            f = recv_frame(b, tmo(5))
            assert f.shape is not None and len(f.shape.q) == 4000
            delays, ids = [], []
            t_stalled = None
            t_give_up = time.monotonic() + tmo(20)
            # Keep reading until the stalled client has been skipping frames for a full second.
            while t_stalled is None or time.monotonic() < t_stalled + 1.0:
                if time.monotonic() >= t_give_up:
                    pytest.fail("the stalled client never stalled: the test proves nothing")
                m = b.recv(timeout=tmo(2))
                if not isinstance(m, bytes):
                    continue
                t = time.monotonic_ns()
                f = decode_telemetry(m)
                if t_stalled is None and stalled_dropped() > 10:
                    t_stalled = time.monotonic()
                if t_stalled is not None:
                    delays.append((t - f.t_capture_ns) / 1e6)
                    ids.append(f.frame_id)
        # Relative to what the surgery site produced meanwhile, so a loaded CI machine (fewer than 90 fps) passes
        # and a live client held up by the stalled one (which got none of these frames) fails.
        span = ids[-1] - ids[0] + 1
        assert len(ids) >= 0.5 * span, f"the live browser got {len(ids)} of {span} frames while the other stalled"
        assert float(np.median(delays)) < 100 * tmo(1), f"median delay {np.median(delays):.1f} ms"
    finally:
        stalled.close()
