"""Zhang calibration against the simulator's true cameras; rejection of bad views; clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import CalibrationError
from app.sim.simcal import INNER, SQUARE_MM
from app.stereo.calibration import Detection, board_points, calibrate_camera, detect_corners, parse_inner


@pytest.mark.slow  # the session's simulated calibration (tests/stereo/conftest.py)
def test_calibration_recovers_the_simulators_intrinsics(sim_cal, sim_cameras) -> None:
    for res, cam in ((sim_cal.result.left, sim_cameras[0]), (sim_cal.result.right, sim_cameras[1])):
        K = res.camera.K
        assert abs(K[0, 0] / cam.K[0, 0] - 1) < 0.003  # focal within 0.3 %
        assert abs(K[1, 1] / cam.K[1, 1] - 1) < 0.003
        assert abs(K[0, 2] - cam.K[0, 2]) < 4.0 and abs(K[1, 2] - cam.K[1, 2]) < 4.0
        # The reported standard deviations are meaningful: the truth lies within 4 sigma.
        std = res.camera.std
        assert np.all(std[:4] > 0)
        err = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]) - np.array(
            [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]]
        )
        assert np.all(np.abs(err) < 4 * std[:4] + 0.05)
        assert abs(res.camera.dist[0] - cam.dist[0]) < 0.02
        assert res.rms_px < 0.3  # the paper reports 0.7197 px
        assert len(res.per_view_rms_px) == len(res.used) and not res.rejected


def test_corners_are_sub_pixel(sim_cal) -> None:
    errs = [
        np.abs(d.corners.reshape(-1, 2) - v.corners_px["left"]).max()
        for d, v in zip(sim_cal.left, sim_cal.views, strict=True)
    ]
    assert np.median(errs) < 0.3


def test_missing_and_misdetected_views_are_listed_not_fatal(sim_cal) -> None:
    dets = list(sim_cal.left)
    blank = np.full((480, 640, 3), 200, np.uint8)
    dets.append(Detection("blank.png", detect_corners(blank, INNER)))
    bad = dets[0].corners.copy()
    bad[:10] += np.float32(6.0)  # a mis-detected board: a block of corners off by 6 px
    dets.append(Detection("misdetected.png", bad))
    res = calibrate_camera(dets, INNER, SQUARE_MM, (640, 480))
    reasons = dict(res.rejected)
    assert reasons["blank.png"] == "board not found"
    assert reasons["misdetected.png"].startswith("outlier")
    assert "misdetected.png" not in res.used and len(res.used) == len(sim_cal.left)
    assert res.rms_px < 0.3


def test_too_few_views_is_a_clear_error(sim_cal) -> None:
    with pytest.raises(CalibrationError, match="usable chessboard views"):
        calibrate_camera(sim_cal.left[:2], INNER, SQUARE_MM, (640, 480))


@pytest.mark.parametrize("text", ["8", "8x", "axb", "1x6", "8-6"])
def test_bad_inner_corner_counts(text: str) -> None:
    with pytest.raises(CalibrationError, match="inner"):
        parse_inner(text)


def test_board_points_layout() -> None:
    g = board_points((8, 6), 25.0)
    assert g.shape == (48, 3)
    assert np.allclose(g[1], [25, 0, 0]) and np.allclose(g[8], [0, 25, 0])
    with pytest.raises(CalibrationError):
        board_points((8, 6), 0.0)
