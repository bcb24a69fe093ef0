"""Load, soak and fault benchmark of training sessions (issue 9).

Starts the surgery site and the operation site as two subprocesses on 127.0.0.1 (real uvicorn, the operation
site recording to SQLite), then from this process:

1. fan-out: 1 observer (the baseline) and then N observers (default 100) + 1 controller sending commands at
   30 Hz; per frame and observer, fan-out delay = received here - ``t_relayed_ns`` of the RELAY section.
   Linux's CLOCK_MONOTONIC is shared by all processes of one machine, so no clock sync is involved.
2. soak: the same load for ``--soak-s`` seconds (120 by default), sampling the operation site's resident
   memory every second; "flat" = the last quarter's median within 10 % (and 20 MB) of the second quarter's.
3. recording: every frame id any observer received is in the SQLite recording.
4. watchdog: the controller inserts at 30 Hz, then the operation site is killed (SIGKILL, the link is cut);
   the surgery site's stop event time minus the last command's send time must be <= 150 ms.

    .venv/bin/python bench/load.py [--quick] [--observers N] [--soak-s S]

Prints a table and writes bench/results/load.json. Loopback only; every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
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
from pathlib import Path
from typing import Any

import numpy as np
from websockets.asyncio.client import connect

from app.protocol.messages import CommandMsg, JoinMsg, dump_message
from app.protocol.telemetry import decode_telemetry

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "load.json"
TELECATH = [sys.executable, "-m", "app.cli"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def wait_http(url: str, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while True:
        try:
            with urllib.request.urlopen(url, timeout=1) as r:
                if json.loads(r.read()).get("link", "up") == "up":
                    return
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"{url} did not come up in {seconds} s")
        time.sleep(0.05)


class Sites:
    def __init__(self, tmp: Path) -> None:
        self.token = secrets.token_urlsafe(24)
        self.key = secrets.token_urlsafe(24)
        self.sp, self.op = free_port(), free_port()
        self.db = tmp / "load.sqlite"
        env = {**os.environ, "TELECATH_LINK_TOKEN": self.token, "TELECATH_INSTRUCTOR_KEY": self.key}
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env, "cwd": ROOT}
        self.surgery = subprocess.Popen(
            [*TELECATH, "surgery-site", "--source", "simple", "--port", str(self.sp)], **quiet
        )
        wait_http(f"http://127.0.0.1:{self.sp}/healthz", 30)
        self.operation = subprocess.Popen(
            [
                *TELECATH,
                "operation-site",
                "--surgery",
                f"ws://127.0.0.1:{self.sp}",
                "--port",
                str(self.op),
                "--db",
                str(self.db),
            ],
            **quiet,
        )
        wait_http(f"http://127.0.0.1:{self.op}/healthz", 30)
        req = urllib.request.Request(
            f"http://127.0.0.1:{self.op}/api/sessions",
            data=json.dumps({"name": "load"}).encode(),
            headers={"Content-Type": "application/json", "Authorization": f"Bearer {self.key}"},
            method="POST",
        )
        with urllib.request.urlopen(req, timeout=5) as r:
            body = json.loads(r.read())
        self.session_id = body["session_id"]
        self.tokens = {k: v.split("#join=")[1] for k, v in body["links"].items()}

    def stop(self) -> None:
        for p in (self.operation, self.surgery):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (self.operation, self.surgery):
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(10)
            if p.poll() is None:
                p.kill()


async def observer(url: str, token: str, stop: asyncio.Event, out: dict[str, Any]) -> None:
    async with connect(url, compression=None, max_size=None, open_timeout=30) as ws:
        await ws.send(dump_message(JoinMsg(token=token, name="observer")))
        while not stop.is_set():
            try:
                data = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            t = time.monotonic_ns()
            if isinstance(data, bytes) and data[1] == 1:
                f = decode_telemetry(data)
                if f.relay is not None and out["measure"]:
                    out["delays"].append((t - f.relay.t_relayed_ns) / 1e6)
                out["ids"].add(f.frame_id)


async def controller(url: str, token: str, stop: asyncio.Event, log: list[int], speed: float = 5.0) -> None:
    async with connect(url, compression=None, max_size=None) as ws:
        await ws.send(dump_message(JoinMsg(token=token, name="controller")))
        seq, sign = 0, 1.0
        t_flip = time.monotonic() + 2
        while not stop.is_set():
            seq += 1
            if time.monotonic() > t_flip:
                sign, t_flip = -sign, time.monotonic() + 2
            await ws.send(
                dump_message(
                    CommandMsg(seq=seq, insert_mm_s=sign * speed, rotate_deg_s=10.0, t_client_ns=time.monotonic_ns())
                )
            )
            log.append(time.monotonic_ns())
            await asyncio.sleep(1 / 30)


async def fanout(sites: Sites, n: int, seconds: float, memory: list[float] | None = None) -> dict[str, Any]:
    url = f"ws://127.0.0.1:{sites.op}/ws"
    stop = asyncio.Event()
    outs = [{"delays": [], "ids": set(), "measure": False} for _ in range(n)]
    tasks = [asyncio.create_task(observer(url, sites.tokens["observer"], stop, o)) for o in outs]
    sent: list[int] = []
    tasks.append(asyncio.create_task(controller(url, sites.tokens["instructor"], stop, sent)))
    await asyncio.sleep(2.0)  # everyone joined and streaming
    for o in outs:
        o["measure"] = True
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        if memory is not None:
            memory.append(rss_mb(sites.operation.pid))
        await asyncio.sleep(1.0)
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    d = np.concatenate([np.asarray(o["delays"]) for o in outs]) if outs else np.zeros(0)
    ids = set().union(*(o["ids"] for o in outs))
    return {
        "observers": n,
        "frames_per_observer": float(np.mean([len(o["delays"]) for o in outs])),
        "median_ms": float(np.median(d)),
        "p99_ms": float(np.percentile(d, 99)),
        "max_ms": float(d.max()),
        "ids": ids,
    }


async def watchdog(sites: Sites) -> dict[str, Any]:
    """Drive at 30 Hz, kill the operation site, time the surgery site's stop event from the last command."""
    surgery = await connect(
        f"ws://127.0.0.1:{sites.sp}/ws/telemetry",
        additional_headers={"Authorization": f"Bearer {sites.token}"},
        compression=None,
        max_size=None,
    )
    stop = asyncio.Event()
    sent: list[int] = []
    ctl = asyncio.create_task(controller(f"ws://127.0.0.1:{sites.op}/ws", sites.tokens["instructor"], stop, sent, 8))
    await asyncio.sleep(1.5)
    sites.operation.send_signal(signal.SIGKILL)
    t_kill = time.monotonic_ns()
    event: dict[str, Any] | None = None
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and event is None:
        data = await asyncio.wait_for(surgery.recv(), 5)
        if isinstance(data, str):
            m = json.loads(data)
            if m.get("type") == "event" and "stop" in m.get("kind", "") and m["t_ns"] >= t_kill - 200_000_000:
                event = m
    stop.set()
    ctl.cancel()
    with contextlib.suppress(BaseException):
        await ctl
    await surgery.close()
    if event is None:
        return {"stopped": False}
    last = max(t for t in sent if t <= event["t_ns"])
    return {
        "stopped": True,
        "stop_after_last_command_ms": (event["t_ns"] - last) / 1e6,
        "kind": event["kind"],
        "detail": event["detail"],
    }


