"""Broker mode vs the direct link (issue 19): capture -> browser-received delay through NATS, in one run.

Two phases on this machine, one after the other, the same load each:

- **direct** (the baseline): a surgery site (``--source simple``, 30 Hz) and ``--relays`` operation sites
  (default 4) linked to it directly, each with ``--browsers`` simulated browsers (default 50, observers), plus
  one extra relay with no browser;
- **broker**: a nats-server (:class:`app.broker.server.BrokerServer`, monitoring on loopback), a surgery site
  publishing rig ``bench`` and the same operation sites, the extra one included, joined through the broker. The
  extra relay's CPU is the per-relay cost; the difference to a relay with browsers is the per-browser cost. Both
  phases have it, so they differ only in the link (until 2026-12-24 only the broker phase had it: one more
  process waking with every frame on a 2-core machine).

Every process runs at the bench's own nice value (``--nice``, in an autogroup of its own: bench/cli_common.py),
inherited once (until 2026-12-24 the sites and browsers added ``--nice`` again, -20 with ``--nice -10``, while
nats-server stayed at -10: the broker's hop waited behind them).

Each simulated browser (worker processes, ``--procs``; bench/observer.py) keeps, for every telemetry frame it
receives inside the measuring window, ``received - t_capture_ns`` (CLOCK_MONOTONIC is shared by the processes of
one machine: no clock sync is involved), the frame id and its four stages: capture -> sent (the surgery site),
sent -> received (the link: a WebSocket, or NATS), received -> relayed and relayed -> browser (the operation
site and the browser), each with its median, p99 and mean over the slowest 1 % of frames. "delivered" = frames
received / frames the surgery site captured in the window (every frame a browser missed, replaced newest-wins or
lost, counts as missed). CPU seconds of every process over the window come from /proc; the broker's bytes and
messages from its /varz.

    .venv/bin/python bench/broker.py [--quick] [--relays N] [--browsers M] [--measure-s S] [--procs P] [--nice N]

Writes bench/results/broker.json. Loopback only; every wait is bounded.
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
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
from cli_common import add_nice_argument, apply_nice
from load import cpu_s, free_port, wait_http
from observer import Stamps, observe
from results_io import write_results

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.broker.server import BrokerServer  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "broker.json"  # broker_quick.json with --quick
TELECATH = [sys.executable, "-m", "app.cli"]
RIG = "bench"
STARTUP_S = 300  # a site starting on a 2-core machine at load 30 (other helpers' benches) took over 120 s
TARGET_MEDIAN_EXTRA_MS = 1.0
TARGET_P99_EXTRA_MS = 5.0


# ---- simulated browsers (worker processes) ----------------------------------------------------------------------
SEGMENTS = ("capture_to_sent", "sent_to_received", "received_to_relayed", "relayed_to_browser")


def _keep(window: Any, out: dict[str, Any]) -> Any:
    """The bookkeeping of one browser (bench/observer.py calls it): the whole delay and its four stages."""

    def on_frame(s: Stamps, t: int) -> None:
        out["seen"] = True
        if t >= window[0]:
            out["delay"].append((t - s.t_capture_ns) / 1e6)
            out["fid"].append(s.frame_id)
            out["stages"].append(
                (
                    s.t_sent_ns - s.t_capture_ns,
                    s.t_received_ns - s.t_sent_ns,
                    s.t_relayed_ns - s.t_received_ns,
                    t - s.t_relayed_ns,
                )
            )

    return on_frame


async def _browsers(urls: list[tuple[str, str]], window: Any, q: Any) -> dict[str, Any]:
    outs: list[dict[str, Any]] = [{"delay": [], "fid": [], "stages": [], "seen": False} for _ in urls]
    tasks = [
        asyncio.create_task(observe(u, t, window, _keep(window, o), 90)) for (u, t), o in zip(urls, outs, strict=True)
    ]
    deadline = time.monotonic() + 120
    while not all(o["seen"] for o in outs) and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    q.put(("ready", sum(bool(o["seen"]) for o in outs)))
    results = await asyncio.gather(*tasks, return_exceptions=True)
    return {
        "delay": [d for o in outs for d in o["delay"]],
        "stages": [st for o in outs for st in o["stages"]],
        "frames": [len(o["fid"]) for o in outs],
        "fid_min": min((min(o["fid"]) for o in outs if o["fid"]), default=-1),
        "fid_max": max((max(o["fid"]) for o in outs if o["fid"]), default=-1),
        "errors": [repr(r) for r in results if isinstance(r, BaseException)][:3],
    }


def _browser_proc(urls: list[tuple[str, str]], window: Any, q: Any) -> None:
    try:
        q.put(("done", asyncio.run(_browsers(urls, window, q))))
    except BaseException as exc:
        q.put(("failed", repr(exc)))


# ---- sites --------------------------------------------------------------------------------------------------------
class Phase:
    """One surgery site and its relays as subprocesses (direct, or through ``broker``)."""

    def __init__(self, tmp: Path, relays: int, broker: BrokerServer | None) -> None:
        self.tmp, self.broker = tmp, broker
        self.key = secrets.token_urlsafe(24)
        self.env = {
            **os.environ,
            "TELECATH_LINK_TOKEN": secrets.token_urlsafe(24),
            "TELECATH_INSTRUCTOR_KEY": self.key,
            "TELECATH_JOIN_BURST": "100000",
        }
        self.procs: list[subprocess.Popen[bytes]] = []
        self.sp = free_port()
        extra: list[str] = []
        if broker is not None:
            extra = ["--broker", broker.url, "--rig", RIG, "--broker-credentials", str(broker.credentials("surgery"))]
        self.relays: list[tuple[subprocess.Popen[bytes], int, str]] = []  # process, port, observer token
        try:
            self._start(relays, broker, extra)
        except BaseException:
            self.stop()  # never leave a site running behind a failed start
            raise

    def _start(self, relays: int, broker: BrokerServer | None, extra: list[str]) -> None:
        self.surgery = self._spawn("surgery-site", "--source", "simple", "--fps", "30", "--port", str(self.sp), *extra)
        wait_http(f"http://127.0.0.1:{self.sp}/healthz", STARTUP_S)
        for i in range(relays + 1):  # the last one: no browser
            port = free_port()
            if broker is None:
                link = ["--surgery", f"ws://127.0.0.1:{self.sp}"]
            else:
                link = [
                    "--broker",
                    broker.url,
                    "--rig",
                    RIG,
                    "--site-name",
                    f"relay{i}",
                    "--broker-credentials",
                    str(broker.credentials("operation" if i == 0 else "viewer")),
                ]
            p = self._spawn("operation-site", "--port", str(port), "--no-3d", "--wiimote", "none", *link)
            wait_http(f"http://127.0.0.1:{port}/healthz", STARTUP_S)
            self.relays.append((p, port, self._session(port)))

    def _spawn(self, *argv: str) -> subprocess.Popen[bytes]:
        log = (self.tmp / f"{argv[0]}-{len(self.procs)}.log").open("wb")
        p = subprocess.Popen([*TELECATH, *argv], stdout=log, stderr=subprocess.STDOUT, env=self.env, cwd=ROOT)
        log.close()
        self.procs.append(p)
        return p

    def _session(self, port: int) -> str:
        req = urllib.request.Request(
            f"http://127.0.0.1:{port}/api/sessions",
            data=json.dumps({"name": "bench"}).encode(),
            headers={"Content-Type": "application/json", "Authorization": f"Bearer {self.key}"},
            method="POST",
        )
        with urllib.request.urlopen(req, timeout=30) as r:
            body = json.loads(r.read())
        return str(body["links"]["observer"].split("#join=")[1])

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(20)
            if p.poll() is None:
                p.kill()
                p.wait(5)


def _varz(port: int) -> dict[str, Any]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/varz", timeout=5) as r:
        return json.loads(r.read())  # type: ignore[no-any-return]


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"median_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
    return {"median_ms": float(np.median(x)), "p99_ms": float(np.percentile(x, 99)), "max_ms": float(x.max())}


def _stages(delay: np.ndarray, stages: np.ndarray) -> dict[str, dict[str, float]]:
    """Each stage's median and p99, and its mean over the slowest 1 % of frames (``tail_mean_ms``: what the
    frames that make the p99 spent where; the four means add up to their mean delay)."""
    if delay.size == 0:
        return {}
    tail = delay >= np.percentile(delay, 99)
    return {
        name: {
            "median_ms": float(np.median(stages[:, i])),
            "p99_ms": float(np.percentile(stages[:, i], 99)),
            "tail_mean_ms": float(stages[tail, i].mean()),
        }
        for i, name in enumerate(SEGMENTS)
    }


async def measure(phase: Phase, browsers: int, seconds: float, procs: int, http_port: int | None) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    window = ctx.Array("q", [2**62, 2**62], lock=False)
    # The last relay has no browser: its CPU is the per-relay cost.
    active = phase.relays[:-1]
    urls = [(f"ws://127.0.0.1:{port}/ws", tok) for _, port, tok in active for _ in range(browsers)]
    chunks = [urls[i::procs] for i in range(procs)]
    workers = [ctx.Process(target=_browser_proc, args=(c, window, q)) for c in chunks if c]
    for w in workers:
        w.start()
    ready = 0
    for _ in workers:
        kind, n = await asyncio.to_thread(q.get, True, 180)
        assert kind == "ready", n
        ready += n
    await asyncio.sleep(2.0)  # everyone streams: settle, then measure
    pids = {"surgery": phase.surgery.pid, **{f"relay{i}": p.pid for i, (p, _, _) in enumerate(phase.relays)}}
    if phase.broker is not None and phase.broker.proc is not None:
        pids["nats-server"] = phase.broker.proc.pid
    cpu0 = {k: cpu_s(v) for k, v in pids.items()}
    varz0 = _varz(http_port) if http_port else None
    t0 = time.monotonic_ns()
    window[0], window[1] = t0, t0 + int(seconds * 1e9)
    await asyncio.sleep(seconds)
    cpu1 = {k: cpu_s(v) for k, v in pids.items()}
    varz1 = _varz(http_port) if http_port else None
    results = []
    for _ in workers:
        kind, r = await asyncio.to_thread(q.get, True, 120)
        if kind != "done":
            raise RuntimeError(f"a browser worker failed: {r}")
        results.append(r)
    for w in workers:
        w.join(30)
    delay = np.asarray([d for r in results for d in r["delay"]], np.float64)
    stages = np.asarray([st for r in results for st in r["stages"]], np.float64).reshape(-1, len(SEGMENTS)) / 1e6
    fid_min = min(r["fid_min"] for r in results if r["fid_min"] >= 0)
    fid_max = max(r["fid_max"] for r in results)
    captured = fid_max - fid_min + 1
    frames = [f for r in results for f in r["frames"]]
    out: dict[str, Any] = {
        "browsers": len(urls),
        "browsers_ready": ready,
        "relays_with_browsers": len(active),
        **_stats(delay),
        "stages": _stages(delay, stages),
        "frames_captured": int(captured),
        "delivered_min": float(min(frames) / captured) if frames else 0.0,
        "delivered_mean": float(np.mean(frames) / captured) if frames else 0.0,
        "cpu_pct": {k: round(100 * (cpu1[k] - cpu0[k]) / seconds, 1) for k in pids},
        "errors": [e for r in results for e in r["errors"]][:3],
    }
    if varz0 and varz1:
        out["nats"] = {
            "in_msgs_s": (varz1["in_msgs"] - varz0["in_msgs"]) / seconds,
            "out_msgs_s": (varz1["out_msgs"] - varz0["out_msgs"]) / seconds,
            "in_bytes_s": (varz1["in_bytes"] - varz0["in_bytes"]) / seconds,
            "out_bytes_s": (varz1["out_bytes"] - varz0["out_bytes"]) / seconds,
            "slow_consumers": varz1.get("slow_consumers", 0),
        }
    return out


async def run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="telecath-bench-broker-") as tmp_s:
        tmp = Path(tmp_s)
        results: dict[str, Any] = {
            "relays": args.relays,
            "browsers_per_relay": args.browsers,
            "fps": 30,
            "measure_s": args.measure_s,
        }
        direct = Phase(tmp, args.relays, None)
        try:
            results["direct"] = await measure(direct, args.browsers, args.measure_s, args.procs, None)
        finally:
            direct.stop()
        http_port = free_port()
        broker = BrokerServer(tmp / "broker", port=0, http_port=http_port).start()
        try:
            via = Phase(tmp, args.relays, broker)
            try:
                results["broker"] = await measure(via, args.browsers, args.measure_s, args.procs, http_port)
            finally:
                via.stop()
        finally:
            broker.stop()
    d, b = results["direct"], results["broker"]
    cpu = b["cpu_pct"]
    idle = cpu[f"relay{args.relays}"]
    loaded = [cpu[f"relay{i}"] for i in range(args.relays)]
    results["extra_median_ms"] = b["median_ms"] - d["median_ms"]
    results["extra_p99_ms"] = b["p99_ms"] - d["p99_ms"]
    results["per_relay_cpu_pct"] = idle
    results["per_browser_cpu_pct"] = (float(np.mean(loaded)) - idle) / max(1, args.browsers)
    results["direct_per_relay_cpu_pct"] = d["cpu_pct"][f"relay{args.relays}"]  # the same relay linked directly
    if "nats" in b:
        results["frame_bytes"] = b["nats"]["in_bytes_s"] / max(1.0, b["nats"]["in_msgs_s"])
    for m in (d, b):  # a starved surgery site captures fewer than 30 frames/s: then the run measures the machine
        m["capture_hz"] = m["frames_captured"] / args.measure_s
    results["targets"] = {
        "median_within_1ms": results["extra_median_ms"] <= TARGET_MEDIAN_EXTRA_MS,
        "p99_within_5ms": results["extra_p99_ms"] <= TARGET_P99_EXTRA_MS,
        # no frame lost beyond what the direct link's newest-wins drops cost in the same run (1 point of slack)
        "delivered_not_worse": b["delivered_mean"] >= d["delivered_mean"] - 0.01,
    }
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 relays x 10 browsers, 10 s")
    ap.add_argument("--relays", type=int, default=4)
    ap.add_argument("--browsers", type=int, default=None, help="per relay (default 50; 10 with --quick)")
    ap.add_argument("--measure-s", type=float, default=None, help="window (default 20 s; 10 with --quick)")
    ap.add_argument("--procs", type=int, default=4, help="browser worker processes (default 4)")
    add_nice_argument(ap, "the bench, the broker, the sites and the browsers")
    args = ap.parse_args()
    args.browsers = args.browsers or (10 if args.quick else 50)
    args.measure_s = args.measure_s or (10.0 if args.quick else 20.0)
    # In an autogroup of its own at that nice value (bench/cli_common.py): a process nice value alone ranks only
    # this session's processes against each other, not against the other jobs of a shared machine.
    niced = apply_nice(args.nice, args.nice_process_only)  # inherited by nats-server, the sites, the browsers
    r = asyncio.run(run(args))
    r["autogroup"] = niced["autogroup"]
    for mode in ("direct", "broker"):
        m = r[mode]
        print(
            f"{mode:7s} {m['browsers']:4d} browsers: median {m['median_ms']:.2f} ms, p99 {m['p99_ms']:.2f} ms, "
            f"delivered >= {100 * m['delivered_min']:.1f} % (mean {100 * m['delivered_mean']:.1f} %), "
            f"cpu {m['cpu_pct']}"
        )
        for name, st in m["stages"].items():
            print(
                f"        {name:20s} median {st['median_ms']:6.2f} p99 {st['p99_ms']:6.2f} "
                f"slowest-1%-mean {st['tail_mean_ms']:6.2f} ms"
            )
    print(
        f"broker - direct: median {r['extra_median_ms']:+.2f} ms, p99 {r['extra_p99_ms']:+.2f} ms; "
        f"per relay {r['per_relay_cpu_pct']:.1f} % CPU, per browser {r['per_browser_cpu_pct']:.2f} % CPU"
    )
    out = RESULTS.with_name("broker_quick.json") if args.quick else RESULTS
    print(f"wrote {write_results(out, r, quick=args.quick)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
