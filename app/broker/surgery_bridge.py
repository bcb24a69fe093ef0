"""The surgery site's side of broker mode: publish the rig, take commands only from the lease holder.

Attached to a :class:`~app.surgery_site.server.SurgerySite` (``site.attachments``), it

- is one more fan-out client of the site's telemetry (:mod:`app.fanout`: its own newest-wins slots, so a slow
  broker connection delays no WebSocket subscriber and vice versa): each frame goes out unchanged (stamped sent
  like every copy) on ``telecath.<rig>.telemetry``, image frames on ``.images``, events and statuses on
  ``.events``; hello, chart and the latest status are also kept in the ``telecath_last`` KV bucket, so a site
  that joins late has them at once;
- takes commands, stops and control actions from ``telecath.<rig>.control``: a stop (or emergency stop) is
  applied whoever sends it; everything else only when its ``Telecath-Lease`` header names the holding the
  site last read from the lease bucket (:class:`app.broker.lease.LeaseGate`); refusals go back to the sender
  on ``telecath.<rig>.errors.<site>``. A stop waiting behind other messages is applied first and makes the
  commands queued ahead of it moot (as on ``/ws/control``, :mod:`app.inbound`);
- answers clock pings on ``telecath.<rig>.clock`` (request/reply) with the same pong as ``/ws/control``;
- treats the end of a holding (lapsed, released, handed over) and the loss of its broker connection as a
  control link drop: stop and disarm (:meth:`SurgerySite.control_lost`); motion only after an explicit re-arm.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import deque
from typing import Any

from nats.errors import Error as NatsError
from nats.js.errors import KeyNotFoundError

from app.broker.config import BrokerConfig
from app.broker.credentials import buckets, connect_options, connect_retrying
from app.broker.lease import Lease, LeaseGate, NotLeaseHolder
from app.errors import ProtocolError, SafetyError
from app.inbound import _moot, _urgent, pong
from app.protocol.image_frame import KIND_IMAGE, peek_kind
from app.protocol.messages import (
    CommandMsg,
    ControlMsg,
    ErrorMsg,
    FeedbackModeMsg,
    PingMsg,
    StopMsg,
    dump_message,
    parse_message,
)

__all__ = ["LEASE_HEADER", "SITE_HEADER", "SurgeryBridge"]

log = logging.getLogger(__name__)

LEASE_HEADER = "Telecath-Lease"
SITE_HEADER = "Telecath-Site"
ACCEPTS = (CommandMsg, StopMsg, ControlMsg, FeedbackModeMsg)
LEASE_POLL_S = 0.05  # how often the lease key is read (a renewal is seen at most this late)
MAX_QUEUED = 256


class SurgeryBridge:
    def __init__(self, config: BrokerConfig) -> None:
        self.config = config
        self.subjects = config.subjects
        self.gate = LeaseGate()
        self.nc: Any = None
        self.kv_last: Any = None
        self.kv_lease: Any = None
        self.connected = False
        self.connects = 0
        self.disconnects = 0
        self.received = 0  # control-subject messages
        self.applied = 0
        self.refused_lease = 0  # commands without the current lease
        self.superseded = 0
        self.lease_ends: list[str] = []
        self.published_frames = 0
        self._queue: deque[tuple[Any, str, str, int]] = deque()  # (parsed message, sender site, lease id, t1)
        self._wake = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._status_text: str | None = None
        self._status_wake = asyncio.Event()
        self.site: Any = None
        self._client: Any = None
        self._refusals: dict[str, int] = {}  # per sender site: the count ErrorMsg carries

    # ---- lifetime ---------------------------------------------------------------------------------------------
    async def start(self, site: Any) -> None:
        self.site = site
        loop = asyncio.get_running_loop()
        self._tasks.append(loop.create_task(self._run(), name="broker-surgery"))

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()
        if self._client is not None:
            self.site.telemetry_clients -= 1
            await self.site.fanout.remove(self._client)
            self._client = None
        if self.nc is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.nc.close(), 2.0)  # a broker that is away must not hold up shutdown

    def _on_connect_failure(self, exc: Exception, attempt: int, retry_in_s: float) -> None:
        log.warning("broker %s unreachable (%s); retrying in %.1f s", self.config.url, exc, retry_in_s)

    async def _run(self) -> None:
        opts = connect_options(self.config.credentials, self.config.url, f"telecath-surgery-{self.config.rig}")
        opts.update(disconnected_cb=self._on_disconnected, reconnected_cb=self._on_reconnected, error_cb=self._on_error)
        self.nc = await connect_retrying(opts, self._on_connect_failure)
        try:
            self.kv_last, self.kv_lease = await buckets(self.nc)
        except NatsError as exc:
            log.error(
                "broker %s has no telecath KV buckets (%s): start it with `telecath broker`; rig %s is not published",
                self.config.url,
                exc,
                self.config.rig,
            )
            return
        await self.nc.subscribe(self.subjects.control, cb=self._on_control)
        await self.nc.subscribe(self.subjects.clock, cb=self._on_clock)
        self.connected = True
        self.connects += 1
        await self._publish_last_values()
        site = self.site
        self._client = site.fanout.add(self._send_bytes, self._send_text, name="broker")
        site.telemetry_clients += 1
        log.info("broker: rig %s published on %s", self.config.rig, self.config.url)
        await asyncio.gather(self._apply_loop(), self._lease_loop(), self._status_loop())

    async def _publish_last_values(self) -> None:
        for what, msg in (("hello", self.site.hello), ("chart", self.site.chart)):
            text = dump_message(msg)
            await self.kv_last.put(self.subjects.last_key(what), text.encode())
            await self.nc.publish(self.subjects.events, text.encode())

    # ---- broker connection --------------------------------------------------------------------------------------
    async def _on_disconnected(self) -> None:
        if not self.connected:
            return
        self.connected = False
        self.disconnects += 1
        log.warning("broker: connection to %s lost", self.config.url)
        self._end(self.gate.lose("the broker connection was lost"))
        self._queue.clear()  # nothing that waited may act after the loss

    async def _on_reconnected(self) -> None:
        self.connected = True
        self.connects += 1
        log.info("broker: reconnected to %s", self.config.url)
        with contextlib.suppress(Exception):
            await self._publish_last_values()

    async def _on_error(self, exc: Exception) -> None:
        log.warning("broker: %s", exc)

    def _end(self, ends: list[Any]) -> None:
        for e in ends:
            self.lease_ends.append(e.reason)
            self.site.control_lost(e.reason)
            self._queue.clear()  # commands of the ended holding, still waiting, never apply

    # ---- telemetry out ------------------------------------------------------------------------------------------
    async def _send_bytes(self, raw: bytes) -> None:
        if not self.connected:
            return  # nothing is kept for a broker that is away: the next frame is newer anyway
        subject = self.subjects.images if peek_kind(raw) == KIND_IMAGE else self.subjects.telemetry
        await self.nc.publish(subject, raw)
        self.published_frames += 1

    async def _send_text(self, text: str) -> None:
        if not self.connected:
            return
        await self.nc.publish(self.subjects.events, text.encode())
        if text.startswith('{"type":"status"'):
            self._status_text = text  # the KV copy: newest wins, written by its own task
            self._status_wake.set()

    async def _status_loop(self) -> None:
        while True:
            await self._status_wake.wait()
            self._status_wake.clear()
            text, self._status_text = self._status_text, None
            if text is not None and self.connected:
                with contextlib.suppress(NatsError, TimeoutError):
                    await self.kv_last.put(self.subjects.last_key("status"), text.encode())

    # ---- commands in ------------------------------------------------------------------------------------------
    async def _on_control(self, msg: Any) -> None:
        t1 = self.site.clock_ns()
        self.received += 1
        headers = msg.headers or {}
        sender = str(headers.get(SITE_HEADER, ""))
        try:
            parsed = parse_message(msg.data, allowed=ACCEPTS)
        except ProtocolError as exc:
            await self._refuse(sender, exc)
            return
        if len(self._queue) >= MAX_QUEUED and _urgent(dump_message(parsed), ACCEPTS) is None:
            await self._refuse(sender, SafetyError("too many commands waiting on the surgery site; slow down"))
            return
        self._queue.append((parsed, sender, str(headers.get(LEASE_HEADER, "")), t1))
        self._wake.set()

    def _next(self) -> tuple[tuple[Any, str, str, int] | None, list[Any]]:
        """The next message, a waiting stop first (what it makes moot is returned to count)."""
        if not self._queue:
            return None, []
        urgent_at = next((i for i, it in enumerate(self._queue) if self._is_urgent(it[0])), None)
        if urgent_at is None or urgent_at == 0:
            return self._queue.popleft(), []
        urgent = self._queue[urgent_at][0]
        kept, moot = deque(), []
        for _ in range(urgent_at):
            item = self._queue.popleft()
            m = _moot(dump_message(item[0]), urgent)
            (moot if m is not None else kept).append(item)
        stop = self._queue.popleft()
        self._queue.extendleft(reversed(kept))
        return stop, [it[0] for it in moot]

    @staticmethod
    def _is_urgent(msg: Any) -> bool:
        return isinstance(msg, StopMsg) or (isinstance(msg, ControlMsg) and msg.action == "emergency_stop")

    async def _apply_loop(self) -> None:
        while True:
            item, moot = self._next()
            if moot:
                self.superseded += len(moot)
                self.site.overtaken(moot)
            if item is None:
                self._wake.clear()
                await self._wake.wait()
                continue
            msg, sender, lease_id, t1 = item
            now = self.site.clock_ns()
            self._end(self.gate.tick(now))
            if not self._is_urgent(msg) and not self.gate.admits(lease_id, now):
                self.refused_lease += 1
                holder = self.gate.active.holder if self.gate.active is not None else "nobody"
                await self._refuse(
                    sender,
                    NotLeaseHolder(
                        f"site {sender or '?'} does not hold rig {self.config.rig} (holder: {holder}); only stops are "
                        "taken from it: ask the holder's instructor to hand the rig over"
                    ),
                )
                continue
            try:
                self.site.apply(msg, t1)
                self.applied += 1
            except (ProtocolError, SafetyError) as exc:
                self.site.bad_messages += 1
                await self._refuse(sender, exc)
            except Exception:  # a bug must not end the command loop (stops behind it would never apply)
                log.exception("broker: applying %r failed", msg)

    async def _refuse(self, sender: str, exc: ProtocolError | SafetyError) -> None:
        if not sender or not self.connected:
            return
        self._refusals[sender] = self._refusals.get(sender, 0) + 1
        err = ErrorMsg(code=exc.code, detail=str(exc)[:1000], count=self._refusals[sender])
        with contextlib.suppress(NatsError, ValueError):
            await self.nc.publish(self.subjects.errors(sender), dump_message(err).encode())

    async def _on_clock(self, msg: Any) -> None:
        t1 = self.site.clock_ns()
        try:
            ping = parse_message(msg.data, allowed=(PingMsg,))
        except ProtocolError:
            return
        assert isinstance(ping, PingMsg)
        with contextlib.suppress(NatsError):
            await msg.respond(pong(ping, t1, self.site.clock_ns()).encode())

    # ---- the lease ----------------------------------------------------------------------------------------------
    async def _lease_loop(self) -> None:
        while True:
            now = self.site.clock_ns()
            self._end(self.gate.tick(now))
            if self.connected:
                read = await self._read_lease()
                if read is not None:
                    self._end(self.gate.observe(read[0], read[1], self.site.clock_ns()))
            await asyncio.sleep(LEASE_POLL_S)

    async def _read_lease(self) -> tuple[Lease | None, int] | None:
        """The lease key's value and revision (None, 0: no key), or None when the broker did not answer."""
        try:
            entry = await self.kv_lease.get(self.subjects.lease_key)
            return Lease.decode(entry.value or b""), int(entry.revision or 0)
        except KeyNotFoundError:
            return None, 0
        except ProtocolError as exc:
            log.warning("broker: bad lease value for rig %s: %s", self.config.rig, exc)
            return None, -1
        except (NatsError, TimeoutError):
            return None

    def status(self) -> dict[str, Any]:
        active = self.gate.active
        return {
            "url": self.config.url,
            "rig": self.config.rig,
            "connected": self.connected,
            "connects": self.connects,
            "holder": active.holder if active is not None else None,
            "received": self.received,
            "applied": self.applied,
            "refused_lease": self.refused_lease,
            "lease_ends": len(self.lease_ends),
            "published_frames": self.published_frames,
        }
