"""Epipolar geometry after rectification: rows match; Loop-Zhang's decomposition rectifies exactly."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st_

from app.stereo.loop_zhang import compare_rectifications, distortion_metrics, loop_zhang
from app.stereo.model import CameraCalibration
from app.stereo.stereo_calibration import epipolar_errors, rectify, rectify_maps, rectifying_homographies


def _points(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-60, 60, n), rng.uniform(-60, 60, n), rng.uniform(-80, 80, n)]


def test_rectified_rows_match_for_the_calibrated_sim_pair(sim_cal, sim_cameras) -> None:
    from app.sim.cameras import project_points

    left, right = sim_cameras
    X = _points(300, 1) + np.array([0.0, -10.0, 0.0])  # around the arch the pair looks at (world mm)
    pl, _ = project_points(left, X)
    pr, _ = project_points(right, X)
    inside = np.all((pl > 5) & (pl < [635, 475]) & (pr > 5) & (pr < [635, 475]), axis=1)
    err = epipolar_errors(sim_cal.result.stereo, pl[inside], pr[inside])
    assert inside.sum() > 100
    assert err.max() < 0.5, err.max()


def test_detected_corners_lie_on_the_same_rows(sim_cal) -> None:
    st = sim_cal.result.stereo
    e = np.concatenate(
        [
            epipolar_errors(st, a.corners.reshape(-1, 2), b.corners.reshape(-1, 2))
            for a, b in zip(sim_cal.left, sim_cal.right, strict=True)
        ]
    )
    # Detected corners carry ~0.07 px of detection noise per axis; the row error is that noise, no more.
    assert np.sqrt(np.mean(e**2)) < 0.2 and e.max() < 1.0


def test_rectified_images_put_a_point_on_one_row(sim_cal, sim_cameras) -> None:
    """Draw one dot per camera at a 3D point's projection; after remapping both dots sit on the same row."""
    from app.sim.cameras import project_points

    st = sim_cal.result.stereo
    maps = rectify_maps(st)
    for X in ([10.0, -20.0, 15.0], [-30.0, 25.0, -20.0]):
        rows = []
        for cam, m in zip(sim_cameras, (maps.left, maps.right), strict=True):
            px, _ = project_points(cam, np.array([X]))
            u, v = px[0]
            img = np.zeros((480, 640), np.uint8)
            cv2.circle(img, (round(u * 16), round(v * 16)), 3 * 16, 255, -1, cv2.LINE_AA, 4)
            r = cv2.remap(img, m[0], m[1], cv2.INTER_LINEAR).astype(np.float64)
            ys = np.arange(r.shape[0])
            rows.append(float((r.sum(axis=1) * ys).sum() / r.sum()))
        assert abs(rows[0] - rows[1]) < 0.5


