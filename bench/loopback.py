"""Loopback delay benchmark: capture at the surgery site -> received by a client, through the operation site's
relay vs directly from the surgery site (the baseline, same run, same frames).

Starts ``telecath demo`` in a subprocess (both sites on 127.0.0.1, free ports), then in this process:
- a browser-like client on the operation site's ``/ws`` that syncs its clock to the operation site with
  ping/pong and computes, per frame, ``(t_received + offset_b) - (t_capture + relay.offset_ns)``: the
  same formula as the page (docs/protocol.md, section 6);
- a direct client on the surgery site's ``/ws/telemetry`` (link token) that syncs to the surgery site;
- a master handle sending insert/retract commands at 30 Hz through the operation site, so the catheter moves.
All three run on one machine, so the raw monotonic difference is also printed as a check of the clock maths.

Every client measures the same window, and every figure counts every frame (issue 21): once all clients are
ready (clock offset known, frames flowing) and ``WARMUP_S`` has passed, the window holds the frames the surgery
site captured in the next N seconds (their ids, from the direct client's capture times; the same ids for the
page), and the run goes on ``TAIL_S`` so its last frames can arrive. Each frame's figure is its age at display
(app/net/delay_stats.py, ``ages_at_display``): capture -> received, a frame replaced newest-wins counting as
shown when the next one arrived, with the client's clock-error bound added (the RELAY's and its own ping
offset's). The page's figure is its own readout (app/static/ages.js: capture -> drawn, every frame; no bound
added, the page keeps none per frame); frames of the window the page had not shown when the run ended are not
in it (``browser.ids_counted`` says how many are).

    .venv/bin/python bench/loopback.py [--quick] [--seconds N]

Prints a table and writes bench/results/loopback.json.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from results_io import write_results
from websockets.asyncio.client import ClientConnection, connect

from app.net.clock import ClockSync
from app.net.delay_stats import ages_at_display, capture_window_ids
from app.protocol.messages import CommandMsg, ControlMsg, JoinMsg, PingMsg, PongMsg, dump_message, parse_message
from app.protocol.telemetry import decode_telemetry

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "loopback.json"
WARMUP_S = 1.0  # the common window opens this long after every client is ready (the same rule as bench/delay.py)
TAIL_S = 0.5  # the run goes on this long after the window, so that its last frames can arrive


async def _pinger(ws: ClientConnection, pings: dict[int, int], stop: asyncio.Event) -> None:
    i = 0
    while not stop.is_set():
        i += 1
        pings[i] = time.monotonic_ns()
        await ws.send(dump_message(PingMsg(id=i, t0_ns=pings[i])))
        await asyncio.sleep(0.1 if i < 5 else 0.5)


async def _client(url: str, headers: dict[str, str], relayed: bool, stop: asyncio.Event, join: str | None) -> dict:
    """Every synced frame: ``[id, capture (surgery clock), capture and received on the server's timeline,
    received (this machine's raw clock), clock-error bound]``, ns."""
    clock = ClockSync()
    pings: dict[int, int] = {}
    frames: list[list[int]] = []
    async with connect(url, additional_headers=headers, compression=None) as ws:
        if join:
            await ws.send(dump_message(JoinMsg(token=join, name="bench-observer")))
        ping_task = asyncio.create_task(_pinger(ws, pings, stop))
        try:
            while not stop.is_set():
                try:
                    data = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                t = time.monotonic_ns()
                if isinstance(data, str):
                    msg = parse_message(data)
                    if isinstance(msg, PongMsg) and msg.id in pings:
                        clock.add_sample(pings.pop(msg.id), msg.t1_ns, msg.t2_ns, t)
                    continue
                f = decode_telemetry(data)
                if not clock.synced:
                    continue
                # clock.offset_ns = server minus this client.
                err = clock.error_ns or 0
                if relayed:
                    assert f.relay is not None
                    if f.relay.offset_error_ns < 0:
                        continue
                    cap_srv = f.t_capture_ns + f.relay.offset_ns
                    err += f.relay.offset_error_ns
                else:
                    cap_srv = f.t_capture_ns
                frames.append([f.frame_id, f.t_capture_ns, cap_srv, t + clock.offset_ns, t, err, len(data)])
                frames[-1].append(f.t_sent_ns - f.t_capture_ns)  # surgery site: capture -> tracked -> on the socket
        finally:
            ping_task.cancel()
    return {"frames": frames, "clock_error_ns": clock.error_ns}


def _every_frame(res: dict, ids: tuple[int, int], end_raw: int) -> dict[str, Any]:
    """The window's figures of one client, every frame: server-timeline ages with the clock bound added
    (``est``), raw same-machine ages (``raw``), the surgery site's own share, and the counts."""
    fr = [r for r in res["frames"] if ids[0] - 1 <= r[0] <= ids[1] + 1] or res["frames"]
    est = ages_at_display({r[0]: r[2] for r in fr}, [(r[0], r[3]) for r in fr], first_id=ids[0], last_id=ids[1])
    raw = ages_at_display(
        {r[0]: r[1] for r in fr}, [(r[0], r[4]) for r in fr], first_id=ids[0], last_id=ids[1], censor_at_ns=end_raw
    )
    err = {r[0]: r[5] for r in fr}
    inside = [r for r in fr if ids[0] <= r[0] <= ids[1]]
    return {
        "est_ns": [int(a.t_shown_ns - a.t_capture_ns + err.get(a.shown_by or -1, 0)) for a in est.ages],
        "raw_ns": [a.t_shown_ns - a.t_capture_ns for a in raw.ages],
        "proc_ns": [r[7] for r in inside],
        "sizes": [r[6] for r in inside],
        "frames_received": len(inside),
        "frames_produced": ids[1] - ids[0] + 1,  # frame ids the surgery site made in the window
        "not_shown": raw.not_shown,
        "clock_error_ns": res["clock_error_ns"],
    }


async def _browser(url: str, stop: asyncio.Event, ready: asyncio.Event) -> dict:
    """Debian Chromium on the page itself: the ages at display the page computes (telecath.ageLog)."""
    from playwright.async_api import async_playwright

    args = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
            # as bench/delay.py: an operation-site page is the foreground task of its machine
            "--disable-renderer-backgrounding", "--disable-background-timer-throttling",
            "--disable-backgrounding-occluded-windows"]  # fmt: skip
    async with async_playwright() as pw:
        browser = await pw.chromium.launch(executable_path="/usr/bin/chromium", args=args)
        try:
            page = await browser.new_page()
            await page.goto(url)
            await page.wait_for_function("() => window.telecath && telecath.delayMs !== null", timeout=30_000)
            ready.set()
            await stop.wait()
            log = await page.evaluate("() => telecath.ageLog.slice()")
            counters = await page.evaluate("() => ({frames: telecath.framesReceived, drawn: telecath.framesDrawn})")
            size = await page.evaluate("() => telecath.lastFrameSize")
        finally:
            await browser.close()
    return {"log": log, "size": size, "counters": counters}


async def _driver(url: str, stop: asyncio.Event, join: str | None, joined: asyncio.Event) -> int:
    sent = 0
    async with connect(url, compression=None) as ws:
        if join:
            await ws.send(dump_message(JoinMsg(token=join, name="bench-driver")))
            await ws.send(dump_message(ControlMsg(action="arm")))  # the manipulator starts disarmed
        joined.set()
        while not stop.is_set():
            direction = 1.0 if (sent // 60) % 2 == 0 else -1.0  # 2 s in, 2 s out
            sent += 1
            await ws.send(
                dump_message(
                    CommandMsg(
                        seq=sent, insert_mm_s=8.0 * direction, rotate_deg_s=30.0, t_client_ns=time.monotonic_ns()
                    )
                )
            )
            await asyncio.sleep(1 / 30)
            while True:  # drain what the operation site sends us, without measuring
                try:
                    await asyncio.wait_for(ws.recv(), 0.0001)
                except TimeoutError:
                    break
    return sent


def _stats(values_ns: list[int]) -> dict[str, float]:
    a = np.asarray(values_ns, dtype=np.float64) / 1e6
    return {
        "n": int(a.size),
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


async def _run(
    seconds: float, env: dict[str, str], source: str, with_browser: bool, demo_args: list[str]
) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "app.cli", "demo", "--surgery-port", "0", "--operation-port", "0", "--source", source]
    proc = subprocess.Popen(
        cmd + demo_args,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=ROOT,
    )
    try:
        surgery = operation = None
        invitations: dict[str, str] = {}
        deadline = time.monotonic() + 30
        assert proc.stdout is not None
        while True:  # the "instructor: URL" line comes last
            line = await asyncio.to_thread(proc.stdout.readline)
            if not line or time.monotonic() > deadline:
                raise RuntimeError("telecath demo did not start")
            m = re.search(r"surgery site (ws://\S+), operation site (ws://\S+)", line)
            if m:
                surgery, operation = m.group(1), m.group(2)
            if inv := re.search(r"(\w+) invitation: \S+#join=(\S+)", line):
                invitations[inv.group(1)] = inv.group(2)
            if line.startswith("instructor: "):
                if tok := re.search(r"#join=(\S+)", line):
                    invitations["instructor"] = tok.group(1)
                break
        assert surgery is not None and operation is not None
        # Keep reading the demo's output: a full pipe would block its logging, and with it the sites.
        threading.Thread(target=proc.stdout.read, name="demo-output", daemon=True).start()
        stop = asyncio.Event()
        joined = asyncio.Event()
        ready = asyncio.Event()
        token = env["TELECATH_LINK_TOKEN"]
        # The driver joins first (as the instructor it holds control); the measuring client observes.
        driver = asyncio.create_task(_driver(operation, stop, invitations.get("instructor"), joined))
        await joined.wait()
        tasks = [
            asyncio.create_task(_client(operation, {}, True, stop, invitations.get("observer"))),
            asyncio.create_task(
                _client(surgery + "/ws/telemetry", {"Authorization": f"Bearer {token}"}, False, stop, None)
            ),
            driver,
        ]
        if with_browser:
            page_url = operation.replace("ws://", "http://").removesuffix("/ws") + "/"
            if "observer" in invitations:
                page_url += "#join=" + invitations["observer"]
            tasks.append(asyncio.create_task(_browser(page_url, stop, ready)))
        else:
            ready.set()
        await asyncio.wait_for(ready.wait(), 60)  # everyone measures over the same window
        await asyncio.sleep(WARMUP_S)
        window = (time.monotonic_ns(), time.monotonic_ns() + int(seconds * 1e9))  # capture times, surgery clock
        await asyncio.sleep(seconds + TAIL_S)
        end_raw = time.monotonic_ns()
        stop.set()
        relayed, direct, commands, *page = await asyncio.gather(*tasks)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    # the window's frame ids, from the direct client's capture times (it sees every frame the surgery site sends it)
    ids = capture_window_ids({r[0]: r[1] for r in direct["frames"] + relayed["frames"]}, *window)
    if ids is None:
        raise RuntimeError("no frame was captured in the measuring window")
    browser = page[0] if page else None
    if browser is not None:
        browser["est_ns"] = [int(age * 1e6) for i, age, _ in browser["log"] if ids[0] <= i <= ids[1]]
        browser["ids_counted"] = sum(ids[0] <= i <= ids[1] for i, _, _ in browser["log"])
        browser["drawn"] = sum(d for i, _, d in browser["log"] if ids[0] <= i <= ids[1])
        del browser["log"]
    return {
        "relayed": _every_frame(relayed, ids, end_raw),
        "direct": _every_frame(direct, ids, end_raw),
        "commands": commands,
        "browser": browser,
        "window_ids": list(ids),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="5 s instead of 30 s")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--demo-args", default="", help="extra 'telecath demo' flags, e.g. \"--no-3d --wiimote none\"")
    ap.add_argument("--no-browser", action="store_true", help="skip the Chromium page client")
    ap.add_argument("--source", default="simple", help="surgery-site source (simple = the 2D phantom, sim = simulator)")
    args = ap.parse_args()
    seconds = args.seconds or (5.0 if args.quick else 30.0)
    env = {**os.environ, "TELECATH_LINK_TOKEN": secrets.token_urlsafe(24), "PYTHONUNBUFFERED": "1"}
    out = asyncio.run(_run(seconds, env, args.source, not args.no_browser, args.demo_args.split()))
    rows = {}
    if out["browser"] is not None and out["browser"]["est_ns"]:
        rows["Chromium page (its own readout: capture -> drawn, every frame)"] = _stats(out["browser"]["est_ns"])
    rows |= {
        "relayed (operation /ws, RELAY + ping offsets)": _stats(out["relayed"]["est_ns"]),
        "relayed, raw same-machine clock": _stats(out["relayed"]["raw_ns"]),
        "direct (surgery /ws/telemetry, baseline)": _stats(out["direct"]["est_ns"]),
        "direct, raw same-machine clock": _stats(out["direct"]["raw_ns"]),
        "surgery site only: capture -> sent (processing)": _stats(out["direct"]["proc_ns"]),
    }
    base = rows["direct (surgery /ws/telemetry, baseline)"]
    rel = rows["relayed (operation /ws, RELAY + ping offsets)"]
    sizes_rel = sorted(set(out["relayed"]["sizes"]))
    sizes_dir = sorted(set(out["direct"]["sizes"]))
    print(
        f"loopback delay, capture -> client received, source {args.source}, {seconds:.0f} s at 30 fps, "
        f"{out['commands']} commands sent, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    print("every frame of one common window: age at display (+ clock-error bound), replaced frames included")
    print(f"{'path':52s} {'n':>5s} {'median ms':>10s} {'p99 ms':>8s} {'max ms':>8s}")
    for name, r in rows.items():
        print(f"{name:52s} {r['n']:5d} {r['median_ms']:10.2f} {r['p99_ms']:8.2f} {r['max_ms']:8.2f}")
    ratio_med = rel["median_ms"] / base["median_ms"] if base["median_ms"] > 0 else float("nan")
    ratio_p99 = rel["p99_ms"] / base["p99_ms"] if base["p99_ms"] > 0 else float("nan")
    print(f"relay hop: median x{ratio_med:.2f}, p99 x{ratio_p99:.2f} of the direct baseline")
    print(f"frame bytes: direct {sizes_dir}, relayed {sizes_rel} (RELAY section adds 35)")
    for name in ("direct", "relayed"):
        got, made = out[name]["frames_received"], out[name]["frames_produced"]
        print(f"{name}: received {got} of the {made} frames produced in the window (newest-wins skips the rest)")
    result = {
        "benchmark": "loopback",
        "seconds": seconds,
        "warmup_s": WARMUP_S,
        "tail_s": TAIL_S,
        "window_ids": out["window_ids"],
        "figure": "age at display of every frame captured in one common window, + clock-error bound",
        "source": args.source,
        "demo_args": args.demo_args,
        "load_average_1min": os.getloadavg()[0],
        "fps": 30,
        "commands_sent": out["commands"],
        "rows": rows,
        "ratio_relayed_over_direct": {"median": ratio_med, "p99": ratio_p99},
        "frame_bytes": {"direct": sizes_dir, "relayed": sizes_rel},
        "frames": {
            k: {
                "received": out[k]["frames_received"],
                "produced": out[k]["frames_produced"],
                "not_shown": out[k]["not_shown"],
            }
            for k in ("direct", "relayed")
        },
        "browser": {k: v for k, v in (out["browser"] or {}).items() if k != "est_ns"},
        "clock_error_ns": {"relayed": out["relayed"]["clock_error_ns"], "direct": out["direct"]["clock_error_ns"]},
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    write_results(RESULTS, result, quick=args.quick)
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
