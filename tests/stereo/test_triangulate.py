"""Triangulation of synthetic matched points is exact (Z = f·b/d via Q, back in the left camera frame)."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st_

from app.stereo.model import CameraCalibration, paper_camera
from app.stereo.stereo_calibration import rectify, rectify_points
from app.stereo.triangulate import disparity_for_depth, triangulate_rectified


def _pair(extrinsics):
    R, T, _ = extrinsics
    return rectify(paper_camera("left"), paper_camera("right"), R, T)


@settings(max_examples=30, deadline=None)
@given(x=st_.floats(-80, 80), y=st_.floats(-60, 60), z=st_.floats(380, 650), seed=st_.integers(0, 2**16))
def test_triangulation_of_synthetic_matches_is_exact(extrinsics, x: float, y: float, z: float, seed: int) -> None:
    R, T, _ = extrinsics
    st = _pair(extrinsics)
    rng = np.random.default_rng(seed)
    X = np.array([[x, y, z]]) + rng.normal(0, 5, (20, 3))
    pl = cv2.projectPoints(X, np.zeros(3), np.zeros(3), st.left.K, st.left.dist)[0].reshape(-1, 2)
    pr = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, st.right.K, st.right.dist)[0].reshape(-1, 2)
    rl, rr = rectify_points(st, "left", pl), rectify_points(st, "right", pr)
    assert np.abs(rl[:, 1] - rr[:, 1]).max() < 1e-6  # same row
    P = triangulate_rectified(st, rl[:, 0], rl[:, 1], rl[:, 0] - rr[:, 0])
    assert np.abs(P - X).max() < 1e-5


def test_depth_is_f_b_over_d(extrinsics) -> None:
    st = _pair(extrinsics)
    f, b = st.focal_rect_px, st.baseline_mm
    offset = st.P1[0, 2] - st.P2[0, 2]  # the principal points differ without CALIB_ZERO_DISPARITY
    for z in (400.0, 500.0, 600.0):
        d = disparity_for_depth(st, z)
        assert abs((d - offset) - f * b / z) < 1e-6
        P = triangulate_rectified(st, [st.P1[0, 2]], [st.P1[1, 2]], [d])
        # The rectified optical axis at depth z (rotated back into the left frame).
        assert abs(np.linalg.norm(P) - z) < 1e-6


def test_points_at_infinity_are_nan(extrinsics) -> None:
    st = _pair(extrinsics)
    offset = st.P1[0, 2] - st.P2[0, 2]
    P = triangulate_rectified(st, [300.0, 300.0], [200.0, 200.0], [offset, offset - 5])
    assert np.all(np.isnan(P))


def test_zero_disparity_mode_is_also_exact(extrinsics) -> None:
    R, T, _ = extrinsics
    a = CameraCalibration(paper_camera("left").K, np.zeros(5), (640, 480))
    st = rectify(a, a, R, T, zero_disparity=True)
    X = np.array([[5.0, -8.0, 480.0], [-20.0, 30.0, 560.0]])
    pl = cv2.projectPoints(X, np.zeros(3), np.zeros(3), a.K, None)[0].reshape(-1, 2)
    pr = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, a.K, None)[0].reshape(-1, 2)
    rl, rr = rectify_points(st, "left", pl), rectify_points(st, "right", pr)
    P = triangulate_rectified(st, rl[:, 0], rl[:, 1], rl[:, 0] - rr[:, 0])
    assert np.abs(P - X).max() < 1e-6
