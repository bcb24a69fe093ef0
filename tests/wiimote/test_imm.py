"""The two-model (still / moving) pose filter: bounded updates after 3-LED and outlier frames, the model
probabilities, averaging on still frames, and the planar beacon's branch kept through the prediction."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.wiimote import fastpath
from app.wiimote.beacon import DEFAULT_BEACON, PLANAR_BEACON
from app.wiimote.camera import PAPER_CAMERA as CAM
from app.wiimote.imm import IMMSettings, PoseIMM
from app.wiimote.kalman import PoseKalman, measurement_cov
from app.wiimote.pipeline import PosePipeline, make_solver
from app.wiimote.pose import Pose
from app.wiimote.rotation import exp_so3
from app.wiimote.simulated import HandPose, SimulatedWiimote, robot_sweep

LEDS = DEFAULT_BEACON.points
SIGMA = 0.58
GATE = IMMSettings().moving.gate_chi2  # both models gate at χ²₆(0.999); 3 LEDs = 6 scalars, the same gate
hand = st.builds(
    HandPose,
    st.floats(-200, 200),
    st.floats(-150, 150),
    st.floats(-2000, -1000),
    st.floats(-15, 15),
    st.floats(-8, 8),
    st.floats(-8, 8),
)


def _settled(truth_bc: Pose, seed: int, frames: int = 60) -> PoseIMM:
    """An IMM that has tracked a still hand at ``truth_bc`` for ``frames`` noisy 4-LED fixes (CRLB noise)."""
    rng = np.random.default_rng(seed)
    f = PoseIMM()
    cov = measurement_cov(truth_bc, LEDS, CAM, SIGMA)
    L = np.linalg.cholesky(cov)
    for k in range(frames):
        d = L @ rng.standard_normal(6)
        f.update(k * 10_000_000, Pose(truth_bc.R @ exp_so3(d[3:]), truth_bc.t + d[:3]), cov)
    return f


def _jump_bound_mm(f: PoseIMM, t_ns: int) -> float:
    """How far one gated frame may move the output: each model moves at most sqrt(gate) of its own prior
    standard deviations (worst direction), and the output is a convex mix of the two, so add the spread of
    the two priors."""
    priors = [m.prior(t_ns) for m in f.models]
    assert priors[0] is not None and priors[1] is not None
    step = max(np.sqrt(GATE * 1.05 * np.linalg.eigvalsh(P[:3, :3]).max()) for _, P in priors)
    return float(step + np.linalg.norm(priors[0][0].t - priors[1][0].t))


@settings(max_examples=30, deadline=None)
@given(h=hand, seed=st.integers(0, 2**16), drop=st.integers(0, 3), noise=st.floats(0.0, 1.0))
def test_a_3_led_frame_moves_the_output_no_further_than_the_gate_allows(h, seed, drop, noise):
    """The frame after a dropout: three true LEDs (with noise up to 1 px) never make the output jump (issue 17:
    30-77 mm spikes after 3-LED frames came from an ambiguous 3-point solve); the jump is within the gate's
    bound and under 5 mm, never a re-initialisation."""
    truth = h.pose()
    f = _settled(truth, seed)
    t = 60 * 10_000_000
    before = f.predicted(t)
    assert before is not None
    bound = _jump_bound_mm(f, t)
    keep = [i for i in range(4) if i != drop]
    rng = np.random.default_rng(seed + 1)
    uv = CAM.project(truth.inverse().transform(LEDS[keep])) + rng.normal(0, noise, (3, 2))
    out = f.update_points(t, uv, LEDS[keep], CAM, SIGMA)
    assert out is not None and f.resets == 0 and f.partial_updates == 1
    jump = float(np.linalg.norm(out.t - before.t))
    assert jump <= bound
    assert jump < 5.0  # true LEDs move a settled filter by mm at most, not the tens of mm of a wrong 3-point pose


@settings(max_examples=30, deadline=None)
@given(
    h=hand,
    seed=st.integers(0, 2**16),
    offset_mm=st.tuples(st.floats(-1000, 1000), st.floats(-1000, 1000), st.floats(-1000, 1000)),
    rot=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
)
def test_gating_bounds_one_outlier_fix(h, seed, offset_mm, rot):
    """A 4-LED fix anywhere (up to 1 m, 1 rad off) moves the output by at most the gate's bound and does not
    re-initialise; the next good fixes bring it back."""
    truth = h.pose()
    f = _settled(truth, seed)
    t = 60 * 10_000_000
    before = f.predicted(t)
    assert before is not None
    bound = _jump_bound_mm(f, t)
    cov = measurement_cov(truth, LEDS, CAM, SIGMA)
    bad = Pose(truth.R @ exp_so3(np.array(rot)), truth.t + np.array(offset_mm))
    out = f.update(t, bad, cov)
    assert f.resets == 0
    assert np.linalg.norm(out.t - before.t) <= bound
    for k in range(61, 120):
        out = f.update(k * 10_000_000, truth, cov)
    assert np.linalg.norm(out.t - truth.t) < 3.0 and f.resets == 0


def test_an_outlier_far_beyond_the_gate_is_counted_as_gated():
    truth = HandPose(40, -30, -1500, 3, -2, 1).pose()
    f = _settled(truth, 3)
    gated = f.gated
    uv = CAM.project(truth.inverse().transform(LEDS[:3])) + np.array([300.0, -200.0])
    f.update_points(60 * 10_000_000, uv, LEDS[:3], CAM, SIGMA)
    assert f.gated == gated + 1


def test_still_hand_weights_the_still_model_and_an_accelerating_one_the_moving_model():
    """Both are constant-velocity models: the still one allows little acceleration (a steady drift is
    'still' to it), the moving one a lot. A robot-like start (3000 mm/s², as the sweep's moves) switches."""
    truth = HandPose(0, 0, -1500).pose()
    f = _settled(truth, 1, frames=100)
    assert f.mu[0] > 0.9
    cov = measurement_cov(truth, LEDS, CAM, SIGMA)
    mu_moving, lag = [], []
    for k in range(100, 130):
        s = (k - 99) * 0.01
        moved = Pose(truth.R, truth.t + np.array([0.5 * 3000.0 * s * s, 0.0, 0.0]))
        f.update(k * 10_000_000, moved, cov)
        mu_moving.append(f.mu[1])
        lag.append(np.linalg.norm(f.pose().t - moved.t))
    assert max(mu_moving) > 0.9
    assert lag[-1] < 5.0  # following, not lagging behind (the move is 135 mm by now)


def test_the_two_model_filter_averages_a_still_hand_more_than_one_model():
    """Still frames (Table 1): the still model averages many frames, the one-model filter only a few."""
    truth = HandPose(30, 20, -1500, 2, 1, 0).pose()
    cov = measurement_cov(truth, LEDS, CAM, SIGMA)
    L = np.linalg.cholesky(cov)
    rng = np.random.default_rng(5)
    meas = []
    for _ in range(400):
        d = L @ rng.standard_normal(6)
        meas.append(Pose(truth.R @ exp_so3(d[3:]), truth.t + d[:3]))
    errs = {}
    for name, f in (("imm", PoseIMM()), ("one", PoseKalman())):
        e = [f.update(k * 10_000_000, m, cov).t - truth.t for k, m in enumerate(meas)]
        errs[name] = np.sqrt(np.mean(np.square(e[100:]), axis=0))
    assert (errs["imm"] < 0.5 * errs["one"]).all()


def _sweep_errors(pipe: PosePipeline, seed: int, seconds: float) -> np.ndarray:
    sim = SimulatedWiimote(PLANAR_BEACON, noise_px=0.6, seed=seed, trajectory=robot_sweep, dropout=0.03)
    errs, shown = [], None
    for k in range(int(seconds * 100)):
        t_ns = k * 10_000_000
        slots, T_bc = sim.observe(t_ns)
        res = pipe.process(t_ns, np.array([(p.u, p.v) for p in slots if p is not None], dtype=float))
        shown = res.filtered or shown
        if shown is not None:
            errs.append(np.abs(shown.t - T_bc.inverse().t))
    return np.array(errs)


def test_planar_beacon_keeps_the_branch_of_the_prediction():
    """A planar beacon's 4-LED pose is two-fold ambiguous; its tracked frames are fused through their
    reprojection from the prediction, so the filter's worst frame beats per-frame PnP's on every axis."""
    f = PoseIMM()
    pipe = PosePipeline(PLANAR_BEACON, make_solver("calibrated"), f, sigma_px=0.68)
    assert pipe.point_updates
    filt = _sweep_errors(pipe, seed=8, seconds=5.0)
    raw = _sweep_errors(PosePipeline(PLANAR_BEACON, make_solver("sqpnp"), None), seed=8, seconds=5.0)
    assert f.point_updates > 400 and f.resets == 0
    assert len(filt) == 500
    assert (filt.max(axis=0) < raw.max(axis=0)).all()


@pytest.mark.skipif(not fastpath.AVAILABLE, reason="numba not installed")
def test_compiled_mixing_matches_the_numpy_reference(monkeypatch):
    fastpath.warm_up()

    def run(enabled: bool) -> np.ndarray:
        monkeypatch.setattr(fastpath, "enabled", enabled)
        sim = SimulatedWiimote(noise_px=0.5, seed=4, trajectory=robot_sweep, dropout=0.05)
        pipe = PosePipeline(DEFAULT_BEACON, make_solver("calibrated"), PoseIMM())
        out = []
        for k in range(300):
            slots, _ = sim.observe(k * 10_000_000)
            res = pipe.process(k * 10_000_000, np.array([(p.u, p.v) for p in slots if p is not None], dtype=float))
            out.append(np.full(12, np.nan) if res.filtered is None else np.r_[res.filtered.t, res.filtered.R.ravel()])
        return np.array(out)

    fast, ref = run(True), run(False)
    assert np.isfinite(fast).all(axis=1).sum() > 290
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-6)
