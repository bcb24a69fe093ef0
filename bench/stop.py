"""Stop benchmark (issues 9 and 16, the safety figures): how soon and how far the catheter stops when the
operation site freezes or dies while a master inserts at 10 mm/s.

    .venv/bin/python bench/stop.py [--quick] [--trials N] [--speed MM_S]

The surgery site (``surgery-site --source simple``: production safety, 100 ms watchdog window shrunk to
0.8 mm / speed (80 ms at 10 mm/s) and checked at its deadline, 3 s hold limit, 100 mm/s² acceleration and
1000 mm/s² stopping deceleration) and an operation site run as subprocesses on 127.0.0.1
(bench/load.py's ``Sites``). A controller (the instructor's browser stand-in) arms and sends a dead-man insert
at ``--speed`` (10 mm/s) at 30 Hz; after 1 s of steady driving the operation site is

- frozen (SIGSTOP: its sockets stay open, so only the watchdog can stop the catheter: a *hold*), then resumed;
- killed (SIGKILL: the control socket closes: a *disarm*), then restarted.

``--trials`` of each (5; ``--quick`` 2), inserting or retracting toward the middle of the catheter's range. For
each, from a second subscriber of the surgery site's telemetry (30 frames/s; each frame's MANIP section has the
depth and the time the last command was applied, surgery clock = this machine's CLOCK_MONOTONIC):

- stop after last command: the surgery site's ``hold`` / ``link_stop`` event time - the last command applied;
- at rest after last command: the first of the first two frames with the same depth, minus the last command
  applied (an upper bound, up to one frame period late: the catheter did not move between the two, and a
  stopping axis moves one way only; the second of the two, one frame later, as the runs before 2026-12-17
  reported it, is kept as ``still_pair_end_after_last_applied_ms``);
- coasting: the depth at rest - the depth when the last command was applied (interpolated between the frames
  around it; the catheter moves at a constant speed there).

Targets (issue 16): at rest <= 150 ms after the last command, coasting <= 1 mm at 10 mm/s. The worst trial is
reported. Writes bench/results/stop.json with the load average.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from cli_common import add_nice_argument, apply_nice  # noqa: E402  (bench/cli_common.py)
from driver import Driver  # noqa: E402  (bench/driver.py)
from load import Sites  # noqa: E402
from results_io import write_results  # noqa: E402  (bench/results_io.py)
from websockets.asyncio.client import connect  # noqa: E402

from app.protocol.telemetry import decode_telemetry  # noqa: E402

TARGET_REST_MS = 150.0
TARGET_COAST_MM = 1.0


class Watcher:
    """The surgery site's telemetry and events, read directly (not through the operation site)."""

    def __init__(self, sites: Sites) -> None:
        self.sites = sites
        self.frames: list[tuple[int, float, int]] = []  # (t_capture_ns, depth_mm, t_last_command_applied_ns)
        self.events: list[dict[str, Any]] = []
        self.ws: Any = None
        self.task: asyncio.Task[None] | None = None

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
                if f.manip is not None:
                    self.frames.append((f.t_capture_ns, f.manip.depth_mm, f.manip.t_last_command_applied_ns))
            elif isinstance(m, str):
                d = json.loads(m)
                if d.get("type") == "event":
                    self.events.append(d)

    async def until(self, cond: Any, seconds: float, what: str) -> None:
        deadline = time.monotonic() + seconds
        while not cond():
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out waiting for {what}")
            await asyncio.sleep(0.01)

    def moving_now(self, speed: float) -> bool:
        """The last two frames show the commanded speed (within 10 %) and a command applied in the last 150 ms
        (loose enough for a busy machine, where frames and commands arrive late)."""
        if len(self.frames) < 2:
            return False
        (t0, d0, _), (t1, d1, a1) = self.frames[-2], self.frames[-1]
        v = (d1 - d0) / ((t1 - t0) / 1e9) if t1 > t0 else 0.0
        return abs(v - speed) <= 0.1 * abs(speed) and a1 > time.monotonic_ns() - 150_000_000

    async def close(self) -> None:
        if self.task is not None:
            self.task.cancel()
        if self.ws is not None:
            await self.ws.close()


