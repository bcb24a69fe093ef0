"""The instructor dashboard: a :class:`DelayMonitor` component and the FastAPI routes that show it.

The operation site wires it in with (see docs/delay.md, "Wiring")::

    monitor = DelayMonitor(proxy=proxy_or_None, send_feedback_mode=callable_or_None)
    app = create_app(settings, components=[..., monitor])       # a Component: subscribes on start
    install_dashboard(app, monitor)                              # routes ahead of the static mount at "/"

Routes: ``/dashboard`` (the page), ``/dashboard.js``, ``/vendor/uPlot.*``, ``/api/delays`` (summaries and
plot series), ``/api/delays.csv`` (the delay log), ``/api/link`` (GET settings/presets/counters; POST a preset
or settings), ``/api/feedback_mode`` (GET/POST), ``/metrics`` (Prometheus text).

The monitor only copies timestamps into the pure :class:`~app.net.delay_stats.DelayTracker` on the loop
(microseconds per frame) and never awaits, as :class:`TelemetrySubscriber` requires.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel

from app.errors import ConfigError
from app.net.delay_stats import DelayTracker, image_inputs, rows_to_csv, telemetry_inputs
from app.net.link_settings import link_settings_from_dict
from app.net.metrics import CONTENT_TYPE, render_metrics
from app.net.presets import PRESETS, preset
from app.netlab.impairment import ImpairmentProxy
from app.ports import SiteContext
from app.protocol.image_frame import ImageFrame
from app.protocol.messages import CommandMsg, DrawnMsg, EventMsg, FeedbackModeMsg, StatusMsg, SurgeryStatus
from app.protocol.telemetry import Telemetry

__all__ = [
    "DEFAULT_TRAINEE",
    "ControlState",
    "DelayMonitor",
    "ImpairmentComponent",
    "dashboard_router",
    "install_dashboard",
]

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent.parent / "static"
DEFAULT_TRAINEE = "browser"
Mode = Literal["coordinates", "images", "both"]


class ControlState:
    """The surgery site's hold / disarm state as the dashboard shows it, from its ``status`` and ``event``
    messages (docs/security.md, "Hold or disarm"). Pure: fed messages, read with :meth:`snapshot`."""

    def __init__(self) -> None:
        self.armed: bool | None = None
        self.holding = False
        self.hold_ms = 0.0
        self.holds = 0  # holds seen (events) since this operation site started
        self.holds_last_minute = 0  # the surgery site's own count
        self.disarms = 0  # armed -> disarmed transitions seen
        self.late_dropped = 0
        self.last = ""  # the latest hold / resume / disarm detail

    def on_event(self, msg: EventMsg) -> None:
        if msg.kind == "hold":
            self.holding, self.holds, self.last = True, self.holds + 1, msg.detail
        elif msg.kind in ("resume", "hold_timeout", "link_stop", "emergency_stop"):
            self.holding, self.last = False, msg.detail

    def on_status(self, state: SurgeryStatus) -> None:
        if self.armed and not state.armed:
            self.disarms += 1
        self.armed = state.armed
        self.holding = state.holding
        self.hold_ms, self.holds_last_minute, self.late_dropped = (
            state.hold_ms,
            state.holds_last_minute,
            state.late_dropped,
        )

    def snapshot(self) -> dict[str, Any]:
        return {
            "armed": self.armed,
            "holding": self.holding,
            "hold_ms": self.hold_ms if self.holding else 0.0,
            "holds": self.holds,
            "holds_last_minute": self.holds_last_minute,
            "disarms": self.disarms,
            "late_dropped": self.late_dropped,
            "last": self.last,
        }


class DelayMonitor:
    """Collects delays of every frame, drawn report and command of the operation site (one per site).

    ``max_log_rows`` bounds the delay log (the CSV export; ``TELECATH_DELAY_LOG_ROWS``).
    ``send_feedback_mode`` is awaited with a :class:`FeedbackModeMsg` when the dashboard switches modes (the
    operation site forwards it to the surgery site). ``proxy`` is the impairment link, if one runs.
    """

    name = "delay"

    def __init__(
        self,
        *,
        proxy: ImpairmentProxy | None = None,
        send_feedback_mode: Callable[[FeedbackModeMsg], Awaitable[None]] | None = None,
        window_s: float = 10.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        max_log_rows: int = 100_000,
    ) -> None:
        self.clock_ns = clock_ns
        self.tracker = DelayTracker(window_ns=int(window_s * 1e9), t0_ns=clock_ns(), max_log_rows=max_log_rows)
        self.proxy = proxy
        self.send_feedback_mode = send_feedback_mode
        self.mode: Mode = "coordinates"
        self._ctx: SiteContext | None = None
        self.bad_inputs = 0
        self.control = ControlState()

    # -- Component ---------------------------------------------------------------------------------------------
    async def start(self, ctx: SiteContext) -> None:
        self._ctx = ctx
        ctx.subscribe(self)

    async def stop(self) -> None:
        if self._ctx is not None:
            self._ctx.unsubscribe(self)
            self._ctx = None

    # -- TelemetrySubscriber -----------------------------------------------------------------------------------
    def on_telemetry(self, frame: Telemetry, raw: bytes) -> None:
        if frame.relay is None:
            return
        self.tracker.on_frame(**telemetry_inputs(frame), nbytes=len(raw), now_ns=self.clock_ns())

    def on_image(self, frame: ImageFrame, raw: bytes) -> None:
        """An image frame (binary kind 2) relayed to the browsers, relay block set."""
        self.tracker.on_frame(**image_inputs(frame), nbytes=len(raw), now_ns=self.clock_ns())

    def on_message(self, msg: BaseModel) -> None:
        """Messages from the site; a DrawnMsg or CommandMsg without a client name counts for ``"browser"``.
        The surgery site's ``feedback_mode`` event (it switched streams) starts a new loss-counting run."""
        if isinstance(msg, StatusMsg):
            self.control.on_status(msg.state)
            return
        if isinstance(msg, EventMsg):
            self.control.on_event(msg)
            if msg.kind == "feedback_mode" and msg.detail in ("coordinates", "images", "both"):
                self.mode = msg.detail  # type: ignore[assignment]
                self.tracker.new_run()
            return
        self.on_browser_message(msg, DEFAULT_TRAINEE)

    def on_browser_message(self, msg: BaseModel, client: str) -> None:
        """A message from the browser of trainee ``client`` (drawn reports, commands, mode switches)."""
        now = self.clock_ns()
        if isinstance(msg, DrawnMsg):
            self.tracker.on_drawn(
                client,
                frame_id=msg.frame_id,
                t_received_ns=msg.t_received_ns,
                t_drawn_ns=msg.t_drawn_ns,
                offset_ns=msg.offset_ns,
                offset_error_ns=msg.offset_error_ns,
                mode=getattr(msg, "mode", None),
                now_ns=now,
            )
        elif isinstance(msg, CommandMsg):
            self.tracker.on_command(client, seq=msg.seq, t_client_ns=msg.t_client_ns, now_ns=now)
        elif isinstance(msg, FeedbackModeMsg):
            self.mode = msg.mode

    # -- views -------------------------------------------------------------------------------------------------
    def delays(self) -> dict[str, Any]:
        now = self.clock_ns()
        out = self.tracker.snapshot(now)
        out["series"] = self.tracker.series(now)
        out["mode"] = self.mode
        out["link"] = self.proxy.stats() if self.proxy is not None else None
        out["control"] = self.control.snapshot()
        return out

    def link_state(self) -> dict[str, Any]:
        return {
            "available": self.proxy is not None,
            "settings": self.proxy.settings.to_dict() if self.proxy is not None else None,
            "stats": self.proxy.stats() if self.proxy is not None else None,
            "presets": {name: p.to_dict() for name, p in PRESETS.items()},
        }

    def set_link(self, body: object) -> dict[str, Any]:
        """Apply ``{"preset": name}`` or settings (see :func:`link_settings_from_dict`). ConfigError if bad."""
        if self.proxy is None:
            raise ConfigError("no impairment link runs on this site; start it with --impair PRESET")
        if isinstance(body, dict) and "preset" in body:
            name = body["preset"]
            if not isinstance(name, str):
                raise ConfigError(f"preset must be a name, one of {', '.join(PRESETS)}")
            self.proxy.update(preset(name))
        else:
            self.proxy.update(link_settings_from_dict(body, self.proxy.settings))
        return self.link_state()

    async def set_mode(self, mode: str) -> None:
        if mode not in ("coordinates", "images", "both"):
            raise ConfigError(f"feedback mode must be coordinates, images or both, got {mode!r}")
        msg = FeedbackModeMsg(mode=mode)  # type: ignore[arg-type]
        if self.send_feedback_mode is not None:
            await self.send_feedback_mode(msg)
        self.mode = msg.mode


