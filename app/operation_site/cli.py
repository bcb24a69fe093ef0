"""``telecath operation-site --surgery ws://HOST:PORT``: serve the operation site and its chart page."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from app.broker.config import add_broker_arguments, config_from_args
from app.operation_site.assemble import add_operation_arguments, build_operation_app
from app.operation_site.settings import OperationSettings
from app.serving import add_tls_arguments, serve_forever

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    settings = OperationSettings.from_env(
        os.environ,
        surgery_url=args.surgery,
        host=args.host,
        port=args.port,
        db_path=Path(args.db) if args.db else None,
        public_url=args.public_url
        or (f"https://{args.host or '127.0.0.1'}:{args.port or 8800}" if args.tls_cert else None),
        surgery_ca=Path(args.surgery_ca) if args.surgery_ca else None,
        allowed_hosts=tuple(h.strip() for h in args.allowed_hosts.split(",") if h.strip())
        if args.allowed_hosts
        else None,
        api_docs=True if args.api_docs else None,
        invitation_ttl_s=args.invitation_ttl_h * 3600 if args.invitation_ttl_h is not None else None,
    )
    broker = config_from_args(args, default_site=f"{settings.host}-{settings.port}")
    app = build_operation_app(settings, args, broker=broker)
    site = app.state.site
    scheme = "https" if args.tls_cert else "http"
    print(f"telecath operation site: {scheme}://{settings.host}:{settings.port}/", flush=True)
    if broker is not None:
        print(f"  rig {broker.rig} through {broker.url} as site {broker.site} ({broker.role})", flush=True)
    if not settings.instructor_key:
        # Shown once on the terminal of whoever started the site; never logged.
        print(f"  instructor key (TELECATH_INSTRUCTOR_KEY): {site.instructor_key}", flush=True)
    print("  create a session: telecath sessions create --site URL --name NAME", flush=True)
    if settings.db_path is not None:
        print(f"  recording to {settings.db_path}", flush=True)
        restored = len(site.sessions.registry.sessions())
        if restored:
            print(f"  {restored} session(s) from the recording still have live invitations", flush=True)
    return serve_forever(app, settings.host, settings.port, args)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``operation-site`` to ``telecath``."""
    p = sub.add_parser(
        "operation-site",
        help="serve the operation site (browser page) linked to a surgery site",
        description="Serve the operation site: relays the surgery site's telemetry to browsers on /ws and their "
        "commands back; serves the navigation chart page. Needs TELECATH_LINK_TOKEN.",
    )
    p.add_argument("--surgery", default=None, help="surgery site URL ws://HOST:PORT (default ws://127.0.0.1:8700)")
    p.add_argument("--host", default=None, help="address to bind (default 127.0.0.1; TELECATH_OPERATION_HOST)")
    p.add_argument("--port", type=int, default=None, help="port (default 8800, 0 = any free)")
    p.add_argument(
        "--db", default=None, help="record every session into this SQLite file (TELECATH_DB; default: no recording)"
    )
    p.add_argument("--public-url", default=None, help="base URL in invitation links (default http://HOST:PORT)")
    p.add_argument(
        "--allowed-hosts",
        default=None,
        help="comma-separated host names the site answers to besides loopback, --host and --public-url's "
        "(DNS rebinding defence; '*' = any; default $TELECATH_ALLOWED_HOSTS, else none)",
    )
    p.add_argument(
        "--invitation-ttl-h",
        type=float,
        default=None,
        help="invitations expire this many hours after they are issued (default 24; TELECATH_INVITATION_TTL_H)",
    )
    p.add_argument("--api-docs", action="store_true", help="serve FastAPI's /docs and /openapi.json (default off)")
    add_tls_arguments(p, "https/wss")
    p.add_argument("--surgery-ca", default=None, help="CA file to verify a wss:// surgery site (default: system)")
    add_operation_arguments(p)
    add_broker_arguments(p, operation=True)
    p.set_defaults(func=_run)