def analyse(frames: list[tuple[int, float, int]], ev: dict[str, Any], t_sig: int, sent: list[int]) -> dict[str, Any]:
    """Stop, rest and coasting figures of one trial from the frames around the signal."""
    after = [f for f in frames if f[0] >= t_sig]
    last_applied = max(a for _, _, a in frames if a > 0)  # the last command the surgery site ever applied
    # The first pair of frames with the same depth: the catheter did not move between them, and a stopping axis
    # moves one way only, so it was at rest by the first of the two (``rest``; before this run the second was
    # reported, one frame period, 33 ms, later: kept as ``still_pair_end``).
    pair = next(((prev, cur) for prev, cur in itertools.pairwise(after) if cur[1] == prev[1]), None)
    if pair is None:
        return {"stopped": False, "detail": "no frame at rest after the signal"}
    rest, still_pair_end = pair
    # depth when the last command was applied: between the frames around that moment, at constant speed
    before = [f for f in frames if f[0] <= last_applied]
    later = [f for f in frames if f[0] > last_applied]
    (ta, da, _), (tb, db, _) = before[-1], later[0]
    d_last = da + (db - da) * (last_applied - ta) / (tb - ta)
    last_sent = max((t for t in sent if t <= t_sig), default=0)
    return {
        "stopped": True,
        "kind": ev["kind"],
        "detail": ev["detail"],
        "stop_after_last_applied_ms": round((ev["t_ns"] - last_applied) / 1e6, 1),
        "stop_after_last_sent_ms": round((ev["t_ns"] - last_sent) / 1e6, 1),
        "at_rest_after_last_applied_ms": round((rest[0] - last_applied) / 1e6, 1),
        "still_pair_end_after_last_applied_ms": round((still_pair_end[0] - last_applied) / 1e6, 1),
        "coasting_mm": round(abs(rest[1] - d_last), 3),
    }


async def trial(sites: Sites, watcher: Watcher, sig: int, speed: float) -> tuple[dict[str, Any], dict[str, int]]:
    driver = Driver(sites.url, sites.tokens["instructor"], speed)  # re-arms when refused as not armed
    t0 = time.monotonic_ns()
    try:
        await asyncio.wait_for(driver.joined.wait(), 90)
        # a fresh operation site on a busy machine takes a while to link, arm and drive
        await watcher.until(lambda: watcher.moving_now(speed), 90, f"steady insertion at {speed} mm/s")
        await asyncio.sleep(1.0)  # steady driving at 30 Hz (the measuring window, not synchronisation)
        await watcher.until(lambda: watcher.moving_now(speed), 10, f"steady insertion at {speed} mm/s")
        assert sites.operation is not None
        pid = sites.operation.pid
        t_sig = time.monotonic_ns()
        os.kill(pid, sig)
        kinds = ("hold",) if sig == signal.SIGSTOP else ("link_stop", "hold")
        await watcher.until(
            lambda: any(e["kind"] in kinds and e["t_ns"] >= t_sig - 300_000_000 for e in watcher.events),
            5,
            f"a {'/'.join(kinds)} event",
        )
        n = len(watcher.frames)
        await watcher.until(lambda: len(watcher.frames) > n + 15, 5, "half a second of frames after the stop")
        # the stop of this fault: the first after the last command applied (a hold while driving, a stall of a
        # busy machine that the next command resumed, is counted, not taken for it)
        last_applied = max(a for _, _, a in watcher.frames if a > 0)
        ev = next(e for e in watcher.events if e["kind"] in kinds and e["t_ns"] >= last_applied)
        row = analyse(list(watcher.frames), ev, t_sig, driver.sent)
        row["holds_while_driving"] = sum(
            1 for e in watcher.events if e["kind"] == "hold" and t0 <= e["t_ns"] < last_applied
        )
        return row, driver.errors
    finally:
        if sig == signal.SIGSTOP:
            with contextlib.suppress(ProcessLookupError):
                os.kill(sites.operation.pid, signal.SIGCONT)  # type: ignore[union-attr]
        await driver.close()


