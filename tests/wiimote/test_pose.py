"""Pose methods, correspondence and the Kalman filter against exact and simulated ground truth."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.errors import ConfigError
from app.wiimote.beacon import DEFAULT_BEACON, PLANAR_BEACON, Beacon
from app.wiimote.camera import PAPER_CAMERA as CAM
from app.wiimote.correspondence import CorrespondenceTracker, acquire
from app.wiimote.kalman import PoseKalman
from app.wiimote.pipeline import PosePipeline, make_solver
from app.wiimote.pose import Pose, pose_covariance
from app.wiimote.pose_dual_quaternion import dual_quaternion_from_pose, pose_from_dual_quaternion
from app.wiimote.rotation import exp_so3, log_so3
from app.wiimote.simulated import HandPose, SimulatedWiimote, robot_sweep

RNG = np.random.default_rng(7)
POSES = [HandPose(0, 0, -1500), HandPose(120, -60, -1100, 10, 6, -4), HandPose(-90, 80, -1900, -15, -5, 7)]


def _cases(beacon: Beacon) -> list[tuple[Pose, np.ndarray]]:
    out = []
    for h in POSES:
        T_cb = h.pose().inverse()
        out.append((T_cb, CAM.project(T_cb.transform(beacon.points))))
    return out


@pytest.mark.parametrize(
    "method, beacon",
    [
        ("calibrated", DEFAULT_BEACON),
        ("dual-quaternion", DEFAULT_BEACON),
        ("sqpnp", DEFAULT_BEACON),
        ("calibrated", PLANAR_BEACON),
        ("dual-quaternion", PLANAR_BEACON),
        ("ippe", PLANAR_BEACON),
    ],
)
def test_exact_pose_from_noise_free_points_in_all_24_orders(method, beacon):
    solver = make_solver(method)
    for T, uv in _cases(beacon):
        for perm in itertools.permutations(range(4)):
            shuffled = uv[list(perm)]
            a = acquire(shuffled, beacon.points, CAM)
            assert a is not None and list(a.led_index) == list(perm)
            pose = solver.solve(a.image_px, beacon.points[a.led_index], CAM)
            assert pose is not None
            np.testing.assert_allclose(pose.t, T.t, atol=1e-6)
            assert np.linalg.norm(log_so3(pose.R @ T.R.T)) < 1e-7  # IPPE (OpenCV) is exact to ~1.5e-8 rad


def test_ippe_refuses_a_non_planar_beacon():
    _, uv = _cases(DEFAULT_BEACON)[0]
    with pytest.raises(ConfigError, match="planar"):
        make_solver("ippe").solve(uv, DEFAULT_BEACON.points, CAM)


def test_dual_quaternion_constraints_and_round_trip():
    T = POSES[1].pose().inverse()
    r, s = dual_quaternion_from_pose(T)
    assert r @ r == pytest.approx(1.0) and r @ s == pytest.approx(0.0, abs=1e-9)
    back = pose_from_dual_quaternion(r, s)
    np.testing.assert_allclose(back.t, T.t, atol=1e-9)
    np.testing.assert_allclose(back.R, T.R, atol=1e-12)


def test_tracker_keeps_correspondences_through_a_missing_point_and_reacquires():
    tr = CorrespondenceTracker(DEFAULT_BEACON.points, CAM)
    prev = None
    for k in range(30):
        T = HandPose(2.0 * k, 0, -1500, 0, 0.2 * k, 0).pose().inverse()
        uv = CAM.project(T.transform(DEFAULT_BEACON.points)) + RNG.normal(0, 0.5, (4, 2))
        keep = [0, 1, 2, 3] if k < 10 or k >= 20 else [0, 2, 3]  # LED 1 hidden for 10 frames
        perm = RNG.permutation(keep)
        a = tr.assign(uv[perm], prev)
        assert a is not None and list(a.led_index) == list(perm)
        assert a.mode == ("acquired" if k == 0 else "tracked")
        prev = T
    # lost (no prediction) with 3 blobs: not acquirable; with 4 again: re-acquired
    assert tr.assign(uv[[0, 2, 3]], None) is None
    perm = RNG.permutation(4)
    a = tr.assign(uv[perm], None)
    assert a is not None and a.mode == "acquired" and list(a.led_index) == list(perm)


def test_pipeline_tracks_with_three_leds_visible():
    pipe = PosePipeline(DEFAULT_BEACON, make_solver("calibrated"), None)
    for k in range(20):
        T = HandPose(k, 0, -1500).pose().inverse()
        uv = CAM.project(T.transform(DEFAULT_BEACON.points))
        pts = uv if k < 5 else uv[[0, 2, 3]]
        res = pipe.process(k * 10_000_000, pts[RNG.permutation(len(pts))])
        assert res.filtered is not None and np.linalg.norm(res.filtered.t - T.t) < 1e-3


def _sweep_errors(kalman: bool, seconds: float = 6.0) -> tuple[float, float]:
    sim = SimulatedWiimote(noise_px=0.5, seed=2, trajectory=robot_sweep)
    pipe = PosePipeline(DEFAULT_BEACON, make_solver("calibrated"), PoseKalman() if kalman else None)
    et, er = [], []
    for k in range(int(seconds * 100)):
        t_ns = k * 10_000_000
        slots, T_bc = sim.observe(t_ns)
        pts = np.array([(p.u, p.v) for p in slots if p is not None], dtype=float)
        res = pipe.process(t_ns, pts)
        if 0.6 <= (t_ns * 1e-9) % 2.0 <= 1.2 and res.filtered is not None:
            T = T_bc.inverse()
            et.append(res.filtered.t - T.t)
            er.append(log_so3(res.filtered.R @ T.R.T))
    return float(np.sqrt(np.mean(np.square(et)))), float(np.degrees(np.sqrt(np.mean(np.square(er)))))


def test_kalman_reduces_error_on_a_noisy_sweep():
    raw_t, raw_r = _sweep_errors(False)
    kf_t, kf_r = _sweep_errors(True)
    # held frames only; the process noise is tuned for moving frames too, so still frames are averaged less
    assert kf_r < 0.75 * raw_r
    assert kf_t < 0.8 * raw_t


def test_per_frame_error_matches_the_cramer_rao_bound():
    # the calibrated (least-squares) solver is efficient: its error covariance is the CRLB
    T = POSES[0].pose().inverse()
    leds = DEFAULT_BEACON.points
    uv = CAM.project(T.transform(leds))
    solver = make_solver("calibrated")
    errs = []
    for _ in range(300):
        p = solver.solve(uv + RNG.normal(0, 0.5, uv.shape), leds, CAM, initial=T)
        errs.append(p.t - T.t)
    bound = np.sqrt(np.diag(pose_covariance(T, leds, CAM, 0.5))[3:])
    np.testing.assert_allclose(np.std(errs, axis=0), bound, rtol=0.2)


def test_kalman_filter_handles_rotation_on_the_manifold():
    kf = PoseKalman()
    R0 = exp_so3(np.array([0.0, 3.0, 0.0]))  # near the 180° wrap
    cov = np.diag([1.0] * 3 + [1e-4] * 3)
    for k in range(50):
        R = R0 @ exp_so3(np.array([0.0, 0.002 * k, 0.0]))
        out = kf.update(k * 10_000_000, Pose(R, np.zeros(3)), cov)
    assert np.degrees(np.linalg.norm(log_so3(out.R @ R.T))) < 0.2
