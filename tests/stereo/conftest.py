"""Session fixtures for the stereo tests: one simulated chessboard calibration (rendered once, ~5 s) and a few
simulated stereo frames with ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from app.sim.simcal import INNER, SQUARE_MM, sim_detections, true_extrinsics
from app.stereo.calibration import Detection
from app.stereo.stereo_calibration import StereoResult, calibrate_stereo

N_VIEWS = 16


@dataclass(frozen=True)
class SimCalibration:
    result: StereoResult
    left: list[Detection]
    right: list[Detection]
    views: list[object]


@pytest.fixture(scope="session")
def sim_cal() -> SimCalibration:
    dl, dr, views = sim_detections(N_VIEWS, seed=5)
    res = calibrate_stereo(dl, dr, INNER, SQUARE_MM, (640, 480))
    return SimCalibration(res, dl, dr, list(views))  # type: ignore[arg-type]


@pytest.fixture(scope="session")
def sim_cameras() -> tuple[object, object]:
    from app.sim.cameras import paper_stereo_pair

    return paper_stereo_pair()


@pytest.fixture(scope="session")
def sim_frames() -> list[object]:
    """Three stereo frames of the catheter moving up the aorta into the arch (truth in the left frame)."""
    from app.sim.world import SimWorld

    world = SimWorld(cameras=("left", "right"), initial_depth_mm=120.0, seed=11)
    frames = []
    t = 0
    for _ in range(3):
        world.command(15.0, 30.0, t)
        t += 400_000_000
        world.update(t)
        frames.append(world.grab(t))
    return frames


@pytest.fixture(scope="session")
def extrinsics() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return true_extrinsics()
