"""telecath wiimote decode / simulate and telecath pose, through the real command entry point."""

from __future__ import annotations

import csv
import json

import numpy as np

from app.cli import main
from app.wiimote.beacon import DEFAULT_BEACON


def test_decode_prints_buttons_accel_and_ir_as_json(capsys):
    rc = main(["wiimote", "decode", "33 60 28 80 82 9a", "9a 67 5f", "ff" * 9])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["report_id"] == "0x33" and out["buttons"] == ["a"]
    assert out["accel"]["raw"] == [515, 522, 616]
    assert out["ir"] == [{"slot": 0, "x": 410, "y": 359, "u": 613, "v": 359, "size": 15}]
    assert len(out["accel"]["g"]) == 3


def test_decode_rejects_bad_hex_and_unknown_reports(capsys):
    assert main(["wiimote", "decode", "33", "zz"]) == 2
    assert "not hex bytes" in capsys.readouterr().err
    assert main(["wiimote", "decode", "99 00 00"]) == 2
    assert "unknown Wiimote input report 0x99" in capsys.readouterr().err


def test_pose_on_a_short_file_matches_the_truth_and_survives_bad_lines(tmp_path, capsys):
    frames, truth = tmp_path / "f.jsonl", tmp_path / "truth.csv"
    assert main(["wiimote", "simulate", "--seconds", "1", "--out", str(frames), "--truth", str(truth)]) == 0
    lines = frames.read_text().splitlines()
    lines.insert(10, '{"t": 0.095, "points": [[1, 2], ')  # broken JSON
    lines.insert(20, '{"t": 0.19, "points": [[1, 2, 3]]}')  # wrong shape
    lines.insert(30, '{"t": 0.28, "points": []}')  # no LEDs: a row without a pose
    frames.write_text("\n".join(lines) + "\n")
    beacon = tmp_path / "b.json"
    beacon.write_text(DEFAULT_BEACON.to_json())
    out = tmp_path / "poses.csv"
    rc = main(["pose", "--ir", str(frames), "--beacon", str(beacon), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1  # bad lines are reported in the exit status, after the whole stream was processed
    assert "line 11:" in err and "line 21:" in err and "points must be 0-4 pairs" in err
    rows = list(csv.DictReader(out.read_text().splitlines()))
    assert list(rows[0]) == ["t", "tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg"]
    assert len(rows) == 101  # 100 frames + the empty one
    empty = [r for r in rows if r["t"] == "0.28"]
    assert empty and empty[0]["tx_mm"] == ""
    want = {r["t"]: r for r in csv.DictReader(truth.read_text().splitlines())}
    last = rows[-1]
    est = np.array([float(last[k]) for k in ("tx_mm", "ty_mm", "tz_mm")])
    ref = np.array([float(want[last["t"]][k]) for k in ("tx_mm", "ty_mm", "tz_mm")])
    assert np.abs(est - ref).max() < 15.0  # mm, at 1.5 m


def test_pose_with_every_method(tmp_path):
    frames = tmp_path / "f.jsonl"
    main(["wiimote", "simulate", "--seconds", "0.3", "--out", str(frames), "--noise-px", "0"])
    beacon = tmp_path / "b.json"
    beacon.write_text(DEFAULT_BEACON.to_json())
    for method in ("calibrated", "dual-quaternion", "sqpnp"):
        out = tmp_path / f"{method}.csv"
        assert (
            main(
                [
                    "pose",
                    "--ir",
                    str(frames),
                    "--beacon",
                    str(beacon),
                    "--method",
                    method,
                    "--filter",
                    "none",
                    "--out",
                    str(out),
                ]
            )
            == 0
        )
        rows = list(csv.DictReader(out.read_text().splitlines()))
        assert all(abs(float(r["tz_mm"]) - 1500.0) < 8.0 for r in rows)  # quantisation only: ~2 mm std
    assert (
        main(
            ["pose", "--ir", str(frames), "--beacon", str(beacon), "--method", "ippe", "--out", str(tmp_path / "x.csv")]
        )
        == 2
    )  # non-planar beacon: clear config error


def test_pose_reports_unreadable_inputs(tmp_path, capsys):
    beacon = tmp_path / "b.json"
    beacon.write_text('{"leds_mm": [[0, 0, 0]]}')
    assert (
        main(["pose", "--ir", str(tmp_path / "nope.jsonl"), "--beacon", str(beacon), "--out", str(tmp_path / "o.csv")])
        == 2
    )
    assert "beacon file" in capsys.readouterr().err


def test_watch_sim_prints_live_lines(capsys):
    assert main(["wiimote", "watch", "--sim", "--seconds", "0.6", "--rate", "20"]) == 0
    out = capsys.readouterr().out
    assert "0x33" in out and "ir[4]=" in out
