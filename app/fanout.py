"""Fan-out of one live stream to many WebSocket clients without letting a slow one delay the others.

Each client has one latest-value slot for binary telemetry (newest wins: a stalled client skips stale frames)
and a small FIFO for JSON control messages (link, hello, chart, status, event, error), which are never dropped:
a client whose control FIFO overflows (``max_control`` messages or ``max_control_bytes`` bytes pending) is too
far behind to be useful and is disconnected. Snapshots (a session's state, the surgery site's status) are
offered with a ``key``: a newer snapshot replaces the pending one in its place, so a burst of joins or a slow
reader never piles up copies of the same state. One sender task per
client does all the awaiting (a plain loop of ``await send_bytes`` over the clients lets one stalled client delay
every client by seconds). Used by both sites: the surgery site's ``/ws/telemetry`` and the operation site's ``/ws``.

Paced streams (issue 16): a slot only helps if a stale frame is still in it when the next one comes. A
sender's ``await send`` returns as soon as the bytes are in the socket's buffers, and a kernel send buffer
holds megabytes (4 MiB here: 16 s of images at 2 Mbit/s), so on a link slower than the stream the frames
queued there instead, seconds deep, where nothing can drop them (and the keepalive pong behind them timed
out). A client given ``unsent`` (how many bytes its connection has not yet put on the network) sends a frame
of a ``paced`` stream only while that is at most ``max_unsent`` bytes: otherwise the frame stays in its slot,
where the next one replaces it (counted in ``dropped_frames``), and the sender looks again after
``PACE_RETRY_S`` or at the next wake. Unpaced streams (poses) and control messages never wait for it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import deque
from collections.abc import Awaitable, Callable, Iterable
from typing import Any

__all__ = ["Client", "Fanout", "close_when_dropped"]

log = logging.getLogger(__name__)

SendBytes = Callable[[bytes], Awaitable[None]]
SendText = Callable[[str], Awaitable[None]]
#: How soon a sender holding a paced frame looks at its connection's queue again (if nothing wakes it first).
PACE_RETRY_S = 0.01


class Client:
    """One receiver: a telemetry slot, a control FIFO and the sender task that drains them."""

    def __init__(
        self,
        name: str,
        send_bytes: SendBytes,
        send_text: SendText,
        prepare: Callable[[bytes], bytes] | None = None,
        max_control: int = 256,
        max_control_bytes: int = 4 << 20,
        unsent: Callable[[], int] | None = None,
        paced: frozenset[int] = frozenset(),
        max_unsent: int = 0,
    ) -> None:
        self.name = name
        self._send_bytes = send_bytes
        self._send_text = send_text
        self._prepare = prepare
        self._slots: dict[int, bytes] = {}  # one latest-value slot per stream (binary kind: telemetry, image)
        # Pending control messages in order; an entry is [text], or [None] once a newer snapshot replaced it.
        self._control: deque[list[str | None]] = deque()
        self._keyed: dict[str, list[str | None]] = {}  # snapshot key -> its pending entry
        self._max_control = max_control
        self._max_control_bytes = max_control_bytes
        self._pending = 0  # live (not replaced) entries
        self.pending_bytes = 0
        self.replaced_messages = 0
        self._wake = asyncio.Event()
        self.sent_frames = 0
        self.dropped_frames = 0
        self.sent_messages = 0
        self._unsent = unsent
        self._paced = paced if unsent is not None else frozenset()
        self._max_unsent = max_unsent
        self._retry: asyncio.TimerHandle | None = None
        self.paced_waits = 0  # times a paced frame stayed in its slot because the connection was still sending
        self.closed = asyncio.Event()
        self.close_reason = ""
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"sender-{self.name}")

    def offer_frame(self, raw: bytes, stream: int = 1) -> None:
        """Replace the stream's slot (counting the frame it replaces as dropped). Never blocks.
        ``stream`` keeps kinds apart (1 telemetry, 2 images) so a big image never displaces a pose."""
        if stream in self._slots:
            self.dropped_frames += 1
        self._slots[stream] = raw
        self._wake.set()

    def offer_json(self, text: str, key: str | None = None) -> None:
        """Queue a control message (kept in order, never dropped). With ``key`` it is a snapshot: it replaces a
        pending message of the same key (which is then not sent; this one goes last)."""
        if self.closed.is_set():
            return
        if key is not None and (old := self._keyed.pop(key, None)) is not None and old[0] is not None:
            self.pending_bytes -= len(old[0])
            self._pending -= 1
            old[0] = None
            self.replaced_messages += 1
        if self._pending >= self._max_control:
            self._close(f"{self._pending} control messages pending: client too slow")
            return
        if self.pending_bytes + len(text) > self._max_control_bytes:
            self._close(f"{self.pending_bytes + len(text)} bytes of control messages pending: client too slow")
            return
        entry: list[str | None] = [text]
        self._control.append(entry)
        if key is not None:
            self._keyed[key] = entry
        self._pending += 1
        self.pending_bytes += len(text)
        self._wake.set()

    def _next_control(self) -> str | None:
        while self._control:
            entry = self._control.popleft()
            text, entry[0] = entry[0], None  # sent: a later snapshot of its key must not count it again
            if text is not None:
                self._pending -= 1
                self.pending_bytes -= len(text)
                return text
        return None

    async def _run(self) -> None:
        try:
            while True:
                await self._wake.wait()
                self._wake.clear()
                while (text := self._next_control()) is not None:
                    await self._send_text(text)
                    self.sent_messages += 1
                for stream in sorted(self._slots):
                    if stream in self._paced and self._busy():
                        continue  # stays in its slot: a newer frame replaces it, or it goes once the queue empties
                    raw = self._slots.pop(stream, None)
                    if raw is None:
                        continue
                    await self._send_bytes(self._prepare(raw) if self._prepare else raw)
                    self.sent_frames += 1
                    if self._control:  # a control message arrived meanwhile: it goes first
                        self._wake.set()
                        break
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # the socket went away: the endpoint's receive loop notices and removes us
            self._close(f"send failed: {type(exc).__name__}: {exc}")

    def unsent_bytes(self) -> int | None:
        """What the connection has not yet put on the network (None without ``unsent``)."""
        return self._unsent() if self._unsent is not None else None

    def _busy(self) -> bool:
        """True (and a look again scheduled) while the connection holds more than ``max_unsent`` unsent bytes."""
        assert self._unsent is not None
        if self._unsent() <= self._max_unsent:
            return False
        self.paced_waits += 1
        if self._retry is None:
            self._retry = asyncio.get_running_loop().call_later(PACE_RETRY_S, self._look_again)
        return True

    def _look_again(self) -> None:
        self._retry = None
        self._wake.set()

    def _close(self, reason: str) -> None:
        if not self.closed.is_set():
            self.close_reason = reason
            log.info("client %s: closing: %s", self.name, reason)
            self.closed.set()

    async def aclose(self) -> None:
        self._close(self.close_reason or "closed")
        if self._retry is not None:
            self._retry.cancel()
            self._retry = None
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task


class Fanout:
    """The set of clients of one stream. All methods run on the server's loop."""

    def __init__(
        self,
        prepare: Callable[[bytes], bytes] | None = None,
        max_control: int = 256,
        max_control_bytes: int = 4 << 20,
    ) -> None:
        self._clients: set[Client] = set()
        self._prepare = prepare
        self._max_control = max_control
        self._max_control_bytes = max_control_bytes
        self._seq = 0

    def add(
        self,
        send_bytes: SendBytes,
        send_text: SendText,
        initial: Iterable[str] = (),
        name: str = "",
        unsent: Callable[[], int] | None = None,
        paced: frozenset[int] = frozenset(),
        max_unsent: int = 0,
    ) -> Client:
        """Register a client; ``initial`` control messages go out before any frame. With ``unsent``, frames of the
        ``paced`` streams wait in their slot while the connection has more than ``max_unsent`` bytes unsent."""
        self._seq += 1
        client = Client(
            name or f"c{self._seq}",
            send_bytes,
            send_text,
            self._prepare,
            self._max_control,
            self._max_control_bytes,
            unsent,
            paced,
            max_unsent,
        )
        for text in initial:
            client.offer_json(text)
        self._clients.add(client)
        client.start()
        return client

    async def remove(self, client: Client) -> None:
        self._clients.discard(client)
        await client.aclose()

    def publish_frame(self, raw: bytes, stream: int = 1) -> None:
        for c in self._clients:
            c.offer_frame(raw, stream)

    def publish_json(self, text: str, key: str | None = None) -> None:
        for c in tuple(self._clients):
            c.offer_json(text, key)

    @property
    def clients(self) -> tuple[Client, ...]:
        return tuple(self._clients)

    async def aclose(self) -> None:
        for c in tuple(self._clients):
            await self.remove(c)


async def close_when_dropped(client: Client, ws: Any) -> None:
    """Close ``ws`` (a Starlette WebSocket) once the fan-out has dropped ``client`` (too far behind); run it as a
    task beside the connection's receive loop and cancel it when the connection ends."""
    await client.closed.wait()
    with contextlib.suppress(Exception):
        await ws.close(code=1013, reason=client.close_reason[:120])
