"""The telecath calibrate / calibrate-stereo / reconstruct commands on files, as a user runs them."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from app.stereo.calib_io import read_camera, read_stereo

SIM_STEREO = str(Path(__file__).resolve().parents[2] / "calibration" / "sim_stereo.yaml")


@pytest.fixture(scope="module")
def board_dirs(sim_cal, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("boards")
    for side in ("left", "right"):
        (root / side).mkdir()
        for i, v in enumerate(sim_cal.views[:10]):
            cv2.imwrite(str(root / side / f"{side}_{i:03d}.png"), v.images[side])
    cv2.imwrite(str(root / "left" / "zz_blank.png"), np.full((480, 640, 3), 190, np.uint8))
    cv2.imwrite(str(root / "right" / "zz_blank.png"), np.full((480, 640, 3), 190, np.uint8))
    return root


def test_calibrate_prints_the_tables_and_writes_yaml(board_dirs: Path, tmp_path: Path, capsys, sim_cameras) -> None:
    out = tmp_path / "cam.yaml"
    rc = main(
        ["calibrate", "--images", str(board_dirs / "left"), "--inner", "8x6", "--square-mm", "25", "--out", str(out)]
    )
    text = capsys.readouterr().out
    assert rc == 0
    assert "RMS reprojection error" in text and "left_000.png" in text and "std dev" in text
    assert "zz_blank.png" in text and "rejected: board not found" in text
    cam = read_camera(out)
    assert abs(cam.fx / sim_cameras[0].K[0, 0] - 1) < 0.005


def test_calibrate_stereo_and_reconstruct(board_dirs: Path, tmp_path: Path, capsys, sim_frames) -> None:
    st_path = tmp_path / "stereo.yaml"
    rc = main(
        [
            "calibrate-stereo",
            "--left",
            str(board_dirs / "left"),
            "--right",
            str(board_dirs / "right"),
            "--inner",
            "8x6",
            "--square-mm",
            "25",
            "--out",
            str(st_path),
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0 and "baseline" in text and "loop_zhang" in text
    st = read_stereo(st_path)
    assert 170 < st.baseline_mm < 185
    f = sim_frames[0]
    lp, rp = tmp_path / "l.png", tmp_path / "r.png"
    cv2.imwrite(str(lp), f.images["left"])
    cv2.imwrite(str(rp), f.images["right"])
    out = tmp_path / "shape.json"
    rc = main(["reconstruct", "--stereo", str(st_path), "--left", str(lp), "--right", str(rp), "--out", str(out)])
    assert rc == 0
    obj = json.loads(out.read_text().strip())
    assert len(obj["points_mm"]) >= 60 and len(obj["tip_mm"]) == 3
    assert np.linalg.norm(np.asarray(obj["tip_mm"]) - np.asarray(f.truth["tip_mm"])) < 3.0


def test_reconstruct_videos_gives_json_lines(sim_frames, tmp_path: Path) -> None:
    paths = {}
    for side in ("left", "right"):
        p = tmp_path / f"{side}.avi"
        vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
        assert vw.isOpened()
        for f in sim_frames:
            vw.write(f.images[side])
        vw.release()
        paths[side] = p
    out = tmp_path / "shapes.jsonl"
    rc = main(
        [
            "reconstruct",
            "--stereo",
            SIM_STEREO,
            "--left",
            str(paths["left"]),
            "--right",
            str(paths["right"]),
            "--out",
            str(out),
        ]
    )
    lines = out.read_text().strip().splitlines()
    assert rc == 0 and len(lines) == len(sim_frames)
    assert all(len(json.loads(s)["points_mm"]) > 0 for s in lines)


def test_clear_errors(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\nimage_width: 640\n")
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), np.zeros((480, 640, 3), np.uint8))
    cv2.imwrite(str(b), np.zeros((240, 320, 3), np.uint8))
    rc = main(["reconstruct", "--stereo", str(bad), "--left", str(a), "--right", str(b)])
    assert rc == 2 and "no 'image_height' entry" in capsys.readouterr().err
    rc = main(["reconstruct", "--stereo", str(tmp_path / "none.yaml"), "--left", str(a), "--right", str(b)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    rc = main(["reconstruct", "--stereo", SIM_STEREO, "--left", str(a), "--right", str(b)])
    assert rc == 2 and "differ in size" in capsys.readouterr().err
    (tmp_path / "c.png").write_bytes(b"not a png")
    rc = main(["reconstruct", "--stereo", SIM_STEREO, "--left", str(tmp_path / "c.png"), "--right", str(a)])
    assert rc == 2 and "could not be decoded" in capsys.readouterr().err
    rc = main(["calibrate", "--images", str(tmp_path / "nodir"), "--square-mm", "25", "--out", str(bad)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
