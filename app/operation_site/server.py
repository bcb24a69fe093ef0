"""The operation site's server: relays the surgery site's telemetry to browsers on ``/ws`` and their commands
back, serves the chart page (``app/static/``), and hosts components (3D scene, OpenIGTLink, recorder).

Every browser gets the link state, the latest hello and the chart on connect, then each telemetry frame with
a RELAY section appended (docs/protocol.md). One slow browser never delays the others (:mod:`fanout`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterable
from typing import Any

from fastapi import FastAPI, WebSocket
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from starlette.websockets import WebSocketDisconnect

from app.errors import ProtocolError, SafetyError
from app.operation_site.components import Component, TelemetrySubscriber
from app.operation_site.fanout import Client, Fanout
from app.operation_site.link import SurgeryLink
from app.operation_site.settings import OperationSettings
from app.protocol.image_frame import KIND_IMAGE, add_relay, peek_kind
from app.protocol.messages import (
    ChartMsg,
    CommandMsg,
    DrawnMsg,
    ErrorMsg,
    FeedbackModeMsg,
    HelloMsg,
    LinkMsg,
    PingMsg,
    PongMsg,
    StopMsg,
    dump_message,
    parse_message,
)
from app.protocol.telemetry import Relay, Telemetry, append_relay, decode_telemetry

__all__ = ["OperationSite", "create_app"]

log = logging.getLogger(__name__)

BROWSER_ACCEPTS = (CommandMsg, StopMsg, PingMsg, DrawnMsg, FeedbackModeMsg)


class OperationSite:
    """Implements :class:`app.operation_site.components.SiteContext`; one per app."""

    def __init__(
        self,
        settings: OperationSettings,
        components: Iterable[Component] = (),
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.settings = settings
        self.components = tuple(components)
        self.clock_ns = clock_ns
        self.fanout = Fanout()
        self.link = SurgeryLink(settings, self._on_frame, self._on_message, self._on_state, clock_ns)
        self._subscribers: list[TelemetrySubscriber] = []
        self._hello: HelloMsg | None = None
        self._chart: ChartMsg | None = None
        self.latest: Telemetry | None = None
        self.frames_relayed = 0
        self.bad_frames = 0
        self.bad_messages = 0
        self.commands_forwarded = 0
        self.drawn: deque[DrawnMsg] = deque(maxlen=600)

    # ---- SiteContext ----------------------------------------------------------------------------------------------
    def subscribe(self, subscriber: TelemetrySubscriber) -> None:
        if subscriber not in self._subscribers:
            self._subscribers.append(subscriber)

    def unsubscribe(self, subscriber: TelemetrySubscriber) -> None:
        with contextlib.suppress(ValueError):
            self._subscribers.remove(subscriber)

    async def send_command(self, msg: CommandMsg | StopMsg, *, origin: str) -> None:
        if isinstance(msg, CommandMsg):
            msg = msg.model_copy(update={"t_relayed_ns": self.clock_ns()})
        log.debug("command from %s: %s", origin, msg)
        await self.link.send(msg)
        self.commands_forwarded += 1

    def latest_hello(self) -> HelloMsg | None:
        return self._hello

    def latest_chart(self) -> ChartMsg | None:
        return self._chart

    # ---- lifetime -------------------------------------------------------------------------------------------------
    async def start(self) -> None:
        self.link.start()
        for c in self.components:
            await c.start(self)

    async def stop(self) -> None:
        for c in reversed(self.components):
            try:
                await c.stop()
            except Exception:
                log.exception("component %s failed to stop", getattr(c, "name", c))
        await self.link.stop()
        await self.fanout.aclose()

    # ---- link callbacks (on the loop) -----------------------------------------------------------------------------
    def _relay(self, t_received_ns: int) -> Relay:
        err = self.link.clock.error_ns
        return Relay(
            t_received_ns=t_received_ns,
            t_relayed_ns=self.clock_ns(),
            offset_ns=-self.link.clock.offset_ns,  # operation minus surgery
            offset_error_ns=err if err is not None else -1,  # -1: not synchronised yet
        )

    def _on_frame(self, raw: bytes, t_received_ns: int) -> None:
        try:
            if peek_kind(raw) == KIND_IMAGE:  # JPEG feedback (the paper's baseline): relayed on its own slot
                self.fanout.publish_frame(add_relay(raw, self._relay(t_received_ns)), KIND_IMAGE)
                return
            frame = decode_telemetry(raw)
        except ProtocolError as exc:
            self.bad_frames += 1
            log.warning("dropped a bad binary frame from the surgery site: %s", exc)
            return
        relay = self._relay(t_received_ns)
        out = append_relay(raw, relay)
        self.fanout.publish_frame(out)
        self.frames_relayed += 1
        frame = dataclasses.replace(frame, relay=relay)
        self.latest = frame
        for sub in tuple(self._subscribers):
            try:
                sub.on_telemetry(frame, out)
            except Exception:
                log.exception("subscriber %r failed on a frame", sub)

    def _notify(self, msg: BaseModel) -> None:
        for sub in tuple(self._subscribers):
            try:
                sub.on_message(msg)
            except Exception:
                log.exception("subscriber %r failed on a message", sub)

    def _on_message(self, msg: BaseModel) -> None:
        if isinstance(msg, HelloMsg):
            self._hello = msg
        elif isinstance(msg, ChartMsg):
            self._chart = msg
        self.fanout.publish_json(dump_message(msg))
        self._notify(msg)

    def _on_state(self, msg: LinkMsg) -> None:
        self.fanout.publish_json(dump_message(msg))
        self._notify(msg)

    # ---- browsers -------------------------------------------------------------------------------------------------
    def initial_messages(self) -> list[str]:
        out = [dump_message(self.link.state)]
        out += [dump_message(m) for m in (self._hello, self._chart) if m is not None]
        return out

    def status(self) -> dict[str, Any]:
        return {
            "link": self.link.state.model_dump(),
            "offset_ns": -self.link.clock.offset_ns,
            "offset_error_ns": self.link.clock.error_ns,
            "clock_samples": self.link.clock.samples,
            "frames_relayed": self.frames_relayed,
            "bad_frames": self.bad_frames,
            "bad_messages": self.bad_messages,
            "commands_forwarded": self.commands_forwarded,
            "browsers": [
                {"name": c.name, "sent": c.sent_frames, "dropped": c.dropped_frames} for c in self.fanout.clients
            ],
            "drawn_reports": len(self.drawn),
            "components": [getattr(c, "name", type(c).__name__) for c in self.components],
        }


async def _close_when_dropped(client: Client, ws: WebSocket) -> None:
    await client.closed.wait()
    with contextlib.suppress(Exception):
        await ws.close(code=1013, reason=client.close_reason[:120])


async def _serve_browser(site: OperationSite, ws: WebSocket) -> None:
    await ws.accept()
    client = site.fanout.add(ws.send_bytes, ws.send_text, initial=site.initial_messages(), name="browser")
    watcher = asyncio.create_task(_close_when_dropped(client, ws))
    bad = 0
    try:
        while True:
            message = await ws.receive()
            t1 = site.clock_ns()
            if message["type"] == "websocket.disconnect":
                break
            text = message.get("text")
            try:
                if text is None:
                    raise ProtocolError("binary messages are not accepted from browsers; send JSON text", "binary")
                msg = parse_message(text, allowed=BROWSER_ACCEPTS)
                if isinstance(msg, PingMsg):
                    client.offer_json(
                        dump_message(PongMsg(id=msg.id, t0_ns=msg.t0_ns, t1_ns=t1, t2_ns=site.clock_ns()))
                    )
                elif isinstance(msg, CommandMsg | StopMsg):
                    await site.send_command(msg, origin=f"browser:{client.name}")
                elif isinstance(msg, DrawnMsg):
                    site.drawn.append(msg)
                    site._notify(msg)
                else:
                    site._notify(msg)
            except (ProtocolError, SafetyError) as exc:
                bad += 1
                site.bad_messages += 1
                code = exc.code if isinstance(exc, ProtocolError) else "link_down"
                client.offer_json(dump_message(ErrorMsg(code=code, detail=str(exc)[:1000], count=bad)))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        watcher.cancel()
        await site.fanout.remove(client)


def create_app(
    settings: OperationSettings,
    components: Iterable[Component] = (),
    clock_ns: Callable[[], int] = time.monotonic_ns,
) -> FastAPI:
    """The operation site as an ASGI app; the link and the components start and stop with its lifespan.
    ``app.state.site`` is the :class:`OperationSite` (the :class:`SiteContext` components receive)."""
    site = OperationSite(settings, components, clock_ns)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await site.start()
        try:
            yield
        finally:
            await site.stop()

    app = FastAPI(title="telecath operation site", lifespan=lifespan)
    app.state.site = site

    @app.websocket("/ws")
    async def browser(ws: WebSocket) -> None:
        await _serve_browser(site, ws)

    @app.get("/api/status")
    async def status() -> JSONResponse:
        return JSONResponse(site.status())

    @app.get("/healthz")
    async def healthz() -> JSONResponse:
        return JSONResponse({"ok": True, "site": "operation", "link": site.link.state.state})

    app.mount("/", StaticFiles(directory=settings.static_dir, html=True), name="static")
    return app
