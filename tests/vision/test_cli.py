"""``telecath track`` on a short recorded video and image folders, and its errors on malformed input."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main

from .synth import CURVE, background, render

BG = background()


def _frames(n: int = 24) -> list[tuple[np.ndarray, tuple[float, float]]]:
    rng = np.random.default_rng(7)
    lengths = [330 + 2.0 * i for i in range(n // 2)] + [330 + 2.0 * (n // 2)] * (n - n // 2)
    return [render(CURVE, length, bg=BG, rng=rng) for length in lengths]


def _read(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_track_video(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frames = _frames()
    video = tmp_path / "front.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (640, 480), isColor=True)
    assert vw.isOpened()
    for img, _ in frames:
        vw.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    vw.release()
    out = tmp_path / "tips.csv"
    assert main(["track", str(video), "--out", str(out)]) == 0
    assert "tracked 24 frames" in capsys.readouterr().out
    rows = _read(out)
    assert list(rows[0]) == ["frame", "t", "tip_x", "tip_y", "speed", "moving"]
    assert len(rows) == 24 and rows[3]["frame"] == "4" and float(rows[3]["t"]) == pytest.approx(0.1)
    for row, (_, truth) in zip(rows, frames, strict=True):
        assert row["tip_x"] != ""
        # MJPG compression and the round cap: a loose bound; the benchmark measures the real error
        assert np.hypot(float(row["tip_x"]) - truth[0], float(row["tip_y"]) - truth[1]) < 3.0
    assert [r["moving"] for r in rows[3:11]] == ["1"] * 8 and [r["moving"] for r in rows[16:]] == ["0"] * 8
    assert float(rows[8]["speed"]) == pytest.approx(60.0, rel=0.2)  # 2 px/frame at 30 fps


def test_track_folder_with_roi_first_tip_and_fps(tmp_path: Path) -> None:
    frames = _frames(6)
    for i, (img, _) in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"{i:06d}.png"), img)
    out = tmp_path / "o" / "tips.csv"
    truth = frames[0][1]
    args = ["track", str(tmp_path), "--out", str(out), "--roi", "0,100,640,380", "--fps", "10"]
    assert main([*args, "--first-tip", f"{truth[0]:.0f},{truth[1]:.0f}"]) == 0
    rows = _read(out)
    assert len(rows) == 6 and float(rows[5]["t"]) == pytest.approx(0.5)
    assert abs(float(rows[0]["tip_x"]) - truth[0]) < 2.5


def test_lost_tip_gives_empty_cells(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), render(CURVE, 0.0, bg=BG, rng=rng)[0])
    out = tmp_path / "tips.csv"
    assert main(["track", str(tmp_path), "--out", str(out)]) == 0
    assert [(r["tip_x"], r["tip_y"], r["moving"]) for r in _read(out)] == [("", "", "0")] * 3


def _err(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    return capsys.readouterr().err


def test_malformed_input_gives_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "tips.csv")
    assert "does not exist" in _err(capsys, ["track", str(tmp_path / "nope.avi"), "--out", out])
    bad = tmp_path / "garbage.avi"
    bad.write_bytes(b"this is not a video" * 100)
    err = _err(capsys, ["track", str(bad), "--out", out])
    assert "garbage.avi" in err and ("cannot open" in err or "no readable frames" in err)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    assert "holds no images" in _err(capsys, ["track", str(empty), "--out", out])
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    img = _frames(1)[0][0]
    cv2.imwrite(str(mixed / "000.png"), img)
    cv2.imwrite(str(mixed / "001.png"), img)
    cv2.imwrite(str(mixed / "002.png"), img[:240, :320])
    err = _err(capsys, ["track", str(mixed), "--out", out])
    assert "frame 3 (002.png) is 320x240" in err and "640x480" in err
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    cv2.imwrite(str(corrupt / "000.png"), img)
    (corrupt / "001.png").write_bytes(b"\x89PNG broken")
    assert "frame 2: cannot read image" in _err(capsys, ["track", str(corrupt), "--out", out])
    assert "ROI must be" in _err(capsys, ["track", str(mixed), "--out", out, "--roi", "1,2,3"])
    assert "--first-tip" in _err(capsys, ["track", str(mixed), "--out", out, "--first-tip", "abc"])
    assert "--fps" in _err(capsys, ["track", str(mixed), "--out", out, "--fps", "0"])
    assert not Path(out).exists() and not list(tmp_path.glob("*.part"))  # failures leave no CSV behind
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert "cannot write the CSV" in _err(capsys, ["track", str(mixed), "--out", str(blocker / "tips.csv")])


def test_track_a_simulator_recording_against_its_truth(tmp_path: Path) -> None:
    """``telecath sim record`` -> ``telecath track`` on its video: the whole offline path, scored by the truth."""
    import json

    rec = tmp_path / "rec"
    assert main(["sim", "record", "--seconds", "1.5", "--out", str(rec), "--cameras", "front", "--no-png"]) == 0
    out = tmp_path / "tips.csv"
    assert main(["track", str(rec / "front.avi"), "--out", str(out)]) == 0
    rows = _read(out)
    truth = [json.loads(line) for line in (rec / "truth.jsonl").read_text().splitlines()]
    assert len(rows) == len(truth) == 45
    assert [int(r["frame"]) for r in rows] == [t["frame_id"] for t in truth]  # frame N of the CSV is truth N
    assert b"\r\n" not in out.read_bytes() and out.read_bytes().count(b"\n") == 46  # LF line ends
    pngs = sorted(p.stem for p in (rec / "front").glob("*.png")) if (rec / "front").is_dir() else []
    assert pngs in ([], [f"{i:06d}" for i in range(1, 46)])
    # the recording folder itself: its front video, the same rows
    out2 = tmp_path / "tips2.csv"
    assert main(["track", str(rec), "--out", str(out2)]) == 0
    assert out2.read_bytes() == out.read_bytes()
    err = [
        np.hypot(
            float(r["tip_x"]) - t["cameras"]["front"]["tip_px"][0],
            float(r["tip_y"]) - t["cameras"]["front"]["tip_px"][1],
        )
        for r, t in zip(rows, truth, strict=True)
    ]
    assert np.median(err) < 1.0 and max(err) < 3.0  # MJPG-compressed, so looser than the benchmark


def test_folder_of_videos_says_which_file_to_pass(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("left.avi", "right.avi"):
        vw = cv2.VideoWriter(str(tmp_path / name), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (64, 48), isColor=True)
        vw.write(np.zeros((48, 64, 3), np.uint8))
        vw.release()
    out = tmp_path / "tips.csv"
    err = _err(capsys, ["track", str(tmp_path), "--out", str(out)])
    assert f"telecath track {tmp_path / 'left.avi'}" in err and "right.avi" in err
    assert not out.exists()
