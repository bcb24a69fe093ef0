"""The operation site's link against a scripted surgery site: a real WebSocket server on an ephemeral loopback
port that says exactly what each test needs (no hello yet, a wrong pong, a clean close), so the link's rules are
checked one at a time: nothing is sent or relayed before the link is up, only the answer to a ping of ours feeds
clock sync, and the back-off restarts once the link was up. scripts/mutation counts on these (docs/testing.md)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel
from websockets.asyncio.server import ServerConnection, serve

from app.errors import SafetyError
from app.operation_site.link import SurgeryLink
from app.operation_site.settings import OperationSettings
from app.protocol.messages import (
    ErrorMsg,
    EventMsg,
    HelloMsg,
    LinkMsg,
    PingMsg,
    PongMsg,
    StopMsg,
    dump_message,
    parse_message,
)
from tests.conftest import TEST_TOKEN, scaled

HELLO = dump_message(HelloMsg(site="surgery", image_size=(64, 48), fps=30.0))


class Peer:
    """A scripted surgery site: records what arrives; each test drives what it says through the live sockets."""

    def __init__(self) -> None:
        self.telemetry: asyncio.Queue[ServerConnection] = asyncio.Queue()
        self.control: asyncio.Queue[ServerConnection] = asyncio.Queue()
        self.pings: asyncio.Queue[PingMsg] = asyncio.Queue()
        self.commands: list[BaseModel] = []
        self.auth: list[str | None] = []
        self.extensions: list[str | None] = []
        self.refuse = False  # answer the handshake with 403
        self.url = ""

    async def handler(self, ws: ServerConnection) -> None:
        assert ws.request is not None
        self.auth.append(ws.request.headers.get("Authorization"))
        self.extensions.append(ws.request.headers.get("Sec-WebSocket-Extensions"))
        if ws.request.path == "/ws/telemetry":
            await self.telemetry.put(ws)
            await ws.wait_closed()
            return
        await self.control.put(ws)
        with contextlib.suppress(Exception):
            async for text in ws:
                msg = parse_message(text)
                if isinstance(msg, PingMsg):
                    await self.pings.put(msg)
                else:
                    self.commands.append(msg)

    def process_request(self, conn: Any, request: Any) -> Any:
        if self.refuse:
            return conn.respond(403, "refused by the test\n")
        return None


@contextlib.asynccontextmanager
async def peer(tls: ssl.SSLContext | None = None) -> AsyncIterator[Peer]:
    p = Peer()
    async with serve(
        p.handler, "127.0.0.1", 0, process_request=p.process_request, compression=None, ssl=tls, max_size=None
    ) as server:
        port = server.sockets[0].getsockname()[1]  # type: ignore[index]
        p.url = f"{'wss' if tls else 'ws'}://127.0.0.1:{port}"
        yield p


class Watch:
    """The link's callbacks, recorded, with a way to wait (bounded) for a condition on them."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []
        self.received: list[int] = []
        self.messages: list[BaseModel] = []
        self.states: list[LinkMsg] = []
        self.changed = asyncio.Event()

    def on_frame(self, raw: bytes, t_received_ns: int) -> None:
        self.frames.append(raw)
        self.received.append(t_received_ns)
        self.changed.set()

    def on_message(self, msg: BaseModel) -> None:
        self.messages.append(msg)
        self.changed.set()

    def on_state(self, msg: LinkMsg) -> None:
        self.states.append(msg)
        self.changed.set()

    async def until(self, predicate: Callable[[], Any], what: str, seconds: float = 10) -> Any:
        async def loop() -> Any:
            while not (value := predicate()):
                self.changed.clear()
                await self.changed.wait()
            return value

        try:
            return await asyncio.wait_for(loop(), scaled(seconds))
        except TimeoutError:
            pytest.fail(f"timed out waiting for {what}")


def settings(url: str, **kw: Any) -> OperationSettings:
    kw.setdefault("ping_interval_s", 60.0)  # after the first five fast pings, none during a test
    return OperationSettings(link_token=TEST_TOKEN, surgery_url=url, **kw)


