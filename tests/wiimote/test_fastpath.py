"""The compiled hot path gives the same numbers as the numpy reference code it mirrors."""

from __future__ import annotations

import numpy as np
import pytest

from app.wiimote import fastpath
from app.wiimote.beacon import DEFAULT_BEACON
from app.wiimote.kalman import PoseKalman
from app.wiimote.pipeline import PosePipeline, make_solver
from app.wiimote.simulated import SimulatedWiimote, robot_sweep

pytestmark = pytest.mark.skipif(not fastpath.AVAILABLE, reason="numba not installed")


def _run(enabled: bool, monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray | None]:
    monkeypatch.setattr(fastpath, "enabled", enabled)
    sim = SimulatedWiimote(noise_px=0.5, seed=11, trajectory=robot_sweep)
    pipe = PosePipeline(DEFAULT_BEACON, make_solver("calibrated"), PoseKalman())
    out: list[np.ndarray | None] = []
    for k in range(300):
        slots, _ = sim.observe(k * 10_000_000)
        pts = np.array([(p.u, p.v) for p in slots if p is not None], dtype=float)
        res = pipe.process(k * 10_000_000, pts)
        out.append(None if res.filtered is None else np.concatenate([res.filtered.t, res.filtered.R.ravel()]))
    return out


@pytest.mark.slow  # numba's compile of the kernels on a fresh clone (then its on-disk cache)
def test_compiled_pipeline_matches_the_numpy_reference(monkeypatch):
    fastpath.warm_up()
    assert fastpath.active()
    fast = _run(True, monkeypatch)
    ref = _run(False, monkeypatch)
    assert sum(f is not None for f in fast) > 290
    for f, r in zip(fast, ref, strict=True):
        assert (f is None) == (r is None)
        if f is not None and r is not None:
            np.testing.assert_allclose(f, r, rtol=0, atol=1e-6)
