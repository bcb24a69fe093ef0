"""Chessboard calibration views: detectable by OpenCV, corners and poses true, whole board in view."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from app.cli import main
from app.sim.chessboard import PATTERN_SIZE, board_object_points, chessboard_views
from app.sim.world import default_cameras


def test_views_are_detectable_and_true() -> None:
    cams = {n: m for n, m in default_cameras().items() if n in ("left", "right")}
    views = chessboard_views(cams, 2, 25.0, seed=2)
    obj = board_object_points(25.0)
    for v in views:
        for name, cam in cams.items():
            grey = cv2.cvtColor(v.images[name], cv2.COLOR_BGR2GRAY)
            found, corners = cv2.findChessboardCorners(grey, PATTERN_SIZE)
            assert found, name
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
            corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), crit).reshape(-1, 2)
            truth = v.corners_px[name]
            err = min(np.abs(corners - truth).max(), np.abs(corners[::-1] - truth).max())  # OpenCV may flip
            assert err < 0.6, (name, err)
            T = v.T_camera_board[name]
            rvec, _ = cv2.Rodrigues(T[:3, :3])
            proj, _ = cv2.projectPoints(obj, rvec, T[:3, 3], cam.K, cam.dist)
            assert np.abs(proj.reshape(-1, 2) - truth).max() < 0.01


def test_cli_writes_left_and_right_folders(tmp_path: Path) -> None:
    assert main(["sim", "chessboard", "--views", "2", "--out", str(tmp_path), "--square-mm", "20"]) == 0
    assert len(list((tmp_path / "left").glob("*.png"))) == 2 == len(list((tmp_path / "right").glob("*.png")))
    meta = json.loads((tmp_path / "truth.json").read_text())
    assert meta["pattern_size"] == [8, 6] and len(meta["views"]) == 2
    assert (tmp_path / "calib" / "left.yaml").is_file()
