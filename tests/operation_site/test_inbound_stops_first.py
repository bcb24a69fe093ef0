"""``serve_inbound(stops_first=True)``: a stop waiting behind a burst of the same peer's messages is handled
first; the commands ahead of it are handed over as superseded (never handled), everything else keeps its order
(issue 15, item 1). The socket here is a stand-in that has every message ready at once, i.e. a burst that
arrived faster than it is handled; tests/sessions/test_stop_wins.py drives the real one."""

from __future__ import annotations

import asyncio
from typing import Any

from app.inbound import MAX_READ_AHEAD_BYTES, serve_inbound
from app.protocol.messages import CommandMsg, ControlMsg, PingMsg, StopMsg, dump_message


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


def test_an_emergency_stop_goes_first_and_an_arm_before_it_is_dropped() -> None:
    """An emergency stop is a stop: it overtakes the commands ahead of it, and an ``arm`` queued before it is
    dropped with them (handled after it, the arm would re-arm what the emergency stop disarmed). A plain stop
    keeps the arm, in its order (stop, then arm: armed and at rest, as in the order sent)."""
    arm = dump_message(ControlMsg(action="arm"))
    estop = dump_message(ControlMsg(action="emergency_stop"))
    texts = [cmd(1), arm, cmd(2), dump_message(PingMsg(id=1, t0_ns=0)), estop, arm, cmd(3)]
    handled: list[Any] = []
    superseded: list[Any] = []

    async def handle(msg: Any, t1: int) -> None:
        handled.append(msg)

    def run(texts: list[str]) -> None:
        handled.clear()
        superseded.clear()
        asyncio.run(
            serve_inbound(
                BurstSocket(texts),  # type: ignore[arg-type]
                where="/ws/control",
                allowed=(CommandMsg, StopMsg, PingMsg, ControlMsg),
                handle=handle,
                reply=lambda t: None,
                clock_ns=lambda: 0,
                stops_first=True,
                on_superseded=lambda msgs, t: superseded.extend(msgs),
            )
        )

    run(texts)
    assert [getattr(m, "action", type(m).__name__) for m in handled] == [
        "emergency_stop",
        "PingMsg",
        "arm",
        "CommandMsg",
    ]
    assert handled[3].seq == 3  # the arm and the command sent after the emergency stop: handled, in order
    assert [getattr(m, "action", getattr(m, "seq", None)) for m in superseded] == [1, "arm", 2]
    run([cmd(1), arm, dump_message(StopMsg(seq=0))])
    assert [type(m).__name__ for m in handled] == ["StopMsg", "ControlMsg"] and handled[1].action == "arm"
    assert [m.seq for m in superseded] == [1]


def test_a_stop_the_socket_does_not_accept_is_not_pre_parsed() -> None:
    """Read-ahead must not let a stop past ``allowed``: on a socket without stops it is refused in its order."""
    replies: list[str] = []
    handled: list[Any] = []

    async def handle(msg: Any, t1: int) -> None:
        handled.append(msg)

    asyncio.run(
        serve_inbound(
            BurstSocket([dump_message(PingMsg(id=1, t0_ns=0)), dump_message(StopMsg(seq=0))]),  # type: ignore[arg-type]
            where="/ws/telemetry",
            allowed=(PingMsg,),
            handle=handle,
            reply=replies.append,
            clock_ns=lambda: 0,
            stops_first=True,
        )
    )
    assert [type(m).__name__ for m in handled] == ["PingMsg"]
    assert len(replies) == 1 and '"not_allowed"' in replies[0]


def test_read_ahead_is_bounded_in_bytes() -> None:
    """A burst of large messages waits in the socket, not in memory: while the handler is busy the reader takes
    at most about ``MAX_READ_AHEAD_BYTES`` off the socket; every message is still handled, in order."""
    big = dump_message(PingMsg(id=1, t0_ns=0))[:-1] + ', "pad": "' + "x" * 900_000 + '"}'  # invalid: extra field
    sock = BurstSocket([big] * 12)
    received = 0
    original = sock.receive

    async def counting_receive() -> dict[str, Any]:
        nonlocal received
        received += 1
        return await original()

    sock.receive = counting_receive  # type: ignore[method-assign]
    replies: list[str] = []
    go = asyncio.Event()

    async def reply(text: str) -> None:
        replies.append(text)
        await go.wait()  # the handler is stuck on the first answer

    async def main() -> int:
        task = asyncio.create_task(
            serve_inbound(
                sock,  # type: ignore[arg-type]
                where="/ws",
                allowed=(PingMsg, StopMsg),
                handle=lambda msg, t: asyncio.sleep(0),
                reply=reply,
                clock_ns=lambda: 0,
                stops_first=True,
            )
        )
        for _ in range(200):  # let the reader run as far as it may (yields, not a timed wait)
            await asyncio.sleep(0)
        taken = received
        go.set()
        await task
        return taken

    taken = asyncio.run(main())
    assert taken <= MAX_READ_AHEAD_BYTES // 900_000 + 2 < 12, taken  # not the whole burst
    assert len(replies) == 12 and all('"invalid"' in r for r in replies)
