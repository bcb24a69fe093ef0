"""The operation site's server: relays the surgery site's telemetry to browsers on ``/ws`` and their commands
back, serves the chart page (``app/static/``), and hosts components (3D scene, OpenIGTLink, recorder).

Every browser gets the link state, the latest hello and the chart on connect, then each telemetry frame with
a RELAY section appended (docs/protocol.md). One slow browser never delays the others (:mod:`app.fanout`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hmac
import logging
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Annotated, Any
from urllib.parse import urlsplit

from fastapi import FastAPI, Header, HTTPException, WebSocket
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from starlette.datastructures import Headers
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.responses import PlainTextResponse
from starlette.types import Receive, Scope, Send
from starlette.websockets import WebSocketDisconnect

from app.errors import ProtocolError, SafetyError
from app.fanout import Client, Fanout, close_when_dropped
from app.inbound import pong, serve_inbound
from app.interfaces import ManipulatorLimits
from app.net.jpeg_feedback import relay_image_frame
from app.operation_site.link import SurgeryLink
from app.operation_site.scene_proxy import scene_router
from app.operation_site.sessions_api import make_router
from app.operation_site.settings import OperationSettings
from app.ports import Component, TelemetrySubscriber
from app.protocol.image_frame import KIND_IMAGE, ImageFrame, peek_kind
from app.protocol.messages import (
    ChartMsg,
    CommandMsg,
    ControlMsg,
    DrawnMsg,
    ErrorMsg,
    EventMsg,
    FeedbackModeMsg,
    HelloMsg,
    JoinMsg,
    LinkMsg,
    PingMsg,
    SessionStateMsg,
    StatusMsg,
    StopMsg,
    dump_message,
    parse_message,
)
from app.protocol.telemetry import Relay, Telemetry, append_relay, capture_on_operation_clock, decode_telemetry
from app.recording.recorder import Recorder
from app.safety.guards import KeyedRateLimit, RateLimited
from app.serving import api_docs_options, site_lifespan, tune_for_latency
from app.sessions.registry import Participant, SessionRegistry, cli_safe_token
from app.sessions.roles import Action, PermissionDenied, Role
from app.sessions.scene_gate import LIVE, SceneGate
from app.sessions.service import Outbound, SessionService

__all__ = ["OperationSite", "create_app"]

log = logging.getLogger(__name__)

BROWSER_ACCEPTS = (CommandMsg, StopMsg, PingMsg, DrawnMsg, FeedbackModeMsg, ControlMsg)
CLOSE_POLICY = 1008
CLOSE_TRY_LATER = 1013


class OperationSite:
    """Implements :class:`app.ports.SiteContext`; one per app."""

    def __init__(
        self,
        settings: OperationSettings,
        components: Iterable[Component] = (),
        clock_ns: Callable[[], int] = time.monotonic_ns,
        wall_ns: Callable[[], int] = time.time_ns,
        broker: Any = None,
    ) -> None:
        self.settings = settings
        self.components = tuple(components)
        self.clock_ns = clock_ns
        self.fanout = Fanout()
        self.link: Any = SurgeryLink(settings, self._on_frame, self._on_message, self._on_state, clock_ns)
        if broker is not None:  # broker mode (app/broker/link.py): the same face, over NATS
            from app.broker.link import BrokerLink

            self.link = BrokerLink(broker, self._on_frame, self._on_message, self._on_state, clock_ns)
        self._subscribers: list[TelemetrySubscriber] = []
        self._hello: HelloMsg | None = None
        self._chart: ChartMsg | None = None
        self.latest: Telemetry | None = None
        self.frames_relayed = 0
        self.images_relayed = 0
        self.bad_frames = 0
        self.bad_messages = 0
        self.commands_forwarded = 0
        self.drawn: deque[DrawnMsg] = deque(maxlen=600)
        # Sessions: who may do what (docs/security.md). The key creates sessions; keep it out of logs.
        self.instructor_key = settings.instructor_key or cli_safe_token(24)
        self.recorder = Recorder(settings.db_path) if settings.db_path is not None else None
        self.sessions = SessionService(
            SessionRegistry(ttl_s=settings.invitation_ttl_s, wall_ns=wall_ns),
            ManipulatorLimits(),
            settings.public_url or f"http://{settings.host}:{settings.port}",
            recorder=self.recorder,
        )
        self.participants: dict[str, tuple[Participant, Client]] = {}
        self.scene_gate = SceneGate()  # who may open the 3D views under /3d/ (app/operation_site/scene_proxy.py)
        self.sockets: dict[str, WebSocket] = {}  # participant id -> its /ws (to disconnect on revoke / end)
        self.sessions.restore()  # invitations kept in the recording work across a restart until they expire
        # Joins per invitation and per address (an observer link must not be a way to flood every session).
        self.join_limits = {
            kind: KeyedRateLimit(settings.join_rate_per_s, settings.join_burst, f"join{what}")
            for kind, what in (("invitation", " with this invitation"), ("address", " from this address"))
        }
        self._next_seq = 1  # commands are re-sequenced on the site link (continuing above the surgery site's)

    # ---- SiteContext ----------------------------------------------------------------------------------------------
    def subscribe(self, subscriber: TelemetrySubscriber) -> None:
        if subscriber not in self._subscribers:
            self._subscribers.append(subscriber)

    def unsubscribe(self, subscriber: TelemetrySubscriber) -> None:
        with contextlib.suppress(ValueError):
            self._subscribers.remove(subscriber)

    async def send_command(self, msg: CommandMsg | StopMsg, *, origin: str) -> None:
        """A command from a component (Wiimote handle, OpenIGTLink): checked like a browser's — it acts for
        the current control holder — then forwarded. Raises ``SafetyError`` when refused."""
        await self.forward(self.sessions.local_master(origin, msg, self.clock_ns()), origin=origin)

    async def forward(self, msg: CommandMsg | StopMsg, *, origin: str) -> None:
        """Forward a checked command to the surgery site. Every master (browsers, OpenIGTLink, Wiimote) numbers its own
        commands; on the site link they are re-numbered from one counter, so the surgery site can refuse
        anything replayed or out of order. Stops go with seq 0: a stop is always safe to apply."""
        if isinstance(msg, CommandMsg):
            now = self.clock_ns()
            # On the surgery site's clock, for its freshness rule (docs/security.md, "Hold or disarm"); never
            # what a browser put there.
            fwd = self.link.clock.local_to_remote(now) if self.link.clock.synced else None
            msg = msg.model_copy(update={"t_relayed_ns": now, "t_forwarded_ns": fwd, "seq": self._next_seq})
            self._next_seq += 1
        else:
            msg = msg.model_copy(update={"seq": 0})
        log.debug("command from %s: %s", origin, msg)
        await self.link.send(msg)
        self.commands_forwarded += 1

    def latest_hello(self) -> HelloMsg | None:
        return self._hello

    def latest_chart(self) -> ChartMsg | None:
        return self._chart

    # ---- lifetime -------------------------------------------------------------------------------------------------
    async def start(self) -> None:
        tune_for_latency()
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
        if self.recorder is not None:
            self.recorder.close()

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
                self._on_image(raw, t_received_ns)
                return
            frame = decode_telemetry(raw)
        except ProtocolError as exc:
            self.bad_frames += 1
            log.warning("dropped a bad binary frame from the surgery site: %s", exc)
            return
        relay = self._relay(t_received_ns)
        out = append_relay(raw, relay)
        frame = dataclasses.replace(frame, relay=relay)
        # Recorded before it is fanned out: whatever a browser saw is on disk (app/recording/recorder.py).
        captured = capture_on_operation_clock(frame)
        delay_ms = None if captured is None else (t_received_ns - captured) / 1e6
        self.sessions.record_telemetry(frame, out, t_received_ns, delay_ms)
        self.fanout.publish_frame(out)
        self.frames_relayed += 1
        self.latest = frame
        # The components (delay monitor, 3D scene, OpenIGTLink...) run after the browsers' senders, which
        # publish_frame has just woken: their bookkeeping never delays the feedback itself.
        asyncio.get_running_loop().call_soon(self._tell_subscribers, frame, out)

    def _tell_subscribers(self, frame: Telemetry, out: bytes) -> None:
        for sub in tuple(self._subscribers):
            try:
                sub.on_telemetry(frame, out)
            except Exception:
                log.exception("subscriber %r failed on a frame", sub)

    def _on_image(self, raw: bytes, t_received_ns: int) -> None:
        """An image frame: fanned out on the image slot; subscribers with ``on_image`` (the delay monitor)
        see it too, so image mode's delays are measured like the coordinates'. Raises ProtocolError."""
        image, out = relay_image_frame(raw, self._relay(t_received_ns))
        self.fanout.publish_frame(out, KIND_IMAGE)
        self.images_relayed += 1
        asyncio.get_running_loop().call_soon(self._tell_image_subscribers, image, out)

    def _tell_image_subscribers(self, image: ImageFrame, out: bytes) -> None:
        for sub in tuple(self._subscribers):
            on_image = getattr(sub, "on_image", None)
            if on_image is None:
                continue
            try:
                on_image(image, out)
            except Exception:
                log.exception("subscriber %r failed on an image frame", sub)

    def notify_browser(self, msg: BaseModel, name: str) -> None:
        """A browser's message for the components; those that track trainees get the participant's name."""
        for sub in tuple(self._subscribers):
            try:
                per_trainee = getattr(sub, "on_browser_message", None)
                if per_trainee is not None:
                    per_trainee(msg, name)
                else:
                    sub.on_message(msg)
            except Exception:
                log.exception("subscriber %r failed on a browser message", sub)

    def views(self) -> dict[str, str]:
        """Where the other views are: the 3D scene (through this origin, when running) and the dashboard."""
        out = {"dashboard": "/dashboard"}
        if self.scene_port() is not None:
            out["scene"] = "/3d/"  # a ticket from POST /api/3d/ticket admits a browser
        return out

    def scene_port(self) -> int | None:
        """The live 3D view's viser port on 127.0.0.1 (None: no scene, or not started)."""
        for c in self.components:
            if getattr(c, "name", "") == "scene":
                with contextlib.suppress(RuntimeError):  # not started yet
                    return int(c.port)  # type: ignore[attr-defined]
        return None

    def _notify(self, msg: BaseModel) -> None:
        for sub in tuple(self._subscribers):
            try:
                sub.on_message(msg)
            except Exception:
                log.exception("subscriber %r failed on a message", sub)

    def _on_message(self, msg: BaseModel) -> None:
        if isinstance(msg, HelloMsg):
            self._hello = msg
            self.sessions.on_hello(msg, self.clock_ns())
        elif isinstance(msg, ChartMsg):
            self._chart = msg
            self.sessions.on_chart(msg, self.clock_ns())
        elif isinstance(msg, StatusMsg):
            if msg.state.last_command_seq >= self._next_seq:
                self._next_seq = msg.state.last_command_seq + 1
            self.deliver(self.sessions.surgery_status(msg))
        elif isinstance(msg, EventMsg):
            self.sessions.surgery_event(msg)
        elif isinstance(msg, ErrorMsg):
            # A refusal from the surgery site answers what the rig's controller sent: for the session that holds
            # the rig and for instructors, not for every browser of every session (issue 15, item 11).
            self._deliver_error(msg)
            self._notify(msg)
            return
        self.fanout.publish_json(dump_message(msg), "status" if isinstance(msg, StatusMsg) else None)
        self._notify(msg)

    def _deliver_error(self, msg: ErrorMsg) -> None:
        holder = self.sessions.rig_holder()
        rig_session = holder.session_id if holder is not None else None
        text = dump_message(msg)
        for p, client in tuple(self.participants.values()):
            if p.session_id == rig_session or p.role is Role.INSTRUCTOR:
                client.offer_json(text)

    async def disconnect(self, participants: Iterable[Participant], reason: str) -> int:
        """Close the /ws of these participants (1008 with ``reason``); their leaving runs as usual, so a
        controller's leaving stops the rig. Returns how many were connected."""
        n = 0
        for p in participants:
            ws = self.sockets.get(p.participant_id)
            if ws is None:
                continue
            n += 1
            with contextlib.suppress(Exception):
                await ws.close(code=CLOSE_POLICY, reason=reason[:120])
        return n

    def deliver(self, outbound: Iterable[Outbound]) -> None:
        """Send session messages to the browsers they are for. A session state is a snapshot: a newer one
        replaces one still waiting in a browser's queue (:mod:`app.fanout`)."""
        for o in outbound:
            text = dump_message(o.msg)
            key = "session" if isinstance(o.msg, SessionStateMsg) else None
            for pid, (p, client) in tuple(self.participants.items()):
                if p.session_id == o.session_id and o.participant_id in (None, pid):
                    client.offer_json(text, key)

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
            "images_relayed": self.images_relayed,
            "bad_frames": self.bad_frames,
            "bad_messages": self.bad_messages,
            "commands_forwarded": self.commands_forwarded,
            "browsers": [
                {"name": c.name, "sent": c.sent_frames, "dropped": c.dropped_frames} for c in self.fanout.clients
            ],
            "drawn_reports": len(self.drawn),
            "components": [getattr(c, "name", type(c).__name__) for c in self.components],
            "sessions": len(self.sessions.registry.sessions()),
            "participants": len(self.participants),
            "recording": str(self.recorder.path) if self.recorder is not None else None,
        }