@settings(max_examples=25, deadline=None)
@given(
    yaw=st_.floats(-25, 25),
    pitch=st_.floats(-6, 6),
    roll=st_.floats(-5, 5),
    tx=st_.floats(80, 200),
    ty=st_.floats(-40, 40),
)
@example(yaw=0.0, pitch=6.1e-05, roll=0.0, tx=80.0, ty=0.0)
def test_loop_zhang_rectifies_any_verged_pair(yaw: float, pitch: float, roll: float, tx: float, ty: float) -> None:
    K = np.array([[1000.0, 0, 319.5], [0, 1000.0, 239.5], [0, 0, 1]])
    R = cv2.Rodrigues(np.radians([pitch, yaw, roll]))[0]
    T = np.array([[-tx], [ty], [0.0]])
    tx_ = np.array([[0, -T[2, 0], T[1, 0]], [T[2, 0], 0, -T[0, 0]], [-T[1, 0], T[0, 0], 0]])
    F = np.linalg.inv(K).T @ tx_ @ R @ np.linalg.inv(K)
    lz = loop_zhang(F, (640, 480))
    X = _points(50, 2) + np.array([0, 0, 500.0])
    a = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, None)[0].reshape(-1, 1, 2)
    # Projected with R itself: cv2.Rodrigues(R) returns a zero vector for rotations under 1e-5 rad, which made
    # the points disagree with F by up to 0.009 px (hypothesis found pitch = 6.1e-05 degrees).
    xb = (K @ (R @ X.T + T)).T
    b = (xb[:, :2] / xb[:, 2:]).reshape(-1, 1, 2)
    ya = cv2.perspectiveTransform(a, lz.H1)[:, 0, 1]
    yb = cv2.perspectiveTransform(b, lz.H2)[:, 0, 1]
    # Rows agree to float precision: 1e-6 px, plus 1e-8 of the coordinate where a near epipole sends points
    # far outside the frame (3e4 px at yaw 11°).
    assert (np.abs(ya - yb) <= 1e-6 + 1e-8 * np.abs(ya)).all()
    assert lz.residual < 1e-9
    # Factors: H ∝ S · Us · Ur · Up (fit scale/offset S applied last).
    assert np.allclose(lz.Hp1[:2], np.eye(3)[:2]) and np.allclose(lz.Hs1[1:], np.eye(3)[1:])


def test_distortion_metrics_of_identity_and_comparison(sim_cal) -> None:
    m = distortion_metrics(np.eye(3), (640, 480))
    assert abs(m.skew_deg) < 1e-9 and abs(m.aspect - 1) < 1e-9 and abs(m.area - 1) < 1e-9
    cmp = compare_rectifications(sim_cal.result.stereo)
    for method in ("opencv", "loop_zhang"):
        for side in ("left", "right"):
            d = cmp[method][side]
            assert abs(d.skew_deg) < 5 and 0.8 < d.aspect < 1.25 and 0.3 < d.area < 3


def test_opencv_rectification_is_a_homography_that_aligns_rows(sim_cal) -> None:
    st = sim_cal.result.stereo
    h1, h2 = rectifying_homographies(st)
    F_rect = np.linalg.inv(h2).T @ st.F @ np.linalg.inv(h1)
    F_rect /= np.abs(F_rect).max()
    ideal = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    assert np.allclose(F_rect, ideal, atol=1e-3) or np.allclose(F_rect, -ideal, atol=1e-3)


def test_rectify_rejects_cameras_of_different_sizes() -> None:
    import pytest

    from app.errors import CalibrationError

    a = CameraCalibration(np.eye(3), np.zeros(5), (640, 480))
    b = CameraCalibration(np.eye(3), np.zeros(5), (320, 240))
    with pytest.raises(CalibrationError, match="different image sizes"):
        rectify(a, b, np.eye(3), np.array([[-100.0], [0], [0]]))


def test_loop_zhang_maps_rectify_distorted_images(sim_cal, sim_cameras) -> None:
    """The paper's rectification applied to whole (distorted) images: a dot lands on the same row in both."""
    from app.sim.cameras import project_points
    from app.stereo.loop_zhang import loop_zhang_maps

    st = sim_cal.result.stereo
    ml, mr = loop_zhang_maps(st, loop_zhang(st.F, st.size))
    for X in ([0.0, -10.0, 0.0], [25.0, 20.0, -15.0]):
        rows = []
        for cam, (mx, my) in zip(sim_cameras, (ml, mr), strict=True):
            px, _ = project_points(cam, np.array([X]))
            img = np.zeros((480, 640), np.uint8)
            cv2.circle(img, (round(px[0, 0] * 16), round(px[0, 1] * 16)), 3 * 16, 255, -1, cv2.LINE_AA, 4)
            r = cv2.remap(img, mx, my, cv2.INTER_LINEAR).astype(np.float64)
            assert r.sum() > 0, "the dot left the rectified view"
            rows.append(float((r.sum(axis=1) * np.arange(r.shape[0])).sum() / r.sum()))
        assert abs(rows[0] - rows[1]) < 0.5
