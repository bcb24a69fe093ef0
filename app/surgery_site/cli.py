"""``telecath surgery-site``: serve the surgery site (frame source + tracker + manipulator)."""

from __future__ import annotations

import argparse
import os

from app.broker.config import add_broker_arguments, config_from_args
from app.serving import add_tls_arguments, serve_forever
from app.surgery_site.server import create_app
from app.surgery_site.settings import (
    DEFAULT_COAST_BUDGET_MM,
    DEFAULT_HOLD_LIMIT_MS,
    DEFAULT_WATCHDOG_MS,
    TRACKERS,
    SurgerySettings,
)
from app.surgery_site.world import make_reconstructor, make_tracker, make_world

__all__ = ["add_surgery_arguments", "register", "settings_from_args"]


def add_surgery_arguments(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """The surgery site's flags (``prefix`` lets the demo add them as ``--surgery-...``)."""
    if not prefix:
        p.add_argument("--host", default=None, help="address to bind (default 127.0.0.1; TELECATH_SURGERY_HOST)")
        p.add_argument("--port", type=int, default=None, help="port (default 8700, 0 = free; TELECATH_SURGERY_PORT)")
        p.add_argument("--api-docs", action="store_true", help="serve FastAPI's /docs and /openapi.json (default off)")
    p.add_argument(
        "--source",
        default=None,
        help="frame source + manipulator: sim (default; the simulator), simple (2D stand-in), camera:INDEX or "
        "video:PATH (real frames; the manipulator is a simulated stand-in, no robot is driven); TELECATH_SOURCE",
    )
    p.add_argument(
        "--tracker", choices=TRACKERS, default=None, help="2D tracker: paper, simple (dark tip) or auto (default)"
    )
    p.add_argument("--fps", type=float, default=None, help="frame rate (default 30; TELECATH_FPS)")
    p.add_argument(
        "--watchdog-ms",
        type=int,
        default=None,
        help=f"hold (decelerate, stay armed) if no fresh command for this long while moving; commands older "
        f"on arrival are dropped (default {DEFAULT_WATCHDOG_MS})",
    )
    p.add_argument(
        "--hold-limit-ms",
        type=int,
        default=None,
        help=f"disarm when a hold lasts longer than this (default {DEFAULT_HOLD_LIMIT_MS}; TELECATH_HOLD_LIMIT_MS)",
    )
    p.add_argument(
        "--coast-budget-mm",
        type=float,
        default=None,
        help=f"shrink the watchdog window to this distance / speed when shorter, so at most this is covered on "
        f"the last command (default {DEFAULT_COAST_BUDGET_MM}; TELECATH_COAST_BUDGET_MM)",
    )
    p.add_argument(
        "--stereo",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="render/reconstruct the left/right pair and send the 3D shape (default on)",
    )
    p.add_argument(
        "--stereo-calibration",
        default=None,
        help="stereo calibration YAML (default calibration/sim_stereo.yaml for the sim)",
    )
    p.add_argument("--stereo-every", type=int, default=None, help="reconstruct every Nth frame (default 2)")
    p.add_argument(
        "--force-limit-n", type=float, default=None, help="stop insertion at this load-cell force (default 1.5 N)"
    )
    p.add_argument("--jpeg-quality", type=int, default=None, help="JPEG quality in image feedback mode (default 90)")


def settings_from_args(args: argparse.Namespace, **extra: object) -> SurgerySettings:
    """Settings from the environment, then the flags, then ``extra`` (the demo's overrides)."""
    overrides: dict[str, object] = {
        "host": getattr(args, "host", None),
        "port": getattr(args, "port", None),
        "source": args.source,
        "tracker": getattr(args, "tracker", None),
        "fps": args.fps,
        "watchdog_ms": args.watchdog_ms,
        "hold_limit_ms": getattr(args, "hold_limit_ms", None),
        "coast_budget_mm": getattr(args, "coast_budget_mm", None),
        "use_stereo": getattr(args, "stereo", None),
        "stereo_calibration": getattr(args, "stereo_calibration", None),
        "stereo_every": getattr(args, "stereo_every", None),
        "force_limit_n": getattr(args, "force_limit_n", None),
        "jpeg_quality": getattr(args, "jpeg_quality", None),
        "api_docs": True if getattr(args, "api_docs", False) else None,
    }
    overrides.update(extra)
    return SurgerySettings.from_env(os.environ, **overrides)


def _run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    world = make_world(settings)
    reconstructor = make_reconstructor(settings, world)
    broker = config_from_args(args)
    app = create_app(settings, world, make_tracker(settings, world), reconstructor, broker=broker)
    stereo = "stereo on" if reconstructor is not None else "stereo off"
    scheme = "wss" if args.tls_cert else "ws"
    print(
        f"telecath surgery site on {scheme}://{settings.host}:{settings.port} (source {settings.source}, {stereo})",
        flush=True,
    )
    if broker is not None:
        print(f"  publishing rig {broker.rig} through {broker.url}", flush=True)
    return serve_forever(app, settings.host, settings.port, args)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``surgery-site`` to ``telecath``."""
    p = sub.add_parser(
        "surgery-site",
        help="serve the surgery site (needs TELECATH_LINK_TOKEN)",
        description="Serve the surgery site: telemetry on /ws/telemetry, commands on /ws/control. "
        "Both require the link token from TELECATH_LINK_TOKEN (docs/configuration.md).",
    )
    add_surgery_arguments(p)
    add_tls_arguments(p, "wss://")
    add_broker_arguments(p, operation=False)
    p.set_defaults(func=_run)