def _host_name(header: str) -> str:
    """The name in a Host header, without its port, lower-case; IPv6 addresses keep their brackets."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[: header.find("]") + 1] if "]" in header else ""
    return header.split(":", 1)[0]


class AllowedHosts(TrustedHostMiddleware):
    """Starlette's TrustedHostMiddleware (the DNS rebinding defence) whose refusal says what was wrong and what
    to do, and is logged: a user who reaches the site by an address nobody configured sees why."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if not self.allow_any and scope["type"] in ("http", "websocket"):
            host = _host_name(Headers(scope=scope).get("host", ""))
            if not host or not any(
                host == p or (p.startswith("*") and host.endswith(p[1:])) for p in self.allowed_hosts
            ):
                detail = (
                    f"Invalid host header: this operation site does not answer to {host!r:.80} (DNS rebinding"
                    " defence); its operator adds the name with --allowed-hosts or TELECATH_ALLOWED_HOSTS"
                    " (or --public-url)"
                )
                log.warning("refused a request for host %.80r from %s", host, scope.get("client"))
                await PlainTextResponse(detail, status_code=400)(scope, receive, send)
                return
        await super().__call__(scope, receive, send)


_DEFAULT_PORTS = {"http": 80, "https": 443}


def _origin_key(origin: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of an http(s) origin, the port filled in; None for anything else."""
    try:
        parts = urlsplit(origin.strip())
        port = parts.port
    except ValueError:
        return None
    scheme = parts.scheme.lower()
    if scheme not in _DEFAULT_PORTS or not parts.hostname:
        return None
    return scheme, parts.hostname.lower(), port if port is not None else _DEFAULT_PORTS[scheme]


def origin_allowed(ws: WebSocket, allowed: tuple[str, ...], public_url: str = "") -> bool:
    """Browsers send ``Origin``: accept the site's own origin (the scheme it is served with, the Host the
    request came to, which TrustedHostMiddleware has checked against the allow-list), ``public_url``'s and the
    configured ones, compared by scheme, host and port (cross-site WebSocket hijacking defence; ``evil://HOST``
    or another port is refused). Non-browser clients send none; they still need an invitation token."""
    origin = ws.headers.get("origin")
    if origin is None:
        return True
    key = _origin_key(origin)
    if key is None:
        return False
    own_scheme = "https" if ws.url.scheme in ("wss", "https") else "http"
    candidates = [f"{own_scheme}://{ws.headers.get('host', '')}", public_url, *allowed]
    return any(key == _origin_key(c) for c in candidates if c)


def _bearer_role(site: OperationSite, authorization: str | None) -> Role:
    """The role an ``Authorization: Bearer`` secret gives (the instructor key counts as an instructor), or
    raise 401 / 403. Any session's invitation will do: these are site-wide views."""
    auth = authorization or ""
    secret = auth[7:].strip() if auth.startswith("Bearer ") else ""
    if not secret:
        raise HTTPException(401, "send 'Authorization: Bearer <invitation token or instructor key>'")
    if hmac.compare_digest(secret.encode(), site.instructor_key.encode()):
        return Role.INSTRUCTOR
    try:
        return site.sessions.registry.authenticate(secret, live=True)[1]
    except PermissionDenied as exc:
        raise HTTPException(403, str(exc)) from exc


