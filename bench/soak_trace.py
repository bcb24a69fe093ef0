"""Where the operation site's memory goes during a soak (issue 21, "the 0.78 MB/min slope").

Runs bench/load.py's soak phase only (its ``Sites`` and ``load_phase``: N observers + 1 controller at 30 Hz,
recording to SQLite), with the operation site started under a probe (this file, ``--probe``) that samples,
every ``--every-s`` seconds, in the site's own process: RSS, the Python heap (``tracemalloc`` traced bytes, with
``--tracemalloc``), glibc's heap (``mallinfo2``: bytes in use vs free bytes kept in the arenas), the number of
gc-tracked objects and of live asyncio tasks; with ``--tracemalloc`` it also writes a snapshot at minute 1 and
at the end and prints the top growth by traceback between them. ``--trim`` calls ``malloc_trim(0)`` before each
sample (RSS that then falls was free heap kept by glibc, not live data); ``MALLOC_ARENA_MAX`` in the
environment passes through to the site.

    .venv/bin/python bench/soak_trace.py [--soak-s S] [--observers N] [--tracemalloc] [--trim] [--nice N]

Prints the samples and the slopes (least squares after the first quarter, as bench/load.py) of RSS, of glibc's
in-use bytes and of the Python heap; writes bench/results/soak_trace.json. A diagnostic, not a target gate.
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import gc
import json
import os
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


_MALLINFO2 = ["arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost"]


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in _MALLINFO2]


def _libc() -> Any:
    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = _Mallinfo2
    libc.malloc_trim.argtypes = [ctypes.c_size_t]
    return libc


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _probe_loop(out_dir: Path, every_s: float, trim: bool, traced: bool) -> None:
    libc = _libc()
    t0 = time.monotonic()
    snap_at = 60.0
    snapped = False
    t_traced = None
    with (out_dir / "samples.jsonl").open("a") as f:
        while True:
            time.sleep(every_s)
            t = time.monotonic() - t0
            rss_before = _rss_mb()
            if trim:
                libc.malloc_trim(0)
            mi = libc.mallinfo2()
            objs = gc.get_objects()
            tasks = sum(isinstance(o, asyncio.Task) for o in objs)
            trackers = [o for o in objs if type(o).__name__ == "DelayTracker"]
            row = {
                "t_s": t,
                "rss_mb": _rss_mb(),
                "rss_mb_before_trim": rss_before,
                "malloc_in_use_mb": (mi.uordblks + mi.hblkhd) / 2**20,
                "malloc_free_kept_mb": mi.fordblks / 2**20,
                "malloc_arena_mb": mi.arena / 2**20,
                "mmapped_mb": mi.hblkhd / 2**20,
                "gc_objects": len(objs),
                "allocated_blocks": sys.getallocatedblocks(),
                "tasks": tasks,
                "threads": threading.active_count(),
            }
            for tr in trackers[:1]:  # the delay monitor's bounded structures (app/net/delay_stats.py), counts
                stats = [tr.site, *tr.trainees.values()]
                row["delay_log_rows"] = len(tr.log)
                row["delay_window_samples"] = sum(len(w._d) for st in stats for w in st.windows.values())
                row["delay_rate_events"] = sum(len(r._d) for st in stats for r in st.rates.values())
                row["delay_series_rows"] = sum(len(st.series) + len(st.command_series) for st in stats)
                row["delay_pending"] = len(tr._pending)
            del objs, trackers
            if traced and t_traced is None and (out_dir / "trace_start").exists():
                tracemalloc.start(12)  # after start-up: importing under tracemalloc takes minutes on a busy machine
                t_traced = t
            if t_traced is not None:
                row["python_heap_mb"] = tracemalloc.get_traced_memory()[0] / 2**20
                if not snapped and t - t_traced >= snap_at:
                    tracemalloc.take_snapshot().dump(str(out_dir / "snap_first.pickle"))
                    snapped = True
                if (out_dir / "snap_now").exists():
                    tracemalloc.take_snapshot().dump(str(out_dir / "snap_last.pickle"))
                    (out_dir / "snap_now").unlink()
                    (out_dir / "snap_done").touch()
            f.write(json.dumps(row) + "\n")
            f.flush()


def probe_main(argv: list[str]) -> int:
    """The operation site under the probe: ``soak_trace.py --probe OUT_DIR EVERY_S TRIM TRACED -- app.cli args``."""
    out_dir, every_s, trim, traced = Path(argv[0]), float(argv[1]), argv[2] == "1", argv[3] == "1"
    threading.Thread(target=_probe_loop, args=(out_dir, every_s, trim, traced), daemon=True).start()
    sys.argv = ["telecath", *argv[5:]]
    from app.cli import main as cli_main

    return cli_main(argv[5:])


def delay_log_row_bytes(rows: int = 20_000) -> dict[str, float]:
    """Python heap per delay-log row (tracemalloc), fed as bench/load.py's controller feeds the site: a command
    and a frame at 30 Hz, every other bounded structure of the tracker filled first, so only the log grows."""
    from app.net.delay_stats import DelayTracker

    ms = 1_000_000
    tr = DelayTracker(window_ns=10_000 * ms, t0_ns=0, max_log_rows=10 * rows)

    def feed(a: int, b: int) -> None:
        for i in range(a, b):
            t = i * 33 * ms
            tr.on_command("controller", seq=i, t_client_ns=t, now_ns=t, offset_ns=0, offset_error_ns=0)
            tr.on_frame(mode="coordinates", frame_id=i, nbytes=200, t_capture_ns=t, t_sent_ns=t,
                        t_received_ns=t + 10 * ms, t_relayed_ns=t + 11 * ms, offset_ns=0, offset_error_ns=100_000,
                        last_command_seq=i, t_command_applied_ns=t + 5 * ms, now_ns=t + 11 * ms)  # fmt: skip

    feed(0, rows)
    n0 = len(tr.log)
    tracemalloc.start()
    a = tracemalloc.get_traced_memory()[0]
    feed(rows, 2 * rows)
    b = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return {"bytes_per_row": (b - a) / (len(tr.log) - n0), "rows_per_command": (len(tr.log) - n0) / rows}


def _slope(t: list[float], y: list[float]) -> float:
    import numpy as np

    k = len(y) // 4
    tt, yy = np.asarray(t[k:], float), np.asarray(y[k:], float)
    if len(tt) < 2 or np.ptp(tt) == 0:
        return float("nan")
    return float(np.polyfit(tt / 60.0, yy, 1)[0])


async def _run(args: argparse.Namespace, out_dir: Path) -> dict[str, Any]:
    sys.path.insert(0, str(ROOT / "bench"))
    import load

    probe = [sys.executable, str(Path(__file__).resolve()), "--probe", str(out_dir), str(args.every_s),
             "1" if args.trim else "0", "1" if args.tracemalloc else "0", "--"]  # fmt: skip

    extra_env = {"TELECATH_DELAY_LOG_ROWS": str(args.delay_log_rows)} if args.delay_log_rows else {}

    class ProbedSites(load.Sites):
        def _spawn(self, *argv: str) -> Any:
            if argv[0] != "operation-site":
                return super()._spawn(*argv)
            import subprocess

            pre = (lambda: os.nice(self.nice)) if self.nice else None
            return subprocess.Popen([*probe, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                                    env=self.env | extra_env, cwd=ROOT, preexec_fn=pre)  # fmt: skip

    with tempfile.TemporaryDirectory() as tmp:
        sites = ProbedSites(Path(tmp), 0, startup_s=300)
        try:
            sites.start_operation(components=False)
            (out_dir / "trace_start").touch()
            task = asyncio.create_task(load.load_phase(sites, args.observers, args.soak_s, args.procs, memory=True))
            if args.tracemalloc:
                await asyncio.sleep(max(0.0, args.soak_s + 5 - 30))  # the last snapshot ~30 s before the end
            soak = await task
            if args.tracemalloc:
                (out_dir / "snap_now").touch()
                for _ in range(600):
                    if (out_dir / "snap_done").exists():
                        break
                    await asyncio.sleep(0.5)
        finally:
            sites.stop()
    return soak


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--probe":
        return probe_main(sys.argv[2:])
    sys.path.insert(0, str(ROOT / "bench"))
    from cli_common import add_nice_argument, apply_nice

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--soak-s", type=float, default=300.0)
    ap.add_argument("--observers", type=int, default=100)
    ap.add_argument("--procs", type=int, default=3)
    ap.add_argument("--every-s", type=float, default=5.0)
    ap.add_argument("--tracemalloc", action="store_true")
    ap.add_argument("--delay-log-rows", type=int, default=None, help="TELECATH_DELAY_LOG_ROWS for the site")
    ap.add_argument("--trim", action="store_true", help="malloc_trim(0) before each sample")
    ap.add_argument("--out", default=None, help="results file (default bench/results/soak_trace.json)")
    ap.add_argument("--keep", default=None, help="folder for the samples and snapshots (default: a temp dir)")
    add_nice_argument(ap, "the sites, observers and controller")
    args = ap.parse_args()
    load_start = os.getloadavg()
    apply_nice(args.nice, args.nice_process_only)
    row_cost = delay_log_row_bytes()
    out_dir = Path(args.keep or tempfile.mkdtemp(prefix="soak_trace_"))
    out_dir.mkdir(parents=True, exist_ok=True)
    soak = asyncio.run(_run(args, out_dir))
    rows = [json.loads(x) for x in (out_dir / "samples.jsonl").read_text().splitlines()]
    t = [r["t_s"] for r in rows]
    keys = ["rss_mb", "rss_mb_before_trim", "malloc_in_use_mb", "malloc_free_kept_mb", "python_heap_mb",
            "gc_objects", "allocated_blocks", "tasks"]  # fmt: skip
    slopes = {k: _slope(t, [r[k] for r in rows]) for k in keys if k in rows[0]}
    top: list[str] = []
    if args.tracemalloc and (out_dir / "snap_last.pickle").exists():
        a = tracemalloc.Snapshot.load(str(out_dir / "snap_first.pickle"))
        b = tracemalloc.Snapshot.load(str(out_dir / "snap_last.pickle"))
        for st in b.compare_to(a, "traceback")[:15]:
            top.append(f"{st.size_diff / 1024:+.1f} KiB ({st.count_diff:+d} blocks): " + " <- ".join(
                f"{fr.filename.split('site-packages/')[-1].replace(str(ROOT) + '/', '')}:{fr.lineno}"
                for fr in list(st.traceback)[::-1][:6]))  # fmt: skip
    for r in rows:
        print(" ".join(f"{k}={r[k]:.1f}" if isinstance(r[k], float) else f"{k}={r[k]}" for k in r))
    print("slopes per minute (after the first quarter):", {k: round(v, 3) for k, v in slopes.items()})
    print("\n".join(top))
    print(f"delay log: {row_cost['bytes_per_row']:.0f} B per row, {row_cost['rows_per_command']:.2f} rows per command")
    res = {
        "args": vars(args)
        | {
            "load_average_start": load_start,
            "load_average_end": os.getloadavg(),
            "MALLOC_ARENA_MAX": os.environ.get("MALLOC_ARENA_MAX"),
        },
        "samples": rows,
        "slopes_per_min": slopes,
        "tracemalloc_top_growth": top,
        "delay_log_row": row_cost,
        "fanout_p99_ms": soak["p99_ms"],
        "fps_per_observer": soak["fps_per_observer"],
    }
    from results_io import write_results

    name = "soak_trace.json" if args.delay_log_rows is None else f"soak_trace_log{args.delay_log_rows}.json"
    out = write_results(Path(args.out) if args.out else ROOT / "bench" / "results" / name, res, quick=False)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
