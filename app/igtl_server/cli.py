"""Command-line options of the OpenIGTLink bridge, for the commands that host it (``telecath operation-site``,
``telecath demo``; their modules call these two functions).

    --igtl-port PORT   serve OpenIGTLink on PORT (Slicer's default is 18944; 0 = any free port); off if absent
    --igtl-host ADDR   address to bind (default 127.0.0.1; OpenIGTLink has no authentication)
    --igtl-v3          send OpenIGTLink v3 messages (header version 2, timing metadata on every message) instead of v2
    --igtl-tdata       also send the tip and shape points as one TDATA message per frame (CatheterTracking)
"""

from __future__ import annotations

import argparse

from app.errors import ConfigError
from app.igtl_server.bridge import IgtlBridge
from app.ports import Component

__all__ = ["add_igtl_arguments", "igtl_components"]


def add_igtl_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--igtl-port``, ``--igtl-host``, ``--igtl-v3`` and ``--igtl-tdata`` to a sub-command."""
    g = parser.add_argument_group("OpenIGTLink (3D Slicer, PLUS; docs/openigtlink.md)")
    g.add_argument(
        "--igtl-port",
        type=int,
        default=None,
        metavar="PORT",
        help="serve OpenIGTLink on PORT (Slicer uses 18944; 0 = any free; default: off)",
    )
    g.add_argument("--igtl-host", default="127.0.0.1", metavar="ADDR", help="address to bind (default 127.0.0.1)")
    g.add_argument(
        "--igtl-v3", action="store_true", help="send v3 messages (header version 2 + timing metadata on every message)"
    )
    g.add_argument("--igtl-tdata", action="store_true", help="also send tip and shape points as one TDATA per frame")


def igtl_components(args: argparse.Namespace) -> list[Component]:
    """``[IgtlBridge(...)]`` when ``--igtl-port`` was given, else ``[]``. Raises :class:`ConfigError` for a bad
    port."""
    port = getattr(args, "igtl_port", None)
    if port is None:
        return []
    if not 0 <= port <= 65535:
        raise ConfigError(f"--igtl-port {port} is not a TCP port; use 0..65535 (OpenIGTLink's default is 18944)")
    host = getattr(args, "igtl_host", "127.0.0.1")
    return [
        IgtlBridge(
            port,
            host,
            header_version=2 if getattr(args, "igtl_v3", False) else 1,
            tdata=bool(getattr(args, "igtl_tdata", False)),
        )
    ]