class Ticks:
    """The link's clock: a counter, so a test can tell which reading stamped what."""

    def __init__(self) -> None:
        self.now = 10**12

    def __call__(self) -> int:
        self.now += 1000
        return self.now


def run(
    body: Callable[[Peer, SurgeryLink, Watch], Awaitable[None]], tls: ssl.SSLContext | None = None, **kw: Any
) -> None:
    async def main() -> None:
        async with peer(tls) as p:
            watch = Watch()
            link = SurgeryLink(
                settings(p.url, **kw), watch.on_frame, watch.on_message, watch.on_state, clock_ns=Ticks()
            )
            link.start()
            try:
                await asyncio.wait_for(body(p, link, watch), scaled(30))
            finally:
                await link.stop()

    asyncio.run(main())


async def get(queue: asyncio.Queue[Any]) -> Any:
    return await asyncio.wait_for(queue.get(), scaled(10))


def test_nothing_is_sent_or_relayed_before_the_hello() -> None:
    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, _ = await get(p.telemetry), await get(p.control)
        await get(p.pings)  # the control socket is open and in use
        assert not link.up and link.state.state == "connecting"
        with pytest.raises(SafetyError, match=r"^the link to the surgery site is connecting; the command was not sent"):
            await link.send(StopMsg(seq=1))
        await tws.send(b"\x01" * 44)  # a frame before the hello: not relayed
        await tws.send(HELLO)
        await watch.until(lambda: link.up, "the link to come up")
        assert watch.states[-1].detail == f"connected to {p.url}" and link.connects == 1
        assert isinstance(watch.messages[-1], HelloMsg)
        await tws.send(b"\x02" * 44)
        await watch.until(lambda: watch.frames, "a frame")
        assert watch.frames == [b"\x02" * 44]
        clock = link.clock_ns
        assert isinstance(clock, Ticks) and 10**12 < watch.received[0] <= clock.now  # stamped by the link's clock
        assert watch.received[0] % 1000 == 0
        await link.send(StopMsg(seq=2))
        while not p.commands:
            await get(p.pings)  # the stop arrives on the control socket, among the pings
        assert p.commands == [StopMsg(seq=2)]
        assert p.auth == [f"Bearer {TEST_TOKEN}", f"Bearer {TEST_TOKEN}"]
        assert p.extensions == [None, None]  # no permessage-deflate offered: it costs CPU and delay

    run(body)


def test_sending_on_a_link_that_is_down_is_refused() -> None:
    async def main() -> None:
        watch = Watch()
        link = SurgeryLink(settings("ws://127.0.0.1:9"), watch.on_frame, watch.on_message, watch.on_state)
        with pytest.raises(SafetyError, match=r"^the link to the surgery site is connecting; the command was not sent"):
            await link.send(StopMsg(seq=1))

    asyncio.run(main())


def test_only_the_answer_to_our_own_ping_feeds_clock_sync() -> None:
    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, cws = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        first, second, third = await get(p.pings), await get(p.pings), await get(p.pings)
        assert (first.id, second.id, third.id) == (1, 2, 3)

        def pong(ping: PingMsg, t0: int | None = None, pid: int | None = None) -> str:
            t0 = ping.t0_ns if t0 is None else t0
            return dump_message(PongMsg(id=ping.id if pid is None else pid, t0_ns=t0, t1_ns=t0 + 5, t2_ns=t0 + 6))

        async def fence(n: int) -> None:  # an error message after the pongs: once it is seen, they were read
            await cws.send(dump_message(ErrorMsg(code=f"fence{n}", detail="", count=0)))
            await watch.until(
                lambda: any(isinstance(m, ErrorMsg) and m.code == f"fence{n}" for m in watch.messages), "the fence"
            )

        await cws.send(pong(first, t0=first.t0_ns + 1))  # our id, a time we never sent
        await cws.send(pong(first, pid=999))  # an id we never sent
        await fence(1)
        assert link.clock.samples == 0 and not link.clock.synced
        await cws.send(pong(second))
        await cws.send(pong(second))  # the same answer again: that ping was answered already
        await fence(2)
        assert link.clock.samples == 1 and link.clock.synced
        await cws.send(pong(first))  # the first answer to an id settles it, even a wrong one
        await cws.send(pong(third))
        await fence(3)
        assert link.clock.samples == 2
        assert not any(isinstance(m, PongMsg) for m in watch.messages)  # pongs are the link's own business

    run(body)


