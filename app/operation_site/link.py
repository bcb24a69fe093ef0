"""The operation site's link to the surgery site: two WebSocket clients, reconnection and clock sync.

Opens ``/ws/telemetry`` (binary frames + hello/chart/status/event) and ``/ws/control`` (commands out, pongs
and errors back) with the link token as a bearer header. The link is ``up`` once both sockets are open and
the hello has arrived; on any failure it goes ``down``, closes both, and retries with exponential back-off
(from ``backoff_initial_s`` doubling to ``backoff_max_s``), counting its attempts since the link was last up
(``attempt N`` in the state and the log); when nothing answers at the address, the reason hints at the fix
(is ``telecath surgery-site`` running there? check ``--surgery``). Clock sync pings the surgery site on the control
socket every ``ping_interval_s`` (every 100 ms for the first 5), see :class:`app.net.clock.ClockSync`.

Commands, stops and control actions go out through an :class:`~app.operation_site.outbox.Outbox` drained by one
sender task per connection, with a small socket write buffer: on a congested link messages wait in the outbox,
where a stop goes ahead of (and cancels) the commands still waiting, instead of behind them in the socket.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl
import time
from collections.abc import Callable

from pydantic import BaseModel
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from app.errors import ProtocolError, SafetyError
from app.net.clock import ClockSync
from app.operation_site.outbox import Outbox
from app.operation_site.settings import OperationSettings
from app.protocol.messages import (
    MAX_MESSAGE_BYTES,
    ErrorMsg,
    HelloMsg,
    LinkMsg,
    PingMsg,
    PongMsg,
    dump_message,
    parse_message,
)

__all__ = ["SurgeryLink"]

log = logging.getLogger(__name__)
FAST_PINGS, FAST_PING_S = 5, 0.1
# Socket write buffer of the control connection (bytes): about ten commands. Beyond it messages wait in the
# outbox, where stops overtake; websockets' default (32 KiB) would hold ~150 commands ahead of a stop.
CONTROL_WRITE_LIMIT = 2048


class SurgeryLink:
    """Keeps the link to the surgery site. Callbacks run on the loop and must not block:
    ``on_frame(raw, t_received_ns)``, ``on_message(msg)``, ``on_state(link_msg)``."""

    def __init__(
        self,
        settings: OperationSettings,
        on_frame: Callable[[bytes, int], None],
        on_message: Callable[[BaseModel], None],
        on_state: Callable[[LinkMsg], None],
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.settings = settings
        self.on_frame = on_frame
        self.on_message = on_message
        self.on_state = on_state
        self.clock_ns = clock_ns
        self.clock = ClockSync()
        self.state = LinkMsg(state="connecting", surgery=settings.surgery_url)
        self.connects = 0
        self.attempts = 0  # connection attempts since the link was last up (1 = the first)
        self.retry_delay_s = 0.0  # the back-off before the next attempt (capped at backoff_max_s)
        self.bad_messages = 0
        self.refusals: dict[str, int] = {}  # ErrorMsg codes from the surgery site on the current connection
        self._control: ClientConnection | None = None
        self._task: asyncio.Task[None] | None = None
        self._ping_id = 0
        self._pings: dict[int, int] = {}
        self.outbox = Outbox()
        self._outbox_ready = asyncio.Event()

    # ---- lifetime ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="surgery-link")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    @property
    def up(self) -> bool:
        return self.state.state == "up"

    async def send(self, msg: BaseModel) -> None:
        """Queue a command, stop or control action for the control socket (the outbox's order: stops first).
        Never waits for the network. Raises :class:`SafetyError` when the link is not up."""
        if self._control is None or not self.up:
            raise SafetyError(f"the link to the surgery site is {self.state.state}; the command was not sent")
        self.outbox.put(msg)
        self._outbox_ready.set()

    async def _sender(self, ws: ClientConnection) -> None:
        """Drain the outbox onto ``ws``, one message at a time (each send waits while the buffer is full)."""
        while True:
            msg = self.outbox.pop()
            if msg is None:
                self._outbox_ready.clear()
                await self._outbox_ready.wait()
                continue
            await ws.send(dump_message(msg))

    # ---- internals --------------------------------------------------------------------------------------------
    def _set_state(self, state: str, detail: str = "") -> None:
        if state == self.state.state and detail == self.state.detail:
            return
        self.state = LinkMsg(state=state, detail=detail[:500], surgery=self.settings.surgery_url)  # type: ignore[arg-type]
        log.info("link %s %s", state, detail)
        self.on_state(self.state)

    def _connect(self, url: str, write_limit: int = 32768) -> connect:
        tls: ssl.SSLContext | None = None
        if url.startswith("wss://"):
            ca = self.settings.surgery_ca
            tls = ssl.create_default_context(cafile=str(ca) if ca is not None else None)
        return connect(
            url,
            ssl=tls,
            additional_headers={"Authorization": f"Bearer {self.settings.link_token}"},
            compression=None,  # binary telemetry does not compress; deflate only costs CPU and delay
            max_size=MAX_MESSAGE_BYTES + 1024,
            open_timeout=self.settings.open_timeout_s,
            ping_interval=5,
            ping_timeout=10,
            write_limit=write_limit,
        )

    async def _run(self) -> None:
        s = self.settings
        delay = s.backoff_initial_s
        while True:
            self.attempts += 1
            self._set_state("connecting", f"attempt {self.attempts}")
            detail = ""
            was_up = False
            try:
                async with (
                    self._connect(s.telemetry_url) as tws,
                    self._connect(s.control_url, CONTROL_WRITE_LIMIT) as cws,
                ):
                    self.outbox.clear()
                    self._control = cws
                    self.refusals = {}
                    self._pings.clear()
                    tasks = [
                        asyncio.create_task(self._read_telemetry(tws)),
                        asyncio.create_task(self._read_control(cws)),
                        asyncio.create_task(self._pinger(cws)),
                        asyncio.create_task(self._sender(cws)),
                    ]
                    try:
                        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                    finally:
                        was_up = self.up
                        for t in tasks:
                            t.cancel()
                        await asyncio.gather(*tasks, return_exceptions=True)
                    for t in done:
                        exc = t.exception()
                        if exc is not None:
                            raise exc
                    detail = "surgery site closed the link"
            except ConnectionClosed as exc:
                rcvd = exc.rcvd
                detail = (
                    f"closed by the surgery site: {rcvd.code} {rcvd.reason}" if rcvd else f"connection lost ({exc})"
                )
            except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
                detail = f"cannot reach {s.surgery_url}: {type(exc).__name__}: {exc}"
                if isinstance(exc, OSError | TimeoutError):  # nothing (or no WebSocket server) answers there
                    detail += f"; is `telecath surgery-site` running at {s.surgery_url}? check --surgery"
            finally:
                self._control = None
                # Nothing queued for the old connection may reach the next one (the surgery site has stopped and
                # disarmed on the link loss; old commands would be stale).
                if dropped := self.outbox.clear():
                    log.warning("link down: %d queued command(s) not sent", dropped)
            if was_up:
                delay = s.backoff_initial_s
                self.attempts = 0
            self.retry_delay_s = delay
            after = f"retrying in {delay:.3g} s" + (
                f" (attempt {self.attempts + 1}; back-off capped at {s.backoff_max_s:.3g} s)" if self.attempts else ""
            )
            self._set_state("down", f"{detail}; {after}")
            await asyncio.sleep(delay)
            delay = min(delay * 2, s.backoff_max_s)

    def _parse(self, text: str | bytes) -> BaseModel | None:
        try:
            return parse_message(text)
        except ProtocolError as exc:
            self.bad_messages += 1
            log.warning("bad message from the surgery site (%s): %s", exc.code, exc)
            return None

    async def _read_telemetry(self, ws: ClientConnection) -> None:
        async for data in ws:
            t_received = self.clock_ns()
            if isinstance(data, bytes):
                if self.up:
                    self.on_frame(data, t_received)
                continue
            msg = self._parse(data)
            if msg is None:
                continue
            if isinstance(msg, HelloMsg):
                self.connects += 1
                self.on_message(msg)
                self._set_state("up", f"connected to {self.settings.surgery_url}")
                continue
            self.on_message(msg)

    async def _read_control(self, ws: ClientConnection) -> None:
        async for data in ws:
            t3 = self.clock_ns()
            msg = self._parse(data)
            if isinstance(msg, PongMsg):
                if self._pings.pop(msg.id, None) == msg.t0_ns:
                    self.clock.add_sample(msg.t0_ns, msg.t1_ns, msg.t2_ns, t3)
            elif isinstance(msg, ErrorMsg):
                # One warning per error code per connection, then DEBUG: a held key against a disarmed
                # manipulator is refused 30 times a second, and logging each would flood the console.
                self.refusals[msg.code] = self.refusals.get(msg.code, 0) + 1
                level = logging.WARNING if self.refusals[msg.code] == 1 else logging.DEBUG
                log.log(level, "surgery site refused a message (%s, %d so far on this link): %s",
                        msg.code, self.refusals[msg.code], msg.detail)  # fmt: skip
                self.on_message(msg)
            elif msg is not None:
                self.on_message(msg)

    async def _pinger(self, ws: ClientConnection) -> None:
        sent = 0
        while True:
            self._ping_id = (self._ping_id + 1) % 2**32
            t0 = self.clock_ns()
            self._pings[self._ping_id] = t0
            if len(self._pings) > 64:  # unanswered pings: forget the oldest
                self._pings.pop(next(iter(self._pings)))
            await ws.send(dump_message(PingMsg(id=self._ping_id, t0_ns=t0)))
            sent += 1
            await asyncio.sleep(FAST_PING_S if sent < FAST_PINGS else self.settings.ping_interval_s)
