"""``telecath sessions create|revoke|invite|end|list|export``.

``create`` asks a running operation site for a new session (needs the site's instructor key, from
``TELECATH_INSTRUCTOR_KEY`` or ``--key``) and prints the invitation links; ``revoke`` makes a session's
invitations stop working (and disconnects who joined with them), ``invite`` issues a new link for a role,
``end`` ends a session; ``list`` and ``export`` read a recording file offline.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

from app.errors import ConfigError, DeviceError
from app.recording.export import export_csv, export_json, export_mcap, export_parquet
from app.recording.recorder import list_sessions, open_recording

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

    r = ss.add_parser(
        "revoke",
        help="revoke a session's invitations on a running operation site",
        description="Revoke invitation links of a session on a running operation site: whoever joined with "
        "them is disconnected.",
    )
    r.add_argument("session_id", help="the session id (telecath sessions list)")
    r.add_argument(
        "--role",
        action="append",
        choices=("instructor", "trainee", "observer"),
        help="revoke this role's link (repeatable; default: every role)",
    )
    i = ss.add_parser(
        "invite",
        help="issue a new invitation link for a role (the old one stops working)",
        description="Issue a new invitation link for one role of a session; the role's old link stops working.",
    )
    i.add_argument("session_id", help="the session id (telecath sessions list)")
    i.add_argument("--role", required=True, choices=("instructor", "trainee", "observer"))
    en = ss.add_parser(
        "end",
        help="end a session: disconnect everyone; its recording stays",
        description="End a session on a running operation site: everyone is disconnected; its recording stays.",
    )
    en.add_argument("session_id", help="the session id (telecath sessions list)")
    for sp, func in ((r, _revoke), (i, _invite), (en, _end)):
        sp.add_argument(
            "--site", default="http://127.0.0.1:8800", help="operation site base URL (default http://127.0.0.1:8800)"
        )
        sp.add_argument(
            "--key",
            default=None,
            help="instructor key, or an instructor invitation token of that session (default $TELECATH_INSTRUCTOR_KEY)",
        )
        sp.set_defaults(func=func)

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


def _post(args: argparse.Namespace, path: str, payload: dict[str, Any]) -> dict[str, Any]:
    key = args.key or os.environ.get("TELECATH_INSTRUCTOR_KEY")
    if not key:
        raise ConfigError("no instructor key: pass --key or set TELECATH_INSTRUCTOR_KEY (printed by the site)")
    req = urllib.request.Request(
        args.site.rstrip("/") + path,
        data=json.dumps(payload).encode(),
        headers={"Content-Type": "application/json", "Authorization": f"Bearer {key}"},
        method="POST",
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            body: dict[str, Any] = json.loads(resp.read())
            return body
    except urllib.error.HTTPError as exc:
        raise ConfigError(f"the operation site refused: {exc.code} {exc.read().decode(errors='replace')}") from exc
    except (urllib.error.URLError, OSError) as exc:
        raise DeviceError(f"cannot reach the operation site at {args.site} ({exc}); is it running?") from exc


def _create(args: argparse.Namespace) -> int:
    body = _post(args, "/api/sessions", {"name": args.name})
    print(f"session {body['session_id']} ({body['name']})")
    for role, link in body["links"].items():
        print(f"  {role:<10} {link}")
    expires = sorted(set(body.get("expires", {}).values()))
    if expires:
        print(f"  the links expire at {expires[0]} (UTC)")
    return 0


def _sid(session_id: str) -> str:
    return urllib.parse.quote(session_id, safe="")


def _revoke(args: argparse.Namespace) -> int:
    payload = {"roles": args.role} if args.role else {}
    body = _post(args, f"/api/sessions/{_sid(args.session_id)}/revoke", payload)
    print(f"session {body['session_id']}: revoked {', '.join(body['revoked'])}; {body['disconnected']} disconnected")
    return 0


def _invite(args: argparse.Namespace) -> int:
    body = _post(args, f"/api/sessions/{_sid(args.session_id)}/invitations", {"role": args.role})
    print(f"session {body['session_id']}: new {body['role']} link (expires {body['expires']} UTC)")
    print(f"  {body['link']}")
    return 0


def _end(args: argparse.Namespace) -> int:
    body = _post(args, f"/api/sessions/{_sid(args.session_id)}/end", {})
    print(f"session {body['session_id']} ended; {body['disconnected']} disconnected")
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
