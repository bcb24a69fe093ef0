"""The surgery site's server: telemetry out on ``/ws/telemetry``, commands in on ``/ws/control``.

Both sockets require the link token (``Authorization: Bearer <token>``); others are closed with code 1008 and
a reason. The connection sequence, message sizes and error codes are in docs/protocol.md. Threads: the frame
source, the tracking pipeline, stereo reconstruction and (image mode only) JPEG encoding run on the capture
thread (:mod:`capture_loop`); everything else runs on the server's loop.

``/ws/control`` takes commands, stops, pings, :class:`ControlMsg` (``arm``, ``emergency_stop``) and
:class:`FeedbackModeMsg`. Each new control connection first receives a :class:`StatusMsg` (with ``armed``,
``disarm_reason`` and ``last_command_seq``, so the operation site continues its sequence above it); every
command then passes the site's one :class:`~app.surgery_site.control.CommandGate` (sequence, dead-man, armed,
force limit, limits). The control socket closing stops and disarms the manipulator. Every stop is logged and
broadcast to all telemetry subscribers as an :class:`EventMsg` with its reason.

Feedback modes (issue 8): ``coordinates`` (default; telemetry frames, binary kind 1), ``images`` (JPEG image
frames of the front camera, binary kind 2, the paper's baseline) or ``both``. Image frames go on their own
newest-wins slot (stream 2) and are encoded only while the mode wants them and someone subscribes.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
import hmac
import logging
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.websockets import WebSocketDisconnect

from app.errors import ProtocolError, SafetyError, TelecathError
from app.fanout import Fanout, close_when_dropped
from app.inbound import pong, serve_inbound
from app.interfaces import Frame, ManipulatorState, ShapeReconstructor, SurgeryWorld, Tracker
from app.net.jpeg_feedback import image_frames_for_capture, wants_images
from app.protocol.image_frame import KIND_IMAGE
from app.protocol.messages import (
    ChartMsg,
    CommandMsg,
    ControlMsg,
    EventMsg,
    FeedbackModeMsg,
    HelloMsg,
    PingMsg,
    StatusMsg,
    StopMsg,
    SurgeryStatus,
    dump_message,
)
from app.protocol.telemetry import Telemetry, encode_telemetry, stamp_sent
from app.safety.supervisor import SafetySupervisor
from app.safety.watchdog import Watchdog
from app.serving import api_docs_options, bounded_send_queue, site_lifespan, tune_for_latency
from app.surgery_site.capture_loop import CaptureLoop
from app.surgery_site.control import CommandGate, GateEvent
from app.surgery_site.pipeline import CommandRecord, Pipeline
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.world import make_reconstructor
from app.vision.chart import reference_chart_png

__all__ = ["SurgerySite", "authorize", "chart_message", "create_app"]

log = logging.getLogger(__name__)

CLOSE_POLICY = 1008
#: The supervisor's periodic check (force limit, hold limit, status); the watchdog is also checked at its own
#: deadline (CommandGate.next_check_ns), so a hold comes when the window ends, not up to a tick later.
WATCHDOG_TICK_S = 0.01
CONTROL_ACCEPTS = (CommandMsg, StopMsg, PingMsg, ControlMsg, FeedbackModeMsg)
#: A telemetry socket's kernel queue of unsent bytes (TCP_NOTSENT_LOWAT, app/serving.py): about 65 ms at
#: 2 Mbit/s; beyond it bytes wait in the transport, where the fan-out sees them.
TELEMETRY_NOTSENT_LOWAT = 16 * 1024
#: An image goes out only while its telemetry connection has at most this much unsent (app/fanout.py, paced
#: streams): a few control messages may be ahead of it, never the previous image.
IMAGE_MAX_UNSENT = 4 * 1024


@dataclasses.dataclass(frozen=True, slots=True)
class Processed:
    """What the capture thread hands the loop: a telemetry frame and its wire bytes, and/or image frames."""

    telemetry: Telemetry | None = None
    raw: bytes = b""
    images: tuple[bytes, ...] = ()


def bearer_ok(authorization: str, token: str) -> bool:
    """Does an ``Authorization`` header carry ``token`` as a bearer (compared in constant time)?"""
    scheme, _, given = authorization.partition(" ")
    return scheme.lower() == "bearer" and bool(given) and hmac.compare_digest(given.encode(), token.encode())


async def authorize(ws: WebSocket, token: str) -> bool:
    """Accept ``ws`` and check its bearer token; on a mismatch close it with 1008 and a reason, return False."""
    auth = ws.headers.get("authorization", "")
    given = auth.partition(" ")[2]
    await ws.accept()
    if bearer_ok(auth, token):
        return True
    reason = "wrong link token" if given else "missing link token: send 'Authorization: Bearer <token>'"
    log.warning("refused %s from %s: %s", ws.url.path, ws.client, reason)
    await ws.close(code=CLOSE_POLICY, reason=f"{reason} (set TELECATH_LINK_TOKEN on both sites)")
    return False


def chart_message(image: np.ndarray, camera: str = "front") -> ChartMsg:
    h, w = image.shape[:2]
    return ChartMsg(
        width=w, height=h, png_b64=base64.b64encode(reference_chart_png(image)).decode("ascii"), camera=camera
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _jsonable(dataclasses.asdict(value))
    return value


def _ms_or_none(ns: int | None) -> float | None:
    return round(ns / 1e6, 1) if ns is not None else None


class SurgerySite:
    """The surgery site's state and loops; one per app. ``world`` is a FrameSource and a Manipulator.
    ``reconstructor`` is the stereo shape reconstructor, or ``None`` (2D only)."""

    def __init__(
        self,
        settings: SurgerySettings,
        world: SurgeryWorld,
        tracker: Tracker,
        reconstructor: ShapeReconstructor | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.settings = settings
        self.world = world
        self.clock_ns = clock_ns
        self.pipeline = Pipeline(
            tracker,
            reconstructor if settings.use_stereo else None,
            clock_ns=clock_ns,
            mm_per_px=world.mm_per_px,
            stereo_every=settings.stereo_every,
        )
        self.fanout = Fanout(prepare=lambda raw: stamp_sent(raw, self.clock_ns()))
        self.watchdog = Watchdog(settings.watchdog_ms, settings.coast_budget_mm)
        self.supervisor = SafetySupervisor(
            self.watchdog,
            settings.force_limit_n,
            start_armed=settings.start_armed,
            hold_limit_ms=settings.hold_limit_ms,
        )
        self.gate = CommandGate(world, self.supervisor)
        self.last_command = CommandRecord()
        self.latest: Telemetry | None = None
        self.feedback_mode = "coordinates"
        self.frames = 0
        self.images_sent = 0
        self.bad_messages = 0
        self.control_clients = 0
        self.superseded = 0  # commands a later stop overtook before they were applied (app/inbound.py)
        self.telemetry_clients = 0  # read by the capture thread (an int: no locking needed)
        self.capture_error: str | None = None
        self.stops: list[GateEvent] = []  # every stop and safety event, for /api/status and the tests
        self.hello = self._make_hello()
        self.chart = chart_message(self._reference())
        self._capture: CaptureLoop[Processed] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self.attachments: list[Any] = []  # started after, stopped before the site: broker mode (app/broker/)

    # ---- set-up -----------------------------------------------------------------------------------------------
    def _reference(self) -> np.ndarray:
        ref = self.world.reference_image("front")
        if ref is not None:
            return np.asarray(ref)
        return np.asarray(self.world.grab(self.clock_ns()).images["front"])

    def _make_hello(self) -> HelloMsg:
        ref = self._reference()
        # Per camera K, dist, size and T_world_camera: "left" lets the operation site place the stereo shape
        # (left-camera frame) in the phantom's world frame.
        models = self.world.hello_camera_models()
        return HelloMsg(
            site="surgery",
            image_size=(int(ref.shape[1]), int(ref.shape[0])),
            fps=float(self.world.fps),
            cameras=tuple(self.world.camera_names),
            limits={k: float(v) for k, v in dataclasses.asdict(self.world.limits).items()},
            camera_models=_jsonable(models),
            phantom=self.world.phantom or self.settings.phantom,
        )

    async def start(self) -> None:
        tune_for_latency()
        loop = asyncio.get_running_loop()
        self._capture = CaptureLoop(self.world, loop, self._process, self._deliver, self._on_capture_error)
        self._capture.start()
        self._tasks.append(loop.create_task(self._supervise(), name="surgery-supervisor"))
        for a in self.attachments:
            await a.start(self)

    async def stop(self) -> None:
        for a in reversed(self.attachments):
            await a.stop()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        if self._capture is not None:
            await asyncio.to_thread(self._capture.stop)
        await self.fanout.aclose()
        with contextlib.suppress(TelecathError):
            self.world.stop("surgery site shutting down", self.clock_ns())
        self.world.close()

    # ---- capture thread -------------------------------------------------------------------------------------------
    def _process(self, frame: Frame) -> Iterator[Processed]:
        """Track the frame; in image mode also JPEG-encode it. With images only (the paper's baseline: the
        camera's picture as it is) the image is encoded and handed over first, so it does not wait behind the
        tracking; with both, the coordinates go first."""
        wanted = wants_images(self.feedback_mode) and self.telemetry_clients > 0  # JPEG only when wanted
        images_first = wanted and self.feedback_mode == "images"
        if images_first:
            yield Processed(images=self._encode(frame))
        state: ManipulatorState = self.world.update(self.clock_ns())
        telemetry = self.pipeline.process(frame, state, self.last_command)
        yield Processed(telemetry, encode_telemetry(telemetry))
        if wanted and not images_first:
            yield Processed(images=self._encode(frame))

    def _encode(self, frame: Frame) -> tuple[bytes, ...]:
        return tuple(
            image_frames_for_capture(
                frame, clock_ns=self.clock_ns, cameras=("front",), quality=self.settings.jpeg_quality
            )
        )

    # ---- loop ---------------------------------------------------------------------------------------------------
    def _deliver(self, item: Processed) -> None:
        if item.telemetry is not None:
            self.latest = item.telemetry
            self.frames += 1
            if self.feedback_mode != "images":
                self.fanout.publish_frame(item.raw)
        if wants_images(self.feedback_mode):
            for img in item.images:  # its own slot: a 90 kB image never displaces, nor waits behind, a pose
                self.fanout.publish_frame(img, KIND_IMAGE)
                self.images_sent += 1

    def _on_capture_error(self, exc: BaseException) -> None:
        self.capture_error = f"{type(exc).__name__}: {exc}"
        self.broadcast(EventMsg(kind="source_failed", detail=self.capture_error[:500], t_ns=self.clock_ns()))

    def broadcast(self, msg: EventMsg | StatusMsg) -> None:
        # A status is a snapshot: a newer one replaces one still queued for a slow subscriber (app/fanout.py).
        self.fanout.publish_json(dump_message(msg), "status" if isinstance(msg, StatusMsg) else None)

    def announce(self, ev: GateEvent) -> None:
        """Log a safety event with its reason and show it to everyone (telemetry subscribers)."""
        log.warning("safety %s: %s%s", ev.kind, ev.reason, " (disarmed)" if ev.disarmed else "")
        if len(self.stops) < 10_000:
            self.stops.append(ev)
        self.broadcast(EventMsg(kind=ev.kind, detail=ev.reason[:500], t_ns=ev.t_ns))
        if ev.disarmed or ev.kind in ("arm", "hold", "resume"):  # the status says so at once, not at the next tick
            self.broadcast(StatusMsg(t_ns=ev.t_ns, state=self.status()))

    async def _supervise(self) -> None:
        """Watchdog and force limit (every 10 ms, and at the watchdog's deadline) and status (at ``status_hz``)."""
        status_every_ns = int(1e9 / self.settings.status_hz)
        next_status = self.clock_ns()
        while True:
            now = self.clock_ns()
            delay = WATCHDOG_TICK_S
            deadline = self.gate.next_check_ns(now)
            if deadline is not None and deadline > now:
                delay = min(delay, (deadline - now) / 1e9 + 0.0002)  # just past it: the window is "no command for"
            await asyncio.sleep(delay)
            now = self.clock_ns()
            state, ev = self.gate.tick(now)
            if ev is not None:
                self.announce(ev)
            if now >= next_status:
                next_status = now + status_every_ns
                self.broadcast(StatusMsg(t_ns=now, state=self.status(state)))

    def status(self, state: ManipulatorState | None = None) -> SurgeryStatus:
        """The slow-rate state (also the first message on every control connection). Numbers are made plain
        floats here: the typed status refuses numpy scalars, and this runs in the watchdog's task."""
        s = state or self.world.update(self.clock_ns())
        return SurgeryStatus(
            depth_mm=float(s.depth_mm),
            rotation_deg=float(s.rotation_deg),
            insert_mm_s=float(s.insert_mm_s),
            rotate_deg_s=float(s.rotate_deg_s),
            commanded_insert_mm_s=float(s.commanded_insert_mm_s),
            commanded_rotate_deg_s=float(s.commanded_rotate_deg_s),
            stopped_reason=s.stopped_reason,
            force_n=None if s.force_n is None else float(s.force_n),
            armed=self.supervisor.armed,
            disarm_reason=self.supervisor.disarm_reason,
            force_limited=self.supervisor.force_limited,
            force_limit_n=self.settings.force_limit_n,
            feedback_mode=self.feedback_mode,
            frames=self.frames,
            images_sent=self.images_sent,
            stereo=self.pipeline.reconstructor is not None,
            stereo_every=self.settings.stereo_every,
            stereo_failures=self.pipeline.errors,
            subscribers=len(self.fanout.clients),
            control_clients=self.control_clients,
            commands=self.gate.commands,
            refused_commands=self.gate.refused,
            superseded_commands=self.superseded,
            bad_messages=self.bad_messages,
            watchdog_fired=self.watchdog.fired_count,
            watchdog_ms=self.settings.watchdog_ms,
            holding=self.supervisor.holding,
            hold_ms=round(self.supervisor.hold_ms(s.t_ns), 1),
            holds=self.supervisor.holds,
            holds_last_minute=self.supervisor.holds_per_minute(s.t_ns),
            hold_limit_ms=self.settings.hold_limit_ms,
            late_commands=self.gate.late,
            late_dropped=self.supervisor.late_dropped,
            last_command_age_ms=_ms_or_none(self.gate.last_age_ns),
            last_command_late_ms=_ms_or_none(self.supervisor.last_late_by_ns),
            usual_command_age_ms=_ms_or_none(self.supervisor.lateness.usual_ns),
            last_command_seq=self.gate.last_command_seq,
            capture_error=self.capture_error,
        )

    @property
    def commands(self) -> int:
        return self.gate.commands

    # ---- commands -------------------------------------------------------------------------------------------------
    def apply(self, msg: CommandMsg | StopMsg | ControlMsg | FeedbackModeMsg, now_ns: int) -> None:
        """Apply one control-socket message. Raises :class:`SafetyError` when the command is refused (replayed,
        disarmed, beyond the limits) or :class:`ProtocolError` for an action this site does not take."""
        if isinstance(msg, FeedbackModeMsg):
            if msg.mode != self.feedback_mode:
                self.feedback_mode = msg.mode
                log.info("feedback mode: %s", msg.mode)
                self.broadcast(EventMsg(kind="feedback_mode", detail=msg.mode, t_ns=now_ns))
            return
        if isinstance(msg, ControlMsg):
            self.announce(self.gate.control(msg, now_ns, by=msg.by or "the operation site"))
            return
        late = self.gate.late
        if isinstance(msg, StopMsg):
            self.announce(self.gate.stop(msg, now_ns))
        else:
            ev = self.gate.command(msg, now_ns)
            if ev is not None:
                self.announce(ev)
        # The operation site's seq-0 safe stops are not commands of the operator; a late command was not applied.
        if msg.seq > 0 and self.gate.late == late:
            self.last_command = CommandRecord(seq=msg.seq, t_applied_ns=self.clock_ns(), t_arrived_ns=now_ns)

    def overtaken(self, msgs: list[CommandMsg | ControlMsg]) -> None:
        """Messages a later stop overtook before they were applied (app/inbound.py): never applied; counted."""
        for msg in msgs:
            if isinstance(msg, CommandMsg):
                self.superseded += 1
            else:
                log.warning("an arm sent before an emergency stop was dropped (%s)", msg.by or "the operation site")

    def control_lost(self, detail: str) -> None:
        """A control connection closed: stop and disarm (motion only after an explicit re-arm)."""
        self.announce(self.gate.link_down(self.clock_ns(), detail))


async def _serve_telemetry(site: SurgerySite, ws: WebSocket) -> None:
    if not await authorize(ws, site.settings.link_token):
        return
    # Images are paced by the connection's send queue (issue 16): on a link slower than the image stream an image
    # waits in its newest-wins slot, where the next replaces it, not seconds deep in the socket's buffers (where
    # the link's keepalive pong waited behind them until the operation site gave up on the link).
    client = site.fanout.add(
        ws.send_bytes,
        ws.send_text,
        initial=(dump_message(site.hello), dump_message(site.chart)),
        name="telemetry",
        unsent=bounded_send_queue(ws.scope, TELEMETRY_NOTSENT_LOWAT),
        paced=frozenset({KIND_IMAGE}),
        max_unsent=IMAGE_MAX_UNSENT,
    )
    site.telemetry_clients += 1
    watcher = asyncio.create_task(close_when_dropped(client, ws))

    async def handle(msg: PingMsg, t1: int) -> None:
        client.offer_json(pong(msg, t1, site.clock_ns()))

    def refused(exc: ProtocolError | SafetyError) -> None:
        site.bad_messages += 1

    try:
        await serve_inbound(
            ws,
            where="/ws/telemetry",
            allowed=(PingMsg,),
            handle=handle,
            reply=client.offer_json,
            clock_ns=site.clock_ns,
            on_refused=refused,
        )
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        site.telemetry_clients -= 1
        watcher.cancel()
        await site.fanout.remove(client)


async def _serve_control(site: SurgerySite, ws: WebSocket) -> None:
    if not await authorize(ws, site.settings.link_token):
        return
    if getattr(site, "broker", None) is not None:  # one controller: the broker's lease holder (app/broker/)
        await ws.close(code=CLOSE_POLICY, reason="broker mode: commands come through the broker (--broker)")
        return
    site.control_clients += 1
    detail = "closed by the operation site"

    async def handle(msg: BaseModel, t1: int) -> None:
        if isinstance(msg, PingMsg):
            await ws.send_text(pong(msg, t1, site.clock_ns()))
            return
        assert isinstance(msg, CommandMsg | StopMsg | ControlMsg | FeedbackModeMsg)
        site.apply(msg, t1)

    def refused(exc: ProtocolError | SafetyError) -> None:
        site.bad_messages += 1
        log.info("refused on /ws/control (%s): %s", exc.code, exc)

    try:
        # First the state, so the operation site knows whether it is armed and continues its sequence numbers
        # above last_command_seq (the guard outlives connections; a restarted operation site would otherwise
        # have every command refused as a replay).
        await ws.send_text(dump_message(StatusMsg(t_ns=site.clock_ns(), state=site.status())))
        await serve_inbound(
            ws,
            where="/ws/control",
            allowed=CONTROL_ACCEPTS,
            handle=handle,
            reply=ws.send_text,
            clock_ns=site.clock_ns,
            on_refused=refused,
            stops_first=True,  # a stop behind queued commands is applied first; those commands are moot
            on_superseded=lambda msgs, t: site.overtaken(msgs),
        )
    except WebSocketDisconnect as exc:
        detail = f"control connection closed (code {exc.code})"
    except RuntimeError as exc:
        detail = f"control connection lost ({exc})"
    finally:
        site.control_clients -= 1
        site.control_lost(detail)


def create_app(
    settings: SurgerySettings,
    world: SurgeryWorld,
    tracker: Tracker,
    reconstructor: ShapeReconstructor | str | None = "auto",
    clock_ns: Callable[[], int] = time.monotonic_ns,
    broker: Any = None,
) -> FastAPI:
    """The surgery site as an ASGI app. The capture thread starts and stops with the app's lifespan;
    ``app.state.site`` is the :class:`SurgerySite` (for tests and the demo). ``reconstructor="auto"`` builds
    the stereo reconstructor when the settings and the world allow it
    (:func:`app.surgery_site.world.make_reconstructor`); pass ``None`` for 2D only. ``broker`` (an
    :class:`app.broker.config.BrokerConfig`) also publishes the rig through NATS (``site.broker``)."""
    if isinstance(reconstructor, str):
        reconstructor = make_reconstructor(settings, world)
    site = SurgerySite(settings, world, tracker, reconstructor, clock_ns)
    if broker is not None:
        from app.broker.surgery_bridge import SurgeryBridge

        site.broker = SurgeryBridge(broker)  # type: ignore[attr-defined]
        site.attachments.append(site.broker)  # type: ignore[attr-defined]

    app = FastAPI(title="telecath surgery site", lifespan=site_lifespan(site), **api_docs_options(settings.api_docs))
    app.state.site = site

    def require_link_token(request: Request) -> None:
        """Everything but /healthz needs the link token: ground truth and counters are not for the network."""
        if not bearer_ok(request.headers.get("authorization", ""), settings.link_token):
            raise HTTPException(401, "send 'Authorization: Bearer <link token>' (TELECATH_LINK_TOKEN)")

    @app.websocket("/ws/telemetry")
    async def telemetry(ws: WebSocket) -> None:
        await _serve_telemetry(site, ws)

    @app.websocket("/ws/control")
    async def control(ws: WebSocket) -> None:
        await _serve_control(site, ws)

    @app.get("/api/truth", dependencies=[Depends(require_link_token)])
    async def truth() -> JSONResponse:
        known = site.world.truth()
        if known is None:
            return JSONResponse({"error": "this source has no ground truth"}, status_code=404)
        return JSONResponse(_jsonable(known))

    @app.get("/api/status", dependencies=[Depends(require_link_token)])
    async def status() -> JSONResponse:
        return JSONResponse(site.status().model_dump())

    @app.get("/healthz")
    async def healthz() -> JSONResponse:
        ok = site.capture_error is None
        return JSONResponse(
            {"ok": ok, "site": "surgery", "frames": site.frames, "error": site.capture_error},
            status_code=200 if ok else 503,
        )

    return app
