"""`telecath sessions list|export` on a recording, and their errors."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest

from app.cli import main
from app.recording.recorder import Recorder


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


def test_export_parquet_typed_columns_and_metrics(db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = tmp_path / "s.parquet"
    assert main(["sessions", "export", "abc", "--db", str(db), "--format", "parquet", "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    table = pq.read_table(out)
    assert table.num_rows == 10
    assert table.schema.field("frame_id").type == pa.int64() and table.schema.field("moving").type == pa.bool_()
    assert table.schema.field("tip_x").type == pa.float64()
    assert table.column("session_id").to_pylist() == ["abc"] * 10
    assert table.column("tip_x").to_pylist()[3] == 13.0
    assert table.column("delay_ms").null_count == 10  # nothing recorded: nulls, not zeros
    meta = table.schema.metadata
    metrics = json.loads(meta[b"telecath.metrics"])
    assert metrics["frames"] == 10 and metrics["insertion_travel_mm"] == 9.0
    assert json.loads(meta[b"telecath.session"])["name"] == "Class A"
    # the same metrics as the JSON export
    assert main(["sessions", "export", "abc", "--db", str(db)]) == 0
    assert json.loads(capsys.readouterr().out)["metrics"] == metrics
    assert main(["sessions", "export", "abc", "--db", str(db), "--format", "parquet"]) == 2
    assert "--out FILE" in capsys.readouterr().err
