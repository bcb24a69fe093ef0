"""The pose filter through LED dropouts: bounded (gated) updates, partial 3-LED frames, correspondence kept."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.wiimote.beacon import DEFAULT_BEACON
from app.wiimote.camera import PAPER_CAMERA as CAM
from app.wiimote.correspondence import CorrespondenceTracker
from app.wiimote.imm import PoseIMM
from app.wiimote.kalman import KalmanSettings, PoseKalman, measurement_cov
from app.wiimote.pipeline import PosePipeline, make_solver
from app.wiimote.pose import Pose
from app.wiimote.rotation import exp_so3, log_so3
from app.wiimote.simulated import HandPose, SimulatedWiimote, robot_sweep

LEDS = DEFAULT_BEACON.points
SIGMA = 0.58
GATE = KalmanSettings().gate_chi2
hand = st.builds(
    HandPose,
    st.floats(-200, 200),
    st.floats(-150, 150),
    st.floats(-2000, -1000),
    st.floats(-15, 15),
    st.floats(-8, 8),
    st.floats(-8, 8),
)


def _settled(truth_bc: Pose, seed: int, frames: int = 40) -> PoseKalman:
    """A filter that has tracked a still hand at ``truth_bc`` for ``frames`` noisy 4-LED fixes."""
    rng = np.random.default_rng(seed)
    kf = PoseKalman()
    cov = measurement_cov(truth_bc, LEDS, CAM, SIGMA)
    L = np.linalg.cholesky(cov)
    for k in range(frames):
        d = L @ rng.standard_normal(6)
        kf.update(k * 10_000_000, Pose(truth_bc.R @ exp_so3(d[3:]), truth_bc.t + d[:3]), cov)
    return kf


def _state(kf: PoseKalman) -> np.ndarray:
    return np.concatenate([kf.p, kf.v, np.zeros(3), kf.w])


def _moved_mahalanobis(kf: PoseKalman, before_pose: Pose, before_P: np.ndarray, before_x: np.ndarray) -> float:
    """Squared Mahalanobis length of the state change w.r.t. the prior (prediction) covariance."""
    dx = _state(kf) - before_x
    dx[6:9] = log_so3(before_pose.R.T @ kf.pose().R)
    return float(dx @ np.linalg.pinv(before_P, hermitian=True) @ dx)


@settings(max_examples=40, deadline=None)
@given(
    h=hand,
    seed=st.integers(0, 2**16),
    offset_mm=st.tuples(st.floats(-1000, 1000), st.floats(-1000, 1000), st.floats(-1000, 1000)),
    rot=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
)
def test_one_bad_full_fix_moves_the_state_at_most_the_gate(h, seed, offset_mm, rot):
    truth = h.pose()
    kf = _settled(truth, seed)
    t = 40 * 10_000_000
    prior = kf.prior(t)
    assert prior is not None
    pose0, P0 = prior
    x0 = np.concatenate([pose0.t, kf.v, np.zeros(3), kf.w])
    bad = Pose(truth.R @ exp_so3(np.array(rot)), truth.t + np.array(offset_mm))
    resets = kf.resets
    kf.update(t, bad, measurement_cov(truth, LEDS, CAM, SIGMA))
    assert kf.resets == resets  # one frame never re-initialises
    assert _moved_mahalanobis(kf, pose0, P0, x0) <= GATE * 1.02
    # in mm: no further than sqrt(gate) prior standard deviations along the worst direction
    assert np.linalg.norm(kf.p - pose0.t) <= np.sqrt(GATE * 1.02 * np.linalg.eigvalsh(P0[:3, :3]).max()) + 1e-9


@settings(max_examples=40, deadline=None)
@given(
    h=hand,
    seed=st.integers(0, 2**16),
    drop=st.integers(0, 3),
    shift_px=st.tuples(st.floats(-300, 300), st.floats(-300, 300)),
)
def test_one_bad_partial_frame_moves_the_state_at_most_the_gate(h, seed, drop, shift_px):
    truth = h.pose()
    kf = _settled(truth, seed)
    t = 40 * 10_000_000
    pose0, P0 = kf.prior(t)  # type: ignore[misc]
    x0 = np.concatenate([pose0.t, kf.v, np.zeros(3), kf.w])
    keep = [i for i in range(4) if i != drop]
    uv = CAM.project(truth.inverse().transform(LEDS[keep])) + np.array(shift_px)
    out = kf.update_points(t, uv, LEDS[keep], CAM, SIGMA)
    assert out is not None and kf.resets == 0
    assert _moved_mahalanobis(kf, pose0, P0, x0) <= GATE * 1.05  # iterated: relinearised, a little slack


@settings(max_examples=30, deadline=None)
@given(h=hand, seed=st.integers(0, 2**16), drop=st.integers(0, 3))
def test_partial_frames_keep_the_pose_where_an_exact_3_point_solution_could_jump(h, seed, drop):
    """Twenty 3-LED frames of a still hand keep the filter on the truth within its own covariance (no
    re-initialisation; with the stalk LED hidden depth is weakly seen and the covariance says so)."""
    truth = h.pose()
    kf = _settled(truth, seed)
    rng = np.random.default_rng(seed + 1)
    keep = [i for i in range(4) if i != drop]
    uv = CAM.project(truth.inverse().transform(LEDS[keep]))
    for k in range(40, 60):
        kf.update_points(k * 10_000_000, uv + rng.normal(0, 0.5, uv.shape), LEDS[keep], CAM, SIGMA)
    assert kf.resets == 0 and kf.partial_updates == 20
    e = kf.p - truth.t
    assert e @ np.linalg.solve(kf.P[:3, :3], e) <= 25.0  # χ²(3) at p = 0.99998
    assert np.abs(CAM.project(kf.pose().inverse().transform(LEDS[keep])) - uv).max() < 2.0


def test_partial_updates_converge_to_the_truth_from_an_offset_prediction():
    truth = HandPose(60, -40, -1400, 5, 3, -2).pose()
    kf = PoseKalman()
    off = Pose(truth.R @ exp_so3(np.array([0.004, -0.003, 0.002])), truth.t + np.array([6.0, -4.0, 25.0]))
    kf.update(0, off, np.diag([25.0, 25.0, 900.0, 1e-4, 1e-4, 1e-4]))
    uv = CAM.project(truth.inverse().transform(LEDS[[0, 1, 3]]))
    for k in range(1, 200):
        kf.update_points(k * 10_000_000, uv, LEDS[[0, 1, 3]], CAM, SIGMA)
    assert np.abs(CAM.project(kf.pose().inverse().transform(LEDS[[0, 1, 3]])) - uv).max() < 0.05


@settings(max_examples=60, deadline=None)
@given(
    h=hand,
    drop=st.integers(0, 3),
    perm_seed=st.integers(0, 2**16),
    err_mm=st.tuples(st.floats(-15, 15), st.floats(-15, 15), st.floats(-60, 60)),
    err_deg=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
)
def test_three_led_frames_are_assigned_from_the_prediction(h, drop, perm_seed, err_mm, err_deg):
    """A 3-LED frame is never assigned wrongly, whatever the prediction's error (up to 15, 15, 60 mm and 1°):
    it is assigned right, or (a prediction too far off to tell) not at all, which the filter treats as no
    measurement. Within the filter's usual prediction error (5, 5, 20 mm, 0.5°) it is always assigned."""
    truth_cb = h.pose().inverse()
    rng = np.random.default_rng(perm_seed)
    uv = CAM.project(truth_cb.transform(LEDS)) + rng.normal(0, 0.6, (4, 2))
    keep = rng.permutation([i for i in range(4) if i != drop])
    predicted = Pose(exp_so3(np.radians(err_deg)) @ truth_cb.R, truth_cb.t + np.array(err_mm))
    a = CorrespondenceTracker(LEDS, CAM).assign(np.round(uv[keep]), predicted)
    if a is not None:
        assert a.mode == "tracked" and list(a.led_index) == list(keep)


