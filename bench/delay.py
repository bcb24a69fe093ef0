"""Delay benchmark (issues 8, 21): where the milliseconds go, on loopback, with the real servers.

    .venv/bin/python bench/delay.py [--quick]

Every figure is the **age at display of every captured frame** (app/net/delay_stats.py, ``ages_at_display``): a
frame replaced newest-wins, skipped by the page or lost on the way counts as shown when the next frame is drawn
(what the trainee sees), a frame nothing showed by the end of the run counts as at least that old; each age has the
clock-error bound of the draw that showed it added (the sites' RELAY bound plus the browser's own; on the poor link
the browser's own only, the RELAY's reported apart: over a 150 ms round trip it is ~75 ms whatever the true error,
and the probes it is compared with run on one clock). The figure over the frames drawn only (``survivors_ms``, what
this benchmark reported before) is kept beside it, with the drop counts per stage. Start-up is left out the same
way for every client: a frame counts when it was captured in the measuring window, which opens ``WARMUP_S`` after
the client has its clock offset and frames flow, and lasts the part's seconds; the run goes on ``TAIL_S`` so that
the window's last frames can be shown.

Two surgery-site configurations, named in the results: ``default`` (what ``telecath surgery-site`` runs: the
simulator, the paper's tracker, stereo 3D every 2nd frame) and ``simple-2d`` (the cheap 2D world, stereo off:
the software's own share). Targets are gated on ``default``.

1. Software-added feedback delay at 30 fps, transparent link (configured link delay 0): capture -> drawn,
   (a) in headless Chromium on the real chart page (drawn = the canvas holds the frame, reported by the page),
   (b) with a WebSocket client standing in for the browser (drawn = received; no display wait), syncing its
   clock with ping/pong like the page (the same offset maths and error bound).
   Target: median <= 3 ms, p99 <= 10 ms.
2. Bytes per frame: coordinates (telemetry frames as the operation site relays them) vs images (JPEG q90 of
   the simulator's front camera, binary kind 2). Target: >= 100x smaller.
3. Poor link (preset ``poor-link``), the real servers (``default``) in both feedback modes: coordinates and
   image mode (the surgery site streams JPEG frames of the simulator's front camera, the paper's baseline,
   switched on by an instructor's ``feedback_mode`` message), against the link's own delay for tiny probes
   sent newest-wins through a proxy of their own in the same run (the baseline; a probe skipped because the
   previous one is still queued counts as shown when the next arrives). Target: coordinates p99 <= link p99
   + 10 ms while image mode's delay grows.
4. Clock offset error bound on loopback (operation site <- surgery site; the stand-in browser and Chromium
   <- operation site). Target: <= 1 ms (p99 over the frames for the browsers).

Writes bench/results/delay.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from results_io import write_results  # noqa: E402  (bench/results_io.py; this folder is on sys.path)
from websockets.asyncio.client import connect  # noqa: E402

from app.net.clock import ClockSync  # noqa: E402
from app.net.delay_stats import ages_at_display, capture_window_ids  # noqa: E402
from app.net.jpeg_feedback import image_frames_for_capture  # noqa: E402
from app.net.presets import preset  # noqa: E402
from app.netlab.dashboard import DelayMonitor, ImpairmentComponent  # noqa: E402
from app.netlab.impairment import ImpairmentProxy  # noqa: E402
from app.operation_site.server import create_app as create_operation_app  # noqa: E402
from app.operation_site.settings import OperationSettings  # noqa: E402
from app.protocol.image_frame import KIND_IMAGE, decode_image_frame  # noqa: E402
from app.protocol.messages import DrawnMsg, FeedbackModeMsg, PingMsg, PongMsg, dump_message, parse_message  # noqa: E402
from app.protocol.telemetry import decode_telemetry  # noqa: E402
from app.serving import QuietServer, bound_port, make_config  # noqa: E402
from app.surgery_site.server import create_app as create_surgery_app  # noqa: E402
from app.surgery_site.settings import SurgerySettings  # noqa: E402
from app.surgery_site.world import make_reconstructor, make_tracker, make_world  # noqa: E402

TOKEN = "bench-link-token-0123456789"
WARMUP_S = 1.0  # the measuring window opens this long after a client has its clock offset and frames flow
TAIL_S = 0.5  # the run goes on this long after the window, so its last frames can be shown
#: The surgery-site configurations measured (``SurgerySettings`` fields beyond the link and 30 fps).
CONFIGS: dict[str, dict[str, Any]] = {
    # what `telecath surgery-site` runs with no options: the simulator, stereo 3D every 2nd frame
    "default": {"source": "sim", "tracker": "auto", "use_stereo": True, "stereo_every": 2},
    # the cheap 2D world with stereo off: the software's own share, not the renderer's or the stereo's
    "simple-2d": {"source": "simple", "tracker": "paper", "use_stereo": False},
}
CONFIG_LABELS = {
    "default": "default: simulator, stereo 3D every 2nd frame",
    "simple-2d": "simple 2D world, stereo off",
}
CHROMIUM_ARGS = [
    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
    # An operation-site page is the foreground task of its machine: do not let Chromium deprioritise it.
    "--disable-renderer-backgrounding", "--disable-background-timer-throttling",
    "--disable-backgrounding-occluded-windows",
]  # fmt: skip


def q(values: list[float], p: float) -> float:
    s = sorted(values)
    if not s:
        return float("nan")
    k = (len(s) - 1) * p / 100
    lo = int(k)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def stats(values: list[float]) -> dict[str, float]:
    return {"n": len(values), "median": round(q(values, 50), 3), "p99": round(q(values, 99), 3),
            "max": round(max(values), 3) if values else float("nan")}  # fmt: skip


class Served:
    def __init__(self, app: Any) -> None:
        self.app = app
        self.server = QuietServer(make_config(app, "127.0.0.1", 0))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("server did not start")
            time.sleep(0.01)
        self.port = bound_port(self.server)
        self.join_token: str | None = None
        self.instructor_token: str | None = None
        self.join_url = ""

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)


def wait_for(pred: Callable[[], Any], seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not pred():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.01)


class SurgeryProcess:
    """The surgery site in its own process (as in reality: no GIL shared with the operation site)."""

    def __init__(self, config: str = "default") -> None:
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--role", "surgery", "--config", config],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("PORT "):
            raise RuntimeError(f"surgery site did not start: {line!r}")
        self.port = int(line.split()[1])

    def stop(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()  # the child exits when its stdin closes
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def serve_surgery(config: str) -> int:
    settings = SurgerySettings(link_token=TOKEN, port=0, fps=30.0, **CONFIGS[config])
    world = make_world(settings)
    app = create_surgery_app(
        settings, world, make_tracker(settings, world), reconstructor=make_reconstructor(settings, world)
    )
    served = Served(app)
    print(f"PORT {served.port}", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    served.stop()
    return 0


def standin_process(
    port: int, seconds: float, token: str | None, report: bool, mode: str = "coordinates"
) -> dict[str, Any]:
    """Run the stand-in browser in its own process (no GIL shared with the operation site). ``mode="images"``
    switches the session to image feedback first (``token`` must then be an instructor's)."""
    argv = [sys.executable, __file__, "--role", "standin", "--port", str(port), "--seconds", str(seconds)]
    argv += ["--mode", mode]
    if token is not None:
        argv += ["--token", token]
    if not report:
        argv.append("--no-report")
    done = subprocess.run(argv, capture_output=True, text=True, timeout=seconds + 60, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def start_sites(
    link: str | None, config: str = "default"
) -> tuple[SurgeryProcess, Served, DelayMonitor, ImpairmentProxy | None]:
    """Both sites (the surgery site in its own process), with ``op.join_token`` (a trainee's) and
    ``op.instructor_token`` for the stand-in browser."""
    surgery = SurgeryProcess(config)
    proxy = None
    components: list[Any] = []
    url = f"ws://127.0.0.1:{surgery.port}"
    if link is not None:
        proxy = ImpairmentProxy("127.0.0.1", surgery.port, preset(link), seed=1)
        components.append(ImpairmentComponent(proxy))
        url = f"ws://{proxy.url_host_port}"
    monitor = DelayMonitor(proxy=proxy)
    components.append(monitor)
    op = Served(
        create_operation_app(
            OperationSettings(link_token=TOKEN, surgery_url=url, port=0, backoff_max_s=0.5), tuple(components)
        )
    )
    wait_for(lambda: op.app.state.site.link.up, 20, "the link")
    site = op.app.state.site
    # every browser joins a session with an invitation token
    _, links = site.sessions.create("delay bench", time.monotonic_ns())
    op.join_url = links["trainee"].replace(links["trainee"].split("/#", 1)[0], f"http://127.0.0.1:{op.port}")
    op.join_token = links["trainee"].split("#join=", 1)[1]
    op.instructor_token = links["instructor"].split("#join=", 1)[1]
    return surgery, op, monitor, proxy


async def standin_browser(
    port: int, seconds: float, report: bool = True, token: str | None = None, mode: str = "coordinates"
) -> dict[str, Any]:
    """A WebSocket client in place of the browser: 'draws' on receipt, reports drawn, syncs its clock with
    ping/pong as the page does (``t_operation = t_local + offset``, error bound from :class:`ClockSync`). In
    ``mode="images"`` it switches the session to image feedback and measures the JPEG frames instead.

    Returns, per frame of ``mode`` received once synced, ``[frame id, capture, received]`` (ns, operation
    timeline) and the clock-error bounds (ns: its own offset's, the RELAY's), and the measuring window: it opens
    ``WARMUP_S`` after the first synced frame and lasts ``seconds``; the run ends ``TAIL_S`` after it."""
    frames: list[list[int]] = []
    parts: dict[str, list[float]] = {"track": [], "to_socket": [], "net_so": [], "relay": [], "net_ob": []}
    sizes: list[int] = []
    sync = ClockSync()
    pings: dict[int, int] = {}
    window: list[int] = []  # [start, end] on the local clock, once the first synced frame arrived
    async with connect(f"ws://127.0.0.1:{port}/ws", compression=None, max_size=None) as ws:
        if token is not None:
            await ws.send(json.dumps({"type": "join", "token": token, "name": "stand-in"}))
        if mode != "coordinates":
            await ws.send(dump_message(FeedbackModeMsg(mode=mode)))  # type: ignore[arg-type]
        give_up = time.monotonic_ns() + int((seconds + 60) * 1e9)
        next_ping = 0.0
        pid = 0
        while time.monotonic_ns() < (window[1] + int(TAIL_S * 1e9) if window else give_up):
            if time.monotonic() >= next_ping:
                pid += 1
                pings[pid] = time.monotonic_ns()
                await ws.send(dump_message(PingMsg(id=pid, t0_ns=pings[pid])))
                next_ping = time.monotonic() + (0.1 if pid < 5 else 0.2)
            try:
                msg = await asyncio.wait_for(ws.recv(), 0.1)
            except TimeoutError:
                continue
            t_recv = time.monotonic_ns()
            if isinstance(msg, str):
                m = parse_message(msg)
                if isinstance(m, PongMsg) and m.id in pings:
                    sync.add_sample(pings.pop(m.id), m.t1_ns, m.t2_ns, t_recv)
                continue
            kind = "images" if msg[1] == KIND_IMAGE else "coordinates" if msg[1] == 1 else None
            if kind != mode:
                continue
            f: Any = decode_image_frame(msg) if kind == "images" else decode_telemetry(msg)
            r = f.relay
            if r is None or r.offset_error_ns < 0 or not sync.synced:
                continue  # as the page: no delay computed across two unsynchronised clocks
            if not window:
                start = t_recv + int(WARMUP_S * 1e9)
                window = [start, start + int(seconds * 1e9)]
            off = sync.offset_ns
            frames.append(
                [f.frame_id, f.t_capture_ns + r.offset_ns, t_recv + off, sync.error_ns or 0, r.offset_error_ns]
            )
            sizes.append(len(msg))
            if kind == "coordinates":
                parts["track"].append((f.t_processed_ns - f.t_capture_ns) / 1e6)
                parts["to_socket"].append((f.t_sent_ns - f.t_processed_ns) / 1e6)
                parts["net_so"].append((r.t_received_ns - f.t_sent_ns - r.offset_ns) / 1e6)
                parts["relay"].append((r.t_relayed_ns - r.t_received_ns) / 1e6)
                parts["net_ob"].append((t_recv + off - r.t_relayed_ns) / 1e6)
                if report:
                    drawn = DrawnMsg(
                        frame_id=f.frame_id,
                        t_received_ns=t_recv,
                        t_drawn_ns=t_recv,
                        offset_ns=off,
                        offset_error_ns=sync.error_ns or 0,
                    )
                    await ws.send(dump_message(drawn))
        off = sync.offset_ns
    return {
        "frames": frames,
        "window": [window[0] + off, window[1] + off] if window else None,
        "end": time.monotonic_ns() + off,
        "parts_ms": parts,
        "bytes": sizes,
        "clock_error_ns": sync.error_ns,
    }


def every_frame(
    captures: dict[int, int],
    draws: list[tuple[int, int]],
    err_ms: dict[int, float],
    window: tuple[int, int],
    end_ns: int,
    relayed: dict[int, int] | None = None,
    received: set[int] | None = None,
) -> dict[str, Any]:
    """The figures of one client over the measuring ``window`` (capture times, operation timeline): the age at
    display of every captured frame with the draw's clock-error bound added (``age_ms``), without it
    (``age_estimate_ms``), the drawn frames alone as before (``survivors_ms``) and the drops per stage.
    ``relayed``: the frames the operation site relayed (its delay monitor), ``received``: ids the client got."""
    ids = capture_window_ids(captures, *window)
    if ids is None:
        return {"error": "no frame captured in the measuring window"}
    lo, hi = ids
    rep = ages_at_display(captures, draws, first_id=lo, last_id=hi, censor_at_ns=end_ns)
    drawn = [a for a in rep.ages if a.drawn]
    produced = hi - lo + 1
    drops: dict[str, int] = {"produced": produced}
    if relayed is not None:
        n_rel = sum(lo <= i <= hi for i in relayed)
        drops["not_relayed"] = produced - n_rel  # lost before the operation site (surgery site's slot, link)
        if received is not None:
            n_recv = sum(lo <= i <= hi for i in received)
            drops["relayed_not_received"] = n_rel - n_recv  # replaced in the operation site's slot to this client
            drops["received_not_drawn"] = n_recv - len(drawn)  # skipped by the page
        else:
            drops["relayed_not_drawn"] = n_rel - len(drawn)  # the operation site's slot or the page
    drops["drawn"] = len(drawn)
    drops["not_shown_by_the_end"] = rep.not_shown
    return {
        "age_ms": rep.summary(err_ms),
        "age_estimate_ms": rep.summary(),
        "survivors_ms": stats([a.age_ms + err_ms.get(a.frame_id, 0.0) for a in drawn]),
        "drops": drops,
        # the bounds of the draws that showed the window's frames
        "clock_error_ms": stats([err_ms[k] for k in sorted({a.shown_by for a in rep.ages} & set(err_ms))]),
        "ages_in_capture_order_ms": [round(a.age_ms, 3) for a in rep.ages],
    }


def standin_figures(
    res: dict[str, Any], relayed: dict[int, int] | None = None, site_bound: bool = True
) -> dict[str, Any]:
    """:func:`every_frame` of a stand-in run (it draws what it receives). The bound added is the stand-in's own
    offset's plus, with ``site_bound``, the RELAY's (as the page's drawn rows carry both: like for like with
    Chromium); without, the RELAY's bound is reported apart (``site_clock_error_ms``)."""
    if res["window"] is None:
        return {"error": "the stand-in never had a synced frame"}
    fr = res["frames"]
    captures = {r[0]: r[1] for r in fr}
    draws = [(r[0], r[2]) for r in fr]
    err = {r[0]: (r[3] + (r[4] if site_bound else 0)) / 1e6 for r in fr}
    out = every_frame(captures | (relayed or {}), draws, err, tuple(res["window"]), res["end"], relayed, set(captures))
    out["site_clock_error_ms"] = stats([r[4] / 1e6 for r in fr])
    w0, w1 = res["window"]
    inside = [k for k, r in enumerate(fr) if w0 <= r[1] <= w1]
    out["parts_ms"] = {k: stats([v[j] for j in inside if j < len(v)]) for k, v in res["parts_ms"].items() if v}
    return out


def run_async(coro: Any) -> Any:
    out: list[Any] = []
    t = threading.Thread(target=lambda: out.append(asyncio.run(coro)))
    t.start()
    t.join()
    return out[0]


def monitor_draws(monitor: DelayMonitor, mode: str) -> tuple[list[tuple[int, int]], dict[int, float]]:
    """The drawn reports the operation site's delay monitor logged: (frame id, drawn, operation timeline) and
    each row's clock-error bound (ms: the RELAY's plus the browser's)."""
    rows = [r for r in list(monitor.tracker.log) if r.kind == "frame" and r.mode == mode]
    return [(r.id, r.t_ns) for r in rows], {r.id: r.clock_error_ms for r in rows}


def part_transparent(seconds: float, config: str) -> dict[str, Any]:
    surgery, op, monitor, _ = start_sites(None, config)
    try:
        res = standin_process(op.port, seconds, op.join_token, report=False)
        standin = standin_figures(res, monitor.tracker.captures("coordinates"))
        chromium: dict[str, Any] = {}
        try:
            from playwright.sync_api import sync_playwright

            with sync_playwright() as pw:
                b = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
                page = b.new_page()
                page.goto(op.join_url)
                page.wait_for_function(
                    "() => window.telecath && telecath.offsetNs !== null && telecath.framesDrawn > 0", timeout=30000
                )
                start = time.monotonic_ns() + int(WARMUP_S * 1e9)  # the operation site's clock is this process's
                window = (start, start + int(seconds * 1e9))
                time.sleep(WARMUP_S + seconds + TAIL_S)  # measuring window, not synchronisation
                end = time.monotonic_ns()
                page_log = page.evaluate("() => telecath.ageLog.slice()")
                b.close()
            draws, err = monitor_draws(monitor, "coordinates")
            relayed = monitor.tracker.captures("coordinates")
            chromium = every_frame(relayed, draws, err, window, end, relayed)
            rows = [
                r
                for r in monitor.tracker.log
                if r.kind == "frame" and window[0] <= r.t_ns - r.values["feedback"] * 1e6 <= window[1]
            ]
            chromium["draw_wait_ms"] = stats([r.values["draw"] for r in rows])
            chromium["track_ms"] = stats([r.values["track"] for r in rows if "track" in r.values])
            # the page's own readout: the same every-frame age (app.js), over the same frame ids
            ids = capture_window_ids(relayed, *window)
            if ids is not None:
                own = [age for i, age, _ in page_log if ids[0] <= i <= ids[1]]
                chromium["page_readout_age_ms"] = stats(own)
        except Exception as exc:  # Chromium missing or failing: the stand-in figure remains
            chromium = {"error": f"{type(exc).__name__}: {exc}"}
        site_err = op.app.state.site.link.clock.error_ns
        return {
            "config": config,
            "label": CONFIG_LABELS[config],
            "settings": CONFIGS[config],
            "standin": standin,
            "chromium": chromium,
            "site_clock_error_ms": (site_err or 0) / 1e6,
            "coordinates_bytes_per_frame": statistics.fmean(res["bytes"]) if res["bytes"] else None,
        }
    finally:
        op.stop()
        surgery.stop()


def image_bytes_per_frame(n: int = 10) -> float:
    try:
        from app.sim.world import SimWorld

        world = SimWorld(cameras=("front",))
        world.command(5.0, 0.0, 0)
        sizes = []
        for i in range(n):
            t = i * 33_333_333
            world.update(t)
            sizes += [len(b) for b in image_frames_for_capture(world.grab(t), clock_ns=time.monotonic_ns)]
        return statistics.fmean(sizes)
    except ImportError:
        from app.net.jpeg_feedback import encode_jpeg
        from app.netlab.experiment import synthetic_frames

        return statistics.fmean(len(encode_jpeg(f.image)) + 48 for f in synthetic_frames(n))


async def stream_through(
    link: str, payload: bytes, seconds: float, fps: float = 30.0, sndbuf: int | None = None
) -> dict[str, Any]:
    """Frames of ``payload`` size at ``fps`` through a fresh proxy with ``link``; newest-wins sending (a frame
    is skipped while the previous one is still in the sender's buffer). Each frame carries its capture time
    and number; its age at display is capture -> last byte in, a skipped one counts as shown when the next
    arrives (as the sites' frames are measured). Window: frames captured ``WARMUP_S`` after the start, for
    ``seconds``. ``sndbuf`` shrinks the sender's kernel buffer so that newest-wins acts before frames pile up."""
    arrivals: list[tuple[int, int]] = []
    n = len(payload)

    async def sink(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readexactly(16)
                await reader.readexactly(n - 16)
                arrivals.append((int.from_bytes(head[8:16], "little"), time.monotonic_ns()))
        except (asyncio.IncompleteReadError, ConnectionError):
            pass

    server = await asyncio.start_server(sink, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    offered: dict[int, int] = {}
    sent = skipped = 0
    async with ImpairmentProxy("127.0.0.1", port, preset(link), seed=2) as proxy:
        _, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
        if sndbuf is not None:
            writer.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
        t0 = time.monotonic_ns()
        window = (t0 + int(WARMUP_S * 1e9), t0 + int((WARMUP_S + seconds) * 1e9))
        period = 1 / fps
        nxt = time.monotonic()
        seq = 0
        while time.monotonic_ns() < window[1]:
            nxt += period
            seq += 1
            offered[seq] = t = time.monotonic_ns()
            if writer.transport.get_write_buffer_size() > 0:
                skipped += 1  # the previous frame is still queued: newest wins, this one is dropped
            else:
                writer.write(t.to_bytes(8, "little") + seq.to_bytes(8, "little") + payload[16:])
                sent += 1
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
        await asyncio.sleep(TAIL_S + 0.5)  # let the last frames arrive
        end = time.monotonic_ns()
        writer.close()
    server.close()
    out = every_frame(offered, arrivals, {}, window, end, relayed=None)
    out.update(sent=sent, skipped=skipped, delivered_fps=round(len(arrivals) / (WARMUP_S + seconds), 2))
    return out


def quarters(ages: list[float]) -> dict[str, float]:
    """Median age of the first and the last quarter of the frames (capture order): does the delay grow?"""
    k = len(ages) // 4 or 1
    return {"first_quarter_median": round(q(ages[:k], 50), 3), "last_quarter_median": round(q(ages[-k:], 50), 3)}


def part_poor_link(seconds: float, config: str = "default") -> dict[str, Any]:
    """Coordinates, then image mode, each through fresh sites (``config``) behind a ``poor-link`` proxy; the
    link's own delay is probed through a proxy of its own during the coordinates run."""
    out: dict[str, Any] = {"config": config, "label": CONFIG_LABELS[config], "link": preset("poor-link").to_dict()}
    probe: list[Any] = []
    for mode in ("coordinates", "images"):
        surgery, op, monitor, _ = start_sites("poor-link", config)
        try:
            streams = None
            if mode == "coordinates":
                streams = threading.Thread(
                    target=lambda: probe.append(asyncio.run(stream_through("poor-link", bytes(16), seconds)))
                )
                streams.start()
            token = op.join_token if mode == "coordinates" else op.instructor_token
            res = standin_process(op.port, seconds, token, report=mode == "coordinates", mode=mode)
            if streams is not None:
                streams.join()
                out["probes"] = probe[0]
            # the browser's own bound only: the sites' offset over a 150 ms round trip is bounded by about
            # +-75 ms whatever its true error, and the probes (one shared clock) carry no bound to compare with
            fig = standin_figures(res, monitor.tracker.captures(mode), site_bound=False)
            fig.update(quarters(fig.get("ages_in_capture_order_ms", [])))
            fig["fps"] = round(fig.get("drops", {}).get("drawn", 0) / seconds, 2)
            fig["bytes_per_frame"] = round(statistics.fmean(res["bytes"]), 1) if res["bytes"] else None
            out[mode] = fig
        finally:
            op.stop()
            surgery.stop()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short run (about a minute)")
    ap.add_argument("--role", choices=("bench", "surgery", "standin"), default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=4.0, help=argparse.SUPPRESS)
    ap.add_argument("--token", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--no-report", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--config", default="default", choices=sorted(CONFIGS), help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="coordinates", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "surgery":
        return serve_surgery(args.config)
    if args.role == "standin":
        res = asyncio.run(standin_browser(args.port, args.seconds, not args.no_report, args.token, args.mode))
        print(json.dumps(res))
        return 0
    secs = 4.0 if args.quick else 12.0
    t0 = time.time()
    transparent = {config: part_transparent(secs, config) for config in CONFIGS}
    tr = transparent["default"]  # the targets are gated on the configuration users run
    img_b = image_bytes_per_frame()
    co_b = tr["coordinates_bytes_per_frame"] or float("nan")
    poor = part_poor_link(secs * 1.5, "default")
    nan = {"median": math.nan, "p99": math.nan}
    sa, ch = tr["standin"].get("age_ms", nan), tr["chromium"].get("age_ms", nan)
    pc, pp = poor["coordinates"].get("age_ms", nan), poor["probes"].get("age_ms", nan)
    pi = {**poor["images"].get("age_ms", nan), **quarters(poor["images"].get("ages_in_capture_order_ms", []))}
    browser_err = [tr["standin"].get("clock_error_ms", nan)["p99"], tr["chromium"].get("clock_error_ms", nan)["p99"]]
    checks = {
        "software_feedback_standin_median_le_3ms": sa["median"] <= 3.0,
        "software_feedback_standin_p99_le_10ms": sa["p99"] <= 10.0,
        "software_feedback_chromium_median_le_3ms": ch["median"] <= 3.0,
        "software_feedback_chromium_p99_le_10ms": ch["p99"] <= 10.0,
        "bytes_ratio_ge_100": img_b / co_b >= 100,
        "poor_link_coordinates_p99_le_link_p99_plus_10ms": pc["p99"] <= pp["p99"] + 10.0,
        "poor_link_coordinates_median_le_link_median_plus_10ms": pc["median"] <= pp["median"] + 10.0,
        # image mode is far slower than the link's own delay (the paper's finding) but, since the surgery site
        # paces images by its socket's queue (issue 16, app/fanout.py), its delay no longer grows through the run
        # (it did: 3.3 -> 10.1 s before, the JPEGs queueing in the kernel's send buffer)
        "poor_link_images_slower_than_the_link": pi["median"] > pp["median"] + 50,
        "poor_link_images_do_not_grow": pi["last_quarter_median"] <= 1.5 * pi["first_quarter_median"],
        "clock_error_p99_le_1ms": tr["site_clock_error_ms"] <= 1.0 and max(browser_err) <= 1.0,
    }
    result = {
        "quick": args.quick,
        "seconds_per_part": secs,
        "warmup_s": WARMUP_S,
        "tail_s": TAIL_S,
        "gated_config": "default",
        "configs": CONFIG_LABELS,
        "transparent": transparent,
        "bytes_per_frame": {
            "coordinates": co_b,
            "images": img_b,
            "ratio": img_b / co_b,
            "coordinates_by_config": {c: t["coordinates_bytes_per_frame"] for c, t in transparent.items()},
        },
        "poor_link": poor,
        "checks": checks,
        "wall_s": round(time.time() - t0, 1),
    }
    out = ROOT / "bench" / "results" / "delay.json"
    write_results(out, result, quick=args.quick)

    def row(name: str, s: dict[str, Any]) -> str:
        p99 = f"{s['p99']:>9.2f}" if "p99" in s else " " * 9
        n = f"{s['n']:>6}" if "n" in s else ""
        return f"{name:<62} {s.get('median', float('nan')):>9.2f} {p99} {n}"

    print(f"{'age at display of every frame (ms) — loopback, 30 fps':<62} {'median':>9} {'p99':>9} {'n':>6}")
    for t in transparent.values():
        print(f"[{t['label']}]")
        for who in ("standin", "chromium"):
            f = t[who]
            if "age_ms" not in f:
                print(f"  {who}: {f.get('error')}")
                continue
            print(row(f"  {who}: capture -> shown, + clock-error bound", f["age_ms"]))
            print(row(f"  {who}: drawn frames only (the old figure)", f["survivors_ms"]))
            print(row(f"  {who}: clock-error bound", f["clock_error_ms"]))
            print(f"    drops: {f['drops']}")
        for k, v in t["standin"].get("parts_ms", {}).items():
            print(row(f"    stand-in, of which {k}", v))
    print(f"[poor link, {poor['label']}]")
    for name in ("coordinates", "images", "probes"):
        f = poor[name]
        if "age_ms" not in f:
            print(f"  {name}: {f.get('error')}")
            continue
        print(row(f"  {name}: every frame", f["age_ms"]))
        print(row(f"  {name}: drawn/arrived only (the old figure)", f["survivors_ms"]))
        print(f"    drops: {f['drops']}")
    print(row("  image mode, first quarter of the run (median)", {"median": pi["first_quarter_median"]}))
    print(row("  image mode, last quarter of the run (median)", {"median": pi["last_quarter_median"]}))
    print(f"bytes/frame: coordinates {co_b:,.0f} B, images {img_b:,.0f} B, ratio {img_b / co_b:.0f}x "
          f"(image mode through the servers: {poor['images'].get('bytes_per_frame') or 0:,.0f} B)")  # fmt: skip
    print(f"clock offset error bound: sites {tr['site_clock_error_ms']:.3f} ms, browsers' p99 {browser_err}")
    for k, v in checks.items():
        print(f"  {'PASS' if v else 'FAIL'} {k}")
    print(f"machine load average {[round(x, 2) for x in os.getloadavg()]} on {os.cpu_count()} CPUs")
    print(f"wrote {out.relative_to(ROOT)} ({result['wall_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
