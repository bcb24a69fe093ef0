"""The OpenIGTLink TCP server: any number of clients, newest value wins per client (docs/openigtlink.md).

Per client there is one writer task and a dict of latest-value slots keyed by stream (the bridge uses one key
for "the messages of the newest telemetry frame" and one per STATUS device). Publishing overwrites a slot and
wakes the writer; the writer takes whatever slots are filled, writes them in one ``write`` and awaits
``drain``. A client that reads slowly (or not at all) therefore blocks only its own writer, and when it
catches up it gets the newest frame - never a queue of stale ones - while memory stays bounded by the slots
plus the transport's high-water mark. Publishing itself never awaits, so it cannot delay the browsers.

Per client there is also one reader task: it frames the inbound stream with :class:`StreamReader`, decodes
known types and hands them to the ``on_message`` callback; malformed headers, wrong body sizes, CRC failures
and unknown types are logged and answered with a STATUS (device ``TelecathInput``), and the connection is kept.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections import deque
from collections.abc import Awaitable, Callable, Hashable
from dataclasses import dataclass

from app.errors import ProtocolError
from app.igtl.header import RawMessage, StreamError, StreamReader
from app.igtl.messages import IgtlMessage, Status, StatusCode, decode, encode_message

__all__ = ["REPLY_DEVICE", "ClientInfo", "IgtlServer", "status_for_error"]

log = logging.getLogger("telecath.igtl")

REPLY_DEVICE = "TelecathInput"
_WRITE_HIGH_WATER = 64 * 1024

_CODES = {
    "bad_crc": StatusCode.CHECKSUM_ERROR,
    "unknown_type": StatusCode.UNKNOWN_INSTRUCTION,
    "too_large": StatusCode.OVERFLOW,
    "refused": StatusCode.ACCESS_DENIED,
}


def status_for_error(exc: ProtocolError, count: int) -> Status:
    """The STATUS answering a refused inbound message: code by kind, subcode = bad messages so far."""
    return Status(int(_CODES.get(exc.code, StatusCode.UNKNOWN_ERROR)), count, exc.code[:20], str(exc)[:500])


@dataclass(frozen=True, slots=True)
class ClientInfo:
    """Who sent an inbound message: ``peer`` is ``host:port`` of the client."""

    peer: str


OnMessage = Callable[[ClientInfo, RawMessage, IgtlMessage], Awaitable[Status | None]]
OnDisconnect = Callable[[ClientInfo], Awaitable[None]]


class _Client:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, peer: str) -> None:
        self.reader = reader
        self.writer = writer
        self.info = ClientInfo(peer)
        self.log = logging.LoggerAdapter(log, {"peer": peer})
        self.slots: dict[Hashable, bytes] = {}
        self.replies: deque[bytes] = deque(maxlen=32)
        self.wake = asyncio.Event()
        self.bad = 0
        self.overwritten = 0
        self.tasks: list[asyncio.Task[None]] = []

    def offer(self, key: Hashable, data: bytes) -> None:
        if self.slots.pop(key, None) is not None:
            self.overwritten += 1
        self.slots[key] = data
        self.wake.set()

    def reply(self, data: bytes) -> None:
        self.replies.append(data)
        self.wake.set()


class IgtlServer:
    """Listen on ``host:port`` (port 0 = ephemeral). Call :meth:`start`, then :meth:`publish` from the loop."""

    def __init__(
        self,
        port: int,
        host: str = "127.0.0.1",
        *,
        on_message: OnMessage | None = None,
        on_disconnect: OnDisconnect | None = None,
        max_clients: int = 64,
        send_buffer_bytes: int = 64 * 1024,
        max_inbound_body: int = 1 << 20,
    ) -> None:
        self._host, self._port = host, port
        self._on_message = on_message
        self._on_disconnect = on_disconnect
        self._max_clients = max_clients
        self._sndbuf = send_buffer_bytes
        self._max_inbound = max_inbound_body  # telecath only takes small messages; bounds memory per client
        self._server: asyncio.Server | None = None
        self._clients: set[_Client] = set()
        self._sticky: dict[Hashable, bytes] = {}
        self._clients_changed = asyncio.Condition()
        self._handlers: set[asyncio.Task[None]] = set()

    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`)."""
        return self._port

    @property
    def client_count(self) -> int:
        return len(self._clients)

    def stats(self) -> list[dict[str, object]]:
        """Per client: peer, bad inbound messages, slot values overwritten before they could be sent, bytes
        waiting in the transport (bounded by the high-water mark plus one write)."""
        return [
            {
                "peer": c.info.peer,
                "bad": c.bad,
                "overwritten": c.overwritten,
                "buffered": c.writer.transport.get_write_buffer_size(),
            }
            for c in self._clients
        ]

    async def wait_clients(self, n: int) -> None:
        """Return once at least ``n`` clients are registered (tests, benchmarks, demos)."""
        async with self._clients_changed:
            await self._clients_changed.wait_for(lambda: len(self._clients) >= n)

    async def _changed(self) -> None:
        async with self._clients_changed:
            self._clients_changed.notify_all()

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._accept, self._host, self._port)
        self._port = self._server.sockets[0].getsockname()[1]
        log.info("OpenIGTLink server listening on %s:%d", self._host, self._port)
        return self._port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for c in list(self._clients):
            for t in c.tasks:
                t.cancel()
            c.writer.close()
        if self._handlers:
            await asyncio.wait(list(self._handlers), timeout=2.0)
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
        self._clients.clear()

    def publish(self, key: Hashable, data: bytes, *, sticky: bool = False) -> None:
        """Offer ``data`` to every client's ``key`` slot (newest wins). ``sticky`` keeps it for clients that
        connect later (link state). Never blocks."""
        if sticky:
            self._sticky[key] = data
        for c in self._clients:
            c.offer(key, data)

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        try:
            await self._serve(reader, writer)
        except asyncio.CancelledError:
            # The connection's top-level task: cancelled only when the loop shuts down; asyncio's stream
            # callback would log a cancelled handler as an error, so end quietly.
            pass
        finally:
            self._handlers.discard(task)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        addr = writer.get_extra_info("peername")
        peer = f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr)
        if len(self._clients) >= self._max_clients:
            log.warning("refusing %s: %d clients already connected", peer, len(self._clients))
            writer.write(encode_message(Status(int(StatusCode.BUSY), 0, "too_many_clients"), REPLY_DEVICE))
            with contextlib.suppress(Exception):
                await writer.drain()
            writer.close()
            return
        # Bound what can pile up for a slow client: a small kernel send buffer plus the transport's high-water
        # mark; beyond that its writer waits and its slots keep only the newest frame.
        sock = writer.get_extra_info("socket")
        if sock is not None and self._sndbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
        transport = writer.transport
        if isinstance(transport, asyncio.WriteTransport):
            transport.set_write_buffer_limits(high=_WRITE_HIGH_WATER)
        c = _Client(reader, writer, peer)
        self._clients.add(c)
        c.log.info("%s connected (%d clients)", peer, len(self._clients))
        for key, data in self._sticky.items():
            c.offer(key, data)
        c.tasks = [asyncio.create_task(self._write_loop(c)), asyncio.create_task(self._read_loop(c))]
        await self._changed()
        try:
            await asyncio.wait(c.tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in c.tasks:
                t.cancel()
            self._clients.discard(c)
            writer.close()
            await self._changed()
            c.log.info("%s disconnected (%d bad messages, %d frames overwritten)", peer, c.bad, c.overwritten)
            if self._on_disconnect is not None:
                try:
                    await self._on_disconnect(c.info)
                except Exception:
                    c.log.exception("on_disconnect failed for %s", peer)

    async def _write_loop(self, c: _Client) -> None:
        try:
            while True:
                await c.wake.wait()
                c.wake.clear()
                chunks = list(c.replies) + list(c.slots.values())
                c.replies.clear()
                c.slots.clear()
                if chunks:
                    c.writer.write(b"".join(chunks))
                    await c.writer.drain()
        except (ConnectionError, OSError) as exc:
            c.log.info("send to %s failed: %s", c.info.peer, exc)

    async def _read_loop(self, c: _Client) -> None:
        stream = StreamReader(self._max_inbound)
        try:
            while data := await c.reader.read(65536):
                stream.feed(data)
                for ev in stream.events():
                    await self._handle(c, ev)
        except (ConnectionError, OSError) as exc:
            c.log.info("receive from %s failed: %s", c.info.peer, exc)

    async def _handle(self, c: _Client, ev: RawMessage | StreamError) -> None:
        if isinstance(ev, StreamError):
            self._refuse(c, ev.error)
            return
        try:
            msg = decode(ev)
        except ProtocolError as exc:
            self._refuse(c, exc)
            return
        c.log.debug("recv %s %r from %s", ev.header.type, ev.header.device_name, c.info.peer)
        if self._on_message is None:
            return
        try:
            answer = await self._on_message(c.info, ev, msg)
        except Exception:
            c.log.exception("handling %s %r from %s failed", ev.header.type, ev.header.device_name, c.info.peer)
            answer = Status(int(StatusCode.UNKNOWN_ERROR), 0, "internal", "telecath failed to handle the message")
        if answer is not None:
            c.reply(encode_message(answer, REPLY_DEVICE))

    def _refuse(self, c: _Client, exc: ProtocolError) -> None:
        c.bad += 1
        c.log.warning("refused message #%d from %s: %s (%s)", c.bad, c.info.peer, exc, exc.code)
        c.reply(encode_message(status_for_error(exc, c.bad), REPLY_DEVICE))