def test_unanswered_pings_are_forgotten_after_64() -> None:
    """The pinger keeps going while the answers travel, so only the ends are certain: the first of 66 unanswered
    pings is forgotten, the newest is not (the exact boundary would race the pinger)."""

    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, cws = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        pings = [await get(p.pings) for _ in range(66)]
        assert [q.id for q in pings] == list(range(1, 67))
        while not p.pings.empty():
            pings.append(p.pings.get_nowait())
        for q in (pings[0], pings[-1]):
            await cws.send(dump_message(PongMsg(id=q.id, t0_ns=q.t0_ns, t1_ns=q.t0_ns, t2_ns=q.t0_ns)))
        await cws.send(dump_message(ErrorMsg(code="fence", detail="", count=0)))
        await watch.until(lambda: any(isinstance(m, ErrorMsg) for m in watch.messages), "the fence")
        assert link.clock.samples == 1

    run(body, ping_interval_s=0.001)


def test_refusals_bad_messages_and_events_from_the_surgery_site(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG, logger="app.operation_site.link")

    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, cws = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        await watch.until(lambda: link.up, "the link to come up")
        await tws.send("{not json")
        await cws.send("[]")
        for _ in range(3):
            await cws.send(dump_message(ErrorMsg(code="not_armed", detail="disarmed", count=1)))
        await tws.send(dump_message(EventMsg(kind="stop", detail="watchdog")))
        await cws.send(dump_message(EventMsg(kind="arm", detail="by the instructor")))
        await watch.until(lambda: sum(isinstance(m, EventMsg) for m in watch.messages) == 2, "both events")
        await watch.until(lambda: link.refusals.get("not_armed") == 3, "three refusals")
        assert link.bad_messages == 2 and link.up  # the link survives what it cannot parse
        errors = [m for m in watch.messages if isinstance(m, ErrorMsg)]
        assert [e.code for e in errors] == ["not_armed"] * 3
        refusals = [(r.levelno, r.getMessage()) for r in caplog.records if "refused a message" in r.getMessage()]
        assert refusals == [  # one warning, then quiet
            (logging.WARNING, "surgery site refused a message (not_armed, 1 so far on this link): disarmed"),
            (logging.DEBUG, "surgery site refused a message (not_armed, 2 so far on this link): disarmed"),
            (logging.DEBUG, "surgery site refused a message (not_armed, 3 so far on this link): disarmed"),
        ]
        bad = [r.getMessage() for r in caplog.records if "bad message" in r.getMessage()]
        assert bad == [
            "bad message from the surgery site (bad_json): not JSON: Expecting property name enclosed in double "
            "quotes: line 1 column 2 (char 1)",
            "bad message from the surgery site (bad_json): a message must be a JSON object, got list",
        ]

    run(body)


