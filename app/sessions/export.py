"""Export a recorded session as CSV or JSON, with its trainee metrics."""

from __future__ import annotations

import csv
import io
import json
import sqlite3
from typing import Any

from app.errors import InputFileError
from app.sessions.recorder import iter_telemetry, list_sessions
from app.sessions.trainee_metrics import TraineeMetrics, compute_metrics

__all__ = ["TELEMETRY_COLUMNS", "export_csv", "export_json", "session_metrics", "session_targets"]

TELEMETRY_COLUMNS = (
    "frame_id",
    "t_ns",
    "tip_x",
    "tip_y",
    "speed_px_s",
    "moving",
    "force_n",
    "depth_mm",
    "rotation_deg",
    "delay_ms",
)


def _check(db: sqlite3.Connection, session_id: str) -> None:
    if session_id not in {s.session_id for s in list_sessions(db)}:
        known = ", ".join(s.session_id for s in list_sessions(db)) or "none"
        raise InputFileError(f"no session {session_id!r} in this recording (sessions: {known})")


def session_targets(db: sqlite3.Connection, session_id: str) -> dict[str, list[tuple[float, float]]]:
    """The target branches recorded for the session (the last ``targets`` event), in chart pixels."""
    row = db.execute(
        "SELECT detail FROM events WHERE session_id = ? AND kind = 'targets' ORDER BY t_ns DESC, id DESC LIMIT 1",
        (session_id,),
    ).fetchone()
    if row is None:
        return {}
    raw = _maybe_json(row[0])
    return {k: [tuple(p) for p in v] for k, v in raw.items()} if isinstance(raw, dict) else {}


def session_metrics(db: sqlite3.Connection, session_id: str) -> TraineeMetrics:
    _check(db, session_id)
    rows = list(iter_telemetry(db, session_id))
    return compute_metrics(
        [r["t_ns"] for r in rows],
        [None if r["tip_x"] is None else (r["tip_x"], r["tip_y"]) for r in rows],
        [r["speed_px_s"] or 0.0 for r in rows],
        [r["force_n"] for r in rows],
        [r["depth_mm"] for r in rows],
        [r["delay_ms"] for r in rows],
        targets_px=session_targets(db, session_id),
    )


def export_csv(db: sqlite3.Connection, session_id: str) -> str:
    """One row per telemetry frame, columns :data:`TELEMETRY_COLUMNS`."""
    _check(db, session_id)
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(TELEMETRY_COLUMNS)
    for r in iter_telemetry(db, session_id):
        w.writerow(["" if r[c] is None else r[c] for c in TELEMETRY_COLUMNS])
    return out.getvalue()


def export_json(db: sqlite3.Connection, session_id: str) -> dict[str, Any]:
    """The whole session: info, telemetry, commands, events and metrics."""
    _check(db, session_id)
    info = next(s for s in list_sessions(db) if s.session_id == session_id)
    commands = [
        dict(r)
        for r in db.execute(
            "SELECT t_ns, participant, kind, insert_mm_s, rotate_deg_s, seq, accepted, reason FROM commands"
            " WHERE session_id = ? ORDER BY t_ns, id",
            (session_id,),
        )
    ]
    events = [
        {**dict(r), "detail": _maybe_json(r["detail"])}
        for r in db.execute(
            "SELECT t_ns, kind, detail FROM events WHERE session_id = ? AND kind NOT IN ('targets', 'hello')"
            " ORDER BY t_ns, id",
            (session_id,),
        )
    ]
    return {
        "session": {
            "session_id": info.session_id,
            "name": info.name,
            "created_ns": info.created_ns,
            "ended_ns": info.ended_ns,
        },
        "telemetry": [{c: r[c] for c in TELEMETRY_COLUMNS} for r in iter_telemetry(db, session_id)],
        "commands": commands,
        "events": events,
        "metrics": session_metrics(db, session_id).as_dict(),
    }


def _maybe_json(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text
