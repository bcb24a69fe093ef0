"""Session recording into SQLite (WAL): telemetry, commands, control changes, delays and events.

Durability rule: a telemetry frame is committed *before* it is fanned out to browsers, so whatever any
browser saw is on disk even if the process is killed the next instant (WAL mode, ``synchronous=NORMAL``:
a committed transaction survives a process kill; only an OS crash or power loss can drop the last ones).
Each call commits its own small transaction — a batch of one frame, which measured ~20-60 µs here.

Call from one thread only (the operation site's event loop).

The ``invitations`` table keeps, per session and role, the SHA-256 *digest* of the live invitation token and
its expiry (UNIX ns), never the token: the operation site reads them back at start so that links survive a
restart until they expire (issue 15, item 9). A revoked invitation's row is deleted.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.errors import InputFileError

__all__ = ["Recorder", "RecordingInfo", "iter_telemetry", "list_sessions", "open_recording"]

SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
  session_id TEXT PRIMARY KEY, name TEXT NOT NULL, created_ns INTEGER NOT NULL, ended_ns INTEGER);
CREATE TABLE IF NOT EXISTS telemetry (
  id INTEGER PRIMARY KEY, session_id TEXT NOT NULL, frame_id INTEGER NOT NULL, t_ns INTEGER NOT NULL,
  tip_x REAL, tip_y REAL, speed_px_s REAL, moving INTEGER NOT NULL, force_n REAL, depth_mm REAL,
  rotation_deg REAL, delay_ms REAL, raw BLOB NOT NULL);
CREATE INDEX IF NOT EXISTS telemetry_session ON telemetry(session_id, t_ns);
CREATE TABLE IF NOT EXISTS commands (
  id INTEGER PRIMARY KEY, session_id TEXT NOT NULL, t_ns INTEGER NOT NULL, participant TEXT NOT NULL,
  kind TEXT NOT NULL, insert_mm_s REAL, rotate_deg_s REAL, seq INTEGER, accepted INTEGER NOT NULL,
  reason TEXT);
CREATE TABLE IF NOT EXISTS events (
  id INTEGER PRIMARY KEY, session_id TEXT NOT NULL, t_ns INTEGER NOT NULL, kind TEXT NOT NULL,
  detail TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS invitations (
  session_id TEXT NOT NULL, role TEXT NOT NULL, digest BLOB NOT NULL, expires_unix_ns INTEGER NOT NULL,
  PRIMARY KEY (session_id, role));
"""


@dataclass(frozen=True, slots=True)
class RecordingInfo:
    session_id: str
    name: str
    created_ns: int
    ended_ns: int | None
    frames: int
    commands: int
    events: int


