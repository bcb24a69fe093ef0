"""The paper's 2D tracker with its compiled kernels (app/vision/fastpath.py) vs the numpy reference code.

    .venv/bin/python bench/tracker_kernels.py [--quick]

The same frames (the simple world and the simulator's front camera, catheter advancing) are tracked twice per
round, kernels on and off in alternate order, in two ways: back to back (warm caches), and paced at 30 fps as
the surgery site runs (a 33 ms sleep between frames, after which caches are cold; this is the time that counts
in the feedback delay). Reported: median and p99 µs per frame, the ratio, and the largest tip difference
between the two (they must agree). Writes bench/results/tracker_kernels.json.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from results_io import write_results  # noqa: E402  (bench/results_io.py; this folder is on sys.path)

from app.interfaces import ManipulatorLimits  # noqa: E402
from app.sim.world import SimWorld  # noqa: E402
from app.surgery_site.simple_world import SimpleWorld  # noqa: E402
from app.vision import fastpath  # noqa: E402
from app.vision.tracker import PaperTracker  # noqa: E402

PERIOD_S = 1 / 30


def frames(world: str, n: int) -> list[tuple[np.ndarray, int]]:
    out = []
    if world == "simple":
        w: Any = SimpleWorld(limits=ManipulatorLimits(), fps=30.0, now_ns=0)
        w.command(3.0, 0.0, 0)
    else:
        w = SimWorld(cameras=("front",))
        w.command(5.0, 20.0, 0)
    for i in range(n):
        t = i * 33_333_333
        w.update(t)
        out.append((np.ascontiguousarray(w.grab(t).images["front"]), t))
    return out


def run(seq: list[tuple[np.ndarray, int]], kernels: bool, paced: bool) -> tuple[list[float], list[Any]]:
    fastpath.enabled = kernels
    tr = PaperTracker()
    times, tips = [], []
    for img, t in seq:
        t0 = time.perf_counter_ns()
        obs = tr.track(img, t)
        times.append((time.perf_counter_ns() - t0) / 1e3)
        tips.append(obs.tip_px)
        if paced:
            time.sleep(PERIOD_S)
    return times[10:], tips  # the first frames acquire the tip: not the steady state


def q(v: list[float], p: float) -> float:
    return float(np.percentile(v, p))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer frames (about 15 s)")
    args = ap.parse_args()
    n, rounds = (120, 1) if args.quick else (240, 2)
    print(f"kernels compiled or loaded in {fastpath.warm_up():.2f} s")
    result: dict[str, Any] = {"frames": n, "rounds": rounds}
    head = ("world / pace", "kernels µs", "p99", "numpy µs", "p99", "ratio", "max tip diff px")
    print(f"{head[0]:<22} {head[1]:>12} {head[2]:>8} {head[3]:>10} {head[4]:>8} {head[5]:>6} {head[6]:>16}")
    for world in ("simple", "sim"):
        seq = frames(world, n)
        for paced in (False, True):
            got: dict[bool, list[float]] = {True: [], False: []}
            diff = 0.0
            for r in range(rounds):
                tips = {}
                for kernels in (True, False) if r % 2 == 0 else (False, True):
                    t, tips[kernels] = run(seq, kernels, paced)
                    got[kernels] += t
                for a, b in zip(tips[True], tips[False], strict=True):
                    if (a is None) != (b is None):
                        diff = float("inf")
                    elif a is not None and b is not None:
                        diff = max(diff, float(np.hypot(a[0] - b[0], a[1] - b[1])))
            k, p = got[True], got[False]
            row = {
                "kernels_us": {"median": round(statistics.median(k), 1), "p99": round(q(k, 99), 1)},
                "numpy_us": {"median": round(statistics.median(p), 1), "p99": round(q(p, 99), 1)},
                "ratio_median": round(statistics.median(p) / statistics.median(k), 2),
                "max_tip_difference_px": diff,
            }
            name = f"{world} / {'30 fps' if paced else 'back to back'}"
            result[name] = row
            print(f"{name:<22} {row['kernels_us']['median']:>12.0f} {row['kernels_us']['p99']:>8.0f} "
                  f"{row['numpy_us']['median']:>10.0f} {row['numpy_us']['p99']:>8.0f} {row['ratio_median']:>6.2f} "
                  f"{diff:>16.2g}")  # fmt: skip
    fastpath.enabled = fastpath.AVAILABLE
    result["load_average_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    out = ROOT / "bench" / "results" / "tracker_kernels.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_results(out, result, quick=args.quick)
    print(f"machine load average {result['load_average_1_5_15']}; wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
