"""Benchmark of the paper's 2D tracker (seed 000, II.A) against simulator ground truth and two baselines.

Runs: per seed, a scripted session driven through ``SimWorld.command`` only (as the operation site would):
insert, pause, pull back, rotate towards a branch, insert into it, pause, pull back, change branch, insert again
— speeds and durations drawn from the seed. Frames of the ``front`` camera are rendered first (rendering is
not timed), then each tracker runs over the same frames on one thread (``cv2.setNumThreads(1)``).

Reported per tracker: tip error (median, p95, max px, over frames where the truth tip is visible and the
tracker gives one), lost frames (truth visible, no tip) overall and after the first second, motion-flag accuracy
against the truth ``moving`` (every frame; the wrong ones also by why, :func:`flag_errors`), and throughput:
frames/s of ``track`` alone, best of the timing passes, both on the wall clock and on this process's CPU time
(``time.process_time``; single thread, so CPU frames/s is frames/s on one core, and it does not drop when other
work shares the machine, as wall-clock frames/s does).

The appearance/disturbance matrix (issue 17): the paper's tracker on the same kind of session with one thing
varied per row — catheter grey level (contrast 50 / 30 / 20 %), width 2 and 6 px, a lighting gradient, wall
texture, sensor noise, camera shake (+-1 px), faster motion, and everything at once — each row against the
baseline row of the same run, on *evaluation* seeds that no parameter was tuned on (the tuning seeds are the
main table's; the JSON says which is which). The README quotes the worst row. The faint row also runs on ten
more fresh seeds (``WIDE_SEEDS``), with the tracker's defaults and with the two checks made for that row turned
off, on the same sessions (``matrix.wide``).

    .venv/bin/python bench/tracking.py            # 3 seeds, ~35 s of simulated session each, two branches
    .venv/bin/python bench/tracking.py --quick    # 1 seed, one branch (matrix: 2 evaluation seeds)
    .venv/bin/python bench/tracking.py --matrix-only   # only the matrix (no baselines, no timing)

Writes ``bench/results/tracking.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from results_io import write_results

from app.interfaces import ManipulatorLimits, Tracker
from app.sim.catheter import rotation_for_branch
from app.sim.render import HardCases, RenderSettings
from app.sim.world import SimWorld
from app.vision.acquire import AcquireSettings
from app.vision.baseline import DarkBlobTracker, FullFrameGradientTracker
from app.vision.tracker import PaperTracker, TrackerSettings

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


def _session(rng: np.random.Generator, quick: bool, speed: float = 1.0) -> list[tuple[str, float, float]]:
    """Actions: ("insert", mm/s, until depth mm), ("pause", s, 0), ("rotate", to branch index, deg/s).
    ``speed`` scales the insertion speeds (the faster-motion variation)."""
    order = list(rng.permutation(len(BRANCHES)))

    def v(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi))

    def sp(lo: float, hi: float) -> float:  # an insertion/pull-back speed, mm/s
        return v(lo, hi) * speed

    acts: list[tuple[str, float, float]] = [
        ("insert", sp(12, 18), v(95, 110)),  # up the descending aorta
        ("pause", v(0.6, 1.2), 0.0),
        ("insert", -sp(4, 8), v(80, 90)),  # pull back
        ("pause", v(0.4, 0.8), 0.0),
    ]
    for n, b in enumerate(order[: 1 if quick else 2]):
        name = BRANCHES[b]
        acts += [
            ("rotate", float(b) + 0.5, v(120, 180)),  # turned away from the branches before this one
            ("insert", sp(12, 18), TURN_AT_MM[name]),
            ("pause", v(0.2, 0.5), 0.0),
            ("rotate", float(b), v(120, 180)),  # towards this branch
            ("insert", sp(8, 14), TURN_AT_MM[name] + v(28, 36)),  # into it
            ("pause", v(0.6, 1.0), 0.0),
            ("insert", -sp(12, 18), 140.0),  # back into the arch (the branch is forgotten)
            ("pause", v(0.4, 0.8), 0.0),
        ]
        if n == 1:
            acts += [("insert", -sp(3, 6), 120.0)]  # a slow pull-back
    return acts


def simulate(seed: int, quick: bool, bubbles: int = 0, render: RenderSettings | None = None, speed: float = 1.0) -> Run:
    rng = np.random.default_rng(seed)
    limits = ManipulatorLimits(max_insert_mm_s=20.0 * max(1.0, speed))
    world = SimWorld(cameras=("front",), seed=seed, hard=HardCases(bubbles=bubbles), render=render, limits=limits)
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

    for kind, a, b in _session(rng, quick, speed):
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


# Why a motion flag is wrong (the figure still counts every frame): the truth moving while its 2D tip moved less
# than UNSEEN_STEP_PX since the previous frame (a rotation turning the bent tip towards or away from the camera:
# nothing in the image to see), or the truth still within JUST_STOPPED frames of moving (the time gradient is a
# backward difference: it sees the last interval's motion). Set a priori: a tenth of a pixel, two frames.
UNSEEN_STEP_PX = 0.1
JUST_STOPPED = 2


def flag_errors(flags: np.ndarray, moving: np.ndarray, tip_px: np.ndarray) -> dict[str, int]:
    """The wrong flags of a run, by why: ``unseen`` move, ``just_stopped``, ``other``."""
    wrong = flags != moving
    step = np.r_[np.inf, np.hypot(*np.diff(tip_px, axis=0).T)]
    unseen = wrong & moving & (step < UNSEEN_STEP_PX)
    recent = np.zeros(moving.size, bool)
    for k in range(1, JUST_STOPPED + 1):
        recent[k:] |= moving[:-k]
    stopped = wrong & ~moving & recent
    return {
        "unseen": int(unseen.sum()),
        "just_stopped": int(stopped.sum()),
        "other": int((wrong & ~unseen & ~stopped).sum()),
    }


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
    flags = np.array([o.moving for o in obs])
    flag = flags == run.moving
    return {
        "frames": n,
        "errors": err[ok],
        "lost": int(lost.sum()),
        "lost_after_1s": int((lost & first_s).sum()),
        "false_tip": int((~run.visible & got).sum()),
        "flag_right": int(flag.sum()),
        "flag_wrong": flag_errors(flags, run.moving, run.tip_px),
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
        **{
            f"flag_wrong_{why}": sum(int(p["flag_wrong"][why]) for p in parts)  # type: ignore[index]
            for why in ("unseen", "just_stopped", "other")
        },
        "fps_median": float(np.median([float(p["fps"]) for p in parts])),  # type: ignore[arg-type]
        "fps_cpu_median": float(np.median([float(p["fps_cpu"]) for p in parts])),  # type: ignore[arg-type]
    }


# The appearance/disturbance matrix: name -> (what varies, render settings, insertion-speed factor). The default
# render is the baseline; the tracker's parameters were set on the main table's seeds (TUNING_SEEDS) and the
# default look, and the matrix runs on EVAL_SEEDS, never used to choose a parameter.
TUNING_SEEDS = (100, 101, 102)
# 301-303 were the evaluation seeds until 2026-12-24, when the motion flag's slow-motion test was designed by
# looking at where that matrix's flags went wrong (seeds 301-302); 401-403 then, until the tracker's hold of an
# ambiguous tube (TrackerSettings.hold_frames) was made for the one frame the faint row lost on seed 401; 501-503
# then, until the acquisition's hysteresis (AcquireSettings.grow_fraction, seed 502) and the check that the image
# changed along a tip's move (TrackerSettings.verify_px, seed 503) were made for the faint row's failures there
# (2026-12-25). Each set looked at becomes a design set: the matrix is reported on seeds no design or parameter
# choice has seen
DESIGN_SEEDS = (301, 302, 303, 401, 402, 403, 501, 502, 503)
EVAL_SEEDS = (601, 602, 603)
MATRIX: dict[str, tuple[str, RenderSettings, float]] = {
    "baseline": ("the simulator's default look (dark tube, ~85 % contrast, 4 px)", RenderSettings(), 1.0),
    "grey 50 %": ("catheter 50 % darker than its background", RenderSettings(catheter_contrast=0.5), 1.0),
    "grey 30 %, noise 5": (
        "catheter 30 % darker than the lumen, sensor noise sigma 5",
        RenderSettings(catheter_contrast=0.3, noise_sigma=5.0),
        1.0,
    ),
    "faint 20 %": ("catheter 20 % darker than its background", RenderSettings(catheter_contrast=0.2), 1.0),
    "width 2 px": ("a thin catheter, 2 px wide", RenderSettings(catheter_width_px=2.0), 1.0),
    "width 6 px": ("a thick catheter, 6 px wide", RenderSettings(catheter_width_px=6.0), 1.0),
    "lighting gradient": ("a 90-grey-level ramp across the view", RenderSettings(light_gradient=90.0), 1.0),
    "wall texture": ("+-15 % smooth random texture on the phantom", RenderSettings(wall_texture=0.15), 1.0),
    "noise 6": ("sensor noise sigma 6 (3x the default)", RenderSettings(noise_sigma=6.0), 1.0),
    "shake 1 px": ("camera vibrating +-1 px at 3.5 / 4.4 Hz", RenderSettings(shake_px=1.0), 1.0),
    "fast x2": ("insertion and pull-back twice as fast (up to 36 mm/s)", RenderSettings(), 2.0),
    "all at once": (
        "grey 30 %, 3 px wide, noise 5, gradient, texture, shake 1 px",
        RenderSettings(
            catheter_contrast=0.3, catheter_width_px=3.0, noise_sigma=5.0, light_gradient=60.0, wall_texture=0.1,
            shake_px=1.0,
        ),
        1.0,
    ),
}  # fmt: skip
ROW_TARGETS = {"median_px": 1.0, "p95_px": 3.0, "flag_accuracy": 0.95, "lost_after_1s": 0}
# The faint row failed on two of three fresh seeds once (501-503) after meeting its targets on the three sets
# before, so three seeds say little about it: it also runs on ten more fresh seeds, with the tracker as it is and
# with the two checks made for it on 502/503 turned off (the acquisition's hysteresis, the check that a move
# changed the image), on the same sessions
WIDE_ROW = "faint 20 %"
WIDE_SEEDS = tuple(range(701, 711))
WITHOUT_CHECKS = TrackerSettings(verify_px=0.0, acquire=AcquireSettings(grow_fraction=1.0))


def _met(p: dict[str, object]) -> bool:
    return (
        float(p["median_px"]) <= ROW_TARGETS["median_px"]  # type: ignore[arg-type]
        and float(p["p95_px"]) <= ROW_TARGETS["p95_px"]  # type: ignore[arg-type]
        and float(p["flag_accuracy"]) >= ROW_TARGETS["flag_accuracy"]  # type: ignore[arg-type]
        and int(p["lost_after_1s"]) <= ROW_TARGETS["lost_after_1s"]  # type: ignore[call-overload]
    )


def run_wide(seeds: tuple[int, ...], quick: bool) -> dict[str, object]:
    """:data:`WIDE_ROW` on ``seeds``, per seed, with the tracker's defaults and with :data:`WITHOUT_CHECKS`."""
    what, render, speed = MATRIX[WIDE_ROW]
    per: dict[str, list[dict[str, object]]] = {"defaults": [], "without_checks": []}
    for seed in seeds:
        run = simulate(seed, quick, render=render, speed=speed)
        for key, settings in (("defaults", TrackerSettings()), ("without_checks", WITHOUT_CHECKS)):
            r = summarize([evaluate(partial(PaperTracker, settings), run, 1)])
            per[key].append(
                {
                    "seed": seed,
                    **{k: r[k] for k in ("median_px", "p95_px", "max_px", "lost_after_1s", "flag_accuracy")},
                    "met": _met(r),
                }
            )
    return {
        "row": WIDE_ROW,
        "what": what,
        "seeds": list(seeds),
        "without_checks": "TrackerSettings(verify_px=0, acquire=AcquireSettings(grow_fraction=1.0)): the tracker "
        "before 2026-12-25",
        **{
            key: {
                "seeds_met": sum(bool(p["met"]) for p in rows),
                "worst_p95_px": max(float(p["p95_px"]) for p in rows),  # type: ignore[arg-type]
                "lost_after_1s": sum(int(p["lost_after_1s"]) for p in rows),  # type: ignore[call-overload]
                "per_seed": rows,
            }
            for key, rows in per.items()
        },
    }


