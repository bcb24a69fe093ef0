"""The ``telecath`` command: one sub-command module per subsystem, each with ``register(subparsers)``.

Each registered sub-command sets ``func`` (``args -> int`` exit status) with ``parser.set_defaults``.
Errors of the :class:`app.errors.TelecathError` family are printed as one line and exit with status 2.

The sub-command modules (and with them numpy, OpenCV, FastAPI, numba ...) are imported only when a command line
needs the full parser: ``telecath --version`` answers from this module alone.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from app import __version__
from app.errors import TelecathError

__all__ = ["build_parser", "main"]

# Owned by the subsystem named in each module; adding a subsystem adds a line here.
COMMAND_MODULES = (
    "app.demo",  # demo
    "app.surgery_site.cli",  # surgery-site
    "app.operation_site.cli",  # operation-site
    "app.sim.cli",  # sim record
    "app.vision.cli",  # track
    "app.stereo.cli",  # calibrate, calibrate-stereo, reconstruct
    "app.wiimote.cli",  # wiimote list|watch|decode, pose
    "app.netlab.cli",  # experiment transmission
    "app.recording.cli",  # sessions create|list|export
    "app.broker.cli",  # broker
)


# The module that registers each top-level command: a command line naming one of these imports only that module
# (``telecath sim record`` does not load FastAPI). Commands missing here still work: all modules load for them.
COMMAND_OWNERS = {
    "demo": "app.demo",
    "surgery-site": "app.surgery_site.cli",
    "operation-site": "app.operation_site.cli",
    "sim": "app.sim.cli",
    "track": "app.vision.cli",
    "calibrate": "app.stereo.cli",
    "calibrate-stereo": "app.stereo.cli",
    "reconstruct": "app.stereo.cli",
    "wiimote": "app.wiimote.cli",
    "pose": "app.wiimote.cli",
    "experiment": "app.netlab.cli",
    "link": "app.netlab.cli",
    "sessions": "app.recording.cli",
    "broker": "app.broker.cli",
}


def _command_of(argv: Sequence[str]) -> str | None:
    """The sub-command a command line names (its first positional argument), if any."""
    for arg in argv:
        if arg == "--":
            return None
        if not arg.startswith("-"):
            return arg
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``telecath`` parser. Given the command line, only the module owning its command is imported (when
    ``COMMAND_OWNERS`` knows it); otherwise, and for ``telecath --help``, every command module."""
    parser = argparse.ArgumentParser(
        prog="telecath",
        description="Tele-operated catheter training: coordinates instead of images.",
    )
    parser.add_argument("--version", action="version", version=f"telecath {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for DEBUG)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    command = _command_of(argv) if argv is not None else None
    owner = COMMAND_OWNERS.get(command or "")
    for name in (owner,) if owner in COMMAND_MODULES else COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _asks_version(argv: Sequence[str]) -> bool:
    """``--version`` among the options before the sub-command (where argparse would take it)."""
    for arg in argv:
        if arg == "--version":
            return True
        if arg == "--" or not arg.startswith("-"):
            return False
    return False


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    if _asks_version(args_in):
        print(f"telecath {__version__}")
        return 0
    parser = build_parser(args_in)
    args = parser.parse_args(args_in)
    level = logging.WARNING - 10 * min(args.verbose, 2) if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except TelecathError as exc:
        print(f"telecath {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
