"""The operation site's link in broker mode: the same face as :class:`app.operation_site.link.SurgeryLink`
(``start``, ``stop``, ``up``, ``send``, ``state``, ``clock``, callbacks), over NATS.

Subscribes to the rig's telemetry, images and events and to its own refusals; reads hello, chart and status from
the ``telecath_last`` KV bucket on every (re)connect, so a site that joins late has them at once. The link is
``up`` while the broker connection is, the hello is known and the surgery site answers clock pings
(request/reply on ``telecath.<rig>.clock``; :class:`app.net.clock.ClockSync` with the same error bound as the
direct link). nats-py reconnects by itself; subscriptions survive the reconnection.

The control lease (:mod:`app.broker.lease`): every third of its TTL the link reads the lease key and writes
what :func:`~app.broker.lease.plan` says (renew its own holding, take a free or lapsed one when
``take_lease``, accept one offered to it once :meth:`accept` was called). Commands, arms and feedback modes go
out only while this site holds the rig, with the holding's id in the ``Telecath-Lease`` header; stops and
emergency stops always go (the surgery site applies a stop from anyone).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import time
from collections.abc import Callable
from typing import Any

from nats.errors import Error as NatsError
from nats.js.errors import KeyNotFoundError, KeyWrongLastSequenceError
from pydantic import BaseModel

from app.broker.config import BrokerConfig
from app.broker.credentials import buckets, connect_options, connect_retrying
from app.broker.lease import Lease, LeaseView, NotLeaseHolder, Write, offer, plan, release
from app.broker.surgery_bridge import LEASE_HEADER, SITE_HEADER
from app.errors import ProtocolError, SafetyError
from app.net.clock import ClockSync
from app.protocol.messages import (
    ControlMsg,
    ErrorMsg,
    HelloMsg,
    LinkMsg,
    PingMsg,
    PongMsg,
    StopMsg,
    dump_message,
    parse_message,
)

__all__ = ["BrokerLink"]

log = logging.getLogger(__name__)
FAST_PINGS, FAST_PING_S = 5, 0.1
PING_TIMEOUT_S = 1.0
MISSED_PINGS_DOWN = 3  # unanswered pings in a row: the surgery site is gone (the link is down)
TELEMETRY_PENDING = 64  # frames a slow relay may have waiting in the client before the broker's copies drop


class BrokerLink:
    def __init__(
        self,
        config: BrokerConfig,
        on_frame: Callable[[bytes, int], None],
        on_message: Callable[[BaseModel], None],
        on_state: Callable[[LinkMsg], None],
        clock_ns: Callable[[], int] = time.monotonic_ns,
        ping_interval_s: float = 0.5,
    ) -> None:
        self.config = config
        self.subjects = config.subjects
        self.on_frame, self.on_message, self.on_state = on_frame, on_message, on_state
        self.clock_ns = clock_ns
        self.ping_interval_s = ping_interval_s
        self.clock = ClockSync()
        self.where = f"{config.url} rig {config.rig}"
        self.state = LinkMsg(state="connecting", surgery=self.where)
        self.connects = 0
        self.attempts = 0
        self.bad_messages = 0
        self.refusals: dict[str, int] = {}
        self.frames = 0
        self.view = LeaseView()
        self.lease_id = ""  # the holding this site wrote last (its own, while the view says so)
        self.lease_writes: list[str] = []  # kinds of the lease writes that succeeded, in order
        self._accept = False
        self.nc: Any = None
        self.kv_last: Any = None
        self.kv_lease: Any = None
        self._connected = False
        self._hello = False
        self._answering = False
        self._task: asyncio.Task[None] | None = None
        self._ping_id = 0
        self._missed = 0  # clock pings unanswered in a row

    # ---- lifetime ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="broker-link")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self.nc is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.nc.close(), 2.0)  # a broker that is away must not hold up shutdown

    @property
    def up(self) -> bool:
        return self.state.state == "up"

    def holds(self) -> bool:
        """Does this site hold the rig (its own holding is the one it last read, not lapsed by its clock)?"""
        cur = self.view.current(self.clock_ns())
        return cur is not None and cur.holder == self.config.site and cur.lease_id == self.lease_id

    async def send(self, msg: BaseModel) -> None:
        """Publish a command, stop or control action on the rig's control subject. Never waits for the network.
        Raises :class:`SafetyError` when the link is not up, or (except for stops) this site does not hold the rig."""
        if not self.up:
            raise SafetyError(f"the link to rig {self.config.rig} is {self.state.state}; the command was not sent")
        urgent = isinstance(msg, StopMsg) or (isinstance(msg, ControlMsg) and msg.action == "emergency_stop")
        if not urgent and not self.holds():
            cur = self.view.current(self.clock_ns())
            raise NotLeaseHolder(
                f"this site ({self.config.site}) does not hold rig {self.config.rig} (holder: "
                f"{cur.holder if cur else 'nobody'}); the holder's instructor can hand it over"
            )
        headers = {SITE_HEADER: self.config.site, LEASE_HEADER: self.lease_id}
        await self.nc.publish(self.subjects.control, dump_message(msg).encode(), headers=headers)

    # ---- lease actions (the instructor's) -----------------------------------------------------------------------
    async def offer(self, to: str) -> None:
        """Offer the rig to site ``to`` (it takes it when its instructor accepts). ValueError if not the holder."""
        await self._write(offer(self.view, self.config.site, to))

    async def release(self) -> None:
        await self._write(release(self.view, self.config.site))

    async def accept(self) -> bool:
        """Accept a hand-off offered to this site; True once this site holds the rig."""
        self._accept = True
        try:
            await self._lease_round()
        finally:
            self._accept = False
        return self.holds()

    def lease_status(self) -> dict[str, Any]:
        cur = self.view.current(self.clock_ns())
        seen = self.view.seen
        return {
            "site": self.config.site,
            "rig": self.config.rig,
            "holder": cur.holder if cur else None,
            "held_here": self.holds(),
            "offered_to": cur.offer_to if cur else "",
            "offered_here": bool(cur and cur.offer_to == self.config.site),
            "revision": seen.revision if seen else None,
            "ttl_ms": self.config.lease_ttl_ms,
            "writes": list(self.lease_writes),
        }

    # ---- internals --------------------------------------------------------------------------------------------
    def _set_state(self, state: str, detail: str = "") -> None:
        if state == self.state.state and detail == self.state.detail:
            return
        self.state = LinkMsg(state=state, detail=detail[:500], surgery=self.where)  # type: ignore[arg-type]
        log.info("broker link %s %s", state, detail)
        self.on_state(self.state)

    def _update_state(self) -> None:
        if not self._connected:
            self._set_state("down", f"broker {self.config.url} unreachable; reconnecting")
        elif not self._hello:
            self._set_state("connecting", f"broker up; waiting for the surgery site of rig {self.config.rig}")
        elif not self._answering and self._missed < MISSED_PINGS_DOWN:
            self._set_state("connecting", f"waiting for the surgery site of rig {self.config.rig} to answer")
        elif not self._answering:
            self._set_state("down", f"the surgery site of rig {self.config.rig} does not answer (clock pings)")
        else:
            if not self.up:
                self.connects += 1
                self.attempts = 0
            self._set_state("up", f"connected to rig {self.config.rig} through {self.config.url}")

    async def _on_disconnected(self) -> None:
        self._connected = False
        self._answering = False
        self._update_state()

    async def _on_reconnected(self) -> None:
        self._connected = True
        await self._load_last_values()
        self._update_state()

    async def _on_error(self, exc: Exception) -> None:
        log.warning("broker: %s", exc)

    def _on_connect_failure(self, exc: Exception, attempt: int, retry_in_s: float) -> None:
        self.attempts = attempt
        self._set_state(
            "down",
            f"cannot reach broker {self.config.url}: {exc}; attempt {attempt}, "
            f"retrying in {retry_in_s:.2g} s; is `telecath broker` running there? check --broker",
        )

    async def _run(self) -> None:
        opts = connect_options(self.config.credentials, self.config.url, f"telecath-operation-{self.config.site}")
        opts.update(disconnected_cb=self._on_disconnected, reconnected_cb=self._on_reconnected, error_cb=self._on_error)
        self.nc = await connect_retrying(opts, self._on_connect_failure)
        self.attempts += 1  # the one that succeeded
        try:
            self.kv_last, self.kv_lease = await buckets(self.nc)
        except NatsError as exc:
            self._set_state(
                "down", f"broker {self.config.url} has no telecath KV buckets ({exc}): start it with `telecath broker`"
            )
            return
        await self.nc.subscribe(self.subjects.telemetry, cb=self._on_binary, pending_msgs_limit=TELEMETRY_PENDING)
        await self.nc.subscribe(self.subjects.images, cb=self._on_binary, pending_msgs_limit=TELEMETRY_PENDING)
        await self.nc.subscribe(self.subjects.events, cb=self._on_event)
        if self.config.role != "viewer":
            await self.nc.subscribe(self.subjects.errors(self.config.site), cb=self._on_refusal)
        self._connected = True
        await self._load_last_values()
        self._update_state()
        await asyncio.gather(self._pinger(), self._lease_loop())

    async def _load_last_values(self) -> None:
        for what in ("hello", "chart", "status"):
            try:
                entry = await self.kv_last.get(self.subjects.last_key(what))
            except (KeyNotFoundError, NatsError, TimeoutError):
                continue
            msg = self._parse(entry.value or b"")
            if msg is not None:
                self._deliver(msg)

    def _parse(self, data: bytes) -> BaseModel | None:
        try:
            return parse_message(data)
        except ProtocolError as exc:
            self.bad_messages += 1
            log.warning("bad message from rig %s (%s): %s", self.config.rig, exc.code, exc)
            return None

    def _deliver(self, msg: BaseModel) -> None:
        if isinstance(msg, HelloMsg):
            self._hello = True
            self.on_message(msg)
            self._update_state()
            return
        self.on_message(msg)

    async def _on_binary(self, msg: Any) -> None:
        t = self.clock_ns()
        if self.up:
            self.frames += 1
            self.on_frame(msg.data, t)

    async def _on_event(self, msg: Any) -> None:
        parsed = self._parse(msg.data)
        if parsed is not None:
            self._deliver(parsed)

    async def _on_refusal(self, msg: Any) -> None:
        parsed = self._parse(msg.data)
        if isinstance(parsed, ErrorMsg):
            self.refusals[parsed.code] = self.refusals.get(parsed.code, 0) + 1
            level = logging.WARNING if self.refusals[parsed.code] == 1 else logging.DEBUG
            log.log(level, "rig %s refused a message (%s): %s", self.config.rig, parsed.code, parsed.detail)
            self.on_message(parsed)

    async def _pinger(self) -> None:
        sent = 0
        while True:
            if self._connected:
                self._ping_id = (self._ping_id + 1) % 2**32
                t0 = self.clock_ns()
                ping = dump_message(PingMsg(id=self._ping_id, t0_ns=t0)).encode()
                try:
                    reply = await self.nc.request(self.subjects.clock, ping, timeout=PING_TIMEOUT_S)
                    t3 = self.clock_ns()
                    pong = parse_message(reply.data, allowed=(PongMsg,))
                    assert isinstance(pong, PongMsg)
                    if pong.id == self._ping_id and pong.t0_ns == t0:
                        self.clock.add_sample(pong.t0_ns, pong.t1_ns, pong.t2_ns, t3)
                    self._missed = 0
                    self._answering = True
                except (NatsError, TimeoutError, ProtocolError):
                    self._missed += 1
                    if self._missed >= MISSED_PINGS_DOWN:
                        self._answering = False
                self._update_state()
            sent += 1
            await asyncio.sleep(FAST_PING_S if sent < FAST_PINGS else self.ping_interval_s)

    async def _lease_loop(self) -> None:
        while True:
            if self._connected:
                with contextlib.suppress(NatsError, TimeoutError):
                    await self._lease_round()
            await asyncio.sleep(self.config.lease_ttl_ms / 3000)

    async def _read_lease(self) -> None:
        try:
            entry = await self.kv_lease.get(self.subjects.lease_key)
            lease: Lease | None = Lease.decode(entry.value or b"")
            revision = int(entry.revision or 0)
        except KeyNotFoundError:
            lease, revision = None, 0
        except ProtocolError:
            lease, revision = None, -1
        self.view.observe(lease, revision, self.clock_ns())

    async def _lease_round(self) -> None:
        await self._read_lease()
        w = plan(
            self.view,
            self.config.site,
            self.clock_ns(),
            want=self.config.take_lease,
            accept=self._accept,
            ttl_ms=self.config.lease_ttl_ms,
            new_id=lambda: secrets.token_hex(8),
        )
        if w is not None:
            await self._write(w)

    async def _write(self, w: Write) -> None:
        """Compare-and-set ``w``; on success the view takes the written value (a lost race: re-read next round)."""
        key = self.subjects.lease_key
        try:
            if w.value is None:
                await self.kv_lease.delete(key, last=w.last)
                revision = 0
            elif w.last <= 0:
                revision = await self.kv_lease.create(key, w.value.encode())
            else:
                revision = await self.kv_lease.update(key, w.value.encode(), last=w.last)
        except KeyWrongLastSequenceError:
            log.info("lease %s of rig %s lost a race; re-reading", w.kind, self.config.rig)
            return
        if w.value is not None:
            self.lease_id = w.value.lease_id
        self.lease_writes.append(w.kind)
        self.view.observe(w.value, revision, self.clock_ns())
        if w.kind in ("take", "accept", "create"):
            log.warning("site %s now holds rig %s (%s)", self.config.site, self.config.rig, w.kind)
