"""The operation site's link against a surgery site that misbehaves: an unparseable message, a bad binary frame,
pongs that never come. The peer is a real WebSocket server on a loopback port standing in for the surgery site
(the real one never sends garbage, so it cannot be made to); the operation site under test is the real one."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import Server, ServerConnection, serve

from app.protocol.messages import HelloMsg, dump_message
from app.protocol.telemetry import Telemetry, encode_telemetry


class Peer:
    """Stands in for the surgery site: on ``/ws/telemetry`` sends hello, garbage text, a bad binary frame and a
    good one, then holds the socket; on ``/ws/control`` counts the pings and answers none."""

    def __init__(self) -> None:
        self.pings = 0
        self.server: Server = serve(self._handle, "127.0.0.1", 0)
        self.thread = threading.Thread(target=self.server.serve_forever, name="peer-surgery-site", daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.server.socket.getsockname()[1]}"

    def _handle(self, conn: ServerConnection) -> None:
        assert conn.request is not None
        try:
            if conn.request.path == "/ws/telemetry":
                conn.send(dump_message(HelloMsg(site="surgery", image_size=(640, 480), fps=30.0)))
                conn.send("{this is not json")
                conn.send(b"\x00\x01 not a telemetry frame")
                t = time.monotonic_ns()
                conn.send(encode_telemetry(Telemetry(7, t, t, t, (10.0, 20.0), 0.0, False)))
            for msg in conn:
                if '"ping"' in str(msg):
                    self.pings += 1
        except ConnectionClosed:
            pass

    def close(self) -> None:
        self.server.shutdown()
        self.thread.join(10)


@pytest.fixture
def peer() -> Iterator[Peer]:
    p = Peer()
    try:
        yield p
    finally:
        p.close()


def test_garbage_from_the_surgery_site_is_counted_and_the_link_survives(
    peer: Peer, operation: Callable[..., Any], wait: Callable[..., Any]
) -> None:
    o = operation(peer.url)
    wait(lambda: o.site.frames_relayed == 1, 10, "the good frame after the garbage to be relayed")
    assert o.site.link.up and o.site.link.connects == 1  # never dropped
    assert o.site.link.bad_messages == 1  # the unparseable text
    assert o.site.bad_frames == 1  # the bad binary frame
    assert o.site.latest is not None and o.site.latest.frame_id == 7


def test_unanswered_pings_are_pruned(peer: Peer, operation: Callable[..., Any], wait: Callable[..., Any]) -> None:
    o = operation(peer.url, ping_interval_s=0.005)
    wait(lambda: peer.pings > 100, 30, "a hundred unanswered pings")
    assert o.site.link.up
    # the link remembers at most the newest 64 pings it is waiting for, not every one it ever sent
    assert 0 < len(o.site.link._pings) <= 64
    assert not o.site.link.clock.synced  # no pong, no clock sample
