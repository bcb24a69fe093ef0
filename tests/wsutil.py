"""WebSocket helpers shared by the integration tests (real servers, real sockets, sync ``websockets`` client).

One version of what several test files had written again: opening a socket, joining an operation-site
session, reading the next JSON message that matches, reading the next telemetry frame, building a command.

Timeouts are passed in by the caller, already scaled (``tmo(5)`` / :func:`tests.conftest.scaled`) where the
test scales them; ``open_timeout`` defaults to the unscaled 5 s every copy used.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import pytest
from websockets.sync.client import ClientConnection, connect

from app.protocol.image_frame import KIND_IMAGE
from app.protocol.messages import CommandMsg, JoinMsg, dump_message
from app.protocol.telemetry import Telemetry, decode_telemetry

__all__ = [
    "OPEN_TIMEOUT_S",
    "bearer_ws",
    "command",
    "drive_until_tip_moves",
    "join",
    "open_joined",
    "recv_frame",
    "recv_json",
    "recv_type",
]

OPEN_TIMEOUT_S = 5.0  # the opening handshake's limit in every original copy (not scaled there either)
_MAX_QUEUE_DEFAULT = 16  # websockets' own default: a client that stops reading pushes back on the server


def bearer_ws(url: str, token: str | None, open_timeout: float = OPEN_TIMEOUT_S) -> ClientConnection:
    """Open a surgery-site socket (``/ws/telemetry`` or ``/ws/control``) with ``Authorization: Bearer token``;
    ``token=None`` sends no header (to test the refusal)."""
    headers = {"Authorization": f"Bearer {token}"} if token is not None else {}
    return connect(url, additional_headers=headers, compression=None, open_timeout=open_timeout)


def open_joined(
    ws_url: str,
    token: str,
    name: str,
    open_timeout: float = OPEN_TIMEOUT_S,
    max_queue: int | None = _MAX_QUEUE_DEFAULT,
) -> ClientConnection:
    """A browser stand-in on the operation site's ``/ws`` that has sent its join (invitation ``token``) and
    has read nothing yet. The connection is a context manager (closes on exit).

    ``max_queue=None``: never stop reading from the socket, so a stand-in that stops calling ``recv`` still
    reads the closing handshake at the end (the default, 16, lets a slow reader push back on the server)."""
    c = connect(ws_url + "/ws", compression=None, open_timeout=open_timeout, max_queue=max_queue)
    c.send(dump_message(JoinMsg(token=token, name=name)))
    return c


def join(
    ws_url: str,
    token: str,
    name: str,
    timeout: float,
    open_timeout: float | None = None,
    max_queue: int | None = _MAX_QUEUE_DEFAULT,
) -> tuple[ClientConnection, dict[str, Any]]:
    """:func:`open_joined`, then wait up to ``timeout`` for the ``welcome``; returns the connection and the
    welcome. ``open_timeout`` defaults to ``timeout``."""
    c = open_joined(ws_url, token, name, timeout if open_timeout is None else open_timeout, max_queue)
    return c, recv_type(c, "welcome", timeout)


def recv_json(
    c: ClientConnection,
    pred: Callable[[dict[str, Any]], bool],
    timeout: float,
    what: str = "expected message",
) -> dict[str, Any]:
    """The next JSON text message for which ``pred`` holds, within ``timeout`` seconds in all; binary frames
    and other messages are skipped. Fails the test (AssertionError, or TimeoutError from ``recv``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = c.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(m, str):
            d: dict[str, Any] = json.loads(m)
            if pred(d):
                return d
    raise AssertionError(f"{what} did not arrive within {timeout:.1f} s")


def recv_type(c: ClientConnection, kind: str, timeout: float) -> dict[str, Any]:
    """The next JSON message whose ``type`` is ``kind`` (see :func:`recv_json`)."""
    return recv_json(c, lambda d: d["type"] == kind, timeout, what=f"a {kind!r} message")


def recv_frame(c: ClientConnection, timeout: float, skip_images: bool = False) -> Telemetry:
    """The next binary telemetry frame, decoded, within ``timeout`` seconds in all; text messages are skipped.

    Every other binary message must decode as telemetry (a ``ProtocolError`` fails the test), except image
    frames when ``skip_images`` (a stream that may carry JPEG feedback frames as well)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = c.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(m, bytes) and not (skip_images and m[1] == KIND_IMAGE):
            return decode_telemetry(m)
    raise AssertionError(f"no telemetry frame within {timeout:.1f} s")


def command(seq: int, insert: float, rotate: float = 0.0, deadman: bool = True) -> str:
    """A ``command`` message (mm/s, deg/s) stamped with this process's monotonic clock, as JSON text."""
    return dump_message(
        CommandMsg(
            seq=seq,
            insert_mm_s=insert,
            rotate_deg_s=rotate,
            t_client_ns=time.monotonic_ns(),
            deadman=deadman,
        )
    )


def drive_until_tip_moves(
    ctl: ClientConnection, tel: ClientConnection, start: Telemetry, px: float, timeout: float
) -> tuple[Telemetry, int]:
    """Insert at 15 mm/s (commands seq 1, 2, ... on ``ctl``), one command per frame read from ``tel`` (the
    stream paces the loop), until the 2D tip is ``px`` pixels right of ``start``; fails after ``timeout``.
    ``ctl`` and ``tel`` may be the same socket (a browser on the operation site). Returns the frame that
    showed it and the last sequence number sent."""
    frame, seq = start, 0
    deadline = time.monotonic() + timeout
    while True:
        assert frame.tip_px is not None and start.tip_px is not None, "a frame without a 2D tip"
        if frame.tip_px[0] >= start.tip_px[0] + px:
            return frame, seq
        if time.monotonic() >= deadline:
            pytest.fail("the tip did not advance")
        seq += 1
        ctl.send(command(seq, 15.0))
        frame = recv_frame(tel, timeout)
