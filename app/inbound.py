"""The receive loop every inbound WebSocket of both sites shares (surgery ``/ws/telemetry`` and
``/ws/control``, operation ``/ws``): JSON text only, each message validated, each bad one answered with an
:class:`~app.protocol.messages.ErrorMsg` (counted per connection) while the connection stays open.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

from pydantic import BaseModel
from starlette.websockets import WebSocket

from app.errors import ProtocolError, SafetyError
from app.protocol.messages import ErrorMsg, PingMsg, PongMsg, dump_message, parse_message

__all__ = ["pong", "serve_inbound"]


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
) -> None:
    """Read messages until the peer closes; ``handle(msg, t_received_ns)`` acts on each valid one and may
    raise :class:`ProtocolError` or :class:`SafetyError` to refuse it. A refusal is answered through
    ``reply`` (a coroutine function or a plain callable such as a fan-out client's ``offer_json``) and
    reported to ``on_refused``. Returns on a clean close; ``WebSocketDisconnect`` / ``RuntimeError`` from a
    lost connection propagate to the caller, which knows what a loss means there."""
    bad = 0
    while True:
        message = await ws.receive()
        t1 = clock_ns()
        if message["type"] == "websocket.disconnect":
            return
        try:
            text = message.get("text")
            if text is None:
                raise ProtocolError(f"binary messages are not accepted on {where}; send JSON text", "binary")
            await handle(parse_message(text, allowed=allowed), t1)
        except (ProtocolError, SafetyError) as exc:
            bad += 1
            on_refused(exc)
            answer = reply(dump_message(ErrorMsg(code=exc.code, detail=str(exc)[:1000], count=bad)))
            if answer is not None:
                await answer
