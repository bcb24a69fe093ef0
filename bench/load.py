"""Load, soak and fault benchmark of training sessions (issue 9, "Targets").

Starts the surgery site and the operation site as subprocesses on 127.0.0.1 (real uvicorn; the operation site
records to SQLite), then:

1. fan-out: 1 observer (the baseline, same run) and then N observers (default 100) + 1 controller commanding
   at 30 Hz. Per frame and observer, fan-out delay = received by the observer - ``t_relayed_ns`` of the
   frame's RELAY section (stamped when the operation site has the frame, before it is recorded and fanned
   out); "through" = received - ``t_received_ns`` (arrival at the operation site). Linux's CLOCK_MONOTONIC is
   shared by every process of one machine, so no clock sync is involved. The observers run in ``--procs``
   worker processes (default 3): 100 Python clients in one process saturate its core and then measure their
   own backlog, not the server's.
2. soak: the same load for ``--soak-minutes`` (10 by default, 20 s with ``--quick``; ``--soak-s`` in
   seconds), sampling the operation site's resident memory every second. The leak test is the memory's
   **slope**: a least-squares line (numpy.polyfit) through the samples after the first quarter (start-up:
   caches, buffers, the recorder's first pages), in MB/min, against ``TARGET_SLOPE_MB_MIN``; a quick run's
   short soak gives a noisy slope, so only a full run's counts. "flat" (kept) = the last quarter's median
   within 10 % (and 20 MB) of the second quarter's. The slope is meant as the growth after every bounded structure
   of the site is full (delay windows, pending frames, plot series: within the first quarter); the one that is
   not, the dashboard's delay log (100 000 rows of ~420 B, one per command: ~0.76 MB/min at 30 Hz for ~55 min,
   then flat; bench/soak_trace.py measured it, issue 21), runs with ``TELECATH_DELAY_LOG_ROWS`` =
   ``SOAK_DELAY_LOG_ROWS`` (full after ~67 s), so the slope shows a leak, not a buffer filling to its ceiling;
   the result records the cap.
3. recording: every frame id any observer received is in that session's SQLite recording.
4. link cut: the controller inserts at 30 Hz, then the operation site is frozen (SIGSTOP: its sockets stay
   open, so only the surgery site's watchdog can stop the catheter: a hold, still armed), resumed, then killed
   (SIGKILL: the control socket closes). For each, the surgery site's stop event time minus the last command's
   send time must be <= 150 ms; "after applied" is measured from the last command the surgery site applied
   (the frames' MANIP section).
5. the load phase again against an operation site with its default components (3D view + simulated Wiimote);
   phases 1-4 run it with ``--no-3d`` (relay, dashboard, recorder), what a class server runs.

The controller re-arms (at most twice a second) when its commands are refused as not armed, as an operator
would; "holds" counts the watchdog holds it was shown while driving normally (a command gap over the 100 ms
limit under load). This machine is shared: ``--nice -10`` runs every process of the benchmark ahead of the other
jobs, to measure the software rather than its neighbours; the load average and the nice value are reported.

    .venv/bin/python bench/load.py [--quick] [--observers N] [--procs P] [--measure-s S] [--soak-minutes M] [--nice N]

Prints a table and writes bench/results/load.json (load_nice-10.json with ``--nice -10``). Loopback only;
every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import secrets
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from cli_common import add_nice_argument, apply_nice
from driver import Driver
from observer import Stamps, observe
from results_io import write_results
from websockets.asyncio.client import connect

from app.protocol.telemetry import decode_telemetry

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "load.json"
TELECATH = [sys.executable, "-m", "app.cli"]
TARGET_P99_MS = 20.0
# A leak shows as a steady climb: 0.5 MB/min is 5 MB over the 10-minute soak (the old 2-minute soak's samples
# never fell, ~1.4 MB/min, issue 21)
TARGET_SLOPE_MB_MIN = 0.5
# The operation site's delay log (TELECATH_DELAY_LOG_ROWS, default 100 000) in this bench: full before the slope's
# window starts (2 000 rows at 30 commands/s: ~67 s), as every other bounded structure of the site is
SOAK_DELAY_LOG_ROWS = 2_000
TARGET_STOP_MS = 150.0
NEVER = 2**62


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb(pid: int) -> float:
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (NaN once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_http(url: str, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while True:
        with contextlib.suppress(OSError, ValueError), urllib.request.urlopen(url, timeout=1) as r:
            if json.loads(r.read()).get("link", "up") == "up":
                return
        if time.monotonic() > deadline:
            raise RuntimeError(f"{url} did not come up in {seconds} s")
        time.sleep(0.05)


class Sites:
    """The surgery site and one operation site (restartable) as subprocesses, with one session per start."""

    def __init__(
        self,
        tmp: Path,
        nice: int = 0,
        log_dir: Path | None = None,
        startup_s: float = 30,
        delay_log_rows: int | None = None,
    ) -> None:
        self.nice = nice
        self.startup_s = startup_s  # a busy machine starts a site slowly (bench/stop.py waits longer)
        self.log_dir = log_dir
        self.token = secrets.token_urlsafe(24)
        self.key = secrets.token_urlsafe(24)
        self.db = tmp / "load.sqlite"
        self.env = {
            **os.environ,
            "TELECATH_LINK_TOKEN": self.token,
            "TELECATH_INSTRUCTOR_KEY": self.key,
            # Every observer joins from loopback with one invitation: lift the per-address/-invitation join limit.
            "TELECATH_JOIN_BURST": "100000",
        }
        if delay_log_rows is not None:
            self.env["TELECATH_DELAY_LOG_ROWS"] = str(delay_log_rows)
        self.sp = free_port()
        self.surgery = self._spawn("surgery-site", "--source", "simple", "--port", str(self.sp))
        try:
            wait_http(f"http://127.0.0.1:{self.sp}/healthz", startup_s)
        except RuntimeError:
            self.surgery.kill()
            self.surgery.wait(5)
            raise
        self.operation: subprocess.Popen[bytes] | None = None
        self.op = 0
        self.session_id = ""
        self.tokens: dict[str, str] = {}

    def _spawn(self, *argv: str) -> subprocess.Popen[bytes]:
        out: Any = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = (self.log_dir / f"{argv[0]}-{time.monotonic_ns()}.log").open("wb")
        pre = (lambda: os.nice(self.nice)) if self.nice else None  # before exec: every thread inherits it
        return subprocess.Popen(
            [*TELECATH, *argv], stdout=out, stderr=subprocess.STDOUT, env=self.env, cwd=ROOT, preexec_fn=pre
        )

    def start_operation(self, components: bool) -> None:
        """A fresh operation site (relay only, or with its default 3D view + simulated Wiimote) and a session."""
        self.op = free_port()
        extra = () if components else ("--no-3d", "--wiimote", "none")
        self.operation = self._spawn(
            "operation-site", "--surgery", f"ws://127.0.0.1:{self.sp}", "--port", str(self.op), "--db", str(self.db),
            *extra,
        )  # fmt: skip
        wait_http(f"http://127.0.0.1:{self.op}/healthz", max(60, self.startup_s))
        req = urllib.request.Request(
            f"http://127.0.0.1:{self.op}/api/sessions",
            data=json.dumps({"name": "load"}).encode(),
            headers={"Content-Type": "application/json", "Authorization": f"Bearer {self.key}"},
            method="POST",
        )
        with urllib.request.urlopen(req, timeout=10) as r:
            body = json.loads(r.read())
        self.session_id = body["session_id"]
        self.tokens = {k: v.split("#join=")[1] for k, v in body["links"].items()}

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.op}/ws"

    def stop_operation(self) -> None:
        p = self.operation
        if p is None:
            return
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGCONT)  # in case it was left frozen
            p.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(15)
        if p.poll() is None:
            p.kill()
            p.wait(5)

    def stop(self) -> None:
        self.stop_operation()
        if self.surgery.poll() is None:
            self.surgery.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.surgery.wait(15)
        if self.surgery.poll() is None:
            self.surgery.kill()


# ---- observers (worker processes) -----------------------------------------------------------------------------
def _keep(window: Any, ready: asyncio.Event, out: dict[str, Any]) -> Callable[[Stamps, int], None]:
    """One browser stand-in's bookkeeping (bench/observer.py calls it for every relayed frame): every frame's
    delays inside the window (``window[0]``..``window[1]``, monotonic ns, set by the main process once
    everybody streams)."""

    def on_frame(s: Stamps, t: int) -> None:
        out["ids"].add(s.frame_id)
        ready.set()
        if t >= window[0]:
            out["fid"].append(s.frame_id)
            out["fanout"].append((t - s.t_relayed_ns) / 1e6)
            out["through"].append((t - s.t_received_ns) / 1e6)

    return on_frame


async def _observe_many(url: str, token: str, n: int, window: Any, q: Any) -> dict[str, Any]:
    outs: list[dict[str, Any]] = [{"ids": set(), "fid": [], "fanout": [], "through": []} for _ in range(n)]
    readies = [asyncio.Event() for _ in range(n)]
    tasks = [
        asyncio.create_task(observe(url, token, window, _keep(window, r, o)))
        for r, o in zip(readies, outs, strict=True)
    ]
    waiting = asyncio.gather(*(r.wait() for r in readies))
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(asyncio.shield(waiting), 90)
    q.put(("ready", sum(r.is_set() for r in readies)))
    results = await asyncio.gather(*tasks, return_exceptions=True)
    waiting.cancel()
    errors = [repr(r) for r in results if isinstance(r, BaseException)]
    return {
        "fanout": np.concatenate([np.asarray(o["fanout"], np.float32) for o in outs]),
        "through": np.concatenate([np.asarray(o["through"], np.float32) for o in outs]),
        "fid": np.concatenate([np.asarray(o["fid"], np.int64) for o in outs]),
        "frames": [len(o["fanout"]) for o in outs],
        "ids": set().union(*(o["ids"] for o in outs)),
        "errors": errors[:5],
        "n_errors": len(errors),
    }


def _observer_proc(url: str, token: str, n: int, window: Any, q: Any, nice: int) -> None:
    if nice:
        os.nice(nice)
    try:
        q.put(("done", asyncio.run(_observe_many(url, token, n, window, q))))
    except BaseException as exc:  # report, never hang the main process
        q.put(("failed", repr(exc)))


# ---- the controller and the surgery-site watcher (main process) ------------------------------------------------
class SurgeryWatcher:
    """A second subscriber of the surgery site's telemetry: its safety events and the last applied command."""

    def __init__(self, sites: Sites) -> None:
        self.sites = sites
        self.events: list[dict[str, Any]] = []
        self.applied: list[tuple[int, int]] = []  # (frame t_capture_ns, t_last_command_applied_ns)
        self.task: asyncio.Task[None] | None = None
        self.ws: Any = None

    async def start(self) -> None:
        self.ws = await connect(
            f"ws://127.0.0.1:{self.sites.sp}/ws/telemetry",
            additional_headers={"Authorization": f"Bearer {self.sites.token}"},
            compression=None,
            max_size=None,
        )
        self.task = asyncio.create_task(self._read())

    async def _read(self) -> None:
        async for m in self.ws:
            if isinstance(m, bytes) and m[1] == 1:
                f = decode_telemetry(m)
                if f.manip is not None and f.manip.t_last_command_applied_ns > 0:
                    self.applied.append((f.t_capture_ns, f.manip.t_last_command_applied_ns))
            elif isinstance(m, str):
                d = json.loads(m)
                if d.get("type") == "event":
                    self.events.append(d)

    async def wait_event(self, kinds: tuple[str, ...], after_ns: int, seconds: float) -> dict[str, Any] | None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            for e in self.events:
                if e["kind"] in kinds and e["t_ns"] >= after_ns:
                    return e
            await asyncio.sleep(0.01)
        return None

    async def wait_applied_after(self, t_ns: int, seconds: float) -> bool:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if self.applied and self.applied[-1][1] > t_ns:
                return True
            await asyncio.sleep(0.01)
        return False

    async def close(self) -> None:
        if self.task is not None:
            self.task.cancel()
        if self.ws is not None:
            await self.ws.close()