async def _join(site: OperationSite, ws: WebSocket) -> tuple[Participant, list[Outbound]] | None:
    """The first message must be a JoinMsg with a valid invitation token; else refuse and close (1008)."""
    try:
        message = await asyncio.wait_for(ws.receive(), site.settings.join_timeout_s)
        if message["type"] == "websocket.disconnect":
            return None
        text = message.get("text")
        if text is None:
            raise ProtocolError("send a JSON join message first", "unauthorized")
        msg = parse_message(text, allowed=(JoinMsg,))
        assert isinstance(msg, JoinMsg)
        now = site.clock_ns()
        site.join_limits["address"].take(ws.client.host if ws.client else "?", now)
        # Per invitation: keyed by the session and role a valid token opens, so made-up tokens grow nothing.
        session, role = site.sessions.registry.authenticate(msg.token)
        site.join_limits["invitation"].take(f"{session.session_id}/{role.value}", now)
        return site.sessions.join(msg, now)
    except (ProtocolError, PermissionDenied, TimeoutError, RateLimited) as exc:
        detail = str(exc) or "no join message in time"
        if isinstance(exc, ProtocolError) and exc.code == "not_allowed":
            detail = "join first: the first message must be {'type': 'join', 'token': <invitation token>}"
        code, close = (
            ("rate_limited", CLOSE_TRY_LATER) if isinstance(exc, RateLimited) else ("unauthorized", CLOSE_POLICY)
        )
        log.warning("refused a browser from %s: %s", ws.client, detail)
        with contextlib.suppress(Exception):
            await ws.send_text(dump_message(ErrorMsg(code=code, detail=detail[:1000], count=1)))
            await ws.close(code=close, reason=detail[:120])
        return None