async def run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        sites = Sites(Path(tmp))
        try:
            base = await fanout(sites, 1, args.measure_s)
            load = await fanout(sites, args.observers, args.measure_s)
            memory: list[float] = []
            soak = await fanout(sites, args.observers, args.soak_s, memory)
            db = sqlite3.connect(sites.db)
            recorded = {
                r[0] for r in db.execute("SELECT frame_id FROM telemetry WHERE session_id = ?", (sites.session_id,))
            }
            db.close()
            seen = base["ids"] | load["ids"] | soak["ids"]
            wd = await watchdog(sites)
        finally:
            sites.stop()
    q = max(1, len(memory) // 4)
    mem_early, mem_late = float(np.median(memory[q : 2 * q])), float(np.median(memory[-q:]))
    for r in (base, load, soak):
        r.pop("ids")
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
        },
        "recording": {"frames_seen_by_observers": len(seen), "missing_from_recording": len(seen - recorded)},
        "watchdog": wd,
        "ratio_p99_load_vs_baseline": load["p99_ms"] / max(base["p99_ms"], 1e-9),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="30 observers, 5 s measure, 20 s soak")
    ap.add_argument("--observers", type=int, default=None)
    ap.add_argument("--measure-s", type=float, default=None)
    ap.add_argument("--soak-s", type=float, default=None)
    args = ap.parse_args()
    args.observers = args.observers or (30 if args.quick else 100)
    args.measure_s = args.measure_s or (5.0 if args.quick else 15.0)
    args.soak_s = args.soak_s or (20.0 if args.quick else 120.0)
    r = asyncio.run(run(args))
    r["args"] = {"observers": args.observers, "measure_s": args.measure_s, "soak_s": args.soak_s, "quick": args.quick}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(r, indent=1))
    b, lo, s, w = r["baseline_1_observer"], r["load"], r["soak"], r["watchdog"]
    print(f"{'case':<28} {'observers':>9} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'frames/obs':>10}")
    for name, x in (("baseline", b), ("load (+1 controller)", lo), ("soak", s)):
        print(
            f"{name:<28} {x['observers']:>9} {x['median_ms']:>10.2f} {x['p99_ms']:>8.2f} {x['max_ms']:>8.1f} "
            f"{x['frames_per_observer']:>10.0f}"
        )
    print(f"p99 ratio load/baseline: {r['ratio_p99_load_vs_baseline']:.2f}")
    print(
        f"memory (RSS, operation site): {s['rss_mb_second_quarter']:.1f} MB -> {s['rss_mb_last_quarter']:.1f} MB "
        f"over {s['seconds']:.0f} s: {'flat' if s['flat'] else 'GROWING'}"
    )
    print(
        f"recording: {r['recording']['frames_seen_by_observers']} frames seen, "
        f"{r['recording']['missing_from_recording']} missing"
    )
    if w.get("stopped"):
        print(f"watchdog: stopped {w['stop_after_last_command_ms']:.0f} ms after the last command ({w['kind']})")
    else:
        print("watchdog: NO STOP seen after the link was cut")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
