"""`telecath sessions list|export` on a recording, and their errors."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest

from app.cli import main
from app.sessions.recorder import Recorder


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "rec.sqlite"
    rec = Recorder(path)
    rec.start_session("abc", "Class A", 0)
    for i in range(10):
        rec.telemetry("abc", i * 33_000_000, i, (10.0 + i, 20.0), 30.0, True, b"r", force_n=0.2, depth_mm=float(i))
    rec.event("abc", 5, "stop", {"reason": "watchdog"})
    rec.close()
    return path


def test_list(db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sessions", "list", "--db", str(db)]) == 0
    out = capsys.readouterr().out
    assert "abc" in out and "Class A" in out and " 10 " in out


def test_export_csv_and_json(db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sessions", "export", "abc", "--db", str(db), "--format", "csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert len(rows) == 10 and rows[3]["tip_x"] == "13.0"
    out = tmp_path / "s.json"
    assert main(["sessions", "export", "abc", "--db", str(db), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["metrics"]["frames"] == 10 and doc["events"][0]["detail"] == {"reason": "watchdog"}


def test_errors(db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sessions", "export", "nope", "--db", str(db)]) == 2
    assert "no session 'nope'" in capsys.readouterr().err
    assert main(["sessions", "list", "--db", str(tmp_path / "missing.sqlite")]) == 2
    assert "no recording" in capsys.readouterr().err