# ---- phases -----------------------------------------------------------------------------------------------------
def _split(n: int, procs: int) -> list[int]:
    procs = max(1, min(procs, n))
    return [n // procs + (i < n % procs) for i in range(procs)]


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"median_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
    return {
        "median_ms": float(np.median(x)),
        "p99_ms": float(np.percentile(x, 99)),
        "max_ms": float(x.max()),
    }


async def load_phase(sites: Sites, n: int, seconds: float, procs: int, memory: bool = False) -> dict[str, Any]:
    """n observers (in worker processes) + 1 controller for ``seconds`` after everyone streams."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    window = ctx.RawArray("q", [NEVER, NEVER])
    workers = [
        ctx.Process(
            target=_observer_proc, args=(sites.url, sites.tokens["observer"], k, window, q, sites.nice), daemon=True
        )
        for k in _split(n, procs)
    ]
    for w in workers:
        w.start()
    # The instructor's browser stand-in: arms, commands at 30 Hz (insert back and forth, rotate), re-arms when
    # refused as not armed, as an operator would after a stop (bench/driver.py).
    ctl = Driver(sites.url, sites.tokens["instructor"], 5.0, 10.0, flip_every_s=2.0, name="controller")
    ready = 0
    for _ in workers:
        kind, value = await asyncio.to_thread(q.get, True, 120)
        if kind != "ready":
            raise RuntimeError(f"an observer process failed: {value}")
        ready += value
    await asyncio.wait_for(ctl.joined.wait(), 30)
    await asyncio.sleep(1.0)  # the join announcements have settled
    assert sites.operation is not None
    pids = {"operation": sites.operation.pid, "surgery": sites.surgery.pid} | {
        f"observers{i}": w.pid for i, w in enumerate(workers) if w.pid
    }
    cpu0 = {k: cpu_s(p) for k, p in pids.items()}
    t0 = time.monotonic_ns()
    window[0], window[1] = t0, t0 + int(seconds * 1e9)
    rss: list[float] = []
    rss_t: list[float] = []
    while time.monotonic_ns() < window[1]:
        rss.append(rss_mb(sites.operation.pid))
        rss_t.append((time.monotonic_ns() - t0) / 1e9)
        await asyncio.sleep(min(1.0, max(0.0, (window[1] - time.monotonic_ns()) / 1e9)))
    cpu = {k: (cpu_s(p) - cpu0[k]) / seconds * 100 for k, p in pids.items()}
    await ctl.close()
    results = []
    for _ in workers:
        kind, value = await asyncio.to_thread(q.get, True, 120)
        if kind != "done":
            raise RuntimeError(f"an observer process failed: {value}")
        results.append(value)
    for w in workers:
        w.join(10)
    fan = np.concatenate([r["fanout"] for r in results])
    through = np.concatenate([r["through"] for r in results])
    # Per frame, the fastest observer's delay: when even that is late, the sites were late for everyone (a
    # server-side stall); a tail seen only by some observers is theirs (their process was not scheduled).
    fid = np.concatenate([r["fid"] for r in results])
    order = np.argsort(fid, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(fid[order]) != 0]) if fid.size else np.zeros(0, np.int64)
    floor = np.minimum.reduceat(fan[order], starts) if fid.size else np.zeros(0)
    frames = [f for r in results for f in r["frames"]]
    out: dict[str, Any] = {
        "observers": n,
        "processes": len(workers),
        "streaming_at_start": ready,
        **_stats(fan),
        "through": _stats(through),
        "fastest_observer_per_frame": _stats(floor),
        "frames_per_observer_median": float(np.median(frames)),
        "frames_per_observer_min": int(min(frames)),
        "fps_per_observer": float(np.median(frames)) / seconds,
        "commands_sent": len(ctl.sent),
        "controller_errors": ctl.errors,
        "safety_stops_while_driving": ctl.stops,
        "observer_errors": sum(r["n_errors"] for r in results),
        "cpu_percent": {"operation": cpu["operation"], "surgery": cpu["surgery"]}
        | {"observers": sum(v for k, v in cpu.items() if k.startswith("observers"))},
        "ids": set().union(*(r["ids"] for r in results)),
        "session_id": sites.session_id,
    }
    if memory:
        out["rss_mb_samples"] = rss
        out["rss_t_s"] = rss_t
    return out


async def link_cut(sites: Sites) -> dict[str, Any]:
    """Freeze (SIGSTOP) then kill (SIGKILL) the operation site while the controller inserts at 30 Hz."""
    assert sites.operation is not None
    pid = sites.operation.pid
    watcher = SurgeryWatcher(sites)
    await watcher.start()
    ctl = Driver(sites.url, sites.tokens["instructor"], 8.0, 10.0, flip_every_s=2.0, rearm=False, name="controller")
    # re-arming is done here, explicitly
    out: dict[str, Any] = {}
    try:
        await asyncio.wait_for(ctl.joined.wait(), 30)
        for name, sig, kinds in (
            ("freeze (SIGSTOP): watchdog hold", signal.SIGSTOP, ("hold",)),
            ("kill (SIGKILL): link drop", signal.SIGKILL, ("link_stop", "hold")),
        ):
            t_drive = time.monotonic_ns()
            if not await watcher.wait_applied_after(t_drive, 10):
                out[name] = {"stopped": False, "detail": "the controller's commands were not applied"}
                break
            await asyncio.sleep(1.0)  # inserting at 30 Hz
            for _ in range(20):  # a load hiccup may have let the watchdog stop it already: re-arm, drive on
                if watcher.applied and watcher.applied[-1][1] > time.monotonic_ns() - 80_000_000:
                    break
                ctl.arm_now.set()
                await watcher.wait_applied_after(time.monotonic_ns(), 5)
            os.kill(pid, sig)
            t_sig = time.monotonic_ns()
            ev = await watcher.wait_event(kinds, t_sig - 300_000_000, 5)
            last_sent = max((t for t in ctl.sent if t <= t_sig), default=0)
            applied = [a for c, a in watcher.applied if ev is None or c <= ev["t_ns"]]
            r: dict[str, Any] = {"stopped": ev is not None}
            if ev is not None:
                r |= {
                    "kind": ev["kind"],
                    "detail": ev["detail"],
                    "stop_after_last_sent_ms": (ev["t_ns"] - last_sent) / 1e6,
                    "stop_after_last_applied_ms": (ev["t_ns"] - max(applied, default=0)) / 1e6,
                }
            out[name] = r
            if sig == signal.SIGSTOP:
                os.kill(pid, signal.SIGCONT)
                ctl.arm_now.set()  # a hold resumes by itself; this re-arms should the hold have timed out
        out["controller_errors"] = ctl.errors
    finally:
        ctl.halt.set()
        ctl.task.cancel()
        with contextlib.suppress(BaseException):
            await ctl.task
        await watcher.close()
    return out


def recorded_ids(db: Path, session_id: str) -> set[int]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return {r[0] for r in con.execute("SELECT frame_id FROM telemetry WHERE session_id = ?", (session_id,))}
    finally:
        con.close()


async def run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        # nice 0 here: the sites inherit this process's nice value and autogroup (bench/cli_common.py)
        sites = Sites(Path(tmp), 0, Path(args.log_dir) if args.log_dir else None, delay_log_rows=SOAK_DELAY_LOG_ROWS)
        try:
            sites.start_operation(components=False)
            base = await load_phase(sites, 1, args.measure_s, 1)
            load = await load_phase(sites, args.observers, args.measure_s, args.procs)
            soak = await load_phase(sites, args.observers, args.soak_s, args.procs, memory=True)
            cut = await link_cut(sites)
            sites.stop_operation()
            comp: dict[str, Any] | None = None
            if not args.skip_components:
                sites.start_operation(components=True)
                comp = await load_phase(sites, args.observers, args.measure_s, args.procs)
                sites.stop_operation()
            phases = [p for p in (base, load, soak, comp) if p is not None]
            recording = {"frames_seen_by_observers": 0, "missing_from_recording": 0}
            for p in phases:
                ids = p.pop("ids")
                recording["frames_seen_by_observers"] += len(ids)
                recording["missing_from_recording"] += len(ids - recorded_ids(sites.db, p.pop("session_id")))
        finally:
            sites.stop()
    memory = soak.pop("rss_mb_samples")
    memory_t = soak.pop("rss_t_s")
    slope = memory_slope_mb_min(memory_t, memory)
    q = max(1, len(memory) // 4)
    mem_early, mem_late = float(np.median(memory[q : 2 * q])), float(np.median(memory[-q:]))
    cut_ok = all(
        isinstance(v, dict) and v.get("stopped") and v["stop_after_last_sent_ms"] <= TARGET_STOP_MS
        for k, v in cut.items()
        if k != "controller_errors"
    )
    return {
        "baseline_1_observer": base,
        "load": load,
        "soak": {
            **soak,
            "seconds": args.soak_s,
            "rss_mb_samples": memory,
            "rss_mb_second_quarter": mem_early,
            "rss_mb_last_quarter": mem_late,
            "flat": mem_late <= max(mem_early * 1.1, mem_early + 20),
            "rss_slope_mb_per_min": slope,
            "slope_target_mb_per_min": TARGET_SLOPE_MB_MIN,
            # the site's delay log ran capped (full before the slope's window); at its default it adds
            # ~420 B a command until 100 000 rows (bench/soak_trace.py)
            "delay_log_rows": SOAK_DELAY_LOG_ROWS,
        },
        "load_with_3d_and_simulated_wiimote": comp,
        "recording": recording,
        "link_cut": cut,
        "ratio_p99_load_vs_baseline": load["p99_ms"] / max(base["p99_ms"], 1e-9),
        "targets_met": {
            "fanout_p99_load": load["p99_ms"] <= TARGET_P99_MS,
            "fanout_p99_soak": soak["p99_ms"] <= TARGET_P99_MS,
            "no_frame_lost": recording["missing_from_recording"] == 0,
            "memory_flat": mem_late <= max(mem_early * 1.1, mem_early + 20),
            "memory_slope_le_target": slope <= TARGET_SLOPE_MB_MIN,
            "stop_within_150ms": cut_ok,
        },
    }


def memory_slope_mb_min(t_s: list[float], rss_mb: list[float]) -> float:
    """Least-squares slope (MB/min) of the memory samples after the first quarter (start-up left out)."""
    k = len(rss_mb) // 4
    t, m = np.asarray(t_s[k:], np.float64), np.asarray(rss_mb[k:], np.float64)
    if len(t) < 2 or np.ptp(t) == 0:
        return float("nan")
    return float(np.polyfit(t / 60.0, m, 1)[0])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="30 observers, 5 s measure, 20 s soak")
    ap.add_argument("--observers", type=int, default=None)
    ap.add_argument("--procs", type=int, default=3, help="observer worker processes (default 3)")
    ap.add_argument("--measure-s", type=float, default=None)
    ap.add_argument("--soak-s", type=float, default=None)
    ap.add_argument("--soak-minutes", type=float, default=None, help="soak length (default 10; --quick 20 s)")
    add_nice_argument(ap, "the sites, observers and controller")
    ap.add_argument("--log-dir", default=None, help="keep the sites' output in this folder (default: discarded)")
    ap.add_argument("--skip-components", action="store_true", help="skip the 3D view + simulated Wiimote phase")
    args = ap.parse_args()
    args.observers = args.observers or (30 if args.quick else 100)
    args.measure_s = args.measure_s or (5.0 if args.quick else 15.0)
    if args.soak_minutes is not None:
        args.soak_s = args.soak_minutes * 60.0
    args.soak_s = args.soak_s or (20.0 if args.quick else 600.0)
    t0, load_start = time.monotonic(), os.getloadavg()
    niced = apply_nice(args.nice, args.nice_process_only)  # inherited by the sites, observers and controller
    r = asyncio.run(run(args))
    r["args"] = vars(args) | {
        "wall_s": time.monotonic() - t0,
        "load_average_start": load_start,
        "load_average_end": os.getloadavg(),
        "autogroup": niced["autogroup"],
    }
    out = RESULTS if not args.nice else RESULTS.with_name(f"load_nice{args.nice}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_results(out, r, quick=args.quick)
    print(
        f"{'case':<34} {'obs':>4} {'median ms':>9} {'p99 ms':>7} {'max ms':>7} {'floor p99':>9} {'fps/obs':>7} "
        f"{'op CPU%':>7} {'cli CPU%':>8} {'holds':>8}"
    )
    rows = [("baseline (1 observer)", r["baseline_1_observer"]), ("load (+1 controller)", r["load"])]
    rows.append((f"soak {args.soak_s:.0f} s", r["soak"]))
    if r["load_with_3d_and_simulated_wiimote"] is not None:
        rows.append(("load, 3D view + sim. Wiimote on", r["load_with_3d_and_simulated_wiimote"]))
    for name, x in rows:
        print(
            f"{name:<34} {x['observers']:>4} {x['median_ms']:>9.2f} {x['p99_ms']:>7.2f} {x['max_ms']:>7.1f} "
            f"{x['fastest_observer_per_frame']['p99_ms']:>9.2f} {x['fps_per_observer']:>7.1f} "
            f"{x['cpu_percent']['operation']:>7.0f} "
            f"{x['cpu_percent']['observers']:>8.0f} {x['safety_stops_while_driving'].get('hold', 0):>8}"
        )
    print("floor p99: p99 over frames of the fastest observer's delay (high = the server was late for everyone)")
    s = r["soak"]
    la = r["args"]["load_average_start"]
    print(f"machine load average at start {la[0]:.1f} (1 min) {la[1]:.1f} (5 min); nice {args.nice}")
    print(f"p99 ratio load/baseline: {r['ratio_p99_load_vs_baseline']:.2f}  (target p99 <= {TARGET_P99_MS:.0f} ms)")
    print(
        f"memory (RSS, operation site): {s['rss_mb_second_quarter']:.1f} MB -> {s['rss_mb_last_quarter']:.1f} MB "
        f"over {s['seconds']:.0f} s: {'flat' if s['flat'] else 'GROWING'}; "
        f"slope {s['rss_slope_mb_per_min']:.2f} MB/min "
        f"(target <= {TARGET_SLOPE_MB_MIN} MB/min{', quick run: too short to count' if args.quick else ''})"
    )
    rec = r["recording"]
    print(f"recording: {rec['frames_seen_by_observers']} frames seen, {rec['missing_from_recording']} missing")
    for name, w in r["link_cut"].items():
        if name == "controller_errors":
            continue
        if w.get("stopped"):
            print(
                f"{name}: {w['kind']} {w['stop_after_last_sent_ms']:.0f} ms after the last command sent "
                f"({w['stop_after_last_applied_ms']:.0f} ms after the last applied)"
            )
        else:
            print(f"{name}: NO STOP seen ({w.get('detail', '')})")
    print("targets met: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in r["targets_met"].items()))
    print(f"wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
