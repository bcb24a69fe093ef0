"""The receive loop every inbound WebSocket of both sites shares (surgery ``/ws/telemetry`` and
``/ws/control``, operation ``/ws``): JSON text only, each message validated, each bad one answered with an
:class:`~app.protocol.messages.ErrorMsg` (counted per connection) while the connection stays open.

With ``stops_first`` (the operation site's ``/ws``, the surgery site's ``/ws/control``) a reader task takes
messages off the socket as they come and a stop (``stop``, or ``control`` ``emergency_stop``) waiting behind
others is handled before them: the commands queued ahead of it are moot (a stop overrides them; applied after it
they would restart the motion) and are handed to ``on_superseded`` instead of ``handle``; so is an ``arm`` queued
ahead of an emergency stop (handled after it, it would re-arm the rig the emergency stop disarmed). Every other
message keeps its order. Stopping always wins, even behind a burst.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any

from pydantic import BaseModel
from starlette.websockets import WebSocket

from app.errors import ProtocolError, SafetyError
from app.protocol.messages import (
    CommandMsg,
    ControlMsg,
    ErrorMsg,
    PingMsg,
    PongMsg,
    StopMsg,
    dump_message,
    parse_message,
)

__all__ = ["pong", "serve_inbound"]

MAX_READ_AHEAD = 256  # messages taken off the socket but not handled yet (beyond it: stop reading, back-pressure)
MAX_READ_AHEAD_BYTES = 4 << 20  # and their bytes: a burst of 1 MiB messages must not pile up in memory


def pong(msg: PingMsg, t1_ns: int, t2_ns: int) -> str:
    """The clock-sync answer to ``msg`` received at ``t1_ns`` and sent at ``t2_ns`` (this site's clock)."""
    return dump_message(PongMsg(id=msg.id, t0_ns=msg.t0_ns, t1_ns=t1_ns, t2_ns=t2_ns))


async def serve_inbound(
    ws: WebSocket,
    *,
    where: str,
    allowed: tuple[type[BaseModel], ...],
    handle: Callable[[Any, int], Awaitable[None]],
    reply: Callable[[str], Awaitable[None] | None],
    clock_ns: Callable[[], int],
    on_refused: Callable[[ProtocolError | SafetyError], None] = lambda exc: None,
    stops_first: bool = False,
    on_superseded: Callable[[list[CommandMsg | ControlMsg], int], None] = lambda msgs, t: None,
) -> None:
    """Read messages until the peer closes; ``handle(msg, t_received_ns)`` acts on each valid one and may
    raise :class:`ProtocolError` or :class:`SafetyError` to refuse it. A refusal is answered through
    ``reply`` (a coroutine function or a plain callable such as a fan-out client's ``offer_json``) and
    reported to ``on_refused``. Returns on a clean close; ``WebSocketDisconnect`` / ``RuntimeError`` from a
    lost connection propagate to the caller, which knows what a loss means there. ``stops_first``: see the
    module docstring."""
    bad = 0

    async def one(message: dict[str, Any], t1: int, parsed: Any = None) -> None:
        nonlocal bad
        try:
            text = message.get("text")
            if text is None:
                raise ProtocolError(f"binary messages are not accepted on {where}; send JSON text", "binary")
            await handle(parsed if parsed is not None else parse_message(text, allowed=allowed), t1)
        except (ProtocolError, SafetyError) as exc:
            bad += 1
            on_refused(exc)
            answer = reply(dump_message(ErrorMsg(code=exc.code, detail=str(exc)[:1000], count=bad)))
            if answer is not None:
                await answer

    if not stops_first:
        while True:
            message = await ws.receive()
            t1 = clock_ns()
            if message["type"] == "websocket.disconnect":
                return
            await one(message, t1)

    ahead = _ReadAhead(ws, clock_ns, allowed)
    reader = asyncio.create_task(ahead.read(), name=f"read-ahead {where}")
    try:
        while True:
            message, t1, stop, superseded = await ahead.next()
            if superseded:
                on_superseded(superseded, t1)
            if message["type"] == "websocket.disconnect":
                return
            await one(message, t1, stop)
    finally:
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await reader


def _as(text: str | None, kind: type[Any]) -> Any:
    """``text`` parsed as a ``kind`` message, or None (cheap test first: most messages are not stops)."""
    if text is None or f'"{kind.model_fields["type"].default}"' not in text:
        return None
    try:
        return parse_message(text, allowed=(kind,))
    except ProtocolError:
        return None


Urgent = StopMsg | ControlMsg  # a stop, or a control emergency_stop


def _urgent(text: str | None, allowed: tuple[type[BaseModel], ...]) -> Urgent | None:
    """``text`` as a stop or an emergency stop this socket accepts, else None."""
    if StopMsg in allowed and (stop := _as(text, StopMsg)) is not None:
        return stop  # type: ignore[no-any-return]
    if ControlMsg in allowed and text is not None and '"emergency_stop"' in text:
        ctl = _as(text, ControlMsg)
        if ctl is not None and ctl.action == "emergency_stop":
            return ctl  # type: ignore[no-any-return]
    return None


def _moot(item_text: str | None, urgent: Urgent) -> CommandMsg | ControlMsg | None:
    """What a message queued ahead of ``urgent`` is, if that makes it moot: a command (any stop overrides it), an
    ``arm`` (an emergency stop disarms; arming after it would undo it). None: it keeps its order."""
    if (cmd := _as(item_text, CommandMsg)) is not None:
        return cmd  # type: ignore[no-any-return]
    if isinstance(urgent, ControlMsg) and (ctl := _as(item_text, ControlMsg)) is not None and ctl.action == "arm":
        return ctl  # type: ignore[no-any-return]
    return None


def _size(message: dict[str, Any]) -> int:
    data = message.get("text") or message.get("bytes") or b""
    return len(data)


class _ReadAhead:
    """Messages taken off the socket as they arrive; :meth:`next` hands out a waiting stop first."""

    def __init__(self, ws: WebSocket, clock_ns: Callable[[], int], allowed: tuple[type[BaseModel], ...]) -> None:
        self.ws, self.clock_ns, self.allowed = ws, clock_ns, allowed
        self.queue: deque[tuple[dict[str, Any], int, Urgent | None]] = deque()
        self.stops = 0  # stops waiting in the queue
        self.bytes = 0  # bytes waiting in the queue
        self.changed = asyncio.Event()
        self.error: BaseException | None = None

    async def read(self) -> None:
        try:
            while True:
                while len(self.queue) >= MAX_READ_AHEAD or self.bytes >= MAX_READ_AHEAD_BYTES:
                    self.changed.clear()
                    await self.changed.wait()
                message = await self.ws.receive()
                stop = _urgent(message.get("text"), self.allowed)
                self.queue.append((message, self.clock_ns(), stop))
                self.stops += stop is not None
                self.bytes += _size(message)
                self.changed.set()
                if message["type"] == "websocket.disconnect":
                    return
        except Exception as exc:  # the connection was lost: the handler loop re-raises it in order
            self.error = exc
            self.changed.set()

    async def next(self) -> tuple[dict[str, Any], int, Urgent | None, list[CommandMsg | ControlMsg]]:
        while not self.queue:
            if self.error is not None:
                raise self.error
            self.changed.clear()
            await self.changed.wait()
        superseded: list[CommandMsg | ControlMsg] = []
        if self.stops and self.queue[0][2] is None:
            # A stop waits behind other messages: it goes first; what it makes moot is dropped.
            urgent = next(item[2] for item in self.queue if item[2] is not None)
            kept: deque[tuple[dict[str, Any], int, Urgent | None]] = deque()
            while self.queue[0][2] is None:
                item = self.queue.popleft()
                if (moot := _moot(item[0].get("text"), urgent)) is not None:
                    superseded.append(moot)
                    self.bytes -= _size(item[0])
                else:
                    kept.append(item)
            stop_item = self.queue.popleft()
            self.queue.extendleft(reversed(kept))
        else:
            stop_item = self.queue.popleft()
        self.stops -= stop_item[2] is not None
        self.bytes -= _size(stop_item[0])
        self.changed.set()  # room for the reader
        return stop_item[0], stop_item[1], stop_item[2], superseded