def test_back_off_doubles_while_refused_and_restarts_once_the_link_was_up() -> None:
    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        def downs() -> list[LinkMsg]:
            return [s for s in watch.states if s.state == "down"]

        tws, cws = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        await watch.until(lambda: link.up, "the link to come up")
        p.refuse = True
        await tws.close()  # a clean close by the surgery site
        await watch.until(lambda: len(downs()) >= 4, "four failed attempts")
        detail = downs()[0].detail
        assert detail == "surgery site closed the link; retrying in 0.01 s"  # back to the start: no attempt count
        assert [s.detail.split("; ", 1)[1] for s in downs()[1:4]] == [
            "retrying in 0.02 s (attempt 2; back-off capped at 0.04 s)",
            "retrying in 0.04 s (attempt 3; back-off capped at 0.04 s)",
            "retrying in 0.04 s (attempt 4; back-off capped at 0.04 s)",
        ]
        connecting = [s.detail for s in watch.states if s.state == "connecting"]
        assert connecting[:4] == ["attempt 1", "attempt 1", "attempt 2", "attempt 3"]
        p.refuse = False
        tws, cws = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        await watch.until(lambda: link.up and link.connects == 2, "the link to come up again")
        n = len(downs())
        await cws.close(1011, "boom")  # the control socket dies: the whole link goes down
        await watch.until(lambda: len(downs()) > n, "the link to go down")
        assert downs()[n].detail == "closed by the surgery site: 1011 boom; retrying in 0.01 s"
        assert link.retry_delay_s == 0.01 and link.attempts == 0

    run(body, backoff_initial_s=0.01, backoff_max_s=0.04)


def test_messages_up_to_the_size_limit_pass_and_a_larger_one_drops_the_link() -> None:
    """Up to MAX_MESSAGE_BYTES + 1024 (a chart PNG and its JSON) arrives; one byte more closes the link (1009)."""
    from app.protocol.messages import MAX_MESSAGE_BYTES

    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, _ = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        await watch.until(lambda: link.up, "the link to come up")
        biggest = b"\x01" * (MAX_MESSAGE_BYTES + 1024)
        await tws.send(biggest)
        await watch.until(lambda: watch.frames, "the biggest frame")
        assert watch.frames == [biggest] and link.up
        await tws.send(biggest + b"\x01")
        await watch.until(lambda: not link.up, "the link to drop")
        assert link.state.state == "down" and "1009" in link.state.detail
        assert len(watch.frames) == 1

    run(body)


def test_a_wss_link_checks_the_surgery_sites_certificate_against_the_given_ca(tmp_path: Path) -> None:
    import trustme

    ca = trustme.CA()
    ca.cert_pem.write_to_path(tmp_path / "ca.pem")
    server_tls = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ca.issue_cert("127.0.0.1").configure_cert(server_tls)

    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, _ = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        await watch.until(lambda: link.up, "the link to come up over TLS")
        assert p.url.startswith("wss://")

    run(body, tls=server_tls, surgery_ca=tmp_path / "ca.pem")

    async def untrusted() -> None:  # without the CA the certificate is refused: the link never comes up
        async with peer(server_tls) as p:
            watch = Watch()
            link = SurgeryLink(settings(p.url), watch.on_frame, watch.on_message, watch.on_state)
            link.start()
            try:
                down = await watch.until(
                    lambda: next((st for st in watch.states if st.state == "down"), None), "the refusal"
                )
                assert "CERTIFICATE_VERIFY_FAILED" in down.detail and p.telemetry.empty()
            finally:
                await link.stop()

    asyncio.run(untrusted())


def test_the_link_runs_as_one_named_task_until_stopped(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="app.operation_site.link")

    async def main() -> None:
        async with peer() as p:
            watch = Watch()
            link = SurgeryLink(settings(p.url), watch.on_frame, watch.on_message, watch.on_state)
            await link.stop()  # stopping a link that never started is fine
            link.start()
            try:
                tws, _ = await get(p.telemetry), await get(p.control)
                await tws.send(HELLO)
                await watch.until(lambda: link.up, "the link to come up")
                assert [t.get_name() for t in asyncio.all_tasks()].count("surgery-link") == 1
                assert watch.states[-1] == LinkMsg(state="up", detail=f"connected to {p.url}", surgery=p.url)
                assert f"link up connected to {p.url}" in [r.getMessage() for r in caplog.records]
            finally:
                await link.stop()
            assert "surgery-link" not in [t.get_name() for t in asyncio.all_tasks()]

    asyncio.run(main())


