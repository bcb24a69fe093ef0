"""The SQLite recorder: WAL, one transaction per call, readable after a hard kill."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from app.errors import InputFileError
from app.recording.recorder import Recorder, iter_telemetry, list_sessions, open_recording

WRITER = r"""
import sys
from app.recording.recorder import Recorder
rec = Recorder(sys.argv[1])
rec.start_session("s1", "kill test", 0)
i = 0
while True:
    rec.telemetry("s1", i, i, (float(i), 2.0), 1.0, True, b"raw")
    print(i, flush=True)  # printed only after the commit: everything printed is on disk
    i += 1
"""


def test_round_trip(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.sqlite")
    rec.start_session("s1", "A", 10)
    for i in range(5):
        rec.telemetry("s1", 100 + i, i, (i, 1.0) if i != 2 else None, 2.0, i % 2 == 0, b"x", force_n=0.1)
    rec.command("s1", 101, "p1", "command", 5.0, 0.0, 1, True)
    rec.event("s1", 102, "stop", {"reason": "watchdog"})
    rec.end_session("s1", 200)
    rec.close()
    db = open_recording(tmp_path / "r.sqlite")
    (info,) = list_sessions(db)
    assert (info.frames, info.commands, info.events, info.ended_ns) == (5, 1, 1, 200)
    rows = list(iter_telemetry(db, "s1"))
    db.close()
    assert [r["frame_id"] for r in rows] == [0, 1, 2, 3, 4]
    assert rows[2]["tip_x"] is None


def test_nothing_acknowledged_is_lost_on_kill(tmp_path: Path) -> None:
    path = tmp_path / "kill.sqlite"
    with subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True) as proc:
        assert proc.stdout is not None
        last = -1
        for line in proc.stdout:
            last = int(line)
            if last >= 300:
                break
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    db = open_recording(path)
    frames = [r["frame_id"] for r in iter_telemetry(db, "s1")]
    db.close()
    assert len(frames) >= last + 1
    assert frames[: last + 1] == list(range(last + 1))


def test_corrupt_and_missing_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(InputFileError, match="not a"):
        open_recording(bad)
    with pytest.raises(InputFileError, match="not a usable"):
        Recorder(bad)
    with pytest.raises(InputFileError, match="no recording"):
        open_recording(tmp_path / "none.sqlite")
