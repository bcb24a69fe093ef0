"""The bridge as a component of the real operation site, linked to a real surgery site (simple world)."""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Any

import numpy as np
from websockets.sync.client import connect

from app.igtl.handle import HandleMapping
from app.igtl.header import HEADER_SIZE, RawMessage, split_body, unpack_header
from app.igtl.messages import IgtlMessage, Status, StatusCode, Transform, decode, encode_message
from app.igtl_server.bridge import DEVICE_LINK, DEVICE_TIP, DEVICE_TRACKING, IgtlBridge
from app.protocol.messages import JoinMsg, dump_message


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        assert chunk, "connection closed"
        buf += chunk
    return buf


def _recv(sock: socket.socket) -> tuple[RawMessage, IgtlMessage]:
    h = unpack_header(_recv_exact(sock, HEADER_SIZE))
    raw = split_body(h, _recv_exact(sock, h.body_size))
    return raw, decode(raw)


def test_bridge_in_the_real_operation_site(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    bridge = IgtlBridge(0, handle=HandleMapping(min_interval_ns=0))
    s = surgery()
    o = operation(s, components=(bridge,))
    wait(lambda: o.site.link.up and o.site.latest_hello() is not None, 10, "the link to come up")
    assert "igtl" in o.site.status()["components"]
    with socket.create_connection(("127.0.0.1", bridge.port), timeout=tmo(10)) as sock:
        seen: dict[str, IgtlMessage] = {}
        while DEVICE_LINK not in seen or (DEVICE_TRACKING not in seen and DEVICE_TIP not in seen):
            raw, msg = _recv(sock)
            seen[raw.header.device_name] = msg
        link = seen[DEVICE_LINK]
        assert isinstance(link, Status) and (link.code, link.error_name) == (StatusCode.OK, "up")
        assert s.ws_url in link.text
        # the simple world renders no stereo pair (2D only): no 3D tip, and the tracking status says why
        tracking = seen.get(DEVICE_TRACKING)
        assert DEVICE_TIP not in seen
        assert isinstance(tracking, Status) and (tracking.code, tracking.error_name) == (StatusCode.NOT_FOUND, "no_3d")
        # A tool from PLUS acts for the control holder: refused while nobody holds control (docs/security.md) ...
        before = o.site.commands_forwarded
        sock.sendall(encode_message(Transform(np.eye(4)), "TelecathHandle"))
        raw, refused = _recv(sock)
        seen[raw.header.device_name] = refused
        while not (isinstance(refused, Status) and "control" in refused.text):
            raw, refused = _recv(sock)
            seen[raw.header.device_name] = refused
        assert o.site.commands_forwarded == before
        # ... and forwarded once an instructor (who takes the free rig) has joined.
        with connect(o.ws_url + "/ws", open_timeout=5) as browser:
            browser.send(dump_message(JoinMsg(token=o.tokens["instructor"], name="instructor")))
            wait(lambda: o.site.sessions.registry.sessions()[0].controller is not None, 10, "the instructor")
            sock.sendall(encode_message(Transform(np.eye(4)), "TelecathHandle"))
            wait(lambda: o.site.commands_forwarded > before, 10, "the handle command to reach the surgery site")
        # every message read meanwhile was the 2D-only world's: still no 3D tip was invented
        assert DEVICE_TIP not in seen
