"""``telecath operation-site --surgery ws://HOST:PORT``: serve the operation site and its chart page."""

from __future__ import annotations

import argparse
import os

import uvicorn

from app.operation_site.server import create_app
from app.operation_site.serving import make_config
from app.operation_site.settings import OperationSettings

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    settings = OperationSettings.from_env(os.environ, surgery_url=args.surgery, host=args.host, port=args.port)
    app = create_app(settings)
    print(f"telecath operation site: open http://{settings.host}:{settings.port}/", flush=True)
    uvicorn.Server(make_config(app, settings.host, settings.port, log_level="info")).run()
    return 0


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
    p.set_defaults(func=_run)