async def _handle(site: OperationSite, p: Participant, client: Client, msg: BaseModel, t1: int) -> None:
    if isinstance(msg, PingMsg):
        client.offer_json(pong(msg, t1, site.clock_ns()))
    elif isinstance(msg, CommandMsg | StopMsg):
        checked = site.sessions.command(p, msg, t1)
        await site.forward(checked, origin=f"browser:{p.name}")
        site.notify_browser(checked, p.name)
    elif isinstance(msg, ControlMsg):
        outbound, to_surgery = site.sessions.control(p, msg, t1)
        site.deliver(outbound)
        for m in to_surgery:
            if isinstance(m, StopMsg):
                await site.forward(m, origin=f"session:{p.name}")
            else:
                await site.link.send(m)  # arm / emergency stop: the surgery site's supervisor acts on it
    elif isinstance(msg, FeedbackModeMsg):
        site.sessions.registry.check(p, Action.SET_FEEDBACK)  # instructors switch coordinates / images
        await site.link.send(msg)
        site.notify_browser(msg, p.name)
    elif isinstance(msg, DrawnMsg):
        site.drawn.append(msg)
        site.notify_browser(msg, p.name)
    else:
        site.notify_browser(msg, p.name)


async def _serve_browser(site: OperationSite, ws: WebSocket) -> None:
    await ws.accept()
    if not origin_allowed(ws, site.settings.allowed_origins, site.settings.public_url):
        reason = f"origin {ws.headers.get('origin')!r} is not allowed (set TELECATH_ALLOWED_ORIGINS)"
        log.warning("refused a browser: %s", reason)
        await ws.close(code=CLOSE_POLICY, reason=reason[:120])
        return
    joined = await _join(site, ws)
    if joined is None:
        return
    p, outbound = joined
    client = site.fanout.add(ws.send_bytes, ws.send_text, initial=site.initial_messages(), name=p.name)
    site.participants[p.participant_id] = (p, client)
    site.sockets[p.participant_id] = ws
    site.deliver(outbound)
    watcher = asyncio.create_task(close_when_dropped(client, ws))

    async def handle(msg: BaseModel, t1: int) -> None:
        await _handle(site, p, client, msg, t1)

    def refused(exc: ProtocolError | SafetyError) -> None:
        site.bad_messages += 1

    try:
        await serve_inbound(
            ws,
            where="/ws",
            allowed=BROWSER_ACCEPTS,
            handle=handle,
            reply=client.offer_json,
            clock_ns=site.clock_ns,
            on_refused=refused,
            stops_first=True,  # a stop behind a burst of this browser's commands is handled first
            on_superseded=lambda cmds, t: site.sessions.superseded(p, cmds, t),
        )
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        watcher.cancel()
        site.participants.pop(p.participant_id, None)
        site.sockets.pop(p.participant_id, None)
        await site.fanout.remove(client)
        outbound, stop = site.sessions.leave(p, site.clock_ns())
        site.deliver(outbound)
        if stop is not None:
            with contextlib.suppress(SafetyError):
                await site.forward(stop, origin="session")


