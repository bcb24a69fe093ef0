"""The whole tracker against the simulator's ground truth (loose bounds; bench/tracking.py measures it)."""

from __future__ import annotations

import numpy as np

from app.sim import catheter as sim_catheter
from app.sim import world as sim_world
from app.vision.tracker import PaperTracker

FPS = 30.0


def _session() -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Insert, pause, pull back, rotate towards the left subclavian, insert into it, pause."""
    world = sim_world.SimWorld(cameras=("front",), seed=5)
    goal = sim_catheter.rotation_for_branch(world.tree, "left_subclavian")
    images, tips, moving, visible = [], [], [], []
    truth: dict = {}

    def grab(i: int) -> dict:
        f = world.grab(round(i * 1e9 / FPS))
        cam = f.truth["cameras"]["front"]
        images.append(f.images["front"])
        tips.append(np.asarray(cam["tip_px"], float))
        moving.append(bool(f.truth["moving"]))
        visible.append(bool(cam["tip_visible"]))
        return f.truth

    i = 0
    for dur, ins, rot in [(1.5, 12.0, 0.0), (0.7, 0.0, 0.0), (0.7, -8.0, 0.0), (0.4, 0.0, 0.0)]:
        world.command(ins, rot, round(i * 1e9 / FPS))
        for _ in range(round(dur * FPS)):
            truth = grab(i)
            i += 1
    world.command(0.0, 90.0, round(i * 1e9 / FPS))  # turn the tip towards the branch
    while float(truth["rotation_deg"]) < goal:
        truth = grab(i)
        i += 1
    world.command(18.0, 0.0, round(i * 1e9 / FPS))  # and push it in
    while float(truth["tip_depth_mm"]) < 185.0:
        truth = grab(i)
        i += 1
    world.command(0.0, 0.0, round(i * 1e9 / FPS))
    for _ in range(20):
        truth = grab(i)
        i += 1
    assert truth["branch"] == "left_subclavian"  # the session really changed branch
    return images, np.array(tips), np.array(moving), np.array(visible)


def test_tracker_follows_the_simulated_catheter_into_a_branch() -> None:
    images, tips, moving, visible = _session()
    tracker = PaperTracker()
    obs = [tracker.track(img, round(k * 1e9 / FPS)) for k, img in enumerate(images)]
    assert visible.all()
    assert all(o.tip_px is not None for o in obs)  # no frame lost, from the first one (automatic start)
    est = np.array([o.tip_px for o in obs], float)
    err = np.hypot(*(est - tips).T)
    assert np.median(err) < 1.0 and np.percentile(err, 95) < 2.0 and err.max() < 4.0
    flag = np.mean([o.moving == m for o, m in zip(obs, moving, strict=True)])
    assert flag > 0.95
    # while paused the tip holds still (the pause before the pull-back, frames 45-65; 5 frames to settle)
    pause = est[45 + 5 : 45 + 21]
    assert np.ptp(pause, axis=0).max() < 0.5 and not any(o.moving for o in obs[45 + 5 : 45 + 21])
    # the speed along the axis: positive while advancing at 12 mm/s, negative while pulling back
    assert np.median([o.speed_px_s for o in obs[10:40]]) > 5
    assert np.median([o.speed_px_s for o in obs[70:85]]) < -5
