"""Benchmark of the paper's 2D tracker (seed 000, II.A) against simulator ground truth and two baselines.

Runs: per seed, a scripted session driven through ``SimWorld.command`` only (as the operation site would):
insert, pause, pull back, rotate towards a branch, insert into it, pause, pull back, change branch, insert again
— speeds and durations drawn from the seed. Frames of the ``front`` camera are rendered first (rendering is
not timed), then each tracker runs over the same frames on one thread (``cv2.setNumThreads(1)``).

Reported per tracker: tip error (median, p95, max px, over frames where the truth tip is visible and the
tracker gives one), lost frames (truth visible, no tip) overall and after the first second, motion-flag accuracy
against the truth ``moving``, and throughput: frames/s of ``track`` alone, best of the timing passes, both on the
wall clock and on this process's CPU time (``time.process_time``; single thread, so CPU frames/s is frames/s
on one core, and it does not drop when other work shares the machine, as wall-clock frames/s does).

    .venv/bin/python bench/tracking.py            # 3 seeds, ~35 s of simulated session each, two branches
    .venv/bin/python bench/tracking.py --quick    # 1 seed, one branch

Writes ``bench/results/tracking.json``.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from results_io import write_results

from app.interfaces import Tracker
from app.sim.catheter import rotation_for_branch
from app.sim.render import HardCases
from app.sim.world import SimWorld
from app.vision.baseline import DarkBlobTracker, FullFrameGradientTracker
from app.vision.tracker import PaperTracker

FPS = 30.0
RESULTS = Path(__file__).resolve().parent / "results" / "tracking.json"
HARD_BUBBLES = 6
BRANCHES = ("left_subclavian", "left_common_carotid", "brachiocephalic")


@dataclass(frozen=True)
class Run:
    seed: int
    images: list[np.ndarray]
    tip_px: np.ndarray  # (N, 2)
    visible: np.ndarray  # (N,) bool
    moving: np.ndarray  # (N,) bool
    branches: list[str]


# depth (mm along the path) at which to turn the tip towards each branch, passing earlier bifurcations turned
# away (measured on the default phantom with app.sim.catheter: the subclavian's junction is at ~164 mm, the
# carotid's ~172, the brachiocephalic's ~188)
TURN_AT_MM = {"left_subclavian": 150.0, "left_common_carotid": 170.0, "brachiocephalic": 186.0}


def _session(rng: np.random.Generator, quick: bool) -> list[tuple[str, float, float]]:
    """Actions: ("insert", mm/s, until depth mm), ("pause", s, 0), ("rotate", to branch index, deg/s)."""
    order = list(rng.permutation(len(BRANCHES)))
    v = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    acts: list[tuple[str, float, float]] = [
        ("insert", v(12, 18), v(95, 110)),  # up the descending aorta
        ("pause", v(0.6, 1.2), 0.0),
        ("insert", -v(4, 8), v(80, 90)),  # pull back
        ("pause", v(0.4, 0.8), 0.0),
    ]
    for n, b in enumerate(order[: 1 if quick else 2]):
        name = BRANCHES[b]
        acts += [
            ("rotate", float(b) + 0.5, v(120, 180)),  # turned away from the branches before this one
            ("insert", v(12, 18), TURN_AT_MM[name]),
            ("pause", v(0.2, 0.5), 0.0),
            ("rotate", float(b), v(120, 180)),  # towards this branch
            ("insert", v(8, 14), TURN_AT_MM[name] + v(28, 36)),  # into it
            ("pause", v(0.6, 1.0), 0.0),
            ("insert", -v(12, 18), 140.0),  # back into the arch (the branch is forgotten)
            ("pause", v(0.4, 0.8), 0.0),
        ]
        if n == 1:
            acts += [("insert", -v(3, 6), 120.0)]  # a slow pull-back
    return acts


def simulate(seed: int, quick: bool, bubbles: int = 0) -> Run:
    rng = np.random.default_rng(seed)
    world = SimWorld(cameras=("front",), seed=seed, hard=HardCases(bubbles=bubbles))
    images: list[np.ndarray] = []
    tips, vis, mov, br = [], [], [], []
    i = 0

    def now() -> int:
        return round(i * 1e9 / FPS)

    def grab() -> dict:
        nonlocal i
        f = world.grab(now())
        c = f.truth["cameras"]["front"]  # type: ignore[index]
        images.append(f.images["front"])
        tips.append(np.asarray(c["tip_px"], float))
        vis.append(bool(c["tip_visible"]))
        mov.append(bool(f.truth["moving"]))  # type: ignore[index]
        br.append(str(f.truth["branch"]))  # type: ignore[index]
        i += 1
        return f.truth  # type: ignore[return-value]

    for kind, a, b in _session(rng, quick):
        if kind == "pause":
            world.command(0.0, 0.0, now())
            for _ in range(round(a * FPS)):
                grab()
        elif kind == "insert":
            world.command(a, 0.0, now())
            for _ in range(int(60 * FPS)):  # until the depth is reached (a cap against dead ends)
                d = float(grab()["tip_depth_mm"])
                if (a > 0 and d >= b) or (a < 0 and d <= b):
                    break
        else:  # rotate to the branch's angle (+ 180 deg when passing its predecessors turned away)
            name = BRANCHES[int(a)]
            goal = rotation_for_branch(world.tree, name) + (180.0 if a % 1 else 0.0)
            cur = float(world.truth(now())["rotation_deg"])  # type: ignore[arg-type]
            delta = (goal - cur + 180.0) % 360.0 - 180.0
            rate = math.copysign(b, delta)
            world.command(0.0, rate, now())
            for _ in range(max(1, round(abs(delta) / b * FPS))):
                grab()
    world.command(0.0, 0.0, now())
    for _ in range(round(0.5 * FPS)):
        grab()
    return Run(seed, images, np.array(tips), np.array(vis), np.array(mov), br)


def evaluate(make: type | object, run: Run, passes: int) -> dict[str, object]:
    best = best_cpu = math.inf
    obs = []
    for _ in range(passes):
        tracker: Tracker = make() if callable(make) else make  # type: ignore[assignment]
        t0, c0 = time.perf_counter(), time.process_time()
        obs = [tracker.track(img, round(k * 1e9 / FPS)) for k, img in enumerate(run.images)]
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    n = len(run.images)
    got = np.array([o.tip_px is not None for o in obs])
    est = np.array([o.tip_px if o.tip_px is not None else (np.nan, np.nan) for o in obs], float)
    err = np.hypot(*(est - run.tip_px).T)
    ok = run.visible & got
    lost = run.visible & ~got
    first_s = np.arange(n) >= round(FPS)
    flag = np.array([o.moving for o in obs]) == run.moving
    return {
        "frames": n,
        "errors": err[ok],
        "lost": int(lost.sum()),
        "lost_after_1s": int((lost & first_s).sum()),
        "false_tip": int((~run.visible & got).sum()),
        "flag_right": int(flag.sum()),
        "fps": n / best,
        "fps_cpu": n / best_cpu if best_cpu > 0 else math.inf,
    }


def summarize(parts: list[dict[str, object]]) -> dict[str, float]:
    errs = np.concatenate([p["errors"] for p in parts])  # type: ignore[misc]
    frames = sum(int(p["frames"]) for p in parts)  # type: ignore[call-overload]
    return {
        "frames": frames,
        "median_px": float(np.median(errs)) if errs.size else math.nan,
        "p95_px": float(np.percentile(errs, 95)) if errs.size else math.nan,
        "max_px": float(errs.max()) if errs.size else math.nan,
        "lost_frames": sum(int(p["lost"]) for p in parts),  # type: ignore[call-overload]
        "lost_after_1s": sum(int(p["lost_after_1s"]) for p in parts),  # type: ignore[call-overload]
        "false_tip_frames": sum(int(p["false_tip"]) for p in parts),  # type: ignore[call-overload]
        "flag_accuracy": sum(int(p["flag_right"]) for p in parts) / frames,  # type: ignore[call-overload]
        "fps_median": float(np.median([float(p["fps"]) for p in parts])),  # type: ignore[arg-type]
        "fps_cpu_median": float(np.median([float(p["fps_cpu"]) for p in parts])),  # type: ignore[arg-type]
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one seed, a shorter session")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds (default 4, --quick 1)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    n_seeds = args.seeds or (1 if args.quick else 3)
    passes = 2 if args.quick else 3
    t0 = time.perf_counter()
    runs = [simulate(100 + k, args.quick) for k in range(n_seeds)]
    render_s = time.perf_counter() - t0
    trackers: dict[str, object] = {
        "paper (ROI time gradient)": PaperTracker,
        "baseline: full-frame time gradient": FullFrameGradientTracker,
        "baseline: whole-frame dark blob": DarkBlobTracker,
    }
    try:  # the simple detector the surgery site started with, when present
        from app.surgery_site.detector import DarkTipDetector

        trackers["baseline: surgery-site DarkTipDetector"] = DarkTipDetector
    except ImportError:
        pass
    # best of ``passes`` timings for the paper's tracker; the (slow) baselines are timed once
    results = {
        name: summarize([evaluate(make, r, passes if k == 0 else 1) for r in runs])
        for k, (name, make) in enumerate(trackers.items())
    }
    # the hard case: drifting bubbles/glints that look like a tip, on one more seed (not part of the targets)
    hard_run = simulate(200, args.quick, bubbles=HARD_BUBBLES)
    hard = {name: summarize([evaluate(make, hard_run, 1)]) for name, make in list(trackers.items())[:3]}
    targets = {"median_px": 1.0, "p95_px": 3.0, "flag_accuracy": 0.98, "lost_after_1s": 0, "fps_cpu_median": 1000.0}
    paper = results["paper (ROI time gradient)"]
    head = f"{'tracker':38s} {'med px':>7s} {'p95 px':>7s} {'max px':>7s} {'lost':>5s} {'lost>1s':>7s} "
    head += f"{'flag %':>7s} {'fps wall':>9s} {'fps cpu':>8s} {'x paper':>8s}"
    print(f"{sum(len(r.images) for r in runs)} frames, {n_seeds} seed(s), rendered in {render_s:.1f} s (untimed)")
    print(head)
    print("-" * len(head))
    for name, r in results.items():
        ratio = r["fps_cpu_median"] / paper["fps_cpu_median"]
        print(
            f"{name:38s} {r['median_px']:7.3f} {r['p95_px']:7.3f} {r['max_px']:7.2f} {r['lost_frames']:5d} "
            f"{r['lost_after_1s']:7d} {100 * r['flag_accuracy']:7.2f} {r['fps_median']:9.0f} "
            f"{r['fps_cpu_median']:8.0f} {ratio:8.2f}"
        )
    print(f"\nhard case: {HARD_BUBBLES} drifting bubbles/glints, seed {hard_run.seed}, {len(hard_run.images)} frames")
    for name, r in hard.items():
        print(
            f"{name:38s} {r['median_px']:7.3f} {r['p95_px']:7.3f} {r['max_px']:7.2f} {r['lost_frames']:5d} "
            f"{r['lost_after_1s']:7d} {100 * r['flag_accuracy']:7.2f} {r['fps_median']:9.0f} "
            f"{r['fps_cpu_median']:8.0f}"
        )
    met = {
        "median_px": paper["median_px"] <= targets["median_px"],
        "p95_px": paper["p95_px"] <= targets["p95_px"],
        "flag_accuracy": paper["flag_accuracy"] >= targets["flag_accuracy"],
        "lost_after_1s": paper["lost_after_1s"] <= targets["lost_after_1s"],
        "fps_cpu_median": paper["fps_cpu_median"] >= targets["fps_cpu_median"],
    }
    print("targets met:", ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in met.items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "bench": "tracking",
        "quick": args.quick,
        "seeds": [r.seed for r in runs],
        "frames": sum(len(r.images) for r in runs),
        "fps_camera": FPS,
        "image_size": [640, 480],
        "threads": 1,
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "opencv": cv2.__version__},
        "results": results,
        "hard_case": {"bubbles": HARD_BUBBLES, "seed": hard_run.seed, "results": hard},
        "targets": targets,
        "targets_met": met,
    }
    write_results(args.out, doc, quick=args.quick)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
