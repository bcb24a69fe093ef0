"""Export a recorded session as CSV, JSON, Parquet or MCAP (for Foxglove, docs/foxglove.md), with its trainee
metrics. This module reads SQLite; :mod:`app.sessions.mcap_export` maps rows to MCAP messages (pure) and
:mod:`app.sessions.mcap_writer` writes the file."""

from __future__ import annotations

import csv
import io
import json
import logging
import sqlite3
from pathlib import Path
from typing import Any

from app.errors import ConfigError, InputFileError
from app.recording.recorder import iter_telemetry, list_sessions
from app.sessions.mcap_export import CommandRow, EventRow, McapExport, SessionRows, TelemetryRow, map_session
from app.sessions.trainee_metrics import TraineeMetrics, compute_metrics

__all__ = [
    "TELEMETRY_COLUMNS",
    "export_csv",
    "export_json",
    "export_mcap",
    "export_parquet",
    "phantom_mesh_for",
    "session_metrics",
    "session_rows",
    "session_targets",
]

log = logging.getLogger("telecath.sessions.export")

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


def session_rows(db: sqlite3.Connection, session_id: str) -> SessionRows:
    """Every recorded row of a session (telemetry with its relayed bytes, commands, events), in time order."""
    _check(db, session_id)
    info = next(s for s in list_sessions(db) if s.session_id == session_id)
    telemetry = [
        TelemetryRow(
            int(r["t_ns"]),
            int(r["frame_id"]),
            r["tip_x"],
            r["tip_y"],
            r["speed_px_s"],
            bool(r["moving"]),
            r["force_n"],
            r["depth_mm"],
            r["rotation_deg"],
            r["delay_ms"],
            bytes(r["raw"]),
        )
        for r in db.execute(
            "SELECT t_ns, frame_id, tip_x, tip_y, speed_px_s, moving, force_n, depth_mm, rotation_deg, delay_ms, raw"
            " FROM telemetry WHERE session_id = ? ORDER BY t_ns, id",
            (session_id,),
        )
    ]
    commands = [
        CommandRow(int(r[0]), r[1], r[2], r[3], r[4], r[5], bool(r[6]), r[7] or "")
        for r in db.execute(
            "SELECT t_ns, participant, kind, insert_mm_s, rotate_deg_s, seq, accepted, reason FROM commands"
            " WHERE session_id = ? ORDER BY t_ns, id",
            (session_id,),
        )
    ]
    events = [
        EventRow(int(r[0]), r[1], r[2])
        for r in db.execute(
            "SELECT t_ns, kind, detail FROM events WHERE session_id = ? ORDER BY t_ns, id", (session_id,)
        )
    ]
    return SessionRows(info.session_id, info.name, info.created_ns, info.ended_ns, telemetry, commands, events)


def phantom_mesh_for(rows: SessionRows, voxel_mm: float = 1.5) -> tuple[Any, Any] | None:
    """The phantom mesh the recorded hello names (the 3D view's mesh: marching cubes at 1.5 mm); ``None``
    without a hello, or when that phantom cannot be loaded here (logged)."""
    from app.errors import TelecathError
    from app.sim.mesh import phantom_mesh
    from app.sim.phantom import phantom_by_name

    hello = next((_maybe_json(e.detail) for e in reversed(rows.events) if e.kind == "hello"), None)
    if not isinstance(hello, dict):
        return None
    name = str(hello.get("phantom", ""))
    try:
        return phantom_mesh(phantom_by_name(name), voxel_mm)
    except (TelecathError, OSError, ValueError) as exc:
        log.warning("phantom %r not exported: %s", name, exc)
        return None


def export_mcap(db: sqlite3.Connection, session_id: str, path: str | Path, *, mesh: bool = True) -> McapExport:
    """Write the session as an MCAP file for Foxglove (channels: :mod:`app.sessions.mcap_export`)."""
    from app.sessions.mcap_writer import write_mcap

    rows = session_rows(db, session_id)
    export = map_session(
        rows,
        mesh=phantom_mesh_for(rows) if mesh else None,
        metrics=session_metrics(db, session_id).as_dict(),
    )
    write_mcap(export, path)
    return export


def export_parquet(db: sqlite3.Connection, session_id: str, path: str | Path) -> None:
    """One row per telemetry frame (:data:`TELEMETRY_COLUMNS` plus ``session_id``, typed columns, nulls where
    nothing was recorded) as Parquet; the trainee metrics ride in the file's metadata under ``telecath.metrics``
    (JSON), the session under ``telecath.session``. Files of several sessions concatenate into one class table
    (``pandas.concat`` / ``polars.concat``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    _check(db, session_id)
    info = next(s for s in list_sessions(db) if s.session_id == session_id)
    rows = list(iter_telemetry(db, session_id))
    types = {
        "frame_id": pa.int64(),
        "t_ns": pa.int64(),
        "moving": pa.bool_(),
    }
    cols: dict[str, Any] = {"session_id": pa.array([session_id] * len(rows), pa.string())}
    for c in TELEMETRY_COLUMNS:
        vals = [None if r[c] is None else (bool(r[c]) if c == "moving" else r[c]) for r in rows]
        cols[c] = pa.array(vals, types.get(c, pa.float64()))
    meta = {
        "telecath.metrics": json.dumps(session_metrics(db, session_id).as_dict(), sort_keys=True),
        "telecath.session": json.dumps(
            {"session_id": info.session_id, "name": info.name, "created_ns": info.created_ns, "ended_ns": info.ended_ns}
        ),
    }
    table = pa.table(cols).replace_schema_metadata(meta)
    try:
        pq.write_table(table, str(path))
    except OSError as exc:
        raise ConfigError(f"cannot write {path} ({exc}); choose another --out") from exc


def _maybe_json(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text
