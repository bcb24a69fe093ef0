"""Building a complete operation site from its settings and command-line flags: the relay itself plus its
components — the delay dashboard (always), the impairment link (``--impair``), the 3D scene (unless
``--no-3d``) and the OpenIGTLink bridge (``--igtl-port``). ``telecath operation-site`` and ``telecath demo``
both build their site here, so they cannot drift apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import hmac
from collections.abc import Callable
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request

from app.errors import ConfigError
from app.igtl_server.cli import add_igtl_arguments, igtl_components
from app.net.presets import PRESETS, preset
from app.netlab.dashboard import DelayMonitor, ImpairmentComponent, install_dashboard
from app.netlab.impairment import ImpairmentProxy
from app.operation_site.server import create_app
from app.operation_site.settings import OperationSettings
from app.ports import Component
from app.protocol.messages import FeedbackModeMsg
from app.sessions.registry import Unauthorized
from app.sessions.roles import Role

__all__ = ["add_operation_arguments", "build_operation_app"]

WIIMOTES = ("simulated", "hid", "none")


def add_operation_arguments(
    p: argparse.ArgumentParser, wiimote_default: str = "none", impair_default: str | None = None
) -> None:
    """Flags for the operation site's components (shared by ``operation-site`` and ``demo``). The demo
    defaults to the simulated Wiimote and a transparent impairment link (so the instructor can switch link
    presets on the dashboard); a real operation site to neither (the simulated chain costs CPU, and a real
    link needs no simulated one)."""
    g = p.add_argument_group("operation-site components")
    g.add_argument(
        "--impair",
        default=impair_default,
        metavar="PRESET",
        help=f"put the impairment link between the sites ({', '.join(PRESETS)}; 'off' for none); presets "
        f"switch live on /dashboard (default: {impair_default or 'off'})",
    )
    g.add_argument("--no-3d", action="store_true", help="do not start the 3D view (viser)")
    g.add_argument(
        "--scene-port",
        type=int,
        default=0,
        help="loopback port of viser behind /3d/ (default: any free port); browsers use /3d/ on the site's port",
    )
    g.add_argument(
        "--scene-mesh",
        default=None,
        help="STL/OBJ/PLY (world frame, mm) to show instead of the phantom (default: the phantom's own mesh)",
    )
    g.add_argument(
        "--wiimote-handle",
        action="store_true",
        help="let the Wiimote act as the master handle (B = dead-man); off by default: every invited 3D viewer, "
        "observers too, would see its controls",
    )
    g.add_argument(
        "--wiimote",
        choices=WIIMOTES,
        default=wiimote_default,
        help="Wiimote for the fly-through: simulated (steered from the 3D view's panel), hid (a real one), none "
        f"(default {wiimote_default})",
    )
    add_igtl_arguments(p)


def _wiimote(kind: str) -> Any:
    if kind == "simulated":
        return "simulated"
    if kind == "hid":
        from app.wiimote.device import WiimoteReader, hid_opener
        from app.wiimote.stream import WiimotePoseStream

        return WiimotePoseStream(WiimoteReader(hid_opener()))
    return None


def _instructor_guard(app_ref: Callable[[], FastAPI]) -> Any:
    """The dashboard's data and controls are for instructors: ``Authorization: Bearer`` with the instructor
    key or an instructor invitation. Its page and scripts are not secret and load without it."""

    def guard(request: Request) -> None:
        path = request.url.path
        if not (path.startswith("/api/") or path == "/metrics"):
            return
        site = app_ref().state.site
        auth = request.headers.get("authorization", "")
        secret = auth[7:].strip() if auth.startswith("Bearer ") else ""
        if not secret:
            raise HTTPException(401, "send 'Authorization: Bearer <instructor key or instructor invitation>'")
        if hmac.compare_digest(secret.encode(), site.instructor_key.encode()):
            return
        try:
            _, role = site.sessions.registry.authenticate(secret, live=True)
        except Unauthorized as exc:
            raise HTTPException(403, str(exc)) from exc
        if role is not Role.INSTRUCTOR:
            raise HTTPException(403, "the dashboard is for instructors")

    return Depends(guard)


def build_operation_app(settings: OperationSettings, args: argparse.Namespace, broker: Any = None) -> FastAPI:
    """The operation site with the components the flags ask for. Raises :class:`ConfigError` for bad flags."""
    components: list[Component] = []
    proxy: ImpairmentProxy | None = None
    if getattr(args, "impair", None) not in (None, "", "off"):
        proxy, url = ImpairmentProxy.for_url(settings.surgery_url, preset(args.impair))
        settings = dataclasses.replace(settings, surgery_url=url)
        components.append(ImpairmentComponent(proxy))
    app: FastAPI | None = None

    def the_app() -> FastAPI:
        assert app is not None
        return app

    async def send_mode(msg: FeedbackModeMsg) -> None:
        await the_app().state.site.link.send(msg)

    monitor = DelayMonitor(proxy=proxy, send_feedback_mode=send_mode, max_log_rows=settings.delay_log_rows)
    components.append(monitor)
    if not getattr(args, "no_3d", False):
        from app.viewer.scene import SceneServer, SceneSettings

        port = getattr(args, "scene_port", 0) or 0
        if not 0 <= port <= 65535:
            raise ConfigError(f"--scene-port {port} is not a TCP port")
        components.append(
            SceneServer(
                SceneSettings(
                    # Loopback only, whatever --host says: browsers reach it through /3d/ on this site's own
                    # port, admitted with a session's invitation (app/operation_site/scene_proxy.py).
                    host="127.0.0.1",
                    port=port,
                    mesh_path=getattr(args, "scene_mesh", None),
                    wiimote_handle=getattr(args, "wiimote_handle", False),
                ),
                wiimote=_wiimote(getattr(args, "wiimote", "none")),
            )
        )
    components += igtl_components(args)
    app = create_app(settings, components=components, broker=broker)
    install_dashboard(app, monitor, dependencies=[_instructor_guard(the_app)])
    return app