def print_wide(wide: dict[str, object]) -> None:
    for key in ("defaults", "without_checks"):
        w = wide[key]
        assert isinstance(w, dict)
        cells = " ".join(f"{p['seed']}:{p['p95_px']:.1f}{'' if p['met'] else '!'}" for p in w["per_seed"])
        seeds = f"{wide['row']} on seeds {wide['seeds'][0]}-{wide['seeds'][-1]}, {key:14s}"
        worst = f"worst p95 {w['worst_p95_px']:.2f} px"
        print(f"{seeds}: {w['seeds_met']}/{len(w['per_seed'])} seeds met, {worst} | {cells}")


def run_matrix(seeds: tuple[int, ...], quick: bool) -> dict[str, dict[str, object]]:
    """One row per variation: the paper's tracker (compiled path) over ``seeds``, pooled and per seed."""
    rows: dict[str, dict[str, object]] = {}
    for name, (what, render, speed) in MATRIX.items():
        parts = [evaluate(PaperTracker, simulate(seed, quick, render=render, speed=speed), 1) for seed in seeds]
        row: dict[str, object] = {"what": what, **summarize(parts)}
        row.pop("fps_median")
        row.pop("fps_cpu_median")
        per_seed = [summarize([p]) for p in parts]
        row["worst_seed"] = {
            "median_px": max(float(p["median_px"]) for p in per_seed),
            "p95_px": max(float(p["p95_px"]) for p in per_seed),
            "flag_accuracy": min(float(p["flag_accuracy"]) for p in per_seed),
            "lost_after_1s": max(int(p["lost_after_1s"]) for p in per_seed),
        }
        w = row["worst_seed"]
        assert isinstance(w, dict)
        met = {
            "median_px": w["median_px"] <= ROW_TARGETS["median_px"],
            "p95_px": w["p95_px"] <= ROW_TARGETS["p95_px"],
            "flag_accuracy": w["flag_accuracy"] >= ROW_TARGETS["flag_accuracy"],
            "lost_after_1s": w["lost_after_1s"] <= ROW_TARGETS["lost_after_1s"],
        }
        row["targets_met"] = met
        row["met"] = all(met.values())
        rows[name] = row
    base = rows["baseline"]
    for row in rows.values():
        row["vs_baseline"] = {
            "median_px": float(row["median_px"]) - float(base["median_px"]),  # type: ignore[arg-type]
            "p95_px": float(row["p95_px"]) - float(base["p95_px"]),  # type: ignore[arg-type]
            "flag_accuracy": float(row["flag_accuracy"]) - float(base["flag_accuracy"]),  # type: ignore[arg-type]
        }
    return rows