def test_a_lost_connection_and_an_unreachable_address_say_which() -> None:
    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, _ = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        await watch.until(lambda: link.up, "the link to come up")
        tws.transport.abort()  # no closing handshake: the TCP connection just ends
        down = await watch.until(lambda: next((s for s in watch.states if s.state == "down"), None), "down")
        assert down.detail.startswith("connection lost (") and down.detail.endswith("; retrying in 0.01 s")

    run(body, backoff_initial_s=0.01)

    import socket

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    async def unreachable() -> None:
        watch = Watch()
        url = f"ws://127.0.0.1:{port}"
        link = SurgeryLink(settings(url), watch.on_frame, watch.on_message, watch.on_state)
        link.start()
        try:
            down = await watch.until(lambda: next((s for s in watch.states if s.state == "down"), None), "down")
        finally:
            await link.stop()
        assert down.detail.startswith(f"cannot reach {url}: ConnectionRefusedError: ")
        assert f"; is `telecath surgery-site` running at {url}? check --surgery; retrying in 0.1 s" in down.detail

    asyncio.run(unreachable())


def test_both_sockets_keep_the_keepalive_and_the_control_socket_a_small_write_buffer() -> None:
    """The websockets keepalive (a ping every 5 s, the link dropped after 10 s without a pong), the message size
    limit, and the write buffers: 2048 bytes on the control socket, so commands back up in the outbox where a stop
    overtakes them, and websockets' 32 KiB on telemetry. Read from the live client connections."""
    from app.operation_site.link import CONTROL_WRITE_LIMIT
    from app.protocol.messages import MAX_MESSAGE_BYTES

    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, _ = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        await watch.until(lambda: link.up, "the link to come up")
        control = link._control
        assert control is not None
        assert CONTROL_WRITE_LIMIT == 2048
        async with link._connect(p.url + "/ws/telemetry") as telemetry:  # what _run opens for telemetry
            await get(p.telemetry)
            for ws, high in ((control, CONTROL_WRITE_LIMIT), (telemetry, 32768)):
                assert (ws.ping_interval, ws.ping_timeout) == (5, 10)
                assert ws.protocol.max_message_size == MAX_MESSAGE_BYTES + 1024
                assert ws.transport.get_write_buffer_limits()[1] == high
                assert ws.request is not None and ws.request.headers["Authorization"] == f"Bearer {TEST_TOKEN}"

    run(body)


