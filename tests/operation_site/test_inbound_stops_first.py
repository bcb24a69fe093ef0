"""``serve_inbound(stops_first=True)``: a stop waiting behind a burst of the same peer's messages is handled
first; the commands ahead of it are handed over as superseded (never handled), everything else keeps its order
(issue 15, item 1). The socket here is a stand-in that has every message ready at once, i.e. a burst that
arrived faster than it is handled; tests/sessions/test_stop_wins.py drives the real one."""

from __future__ import annotations

import asyncio
from typing import Any

from app.inbound import serve_inbound
from app.protocol.messages import CommandMsg, PingMsg, StopMsg, dump_message


class BurstSocket:
    """Has ``texts`` ready, then the disconnect."""

    def __init__(self, texts: list[str]) -> None:
        self.items: list[dict[str, Any]] = [{"type": "websocket.receive", "text": t} for t in texts]
        self.items.append({"type": "websocket.disconnect", "code": 1000})

    async def receive(self) -> dict[str, Any]:
        return self.items.pop(0)


def cmd(seq: int) -> str:
    return dump_message(CommandMsg(seq=seq, insert_mm_s=10.0, rotate_deg_s=0.0, t_client_ns=0))


def test_a_stop_behind_a_burst_goes_first_and_the_commands_before_it_are_superseded() -> None:
    texts = [cmd(i) for i in range(1, 51)] + [dump_message(PingMsg(id=1, t0_ns=0)), "{bad json", cmd(51)]
    texts += [dump_message(StopMsg(seq=52, reason="stop now")), cmd(53)]
    handled: list[Any] = []
    superseded: list[int] = []
    replies: list[str] = []

    async def handle(msg: Any, t1: int) -> None:
        handled.append(msg)

    async def main() -> None:
        await serve_inbound(
            BurstSocket(texts),  # type: ignore[arg-type]
            where="/ws",
            allowed=(CommandMsg, StopMsg, PingMsg),
            handle=handle,
            reply=replies.append,
            clock_ns=lambda: 0,
            stops_first=True,
            on_superseded=lambda cmds, t: superseded.extend(c.seq for c in cmds),
        )

    asyncio.run(main())
    assert [type(m).__name__ for m in handled] == ["StopMsg", "PingMsg", "CommandMsg"]
    assert handled[2].seq == 53  # sent after the stop: handled, after it
    assert superseded == list(range(1, 52))
    assert len(replies) == 1 and '"bad_json"' in replies[0]  # the bad message is still answered, in order


def test_without_a_stop_the_order_is_kept() -> None:
    texts = [cmd(i) for i in range(1, 20)]
    handled: list[int] = []

    async def handle(msg: Any, t1: int) -> None:
        handled.append(msg.seq)

    asyncio.run(
        serve_inbound(
            BurstSocket(texts),  # type: ignore[arg-type]
            where="/ws",
            allowed=(CommandMsg, StopMsg),
            handle=handle,
            reply=lambda t: None,
            clock_ns=lambda: 0,
            stops_first=True,
        )
    )
    assert handled == list(range(1, 20))