class Recorder:
    """Append-only writer of one SQLite file (several sessions may share it)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)
            self._db.execute(
                "INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
            )
        except sqlite3.DatabaseError as exc:
            raise InputFileError(
                f"{self.path} is not a usable telecath recording ({exc}); choose another --db"
            ) from exc
        self.frames_written = 0

    def close(self) -> None:
        self._db.close()

    def start_session(self, session_id: str, name: str, created_ns: int) -> None:
        self._db.execute(
            "INSERT OR IGNORE INTO sessions(session_id, name, created_ns) VALUES (?, ?, ?)",
            (session_id, name, created_ns),
        )

    def invitation(self, session_id: str, role: str, digest: bytes, expires_unix_ns: int) -> None:
        self._db.execute(
            "INSERT OR REPLACE INTO invitations(session_id, role, digest, expires_unix_ns) VALUES (?, ?, ?, ?)",
            (session_id, role, digest, expires_unix_ns),
        )

    def revoke_invitation(self, session_id: str, role: str) -> None:
        self._db.execute("DELETE FROM invitations WHERE session_id = ? AND role = ?", (session_id, role))

    def live_invitations(self, now_unix_ns: int) -> list[tuple[str, str, int, bool, str, bytes, int]]:
        """``(session_id, name, created_ns, ended, role, digest, expires_unix_ns)`` of every invitation that has
        not expired (expired ones are deleted)."""
        self._db.execute("DELETE FROM invitations WHERE expires_unix_ns <= ?", (now_unix_ns,))
        rows = self._db.execute(
            "SELECT s.session_id, s.name, s.created_ns, s.ended_ns IS NOT NULL, i.role, i.digest, i.expires_unix_ns"
            " FROM invitations i JOIN sessions s ON s.session_id = i.session_id ORDER BY s.created_ns"
        ).fetchall()
        return [(str(a), str(b), int(c), bool(d), str(e), bytes(f), int(g)) for a, b, c, d, e, f, g in rows]

    def end_session(self, session_id: str, ended_ns: int) -> None:
        self._db.execute("UPDATE sessions SET ended_ns = ? WHERE session_id = ?", (ended_ns, session_id))

    def telemetry(
        self,
        session_id: str,
        t_ns: int,
        frame_id: int,
        tip: tuple[float, float] | None,
        speed_px_s: float,
        moving: bool,
        raw: bytes,
        force_n: float | None = None,
        depth_mm: float | None = None,
        rotation_deg: float | None = None,
        delay_ms: float | None = None,
    ) -> None:
        x, y = tip if tip is not None else (None, None)
        self._db.execute(
            "INSERT INTO telemetry(session_id, frame_id, t_ns, tip_x, tip_y, speed_px_s, moving, force_n, depth_mm,"
            " rotation_deg, delay_ms, raw) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (session_id, frame_id, t_ns, x, y, speed_px_s, int(moving), force_n, depth_mm, rotation_deg, delay_ms, raw),
        )
        self.frames_written += 1

    def command(
        self,
        session_id: str,
        t_ns: int,
        participant: str,
        kind: str,
        insert_mm_s: float | None,
        rotate_deg_s: float | None,
        seq: int | None,
        accepted: bool,
        reason: str = "",
    ) -> None:
        self._db.execute(
            "INSERT INTO commands(session_id, t_ns, participant, kind, insert_mm_s, rotate_deg_s, seq, accepted,"
            " reason) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (session_id, t_ns, participant, kind, insert_mm_s, rotate_deg_s, seq, int(accepted), reason),
        )

    def event(self, session_id: str, t_ns: int, kind: str, detail: dict[str, Any] | str) -> None:
        text = detail if isinstance(detail, str) else json.dumps(detail, sort_keys=True)
        self._db.execute(
            "INSERT INTO events(session_id, t_ns, kind, detail) VALUES (?, ?, ?, ?)", (session_id, t_ns, kind, text)
        )


def open_recording(path: str | Path) -> sqlite3.Connection:
    """Open a recording read-only for listing, export and replay; clear error if it is not one."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"no recording at {p}; pass the --db the operation site was started with")
    try:
        db = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
    except sqlite3.DatabaseError as exc:
        raise InputFileError(f"{p} is not a telecath recording ({exc})") from exc
    db.row_factory = sqlite3.Row
    return db


def list_sessions(db: sqlite3.Connection) -> list[RecordingInfo]:
    rows = db.execute(
        "SELECT s.session_id, s.name, s.created_ns, s.ended_ns,"
        " (SELECT COUNT(*) FROM telemetry t WHERE t.session_id = s.session_id),"
        " (SELECT COUNT(*) FROM commands c WHERE c.session_id = s.session_id),"
        " (SELECT COUNT(*) FROM events e WHERE e.session_id = s.session_id)"
        " FROM sessions s ORDER BY s.created_ns"
    ).fetchall()
    return [RecordingInfo(*tuple(r)) for r in rows]


def iter_telemetry(db: sqlite3.Connection, session_id: str) -> Iterator[sqlite3.Row]:
    yield from db.execute(
        "SELECT frame_id, t_ns, tip_x, tip_y, speed_px_s, moving, force_n, depth_mm, rotation_deg, delay_ms"
        " FROM telemetry WHERE session_id = ? ORDER BY t_ns, id",
        (session_id,),
    )