def worst_row(rows: dict[str, dict[str, object]]) -> str:
    """The row with the largest worst-seed p95 error (ties: the lowest flag accuracy)."""
    return max(
        rows,
        key=lambda n: (
            int(rows[n]["lost_after_1s"]) > 0,  # type: ignore[call-overload]
            float(rows[n]["worst_seed"]["p95_px"]),  # type: ignore[index]
            -float(rows[n]["worst_seed"]["flag_accuracy"]),  # type: ignore[index]
        ),
    )


def print_matrix(rows: dict[str, dict[str, object]]) -> None:
    head = f"{'variation':20s} {'med px':>7s} {'p95 px':>7s} {'max px':>7s} {'lost>1s':>7s} {'flag %':>7s}"
    head += f" {'worst-seed p95':>14s} {'flag':>6s}  met"
    print(head)
    print("-" * len(head))
    for name, r in rows.items():
        w = r["worst_seed"]
        assert isinstance(w, dict)
        print(
            f"{name:20s} {r['median_px']:7.3f} {r['p95_px']:7.3f} {r['max_px']:7.2f} {r['lost_after_1s']:7d} "
            f"{100 * float(r['flag_accuracy']):7.2f} {w['p95_px']:14.3f} {100 * w['flag_accuracy']:6.1f}  "  # type: ignore[arg-type]
            f"{'yes' if r['met'] else 'NO'}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one seed, a shorter session")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds (default 4, --quick 1)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--matrix-only", action="store_true", help="only the appearance/disturbance matrix")
    ap.add_argument("--no-matrix", action="store_true", help="skip the appearance/disturbance matrix")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    from app.vision import fastpath

    fastpath.warm_up()  # time and evaluate the path the surgery site runs
    matrix: dict[str, dict[str, object]] | None = None
    eval_seeds = EVAL_SEEDS[:2] if args.quick else EVAL_SEEDS
    if not args.no_matrix:
        t_m = time.perf_counter()
        matrix = run_matrix(eval_seeds, args.quick)
        print(f"appearance/disturbance matrix, evaluation seeds {list(eval_seeds)} ({time.perf_counter() - t_m:.0f} s)")
        print_matrix(matrix)
        print(f"worst row: {worst_row(matrix)}\n")
        wide = run_wide(WIDE_SEEDS[:2] if args.quick else WIDE_SEEDS, args.quick)
        print_wide(wide)
        print()
    doc_matrix = None
    if matrix is not None:
        doc_matrix = {
            "evaluation_seeds": list(eval_seeds),
            "tuning_seeds": list(TUNING_SEEDS),
            "tuning_scenes": "the default look (row 'baseline') on the tuning seeds; no parameter was set on a matrix "
            "row or on an evaluation seed",
            "design_seeds": list(DESIGN_SEEDS),
            "design_note": "the motion flag's slow-motion test (app/vision/motion.py) was designed on the matrix of "
            "seeds 301-302 (its parameters set a priori, the tuning seeds could not tell them apart), the tracker's "
            "hold of a tube that runs out of the window (hold_frames) on the faint row's one lost frame of seed 401, "
            "the acquisition's hysteresis (AcquireSettings.grow_fraction) on the faint row's seed 502 and the check "
            "that the image changed along a tip's move (TrackerSettings.verify_px) on its seed 503; the matrix is "
            "reported on the evaluation seeds, which no design saw",
            "row_targets": ROW_TARGETS,
            "row_targets_note": "flag accuracy 95 % per row (issue 17's shake target); the main table keeps 98 %",
            "worst_row": worst_row(matrix),
            "rows": matrix,
            "wide": wide,
        }
    if args.matrix_only:
        if doc_matrix is None:
            ap.error("--matrix-only and --no-matrix exclude each other")
        prev = json.loads(args.out.read_text()) if args.out.exists() else {"bench": "tracking"}
        prev["matrix"] = doc_matrix
        write_results(args.out, prev, quick=args.quick)
        print(f"wrote the matrix into {args.out}")
        return 0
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
        from app.vision.dark_tip import DarkTipDetector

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
    # the cost with a shaking camera (the view's shift is then measured on every frame; in a still view only on
    # every third once it has stood still, StabilizeSettings.still_after): seed 100's session with the matrix's
    # 1 px shake, the paper's tracker (best of ``passes``) and the full-frame baseline on the same frames
    shake_run = simulate(100, args.quick, render=RenderSettings(shake_px=1.0))
    shake = {
        name: summarize([evaluate(make, shake_run, passes if k == 0 else 1)])
        for k, (name, make) in enumerate(list(trackers.items())[:2])
    }
    print(f"\nshaking camera (1 px), seed {shake_run.seed}, {len(shake_run.images)} frames")
    for name, r in shake.items():
        print(f"{name:38s} flag {100 * r['flag_accuracy']:6.2f} %  fps cpu {r['fps_cpu_median']:8.0f}")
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
    wrong = {why: int(paper[f"flag_wrong_{why}"]) for why in ("unseen", "just_stopped", "other")}
    print(
        f"paper's motion flag wrong on {sum(wrong.values())} of {int(paper['frames'])} frames: {wrong['unseen']} a "
        f"move the 2D image cannot show (tip < {UNSEEN_STEP_PX} px since the previous frame), "
        f"{wrong['just_stopped']} within {JUST_STOPPED} frames of a stop, {wrong['other']} other"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "bench": "tracking",
        "quick": args.quick,
        "seeds": [r.seed for r in runs],
        "seed_role": "tuning: the tracker's defaults were measured on these seeds; the matrix is the evaluation set",
        "frames": sum(len(r.images) for r in runs),
        "fps_camera": FPS,
        "image_size": [640, 480],
        "threads": 1,
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "opencv": cv2.__version__},
        "results": results,
        "hard_case": {"bubbles": HARD_BUBBLES, "seed": hard_run.seed, "results": hard},
        "shake_speed": {"shake_px": 1.0, "seed": shake_run.seed, "results": shake},
        "targets": targets,
        "targets_met": met,
    }
    if doc_matrix is not None:
        doc["matrix"] = doc_matrix
    elif args.out.exists() and "matrix" in (prev := json.loads(args.out.read_text())):
        doc["matrix"] = prev["matrix"]  # --no-matrix keeps the stored matrix, as --matrix-only keeps the table
    write_results(args.out, doc, quick=args.quick)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