def toward_middle(watcher: Watcher, speed: float) -> float:
    """Insert while the catheter is in the shallow half of the simple world's 0-201 mm range, else retract, so a
    trial never runs into an end of travel (where it would stop for another reason)."""
    depth = watcher.frames[-1][1] if watcher.frames else 15.0
    return speed if depth < 100.0 else -speed


async def run(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {"freeze (SIGSTOP): hold": [], "kill (SIGKILL): link drop": []}
    errors: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        sites = Sites(Path(tmp), 0, Path(args.log_dir) if args.log_dir else None, startup_s=180)
        try:
            sites.start_operation(components=False)
            watcher = Watcher(sites)
            await watcher.start()
            try:
                for case, sig in (
                    ("freeze (SIGSTOP): hold", signal.SIGSTOP),
                    ("kill (SIGKILL): link drop", signal.SIGKILL),
                ):
                    for _ in range(args.trials):
                        try:
                            r, e = await trial(sites, watcher, sig, toward_middle(watcher, args.speed))
                        except RuntimeError as exc:  # could not drive steadily (a busy machine): reported
                            r, e = {"stopped": False, "detail": f"not run: {exc}"}, {}
                        out[case].append(r)
                        errors = {k: errors.get(k, 0) + v for k, v in e.items()}
                        print(case, r, flush=True)
                        if sig == signal.SIGKILL:
                            sites.stop_operation()
                            sites.start_operation(components=False)
            finally:
                await watcher.close()
        finally:
            sites.stop()
    worst: dict[str, Any] = {}
    for case, rows in out.items():
        ok = [r for r in rows if r.get("stopped")]
        worst[case] = {
            "trials": len(rows),
            "stopped": len(ok),
            **{
                k: max(r[k] for r in ok) if ok else None
                for k in (
                    "stop_after_last_applied_ms",
                    "stop_after_last_sent_ms",
                    "at_rest_after_last_applied_ms",
                    "still_pair_end_after_last_applied_ms",
                    "coasting_mm",
                )
            },
            "holds_while_driving": sum(r.get("holds_while_driving", 0) for r in ok),
        }
    met = {
        "at_rest_within_150ms": all(
            w["stopped"] == w["trials"] and w["at_rest_after_last_applied_ms"] <= TARGET_REST_MS for w in worst.values()
        ),
        "coasting_within_1mm": all(
            w["stopped"] == w["trials"] and w["coasting_mm"] <= TARGET_COAST_MM for w in worst.values()
        ),
    }
    return {"speed_mm_s": args.speed, "trials": out, "worst": worst, "targets_met": met, "driver_errors": errors}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 trials of each")
    ap.add_argument("--trials", type=int, default=None, help="trials of each case (default 5)")
    ap.add_argument("--speed", type=float, default=10.0, help="insert speed, mm/s (default 10)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "stop.json"))
    ap.add_argument("--log-dir", default=None, help="keep the sites' output in this folder (default: discarded)")
    add_nice_argument(ap)
    args = ap.parse_args()
    args.trials = args.trials or (2 if args.quick else 5)
    niced = apply_nice(args.nice, args.nice_process_only)  # inherited by the sites
    load0 = os.getloadavg()
    r = asyncio.run(run(args))
    r |= {**niced, "load_average_start": load0, "load_average_end": os.getloadavg(), "cpus": os.cpu_count()}
    write_results(args.out, r, quick=args.quick)
    print(f"{'case':<28} {'stop ms':>8} {'at rest ms':>10} {'coasting mm':>11}   (worst trial; after the last command)")
    for case, w in r["worst"].items():
        print(
            f"{case:<28} {w['stop_after_last_applied_ms']!s:>8} {w['at_rest_after_last_applied_ms']!s:>10} "
            f"{w['coasting_mm']!s:>11}   ({w['stopped']} of {w['trials']} stopped)"
        )
    print(f"targets: {r['targets_met']}; load average {load0[0]:.1f}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
