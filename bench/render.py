"""Rendering speed of the simulator on one core: frames/s for the stereo pair and the front camera.

Compares, in the same run, the default renderer (static background cached per camera, catheter drawn 3x
supersampled, motion blur, noise) against baselines: no background cache (the phantom re-rendered every frame)
and no supersampling. The catheter is moving (insert 8 mm/s, rotate 30 deg/s), so motion blur is on.

    .venv/bin/python bench/render.py [--quick]

Writes bench/results/render.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import platform
import time
from pathlib import Path

import cv2
import numpy as np
from results_io import write_results

from app.sim.render import RenderSettings
from app.sim.world import SimWorld


def _stats(times: list[float], cpu: list[float]) -> dict[str, float]:
    a = np.asarray(times)
    c = np.asarray(cpu)
    return {
        "cpu_median_ms": float(np.median(c)),
        "cpu_p99_ms": float(np.percentile(c, 99)),
        "fps_cpu": float(1000.0 / np.median(c)),
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "fps_median": float(1000.0 / np.median(a)),
        "frames": len(times),
    }


def run(cameras: tuple[str, ...], configs: dict[str, RenderSettings], frames: dict[str, int]) -> dict[str, dict]:
    """Time every config on the same scenario, interleaved in rounds so machine noise hits all alike."""
    dt = int(1e9 / 30)
    worlds = {}
    for name, st in configs.items():
        w = SimWorld(cameras, render=st, initial_depth_mm=100.0)
        w.command(8.0, 30.0, 0)
        for k in range(5):  # warm-up
            w.grab(k * dt)
        worlds[name] = w
    times: dict[str, list[float]] = {n: [] for n in configs}
    cpu: dict[str, list[float]] = {n: [] for n in configs}
    k = {n: 5 for n in configs}
    rounds = 8
    for _ in range(rounds):
        for name, w in worlds.items():
            for _ in range(max(1, frames[name] // rounds)):
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                w.grab(k[name] * dt)
                times[name].append((time.perf_counter_ns() - t0) / 1e6)
                cpu[name].append((time.thread_time_ns() - c0) / 1e6)
                k[name] += 1
    return {n: _stats(t, cpu[n]) for n, t in times.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (CI)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    frames = 45 if args.quick else 240
    configs = {
        "default": RenderSettings(),
        "no_background_cache": RenderSettings(cache_background=False),
        "no_supersampling": RenderSettings(supersample=1),
        "no_blur_no_noise": RenderSettings(motion_blur=False, noise_sigma=0.0),
    }
    rigs = {"stereo (left+right)": ("left", "right"), "front": ("front",), "all three": ("front", "left", "right")}
    results: dict[str, dict[str, dict[str, float]]] = {}
    for rig, cams in rigs.items():
        use = {n: c for n, c in configs.items() if rig != "all three" or n == "default"}
        counts = {n: (frames if n != "no_background_cache" else max(16, frames // 8)) for n in use}
        results[rig] = run(cams, use, counts)
    head = f"{'median ms':>10s} {'p99 ms':>8s} {'frames/s':>9s} {'vs default':>10s} {'CPU ms':>7s} {'CPU fps':>8s}"
    print(f"{'cameras':22s} {'renderer':22s} {head}")
    for rig, rows in results.items():
        base = rows["default"]["median_ms"]
        for name, r in rows.items():
            ratio = r["median_ms"] / base
            row = f"{r['median_ms']:10.2f} {r['p99_ms']:8.2f} {r['fps_median']:9.1f} {ratio:9.2f}x"
            row += f" {r['cpu_median_ms']:7.2f} {r['fps_cpu']:8.1f}"
            print(f"{rig:22s} {name:22s} {row}")
    stereo = results["stereo (left+right)"]["default"]
    verdict = "keeps up" if stereo["cpu_p99_ms"] < 1000 / 30 else "does NOT keep up"
    print(
        f"stereo pair at 30 fps on one core: {verdict} (CPU per frame median {stereo['cpu_median_ms']:.1f} ms, "
        f"p99 {stereo['cpu_p99_ms']:.1f} ms of a 33.3 ms budget; wall p99 {stereo['p99_ms']:.1f} ms includes "
        "waiting for other processes on this shared core)"
    )
    out = {
        "bench": "render",
        "quick": args.quick,
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine()},
        "one_core": True,
        "results": results,
    }
    path = Path(__file__).parent / "results" / "render.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_results(path, out, quick=args.quick)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
