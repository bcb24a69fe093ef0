"""``telecath sim record`` on one core: CPU seconds per simulated second with the default three cameras.

Compares, in the same run, the default (MJPG videos + truth, no PNGs) against the baseline of the old default
(every frame also written as PNG), both through :func:`app.sim.record.record` in this process pinned to one core,
and the whole command line (``telecath sim record --seconds S`` in a child pinned to the same core, imports and
all, CPU from ``getrusage``). Real time is reached when the CPU per simulated second is below 1; wall time is
reported too but depends on what else runs on the machine.

    .venv/bin/python bench/sim_record.py [--quick] [--seconds 3]

Writes bench/results/sim_record.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results_io import write_results

ROOT = Path(__file__).resolve().parents[1]


def _one_core() -> int:
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def _in_process(seconds: float, png: bool, out: Path) -> dict[str, float]:
    from app.sim.record import record

    t0, c0 = time.perf_counter(), time.process_time()
    meta = record(out, seconds, png=png)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    sim_s = float(meta["seconds"])  # type: ignore[arg-type]
    return {
        "frames": float(meta["frames"]),  # type: ignore[arg-type]
        "cpu_s": cpu,
        "wall_s": wall,
        "cpu_per_sim_s": cpu / sim_s,
        "realtime_factor_cpu": sim_s / cpu,
    }


def _command_line(seconds: float, core: int, out: Path) -> dict[str, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    telecath = str(Path(sys.executable).with_name("telecath"))
    argv = ["taskset", "-c", str(core), telecath, "sim", "record", "--seconds", str(seconds), "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(
        argv,
        check=True,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"cpu_s": cpu, "wall_s": wall, "cpu_per_sim_s": cpu / seconds, "realtime_factor_cpu": seconds / cpu}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=None, help="simulated seconds per run (default 3; 1 with --quick)")
    ap.add_argument("--quick", action="store_true", help="1 simulated second per run")
    args = ap.parse_args()
    args.seconds = args.seconds or (1.0 if args.quick else 3.0)
    core = _one_core()
    tmp = Path(tempfile.mkdtemp(prefix="bench-sim-record-"))
    try:
        _in_process(0.2, False, tmp / "warm")  # imports, first allocations: not part of either figure
        results = {
            "default (videos + truth)": _in_process(args.seconds, False, tmp / "a"),
            "baseline: + PNG per frame (old default)": _in_process(args.seconds, True, tmp / "b"),
            "command line, default": _command_line(args.seconds, core, tmp / "c"),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"telecath sim record --seconds {args.seconds:g}, three cameras, one core (core {core}):")
    for name, r in results.items():
        print(
            f"  {name:42s} CPU {r['cpu_s']:5.2f} s = {r['cpu_per_sim_s']:.2f} s per simulated s "
            f"({r['realtime_factor_cpu']:.2f}x real time), wall {r['wall_s']:.2f} s"
        )
    out = {
        "bench": "sim_record",
        "seconds": args.seconds,
        "cameras": ["front", "left", "right"],
        "machine": {
            "python": platform.python_version(),
            "cpu": platform.processor() or platform.machine(),
            "loadavg_1min": os.getloadavg()[0],
        },
        "results": results,
    }
    path = ROOT / "bench" / "results" / "sim_record.json"
    write_results(path, out, quick=args.quick)
    print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