class ImpairmentComponent:
    """Runs an :class:`ImpairmentProxy` with the operation site's lifetime (a :class:`Component`)."""

    name = "link-impairment"

    def __init__(self, proxy: ImpairmentProxy) -> None:
        self.proxy = proxy

    async def start(self, ctx: SiteContext) -> None:
        await self.proxy.start()

    async def stop(self) -> None:
        await self.proxy.stop()


def _bad(exc: Exception, status: int = 400) -> JSONResponse:
    return JSONResponse({"error": str(exc)}, status_code=status)


async def _json_body(request: Request) -> object:
    try:
        return await request.json()
    except ValueError as exc:
        raise ConfigError(f"the body must be JSON: {exc}") from exc


def dashboard_router(monitor: DelayMonitor, dependencies: Sequence[Any] = ()) -> APIRouter:
    """The dashboard's routes bound to ``monitor``. Include it before any catch-all static mount.
    ``dependencies`` (FastAPI ``Depends(...)``) guard every route, e.g. the sessions' instructor check."""
    r = APIRouter(dependencies=list(dependencies))

    @r.get("/dashboard", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "dashboard.html", media_type="text/html")

    @r.get("/dashboard.js", include_in_schema=False)
    async def script() -> FileResponse:
        return FileResponse(STATIC / "dashboard.js", media_type="text/javascript")

    @r.get("/vendor/{name}", include_in_schema=False)
    async def vendor(name: str) -> Response:
        allowed = {"uPlot.iife.min.js": "text/javascript", "uPlot.min.css": "text/css"}
        if name not in allowed:
            return PlainTextResponse("not found", status_code=404)
        return FileResponse(STATIC / "vendor" / name, media_type=allowed[name])

    @r.get("/api/delays")
    async def delays() -> JSONResponse:
        return JSONResponse(monitor.delays())

    @r.get("/api/delays.csv")
    async def delays_csv() -> Response:
        return Response(
            rows_to_csv(monitor.tracker.log),
            media_type="text/csv",
            headers={"Content-Disposition": 'attachment; filename="telecath-delays.csv"'},
        )

    @r.get("/api/link")
    async def get_link() -> JSONResponse:
        return JSONResponse(monitor.link_state())

    @r.post("/api/link")
    async def post_link(request: Request) -> JSONResponse:
        try:
            return JSONResponse(monitor.set_link(await _json_body(request)))
        except ConfigError as exc:
            return _bad(exc, 409 if monitor.proxy is None else 400)

    @r.get("/api/feedback_mode")
    async def get_mode() -> JSONResponse:
        return JSONResponse({"mode": monitor.mode})

    @r.post("/api/feedback_mode")
    async def post_mode(request: Request) -> JSONResponse:
        try:
            body = await _json_body(request)
            mode = body.get("mode") if isinstance(body, dict) else None
            await monitor.set_mode(mode)  # type: ignore[arg-type]
        except ConfigError as exc:
            return _bad(exc)
        except Exception as exc:  # the site could not forward it (link down): say so, keep serving
            log.warning("feedback mode switch failed: %s", exc)
            return _bad(exc, 503)
        return JSONResponse({"mode": monitor.mode})

    @r.get("/metrics")
    async def metrics() -> Response:
        now = monitor.clock_ns()
        link = monitor.proxy.stats() if monitor.proxy is not None else None
        return Response(render_metrics(monitor.tracker.snapshot(now), link), media_type=CONTENT_TYPE)

    return r


def install_dashboard(app: FastAPI, monitor: DelayMonitor, dependencies: Sequence[Any] = ()) -> None:
    """Add the dashboard's routes to ``app`` *ahead of* its other routes, so a catch-all static mount at
    ``/`` (the operation site's) does not shadow them. Safe to call after the app was built."""
    app.router.routes[0:0] = dashboard_router(monitor, dependencies).routes
