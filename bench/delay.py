"""Delay benchmark (issue 8): where the milliseconds go, on loopback, with the real servers.

    .venv/bin/python bench/delay.py [--quick]

1. Software-added feedback delay at 30 fps, transparent link (configured link delay 0): capture -> drawn,
   (a) in headless Chromium on the real chart page (drawn = the canvas holds the frame, reported by the page),
   (b) with a WebSocket client standing in for the browser (drawn = received; no display wait).
   Target: median <= 3 ms, p99 <= 10 ms.
2. Bytes per frame: coordinates (telemetry frames as the operation site relays them) vs images (JPEG q90 of
   the simulator's front camera, binary kind 2). Target: >= 100x smaller.
3. Poor link (preset ``poor-link``), the real servers in both feedback modes: coordinates (the default) and
   image mode (the surgery site streams JPEG frames of the simulator's front camera, the paper's baseline,
   switched on by an instructor's ``feedback_mode`` message), against the link's own delay for tiny probes
   measured in the same run (the baseline). Target: coordinates p99 <= link p99 + 10 ms while image mode's
   delay grows.
4. Clock offset error bound on loopback (operation site <- surgery site; stand-in browser <- operation site).
   Target: <= 1 ms.

Writes bench/results/delay.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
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
from app.net.dashboard import DelayMonitor, ImpairmentComponent  # noqa: E402
from app.net.impairment import ImpairmentProxy  # noqa: E402
from app.net.jpeg_feedback import image_frames_for_capture  # noqa: E402
from app.net.presets import preset  # noqa: E402
from app.operation_site.server import create_app as create_operation_app  # noqa: E402
from app.operation_site.settings import OperationSettings  # noqa: E402
from app.protocol.image_frame import KIND_IMAGE, decode_image_frame  # noqa: E402
from app.protocol.messages import DrawnMsg, FeedbackModeMsg, PingMsg, PongMsg, dump_message, parse_message  # noqa: E402
from app.protocol.telemetry import decode_telemetry  # noqa: E402
from app.serving import QuietServer, bound_port, make_config  # noqa: E402
from app.surgery_site.server import create_app as create_surgery_app  # noqa: E402
from app.surgery_site.settings import SurgerySettings  # noqa: E402
from app.surgery_site.world import make_tracker, make_world  # noqa: E402

TOKEN = "bench-link-token-0123456789"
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

    def __init__(self, source: str = "simple") -> None:
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--role", "surgery", "--source", source],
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


def serve_surgery(source: str) -> int:
    # "simple": the paper's tracker (the production tracker of the simulator and camera sources) on the cheap
    # 2D world, so that the delay measured is the software's, not the renderer's. "sim": the simulator's front
    # camera (2D only), whose JPEG frames are the image mode's payload.
    settings = SurgerySettings(link_token=TOKEN, port=0, fps=30.0, tracker="paper", source=source, use_stereo=False)
    world = make_world(settings)
    served = Served(create_surgery_app(settings, world, make_tracker(settings, world), reconstructor=None))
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
    link: str | None, source: str = "simple"
) -> tuple[SurgeryProcess, Served, DelayMonitor, ImpairmentProxy | None]:
    """Both sites (the surgery site in its own process), with ``op.join_token`` (a trainee's) and
    ``op.instructor_token`` for the stand-in browser."""
    surgery = SurgeryProcess(source)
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
    """A WebSocket client in place of the browser: 'draws' on receipt, reports drawn, syncs its clock. In
    ``mode="images"`` it switches the session to image feedback and measures the JPEG frames instead."""
    feedback: list[float] = []
    parts: dict[str, list[float]] = {
        "track": [], "to_socket": [], "net_so": [], "relay": [], "net_ob": [], "after_tracking": [],
    }  # fmt: skip
    sizes: list[int] = []
    sync = ClockSync()
    pings: dict[int, int] = {}
    async with connect(f"ws://127.0.0.1:{port}/ws", compression=None, max_size=None) as ws:
        if token is not None:
            await ws.send(json.dumps({"type": "join", "token": token, "name": "stand-in"}))
        if mode != "coordinates":
            await ws.send(dump_message(FeedbackModeMsg(mode=mode)))  # type: ignore[arg-type]
        end = time.monotonic() + seconds
        next_ping = 0.0
        pid = 0
        while time.monotonic() < end:
            if time.monotonic() >= next_ping:
                pid += 1
                pings[pid] = time.monotonic_ns()
                await ws.send(dump_message(PingMsg(id=pid, t0_ns=pings[pid])))
                next_ping = time.monotonic() + 0.2
            try:
                msg = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            t_recv = time.monotonic_ns()
            if isinstance(msg, bytes) and msg[1] == KIND_IMAGE:
                if mode == "coordinates":
                    continue
                img = decode_image_frame(msg)
                if img.relay is not None:
                    sizes.append(len(msg))
                    off = -sync.offset_ns
                    feedback.append((t_recv + off - img.t_capture_ns - img.relay.offset_ns) / 1e6)
                continue
            if isinstance(msg, bytes):
                if msg[1] != 1 or mode == "images":
                    continue
                t = decode_telemetry(msg)
                if t.relay is None:
                    continue
                sizes.append(len(msg))
                # browser clock = operation clock + (-offset); the stand-in shares the machine's monotonic clock
                t_cap_op = t.t_capture_ns + t.relay.offset_ns
                off = -sync.offset_ns
                feedback.append((t_recv + off - t_cap_op) / 1e6)
                r = t.relay
                parts["track"].append((t.t_processed_ns - t.t_capture_ns) / 1e6)
                parts["to_socket"].append((t.t_sent_ns - t.t_processed_ns) / 1e6)
                parts["net_so"].append((r.t_received_ns - t.t_sent_ns - r.offset_ns) / 1e6)
                parts["relay"].append((r.t_relayed_ns - r.t_received_ns) / 1e6)
                parts["net_ob"].append((t_recv + off - r.t_relayed_ns) / 1e6)
                parts["after_tracking"].append(feedback[-1] - parts["track"][-1])
                if report:
                    await ws.send(
                        dump_message(
                            DrawnMsg(
                                frame_id=t.frame_id,
                                t_received_ns=t_recv,
                                t_drawn_ns=t_recv,
                                offset_ns=off,
                                offset_error_ns=sync.error_ns or 0,
                            )
                        )
                    )
            else:
                m = parse_message(msg)
                if isinstance(m, PongMsg) and m.id in pings:
                    sync.add_sample(pings.pop(m.id), m.t1_ns, m.t2_ns, t_recv)
    return {"feedback_ms": feedback, "parts_ms": parts, "bytes": sizes, "clock_error_ns": sync.error_ns}


def run_async(coro: Any) -> Any:
    out: list[Any] = []
    t = threading.Thread(target=lambda: out.append(asyncio.run(coro)))
    t.start()
    t.join()
    return out[0]


def part_transparent(seconds: float) -> dict[str, Any]:
    surgery, op, monitor, _ = start_sites(None)
    try:
        standin = standin_process(op.port, seconds, op.join_token, report=False)
        chromium: dict[str, Any] = {}
        try:
            from playwright.sync_api import sync_playwright

            with sync_playwright() as pw:
                b = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
                page = b.new_page()
                page.goto(op.join_url)
                page.wait_for_function("() => window.telecath && telecath.framesReceived > 10", timeout=20000)
                n0 = len(monitor.tracker.log)
                time.sleep(seconds)  # measuring window, not synchronisation
                rows = [r for r in list(monitor.tracker.log)[n0:] if r.kind == "frame"]
                b.close()
            fb = [r.values["feedback"] for r in rows]
            pre_draw = [r.values["feedback"] - r.values["draw"] for r in rows]
            chromium = {
                "feedback_ms": stats(fb),
                "capture_to_received_ms": stats(pre_draw),
                "draw_wait_ms": stats([r.values["draw"] for r in rows]),
                "track_ms": stats([r.values["track"] for r in rows if "track" in r.values]),
                "clock_error_ms": stats([r.clock_error_ms for r in rows]),
            }
        except Exception as exc:  # Chromium missing or failing: the stand-in figure remains
            chromium = {"error": f"{type(exc).__name__}: {exc}"}
        site_err = op.app.state.site.link.clock.error_ns
        return {
            "standin": {
                "feedback_ms": stats(standin["feedback_ms"]),
                "parts_ms": {k: stats(v) for k, v in standin["parts_ms"].items()},
                "clock_error_ms": (standin["clock_error_ns"] or 0) / 1e6,
            },
            "chromium": chromium,
            "site_clock_error_ms": (site_err or 0) / 1e6,
            "coordinates_bytes_per_frame": statistics.fmean(standin["bytes"]) if standin["bytes"] else None,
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
        from app.net.experiment import synthetic_frames
        from app.net.jpeg_feedback import encode_jpeg

        return statistics.fmean(len(encode_jpeg(f.image)) + 48 for f in synthetic_frames(n))


async def stream_through(
    link: str, payload: bytes, seconds: float, fps: float = 30.0, sndbuf: int | None = None
) -> dict[str, Any]:
    """Frames of ``payload`` size at ``fps`` through a fresh proxy with ``link``; newest-wins sending (a frame
    is skipped while the previous one is still in the sender's buffer). Delay = capture -> last byte in.
    ``sndbuf`` shrinks the sender's kernel buffer so that newest-wins acts before frames pile up there."""
    arrivals: asyncio.Queue[int] = asyncio.Queue()
    n = len(payload)

    async def sink(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readexactly(8)
                await reader.readexactly(n - 8)
                arrivals.put_nowait(int.from_bytes(head, "little"))
                _ = time.monotonic_ns()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass

    delays: list[float] = []

    async def collect() -> None:
        while True:
            t_cap = await arrivals.get()
            delays.append((time.monotonic_ns() - t_cap) / 1e6)

    server = await asyncio.start_server(sink, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    collector = asyncio.create_task(collect())
    sent = skipped = 0
    async with ImpairmentProxy("127.0.0.1", port, preset(link), seed=2) as proxy:
        _, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
        if sndbuf is not None:
            writer.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
        end = time.monotonic() + seconds
        period = 1 / fps
        nxt = time.monotonic()
        while time.monotonic() < end:
            nxt += period
            if writer.transport.get_write_buffer_size() > 0:
                skipped += 1  # the previous frame is still queued: newest wins, this one is dropped
            else:
                writer.write(time.monotonic_ns().to_bytes(8, "little") + payload[8:])
                sent += 1
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
        await asyncio.sleep(1.0)  # let the last frames arrive
        writer.close()
    collector.cancel()
    server.close()
    first, last = delays[: len(delays) // 4 or 1], delays[-(len(delays) // 4 or 1) :]
    return {
        **stats(delays),
        "sent": sent,
        "skipped": skipped,
        "delivered_fps": round(len(delays) / seconds, 2),
        "first_quarter_median": round(q(first, 50), 3),
        "last_quarter_median": round(q(last, 50), 3),
    }


def part_poor_link(seconds: float) -> dict[str, Any]:
    """Coordinates, then image mode, each through fresh sites on the simulator behind a ``poor-link`` proxy;
    the link's own delay is probed through a proxy of its own during the coordinates run."""

    def quarters(values: list[float]) -> dict[str, float]:
        k = len(values) // 4 or 1
        first, last = q(values[:k], 50), q(values[-k:], 50)
        return {"first_quarter_median": round(first, 3), "last_quarter_median": round(last, 3)}

    out: dict[str, Any] = {"link": preset("poor-link").to_dict()}
    probe: list[Any] = []
    for mode in ("coordinates", "images"):
        surgery, op, _, _ = start_sites("poor-link", source="sim")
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
                out["link_probe_ms"] = probe[0]
            fb = res["feedback_ms"]
            out[f"{mode}_feedback_ms"] = {**stats(fb), **quarters(fb)}
            out[f"{mode}_fps"] = round(len(fb) / seconds, 2)
            out[f"{mode}_bytes_per_frame"] = round(statistics.fmean(res["bytes"]), 1) if res["bytes"] else None
        finally:
            op.stop()
            surgery.stop()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short run (about 25 s)")
    ap.add_argument("--role", choices=("bench", "surgery", "standin"), default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=4.0, help=argparse.SUPPRESS)
    ap.add_argument("--token", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--no-report", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--source", default="simple", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="coordinates", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "surgery":
        return serve_surgery(args.source)
    if args.role == "standin":
        res = asyncio.run(standin_browser(args.port, args.seconds, not args.no_report, args.token, args.mode))
        print(json.dumps(res))
        return 0
    secs = 4.0 if args.quick else 12.0
    t0 = time.time()
    tr = part_transparent(secs)
    img_b = image_bytes_per_frame()
    co_b = tr["coordinates_bytes_per_frame"] or float("nan")
    poor = part_poor_link(secs * 1.5)
    sa, ch = tr["standin"]["feedback_ms"], tr["chromium"]
    pc, pp, pi = poor["coordinates_feedback_ms"], poor["link_probe_ms"], poor["images_feedback_ms"]
    checks = {
        "software_feedback_standin_median_le_3ms": sa["median"] <= 3.0,
        "software_feedback_standin_p99_le_10ms": sa["p99"] <= 10.0,
        "software_feedback_chromium_median_le_3ms": ch.get("feedback_ms", {}).get("median", 99) <= 3.0,
        "software_feedback_chromium_p99_le_10ms": ch.get("feedback_ms", {}).get("p99", 99) <= 10.0,
        "bytes_ratio_ge_100": img_b / co_b >= 100,
        "poor_link_coordinates_p99_le_link_p99_plus_10ms": pc["p99"] <= pp["p99"] + 10.0,
        "poor_link_coordinates_median_le_link_median_plus_10ms": pc["median"] <= pp["median"] + 10.0,
        # image mode's delay grows: far above the link's own, and still rising at the end of the run
        "poor_link_images_grow": pi["median"] > pp["median"] + 50
        and pi["last_quarter_median"] > pi["first_quarter_median"],
        "clock_error_le_1ms": tr["site_clock_error_ms"] <= 1.0 and tr["standin"]["clock_error_ms"] <= 1.0,
    }
    result = {
        "quick": args.quick,
        "seconds_per_part": secs,
        "transparent": tr,
        "bytes_per_frame": {"coordinates": co_b, "images": img_b, "ratio": img_b / co_b},
        "poor_link": poor,
        "checks": checks,
        "wall_s": round(time.time() - t0, 1),
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
    }
    out = ROOT / "bench" / "results" / "delay.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_results(out, result, quick=args.quick)

    def row(name: str, s: dict[str, Any]) -> str:
        p99 = f"{s['p99']:>9.2f}" if "p99" in s else " " * 9
        n = f"{s['n']:>6}" if "n" in s else ""
        return f"{name:<58} {s.get('median', float('nan')):>9.2f} {p99} {n}"

    print(f"{'delay (ms) — loopback, 30 fps':<58} {'median':>9} {'p99':>9} {'n':>6}")
    print(row("software-added feedback, stand-in browser (capture->recv)", sa))
    for k, v in tr["standin"]["parts_ms"].items():
        print(row(f"  of which {k}", v))
    if "feedback_ms" in ch:
        print(row("software-added feedback, Chromium (capture->drawn)", ch["feedback_ms"]))
        print(row("  of which capture->received in Chromium", ch["capture_to_received_ms"]))
        print(row("  of which received->drawn (canvas updated)", ch["draw_wait_ms"]))
        print(row("  of which capture->tracked (surgery site)", ch["track_ms"]))
    else:
        print(f"Chromium part failed: {ch.get('error')}")
    print(row("poor link: coordinates feedback (real servers, simulator)", pc))
    print(row("poor link: image-mode feedback (real servers, simulator)", pi))
    print(row("  image mode, first quarter of the run (median)", {"median": pi["first_quarter_median"]}))
    print(row("  image mode, last quarter of the run (median)", {"median": pi["last_quarter_median"]}))
    print(row("poor link: the link itself (16-byte probes, baseline)", pp))
    print(f"bytes/frame: coordinates {co_b:,.0f} B, images {img_b:,.0f} B, ratio {img_b / co_b:.0f}x "
          f"(image mode through the servers: {poor['images_bytes_per_frame'] or 0:,.0f} B)")  # fmt: skip
    print(f"delivered on the poor link: image mode {poor['images_fps']} fps, coordinates {poor['coordinates_fps']} "
          "fps (30 captured)")  # fmt: skip
    print(f"clock offset error bound: sites {tr['site_clock_error_ms']:.3f} ms, "
          f"stand-in browser {tr['standin']['clock_error_ms']:.3f} ms")  # fmt: skip
    for k, v in checks.items():
        print(f"  {'PASS' if v else 'FAIL'} {k}")
    print(f"machine load average {result['load_average_1_5_15']} on {os.cpu_count()} CPUs (shared with other work)")
    print(f"wrote {out.relative_to(ROOT)} ({result['wall_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
