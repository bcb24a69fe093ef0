"""``telecath sessions create|list|export``.

``create`` asks a running operation site for a new session (needs the site's instructor key, from
``TELECATH_INSTRUCTOR_KEY`` or ``--key``) and prints the invitation links; ``list`` and ``export`` read a
recording file offline.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.error
import urllib.request
from pathlib import Path

from app.errors import ConfigError, DeviceError
from app.sessions.export import export_csv, export_json, export_mcap, export_parquet
from app.sessions.recorder import list_sessions, open_recording

__all__ = ["register"]

DEFAULT_DB = "recordings/telecath.sqlite"


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sessions",
        help="create training sessions; list and export recordings",
        description="Create training sessions on a running operation site; list and export the sessions of a "
        "recording (docs/sessions.md).",
    )
    ss = p.add_subparsers(dest="sessions_command", metavar="ACTION", required=True)

    c = ss.add_parser(
        "create",
        help="create a session on a running operation site and print invitation links",
        description="Create a training session on a running operation site (POST /api/sessions with the instructor "
        "key) and print its instructor, trainee and observer invitation links.",
    )
    c.add_argument(
        "--site", default="http://127.0.0.1:8800", help="operation site base URL (default http://127.0.0.1:8800)"
    )
    c.add_argument("--name", required=True, help="session name shown to participants")
    c.add_argument("--key", default=None, help="instructor key (default: $TELECATH_INSTRUCTOR_KEY)")
    c.set_defaults(func=_create)

    ls = ss.add_parser(
        "list", help="list the sessions in a recording", description="List the sessions recorded in a SQLite file."
    )
    ls.add_argument("--db", default=DEFAULT_DB, help=f"recording file (default {DEFAULT_DB})")
    ls.set_defaults(func=_list)

    e = ss.add_parser(
        "export",
        help="export one recorded session: CSV or Parquet (telemetry), JSON (everything), MCAP (Foxglove)",
        description="Export one recorded session. csv: one telemetry row per frame. json: session, telemetry, "
        "commands, events, participants, trainee metrics. parquet: the CSV's rows as typed columns, trainee metrics "
        "in the file metadata (needs --out). mcap: every channel for Foxglove, docs/foxglove.md (needs --out).",
    )
    e.add_argument("session_id", help="the session id (telecath sessions list)")
    e.add_argument("--db", default=DEFAULT_DB, help=f"recording file (default {DEFAULT_DB})")
    e.add_argument(
        "--format", choices=("csv", "json", "parquet", "mcap"), default="json", help="output format (default json)"
    )
    e.add_argument("--out", default="-", help="output file (default standard output; parquet and mcap need a file)")
    e.add_argument("--no-mesh", action="store_true", help="mcap: leave the phantom mesh out (default: included)")
    e.set_defaults(func=_export)


def _create(args: argparse.Namespace) -> int:
    key = args.key or os.environ.get("TELECATH_INSTRUCTOR_KEY")
    if not key:
        raise ConfigError("no instructor key: pass --key or set TELECATH_INSTRUCTOR_KEY (printed by the site)")
    req = urllib.request.Request(
        args.site.rstrip("/") + "/api/sessions",
        data=json.dumps({"name": args.name}).encode(),
        headers={"Content-Type": "application/json", "Authorization": f"Bearer {key}"},
        method="POST",
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            body = json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        raise ConfigError(f"the operation site refused: {exc.code} {exc.read().decode(errors='replace')}") from exc
    except (urllib.error.URLError, OSError) as exc:
        raise DeviceError(f"cannot reach the operation site at {args.site} ({exc}); is it running?") from exc
    print(f"session {body['session_id']} ({body['name']})")
    for role, link in body["links"].items():
        print(f"  {role:<10} {link}")
    return 0


def _list(args: argparse.Namespace) -> int:
    db = open_recording(args.db)
    rows = list_sessions(db)
    db.close()
    print(f"{'session':<10} {'frames':>7} {'commands':>8} {'events':>6}  name")
    for r in rows:
        print(f"{r.session_id:<10} {r.frames:>7} {r.commands:>8} {r.events:>6}  {r.name}")
    return 0


def _export(args: argparse.Namespace) -> int:
    if args.format in ("parquet", "mcap"):
        if args.out == "-":
            raise ConfigError(f"--format {args.format} writes a binary file: pass --out FILE")
        db = open_recording(args.db)
        try:
            if args.format == "parquet":
                export_parquet(db, args.session_id, args.out)
                print(f"wrote {args.out}")
            else:
                exp = export_mcap(db, args.session_id, args.out, mesh=not args.no_mesh)
                print(f"wrote {args.out}: " + ", ".join(f"{t} {n}" for t, n in sorted(exp.counts.items())))
        finally:
            db.close()
        return 0
    db = open_recording(args.db)
    try:
        text = (
            export_csv(db, args.session_id)
            if args.format == "csv"
            else json.dumps(export_json(db, args.session_id), indent=1)
        )
    finally:
        db.close()
    if args.out == "-":
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    else:
        Path(args.out).write_text(text)
    return 0