def create_app(
    settings: OperationSettings,
    components: Iterable[Component] = (),
    clock_ns: Callable[[], int] = time.monotonic_ns,
    wall_ns: Callable[[], int] = time.time_ns,
    broker: Any = None,
) -> FastAPI:
    """The operation site as an ASGI app; the link and the components start and stop with its lifespan.
    ``app.state.site`` is the :class:`OperationSite` (the :class:`SiteContext` components receive). ``broker``
    (an :class:`app.broker.config.BrokerConfig`) joins the rig through NATS instead of the direct link."""
    site = OperationSite(settings, components, clock_ns, wall_ns, broker)

    app = FastAPI(title="telecath operation site", lifespan=site_lifespan(site), **api_docs_options(settings.api_docs))
    app.state.site = site
    # DNS rebinding: a page of evil.example whose name now resolves to this site sends Host: evil.example. Only
    # the configured names are answered (HTTP 400 otherwise, WebSockets included).
    if "*" not in settings.allowed_hosts:
        app.add_middleware(AllowedHosts, allowed_hosts=list(settings.trusted_hosts), www_redirect=False)

    @app.websocket("/ws")
    async def browser(ws: WebSocket) -> None:
        await _serve_browser(site, ws)

    # Everything but the page's static files and /healthz needs a credential (issue 15, item 8).
    @app.get("/api/status")
    async def status(authorization: Annotated[str | None, Header()] = None) -> JSONResponse:
        if _bearer_role(site, authorization) is not Role.INSTRUCTOR:  # names, the recording's path: instructors
            raise HTTPException(403, "the site's status is for instructors")
        return JSONResponse(site.status())

    @app.get("/api/views")
    async def views(authorization: Annotated[str | None, Header()] = None) -> JSONResponse:
        _bearer_role(site, authorization)
        return JSONResponse(site.views())

    @app.get("/healthz")
    async def healthz() -> JSONResponse:
        return JSONResponse({"ok": True, "site": "operation", "link": site.link.state.state})

    from app.recording.replay import ReplayRegistry  # viser: the sessions' routes import it anyway

    replays = ReplayRegistry()
    app.state.replays = replays

    def scene_port(scope: str) -> int | None:
        if scope == LIVE:
            return site.scene_port()
        replay = replays.get(scope.split(":", 1)[1])
        return replay.port if replay is not None else None

    app.include_router(
        make_router(
            site.sessions,
            site.instructor_key,
            site.clock_ns,
            replays=replays,
            scene_gate=site.scene_gate,
            disconnect=site.disconnect,
            public_url=settings.public_url,
        )
    )
    app.include_router(
        scene_router(
            site.scene_gate,
            scene_port,
            site.sessions.registry,
            site.instructor_key,
            lambda ws: origin_allowed(ws, site.settings.allowed_origins),
        )
    )

    if broker is not None:
        from app.broker.api import broker_router

        app.include_router(broker_router(site, _bearer_role))
    app.mount("/", StaticFiles(directory=settings.static_dir, html=True), name="static")
    return app