def test_a_handshake_that_never_completes_gives_up_after_open_timeout_and_says_so() -> None:
    """A port that accepts TCP but never answers the WebSocket handshake: the attempt ends after
    ``open_timeout_s`` (without it the link would wait there forever) and the state names the timeout."""

    async def main() -> None:
        held: list[asyncio.StreamWriter] = []

        async def silent(_r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            held.append(w)

        server = await asyncio.start_server(silent, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        watch = Watch()
        url = f"ws://127.0.0.1:{port}"
        link = SurgeryLink(
            settings(url, open_timeout_s=0.05, backoff_initial_s=60.0, backoff_max_s=60.0),
            watch.on_frame,
            watch.on_message,
            watch.on_state,
        )
        link.start()
        try:
            down = await watch.until(lambda: next((s for s in watch.states if s.state == "down"), None), "down")
        finally:
            await link.stop()
            for w in held:
                w.close()
            server.close()
            await server.wait_closed()
        assert down.detail == (
            f"cannot reach {url}: TimeoutError: timed out during opening handshake; is `telecath surgery-site` "
            f"running at {url}? check --surgery; retrying in 60 s (attempt 2; back-off capped at 60 s)"
        )
        assert link.attempts == 1 and len(held) >= 1

    asyncio.run(main())


def test_the_first_five_pings_are_fast_then_the_interval_applies() -> None:
    """Five pings at the fast cadence, then ``ping_interval_s`` (60 s here): a sixth within the next half second
    would be a fast ping too many. (Correct code cannot fail this wait; it only catches a longer fast phase.)"""

    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, _ = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        pings = [await get(p.pings) for _ in range(5)]
        assert [q.id for q in pings] == [1, 2, 3, 4, 5]
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(p.pings.get(), 0.5)

    run(body)


def test_unanswered_pings_are_pruned_to_exactly_the_newest_64() -> None:
    """The link and this test share one event loop, so between the pinger's steps its table of unanswered pings
    can be read exactly: never more than 64, and once more than 64 went out, exactly the newest 64."""

    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, _ = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        for n in range(1, 71):
            ping = await get(p.pings)
            assert ping.id == n
            table = link._pings
            assert len(table) == min(link._ping_id, 64), (n, len(table))
            assert list(table) == list(range(link._ping_id - len(table) + 1, link._ping_id + 1))

    run(body, ping_interval_s=0.001)


def test_messages_still_queued_when_the_link_drops_are_dropped_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    """Stops queued but not yet taken by the sender when the surgery site closes the control socket never reach
    the next connection (the surgery site stopped and disarmed on the loss; old messages would be stale), and the
    loss is logged with their number. The stops are queued from the link's own callback, in the instant before
    the close is read, so the sender cannot have taken them."""
    caplog.set_level(logging.WARNING, logger="app.operation_site.link")

    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        tws, cws = await get(p.telemetry), await get(p.control)
        await tws.send(HELLO)
        await watch.until(lambda: link.up, "the link to come up")
        on_message = link.on_message

        def queue_then_lose(msg: BaseModel) -> None:
            on_message(msg)
            if isinstance(msg, EventMsg) and msg.detail == "queue":
                link.outbox.put(StopMsg(seq=7))
                link.outbox.put(StopMsg(seq=8))

        link.on_message = queue_then_lose
        await cws.send(dump_message(EventMsg(kind="stop", detail="queue")))
        await cws.close()
        await watch.until(lambda: not link.up, "the link to go down")
        tws2, _ = await get(p.telemetry), await get(p.control)
        await tws2.send(HELLO)
        await watch.until(lambda: link.up and link.connects == 2, "the link to come up again")
        assert len(link.outbox) == 0 and not any(isinstance(m, StopMsg) for m in p.commands)
        lost = [(r.levelno, r.getMessage()) for r in caplog.records if "queued" in r.getMessage()]
        assert lost == [(logging.WARNING, "link down: 2 queued command(s) not sent")]

    run(body, backoff_initial_s=0.01)


def test_a_new_link_says_connecting_to_its_address_with_nothing_counted() -> None:
    async def main() -> None:
        watch = Watch()
        url = "ws://127.0.0.1:9"
        link = SurgeryLink(settings(url), watch.on_frame, watch.on_message, watch.on_state)
        assert link.state == LinkMsg(state="connecting", surgery=url) and not link.up
        assert (link.connects, link.attempts, link.retry_delay_s, link.bad_messages) == (0, 0, 0.0, 0)
        assert link.refusals == {} and link._control is None and watch.states == []

    asyncio.run(main())


def test_a_long_reason_is_cut_to_the_500_characters_a_link_message_holds() -> None:
    import socket

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    async def main() -> None:
        watch = Watch()
        url = f"ws://127.0.0.1:{port}/" + "a" * 600
        link = SurgeryLink(settings(url, backoff_initial_s=60.0), watch.on_frame, watch.on_message, watch.on_state)
        link.start()
        try:
            down = await watch.until(lambda: next((s for s in watch.states if s.state == "down"), None), "down")
        finally:
            await link.stop()
        assert len(down.detail) == 500 and down.detail.startswith(f"cannot reach {url[:100]}")

    asyncio.run(main())


def test_ping_ids_wrap_at_2_to_the_32() -> None:
    async def body(p: Peer, link: SurgeryLink, watch: Watch) -> None:
        pings = [await get(p.pings) for _ in range(3)]
        assert [q.id for q in pings] == [2**32 - 1, 0, 1]

    async def main() -> None:
        async with peer() as p:
            watch = Watch()
            link = SurgeryLink(settings(p.url), watch.on_frame, watch.on_message, watch.on_state, clock_ns=Ticks())
            link._ping_id = 2**32 - 2  # the counter just before it wraps
            link.start()
            try:
                await asyncio.wait_for(body(p, link, watch), scaled(30))
            finally:
                await link.stop()

    asyncio.run(main())
