"""Issue 17 item 3: stereo on an unseen verging rig — the wall the catheter touches, the tip's depth, a pair that
is not one object, and the 24-view calibration's tangential terms (bench/stereo_matrix.py measures the rows)."""

from __future__ import annotations

import numpy as np

from app.sim.cameras import random_verging_rig
from app.sim.render import RenderSettings
from app.sim.simcal import INNER, SQUARE_MM
from app.sim.world import SimWorld
from app.stereo.sparse import SparseParams, _fit_tip, _project_rect, shape_from_rectified, trace_view
from app.stereo.stereo_calibration import calibrate_stereo
from app.stereo.triangulate import triangulate_rectified


def _distance_to(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    q = np.arange(0, s[-1], 0.2)
    dense = np.stack([np.interp(q, s, polyline[:, k]) for k in range(2)], axis=1)
    return np.min(np.linalg.norm(points[:, None] - dense[None], axis=2), axis=1)


def test_the_trace_does_not_follow_a_wall_the_catheter_touches() -> None:
    # tuning rig 1011, 7th frame: the right view's catheter runs against the aorta's wall; the grown mask used
    # to bridge into the wall and the trace followed it (125 px RMS, the shape 180 mm off)
    L, R, _ = random_verging_rig(1011)
    world = SimWorld(
        cameras=("left", "right"),
        initial_depth_mm=90.0,
        seed=1011,
        render=RenderSettings(catheter_contrast=0.3),
        camera_models={"left": L, "right": R},
    )
    t = 0
    for i in range(7):
        world.command(12.0, 45.0 if (i // 4) % 2 == 0 else -45.0, t)
        t += 250_000_000
        world.update(t)
    f = world.grab(t)
    for side in ("left", "right"):
        cl = trace_view(f.images[side], SparseParams().segment)
        assert cl is not None
        truth = np.asarray(f.truth["cameras"][side]["shape_px"])
        truth = truth[(truth[:, 0] >= 0) & (truth[:, 0] < 640) & (truth[:, 1] >= 0) & (truth[:, 1] < 480)]
        assert _distance_to(cl.points_px, truth).max() < 2.0, side


def _line_views(st: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A straight 3D tube (left camera frame) and its rectified left/right polylines, insertion end first."""
    s = np.linspace(0.0, 60.0, 120)[:, None]
    X = np.array([10.0, 40.0, 560.0]) + s * np.array([0.35, -0.9, 0.25]) / np.linalg.norm([0.35, -0.9, 0.25])
    pl, pr = _project_rect(st, X)  # type: ignore[arg-type]
    return X, pl, pr


def test_tip_ends_on_different_rows_inside_both_images_reject_the_pair(sim_cal) -> None:
    st = sim_cal.result.stereo
    _, pl, pr = _line_views(st)
    short = pr[:80]  # the right trace ends ~40 rows before the left one: not the same object's end
    assert shape_from_rectified(st, pl, short, SparseParams(), ends_inside=(True, True)) is None
    # one end on an image border (the catheter leaves that view): matched as far as both see it
    assert shape_from_rectified(st, pl, short, SparseParams(), ends_inside=(True, False)) is not None


def test_the_tip_takes_its_depth_from_the_matched_curve_not_the_apexes_disparity(sim_cal) -> None:
    st = sim_cal.result.stereo
    X, pl, pr = _line_views(st)
    d_tan = pr[-1] - pr[-2]
    apex_r = pr[-1] + 0.7 * d_tan / np.linalg.norm(d_tan)  # the right apex detected 0.7 px along the tube
    fitted = _fit_tip(st, X[:-10], pl[-1], apex_r, SparseParams())
    direct = triangulate_rectified(st, [pl[-1, 0]], [0.5 * (pl[-1, 1] + apex_r[1])], [pl[-1, 0] - apex_r[0]])[0]
    u = (X[-1] - X[0]) / np.linalg.norm(X[-1] - X[0])

    def off_line(p: np.ndarray) -> float:  # the error across the tube (depth), not along it
        e = p - X[-1]
        return float(np.linalg.norm(e - (e @ u) * u))

    assert np.linalg.norm(fitted - X[-1]) < 0.3
    assert off_line(fitted) < 0.02 and off_line(direct) > 0.1


def test_tangential_terms_are_fixed_only_when_the_data_do_not_support_them(sim_cal) -> None:
    # the simulator's lenses have no decentering: neither camera's own p1, p2 is significant, so they are 0
    st = sim_cal.result.stereo
    assert np.all(st.left.dist[2:4] == 0) and np.all(st.right.dist[2:4] == 0)
    forced = calibrate_stereo(sim_cal.left, sim_cal.right, INNER, SQUARE_MM, (640, 480), tangential=True).stereo
    assert np.any(forced.left.dist[2:4] != 0) and np.any(forced.right.dist[2:4] != 0)
