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


def test_sparse_matching_of_synthetic_rectified_centerlines(extrinsics) -> None:
    """Pure matching + triangulation on exact rectified polylines: the shape comes back to within the
    smoother's bias (< 0.1 mm RMS on this curve, 0.25 mm at most, at the ends); when the
    right view loses the tip (its apex is on another row) the tip falls back to the centerline's end."""
    from app.stereo.sparse import SparseParams, shape_from_rectified

    st = _pair(extrinsics)
    s = np.linspace(0, 1, 400)
    X = np.c_[10 * np.sin(3 * s), 60 - 140 * s, 500 + 15 * s]  # a curve going up the image, 500-515 mm deep
    Xr = X @ st.R1.T  # into the rectified left frame

    def proj(P: np.ndarray, Xc: np.ndarray) -> np.ndarray:
        h = np.c_[Xc, np.ones(len(Xc))] @ P.T
        return h[:, :2] / h[:, 2:]

    pl, pr = proj(st.P1, Xr), proj(st.P2, Xr)
    il, ir = np.r_[0:399:2, 399], np.r_[0:399:3, 399]  # different samplings, both ending at the apex
    shape = shape_from_rectified(st, pl[il], pr[ir], SparseParams())
    assert shape is not None
    d = np.min(np.linalg.norm(shape.points_mm[:, None] - X[None], axis=2), axis=1)
    assert np.sqrt(np.mean(d**2)) < 0.1 and d.max() < 0.25
    assert np.linalg.norm(np.asarray(shape.tip_mm) - X[-1]) < 0.05
    cut = shape_from_rectified(st, pl[il], pr[:-40:3], SparseParams())  # right view misses the last 10 %
    assert cut is not None
    assert np.allclose(cut.tip_mm, cut.points_mm[-1])
    assert np.min(np.linalg.norm(X - np.asarray(cut.tip_mm), axis=1)) < 0.1  # still on the catheter
