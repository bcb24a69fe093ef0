"""OpenCV FileStorage round trips and clear errors for corrupt, incomplete or missing calibration files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from app.errors import CalibrationError
from app.stereo.calib_io import read_camera, read_stereo, write_camera, write_stereo
from app.stereo.model import paper_camera

REPO = Path(__file__).resolve().parents[2]


def test_paper_calibrations_hold_tables_i_and_ii() -> None:
    left = read_camera(REPO / "calibration" / "paper_left.yaml")
    right = read_camera(REPO / "calibration" / "paper_right.yaml")
    assert left.fx == 991.74 and left.cx == 319.5 and left.cy == 239.5 and right.fy == 1028.0
    assert np.allclose(left.dist[:4], [-0.197, 0.628, 0, 0]) and np.allclose(right.dist[:2], [-0.2443, 0.8192])
    assert left.size == (640, 480) and left.rms == pytest.approx(0.7197)


def test_camera_round_trip_is_readable_by_plain_opencv(tmp_path: Path) -> None:
    cam = paper_camera("right")
    p = tmp_path / "cam.yaml"
    write_camera(p, cam)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)  # what any OpenCV program does
    assert np.allclose(fs.getNode("camera_matrix").mat(), cam.K)
    assert fs.getNode("image_width").real() == 640
    fs.release()
    back = read_camera(p)
    assert np.allclose(back.K, cam.K) and np.allclose(back.dist, cam.dist)


def test_stereo_round_trip(tmp_path: Path, sim_cal) -> None:
    st = sim_cal.result.stereo
    p = tmp_path / "stereo.yaml"
    write_stereo(p, st)
    back = read_stereo(p)
    for k in ("R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q"):
        assert np.allclose(getattr(back, k), getattr(st, k)), k
    assert np.allclose(back.left.K, st.left.K) and back.size == st.size and back.rms == pytest.approx(st.rms)


def test_shipped_sim_stereo_file_loads() -> None:
    st = read_stereo(REPO / "calibration" / "sim_stereo.yaml")
    assert st.size == (640, 480) and 150 < st.baseline_mm < 200


def _stereo_text(tmp_path: Path, sim_cal) -> str:
    p = tmp_path / "good.yaml"
    write_stereo(p, sim_cal.result.stereo)
    return p.read_text()


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="does not exist"):
        read_stereo(tmp_path / "nope.yaml")


@pytest.mark.parametrize(
    "content, match",
    [
        ("", "empty|not"),
        ("\x00\x01\x02 garbage", "not readable|empty|not"),
        ("%YAML:1.0\n---\ncamera_matrix: [1, 2\n", "not readable"),
        ("%YAML:1.0\n---\nimage_width: 640\n", "no 'image_height'"),
        ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: 3\n", "opencv-matrix"),
    ],
)
def test_corrupt_camera_files(tmp_path: Path, content: str, match: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(content)
    with pytest.raises(CalibrationError, match=match):
        read_camera(p)


def test_wrong_shape_and_not_a_rotation(tmp_path: Path, sim_cal) -> None:
    text = _stereo_text(tmp_path, sim_cal)
    p = tmp_path / "bad.yaml"
    # Q as 3x4 instead of 4x4.
    i = text.index("\nQ: !!opencv-matrix")
    bad = (
        text[:i] + "\nQ: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [" + ", ".join(["1."] * 12) + "]\n"
    )
    p.write_text(bad)
    with pytest.raises(CalibrationError, match="'Q' is 3x4, expected 4x4"):
        read_stereo(p)
    st = sim_cal.result.stereo
    from dataclasses import replace

    write_stereo(p, replace(st, R=st.R * 2.0))
    with pytest.raises(CalibrationError, match="not a rotation"):
        read_stereo(p)


def test_a_mono_file_is_not_a_stereo_file(tmp_path: Path) -> None:
    p = tmp_path / "mono.yaml"
    write_camera(p, paper_camera("left"))
    with pytest.raises(CalibrationError, match="no 'left_camera_matrix'"):
        read_stereo(p)