@settings(max_examples=60, deadline=None)
@given(
    h=hand,
    drop=st.integers(0, 3),
    perm_seed=st.integers(0, 2**16),
    err_mm=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-20, 20)),
    err_deg=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)),
)
def test_three_led_frames_near_the_prediction_are_always_assigned(h, drop, perm_seed, err_mm, err_deg):
    truth_cb = h.pose().inverse()
    rng = np.random.default_rng(perm_seed)
    uv = CAM.project(truth_cb.transform(LEDS)) + rng.normal(0, 0.6, (4, 2))
    keep = rng.permutation([i for i in range(4) if i != drop])
    predicted = Pose(exp_so3(np.radians(err_deg)) @ truth_cb.R, truth_cb.t + np.array(err_mm))
    a = CorrespondenceTracker(LEDS, CAM).assign(np.round(uv[keep]), predicted)
    assert a is not None and a.mode == "tracked" and list(a.led_index) == list(keep)


def _sweep(pipe: PosePipeline, seed: int, dropout: float, seconds: float) -> tuple[np.ndarray, int]:
    sim = SimulatedWiimote(noise_px=0.6, seed=seed, trajectory=robot_sweep, dropout=dropout)
    errs, three = [], 0
    for k in range(int(seconds * 100)):
        t_ns = k * 10_000_000
        slots, T_bc = sim.observe(t_ns)
        pts = np.array([(p.u, p.v) for p in slots if p is not None], dtype=float)
        three += len(pts) == 3
        res = pipe.process(t_ns, pts)
        if res.filtered is not None:
            errs.append(np.abs(res.filtered.t - T_bc.inverse().t))
    return np.array(errs), three


@pytest.mark.parametrize("make_filter", [PoseKalman, PoseIMM], ids=["one-model", "imm"])
def test_dropouts_on_the_sweep_give_no_spike_worse_than_per_frame_pnp(make_filter):
    """3 % of frames with one LED missing: every 3-LED frame is a partial update (no 3-point jump, no reset),
    correspondence is kept (no re-acquisition), and the filter's worst frame beats per-frame PnP's."""
    kf = make_filter()
    pipe = PosePipeline(DEFAULT_BEACON, make_solver("calibrated"), kf, sigma_px=0.68)
    filt, three = _sweep(pipe, seed=5, dropout=0.03, seconds=8.0)
    raw, _ = _sweep(PosePipeline(DEFAULT_BEACON, make_solver("sqpnp"), None), seed=5, dropout=0.03, seconds=8.0)
    assert three >= 10
    assert kf.partial_updates == three and kf.resets == 0
    assert len(filt) == 800
    assert (filt.max(axis=0) < raw.max(axis=0)).all()
    assert (np.percentile(filt, 99, axis=0) < np.percentile(raw, 99, axis=0)).all()
