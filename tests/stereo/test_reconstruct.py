"""Reconstruction of simulated frames against the simulator's ground truth; clear errors for bad input."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import ConfigError, TrackingError
from app.interfaces import ShapeReconstructor
from app.stereo.reconstruct import StereoReconstructor, to_world


def _dense(p: np.ndarray, step: float = 0.1) -> np.ndarray:
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    t = np.arange(0, s[-1], step)
    return np.stack([np.interp(t, s, p[:, k]) for k in range(3)], axis=1)


def _errors(shape, truth) -> tuple[float, float, float]:
    td = _dense(np.asarray(truth["shape_mm"]))
    d = np.min(np.linalg.norm(shape.points_mm[:, None, :] - td[None], axis=2), axis=1)
    tip = float(np.linalg.norm(np.asarray(shape.tip_mm) - np.asarray(truth["tip_mm"])))
    return float(np.sqrt(np.mean(d**2))), float(d.max()), tip


@pytest.mark.parametrize("method", ["sparse", "bm"])
def test_reconstruction_of_simulated_frames_meets_a_loose_bound(sim_cal, sim_frames, method: str) -> None:
    rec = StereoReconstructor(sim_cal.result.stereo, method=method)  # type: ignore[arg-type]
    assert isinstance(rec, ShapeReconstructor)
    tips = []
    for f in sim_frames:
        shape = rec.reconstruct(f.images["left"], f.images["right"])
        assert shape is not None
        rms, mx, tip = _errors(shape, f.truth)
        assert rms < 1.5 and mx < 6.0, (rms, mx)
        tips.append(tip)
        # Ordered from the insertion end (bottom of the image, large y) to the tip.
        assert shape.points_mm[0, 1] > shape.points_mm[-1, 1]
        assert 60 <= len(shape.points_mm) <= 90
        # The shape spans the visible catheter: it reaches within a few mm of the true tip.
        assert np.linalg.norm(shape.points_mm[-1] - np.asarray(f.truth["tip_mm"])) < 4.0
    assert np.median(tips) < 2.0


def test_shape_in_world_frame(sim_cal, sim_frames, extrinsics) -> None:
    _, _, T_world_left = extrinsics
    f = sim_frames[0]
    shape = StereoReconstructor(sim_cal.result.stereo).reconstruct(f.images["left"], f.images["right"])
    assert shape is not None
    _, tip_w = to_world(shape, T_world_left)
    assert np.linalg.norm(tip_w - np.asarray(f.truth["tip_world_mm"])) < 2.0


def test_no_catheter_gives_none(sim_cal) -> None:
    blank = np.full((480, 640, 3), 210, np.uint8)
    for method in ("sparse", "bm"):
        assert StereoReconstructor(sim_cal.result.stereo, method=method).reconstruct(blank, blank) is None  # type: ignore[arg-type]


def test_pairs_of_different_sizes_are_refused(sim_cal) -> None:
    rec = StereoReconstructor(sim_cal.result.stereo)
    with pytest.raises(TrackingError, match="differ in size"):
        rec.reconstruct(np.zeros((480, 640, 3), np.uint8), np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(TrackingError, match="calibration is for 640x480"):
        rec.reconstruct(np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(TrackingError, match="uint8"):
        rec.reconstruct(np.zeros((480, 640), np.float32), np.zeros((480, 640), np.float32))  # type: ignore[arg-type]


def test_unknown_method_and_missing_calibration(tmp_path) -> None:
    from app.errors import CalibrationError

    with pytest.raises(ConfigError, match="sparse, bm"):
        StereoReconstructor(tmp_path / "x.yaml", method="sgbm")  # type: ignore[arg-type]
    with pytest.raises(CalibrationError, match="does not exist"):
        StereoReconstructor(tmp_path / "x.yaml")


def test_live_sim_pair_with_the_shipped_calibration_and_hello_pose(sim_frames) -> None:
    """What the surgery site runs: the shipped sim_stereo.yaml; the operation site places the shape with the
    left camera's T_world_camera from the hello message."""
    from app.sim.world import SimWorld
    from app.stereo.reconstruct import sim_reconstructor

    rec = sim_reconstructor()
    world = SimWorld(cameras=("left", "right"), initial_depth_mm=150.0, seed=2)
    T_world_left = np.asarray(world.hello_camera_models()["left"]["T_world_camera"]).reshape(4, 4)
    f = world.grab(0)
    shape = rec.reconstruct(f.images["left"], f.images["right"])
    assert shape is not None
    pts_w, tip_w = to_world(shape, T_world_left)
    assert np.linalg.norm(tip_w - np.asarray(f.truth["tip_world_mm"])) < 2.0
    world_truth = _dense(np.asarray(f.truth["shape_world_mm"]))
    d = np.min(np.linalg.norm(pts_w[:, None, :] - world_truth[None], axis=2), axis=1)
    assert np.sqrt(np.mean(d**2)) < 1.5
    assert _errors(shape, f.truth)[0] < 1.5
