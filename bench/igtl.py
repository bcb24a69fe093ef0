"""OpenIGTLink bridge benchmark: per-message sizes, and the delay the bridge adds against the browser path.

    .venv/bin/python bench/igtl.py [--quick] [--fps 60] [--frames N]

Sizes: bytes on the wire (58-byte header included) of each message of one frame with a 90-point shape, and
of the telemetry frame itself for comparison.

Delay: this process plays the operation site's relay step. Per frame it takes ``t0 = monotonic_ns()``, offers
the raw telemetry to the real browser fan-out (:class:`app.fanout.Fanout`, newest-wins, over a
WebSocket - the browser-path stand-in) and hands the decoded frame to :class:`app.igtl_server.bridge.IgtlBridge`
(``on_telemetry``), exactly the order of ``OperationSite._on_frame``. A child process holds one WebSocket
client and one raw OpenIGTLink TCP client on 127.0.0.1 and stamps ``monotonic_ns()`` (CLOCK_MONOTONIC, the
same clock across processes) when each frame is complete: the telemetry message for the WebSocket, the
frame's last OpenIGTLink message (``CatheterShape``) for the bridge. Reported: median and p99 of
``t_received - t0`` per path and the difference (the extra delay of the bridge path). Encoding cost per frame
(all four messages + CRC-64) is measured alone in-process.

Before/after the compiled CRC: the encoding cost and the baseline delay run are measured twice in the same
run, once with the compiled CRC the bridge uses (``fastcrc``, :func:`app.igtl.crc64.crc64`) and once with the
pure-Python CRC it used before (:func:`app.igtl.crc64.crc64_pure`, patched into :mod:`app.igtl.header`).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from results_io import write_results  # noqa: E402  (bench/results_io.py; this folder is on sys.path)

import app.igtl.header as igtl_header  # noqa: E402
from app.igtl.crc64 import crc64, crc64_pure  # noqa: E402
from app.igtl.frames import RAS_FROM_LPS  # noqa: E402
from app.igtl.header import RawMessage, StreamReader, timestamp_from_unix_ns  # noqa: E402
from app.igtl.messages import Status, StatusCode, Transform, decode, encode_message  # noqa: E402
from app.igtl_server.bridge import (  # noqa: E402
    DEVICE_SHAPE,
    DEVICE_TDATA,
    DEVICE_TIP,
    IgtlBridge,
    frame_messages,
    timing_metadata,
)
from app.protocol.telemetry import Relay, Telemetry, decode_telemetry, encode_telemetry, quantise_shape  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "igtl.json"


def shape_points(n: int = 90) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return np.stack([10 + 60 * s, -20 + 15 * np.sin(3 * s), 300 + 40 * s**2], axis=1)


def make_frame(frame_id: int, t_ns: int, pts: np.ndarray) -> Telemetry:
    # the tip's x carries the frame id so the OpenIGTLink client can match frames (RAS x = -id)
    return Telemetry(
        frame_id=frame_id,
        t_capture_ns=t_ns,
        t_processed_ns=t_ns,
        t_sent_ns=t_ns,
        tip_px=(320.0, 240.0),
        speed_px_s=12.0,
        moving=True,
        tip_mm=(float(frame_id), float(pts[-1, 1]), float(pts[-1, 2])),
        shape=quantise_shape(pts),
        relay=Relay(t_ns, t_ns, 0, 1000),
    )


def sizes() -> dict[str, int]:
    pts = shape_points(90)
    frame = make_frame(1, 0, pts)
    ts = timestamp_from_unix_ns(time.time_ns())
    out = {dev: len(encode_message(m, dev, timestamp=ts)) for dev, m in frame_messages(frame, RAS_FROM_LPS)}
    out["STATUS TelecathLink (link up)"] = len(
        encode_message(Status(int(StatusCode.OK), 0, "up", "ws://127.0.0.1:8700"), "TelecathLink")
    )
    out["frame total (4 messages)"] = sum(v for k, v in out.items() if not k.startswith("STATUS"))
    out["telemetry frame (browser path, same frame)"] = len(encode_telemetry(frame))
    # v3 (header version 2) with the timing metadata on every message, and the optional TDATA
    meta = timing_metadata(frame, time.time_ns(), time.time_ns())
    v3 = {
        dev: len(encode_message(m, dev, timestamp=ts, version=2, metadata=meta))
        for dev, m in frame_messages(frame, RAS_FROM_LPS, tdata=True)
    }
    out["v3 with timing metadata: CatheterTip"] = v3[DEVICE_TIP]
    out["v3 frame total (4 messages)"] = sum(v for k, v in v3.items() if k != DEVICE_TDATA)
    out["TDATA CatheterTracking (tip + 90 points), v3"] = v3[DEVICE_TDATA]
    return out


@contextlib.contextmanager
def crc_impl(fn: Callable[..., int]) -> Iterator[None]:
    """Run the bridge's encoder with ``fn`` as its CRC-64 (pure = the code before issue 20)."""
    saved = igtl_header.crc64
    igtl_header.crc64 = fn
    try:
        yield
    finally:
        igtl_header.crc64 = saved


def encode_cost_us(n: int = 300) -> float:
    pts = shape_points(90)
    frame = make_frame(1, 0, pts)
    t = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        b"".join(encode_message(m, d, timestamp=1) for d, m in frame_messages(frame, RAS_FROM_LPS))
        t.append(time.perf_counter_ns() - t0)
    return statistics.median(t) / 1000


# ---- child: the clients -------------------------------------------------------------------------------------
async def client_main(igtl_port: int, ws_port: int, n_frames: int, stalled: int) -> None:
    import socket

    from websockets.asyncio.client import connect

    hold = []
    if stalled:  # an OpenIGTLink client that connects and never reads
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect(("127.0.0.1", igtl_port))
        hold.append(sock)

    got_ws: dict[int, int] = {}
    got_igtl: dict[int, int] = {}

    async def ws_reader() -> None:
        async with connect(f"ws://127.0.0.1:{ws_port}", max_size=None) as ws:
            async for data in ws:
                now = time.monotonic_ns()
                if isinstance(data, bytes):
                    f = decode_telemetry(data)
                    got_ws[f.frame_id] = now
                    if f.frame_id >= n_frames:
                        return

    async def igtl_reader() -> None:
        r, w = await asyncio.open_connection("127.0.0.1", igtl_port)
        stream = StreamReader()
        fid = -1
        while data := await r.read(65536):
            stream.feed(data)
            for ev in stream.events():
                now = time.monotonic_ns()
                if not isinstance(ev, RawMessage):
                    continue
                if ev.header.device_name == DEVICE_TIP:
                    m = decode(ev)
                    assert isinstance(m, Transform)
                    fid = round(-m.matrix[0, 3])
                elif ev.header.device_name == DEVICE_SHAPE and fid > 0:
                    got_igtl[fid] = now
                    if fid >= n_frames:
                        w.close()
                        return

    print("ready", flush=True)
    await asyncio.wait_for(asyncio.gather(ws_reader(), igtl_reader()), timeout=60 + n_frames / 10)
    print(json.dumps({"ws": got_ws, "igtl": got_igtl}), flush=True)
    await asyncio.to_thread(sys.stdin.readline)  # keep the stalled client connected until the parent has looked


# ---- parent: the operation site's relay step ---------------------------------------------------------------
class _Site:
    def __init__(self) -> None:
        self.subs: list[Any] = []

    def subscribe(self, s: Any) -> None:
        self.subs.append(s)

    def unsubscribe(self, s: Any) -> None:
        self.subs.remove(s)

    async def send_command(self, msg: Any, *, origin: str) -> None:
        pass

    def latest_hello(self) -> None:
        return None

    def latest_chart(self) -> None:
        return None


def _stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs)
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": len(a)}


async def delay_run(n_frames: int, fps: float, stalled: bool = False) -> dict[str, Any]:
    from websockets.asyncio.server import serve

    from app.fanout import Fanout

    fanout = Fanout()
    ws_connected = asyncio.Event()

    async def handler(ws: Any) -> None:
        client = fanout.add(ws.send, ws.send, name="bench-browser")
        ws_connected.set()
        await ws.wait_closed()
        await fanout.remove(client)

    site = _Site()
    bridge = IgtlBridge(0)
    await bridge.start(site)  # type: ignore[arg-type]
    async with serve(handler, "127.0.0.1", 0) as ws_server:
        ws_port = next(iter(ws_server.sockets)).getsockname()[1]
        child = await asyncio.create_subprocess_exec(
            sys.executable,
            __file__,
            "--client",
            str(bridge.port),
            str(ws_port),
            str(n_frames),
            str(int(stalled)),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            limit=16 << 20,  # the child's result is one JSON line of every frame's times (1,800 frames: > 64 KiB)
        )
        assert child.stdout is not None
        assert (await child.stdout.readline()).strip() == b"ready"
        await asyncio.wait_for(bridge.server.wait_clients(2 if stalled else 1), 10)
        await asyncio.wait_for(ws_connected.wait(), 10)
        pts = shape_points(90)
        t0: dict[int, int] = {}
        period = 1.0 / fps
        start = time.monotonic()
        for i in range(1, n_frames + 1):
            now = time.monotonic_ns()
            frame = make_frame(i, now, pts)
            raw = encode_telemetry(frame)  # the relayed bytes (RELAY appended) as the browsers get them
            t = time.monotonic_ns()
            fanout.publish_frame(raw)
            bridge.on_telemetry(decode_telemetry(raw), raw)
            t0[i] = t
            await asyncio.sleep(max(0.0, start + i * period - time.monotonic()))  # pacing at fps, not sync
        line = await asyncio.wait_for(child.stdout.readline(), 60)
        overwritten = sum(int(x["overwritten"]) for x in bridge.server.stats())  # the child still holds on
        assert child.stdin is not None
        child.stdin.write(b"bye\n")
        await child.stdin.drain()
        await child.wait()
    await bridge.stop()
    await fanout.aclose()
    got = json.loads(line)
    ws_d = [(got["ws"][str(i)] - t0[i]) / 1000 for i in t0 if str(i) in got["ws"]]
    ig_d = [(got["igtl"][str(i)] - t0[i]) / 1000 for i in t0 if str(i) in got["igtl"]]
    both = [i for i in t0 if str(i) in got["ws"] and str(i) in got["igtl"]]
    extra = [(got["igtl"][str(i)] - got["ws"][str(i)]) / 1000 for i in both]
    return {
        "frames_pushed": n_frames,
        "fps": fps,
        "stalled_igtl_client": stalled,
        "igtl_frames_overwritten": overwritten,
        "browser_ws": _stats(ws_d),
        "igtl_tcp": _stats(ig_d),
        "extra_igtl_minus_ws": _stats(extra),
        "ratio_median_igtl_over_ws": float(np.median(ig_d) / np.median(ws_d)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="300 frames (5 s at 60 fps)")
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--client", nargs=4, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client:
        asyncio.run(client_main(*args.client))
        return 0
    n = args.frames or (300 if args.quick else 1800)
    sz = sizes()
    enc = encode_cost_us()
    asyncio.run(delay_run(min(n, 60), args.fps))  # warm-up (imports, first connections), not reported
    with crc_impl(crc64_pure):
        enc_pure = encode_cost_us()
        delay_pure = asyncio.run(delay_run(n, args.fps))
    assert igtl_header.crc64 is crc64
    delay = asyncio.run(delay_run(n, args.fps))
    stalled = asyncio.run(delay_run(n, args.fps, stalled=True))
    print("OpenIGTLink message sizes (bytes on the wire, header included; 90-point shape)")
    for k, v in sz.items():
        print(f"  {k:<44} {v:>6}")
    print(f"\nencoding one frame (4 messages + CRC-64): median {enc:.0f} µs compiled CRC (fastcrc),")
    print(f"  {enc_pure:.0f} µs with the pure-Python CRC used before")
    for run, title in (
        (delay_pure, "before: pure-Python CRC"),
        (delay, "baseline (compiled CRC)"),
        (stalled, "with a second OpenIGTLink client that never reads"),
    ):
        print(f"\ndelay, arrival at the subscriber -> complete receipt, {n} frames at {args.fps:g} fps: {title}")
        print(f"  {'path':<34} {'median µs':>10} {'p99 µs':>10} {'n':>6}")
        for key, label in (
            ("browser_ws", "browser path (Fanout -> WebSocket)"),
            ("igtl_tcp", "OpenIGTLink bridge (TCP)"),
            ("extra_igtl_minus_ws", "extra: igtl - ws, same frame"),
        ):
            st = run[key]
            print(f"  {label:<34} {st['median_us']:>10.0f} {st['p99_us']:>10.0f} {st['n']:>6}")
        print(f"  ratio of medians igtl / ws: {run['ratio_median_igtl_over_ws']:.2f}")
        if run["stalled_igtl_client"]:
            print(f"  frames overwritten for the stalled client (newest wins): {run['igtl_frames_overwritten']}")
    ratio = stalled["browser_ws"]["median_us"] / delay["browser_ws"]["median_us"]
    print(f"\nbrowser path median with / without a stalled OpenIGTLink client: {ratio:.2f}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    write_results(
        RESULTS,
        {
            "sizes_bytes": sz,
            "encode_frame_median_us": enc,
            "encode_frame_median_us_pure_crc_before": enc_pure,
            "delay": delay,
            "delay_pure_crc_before": delay_pure,
            "delay_with_stalled_igtl_client": stalled,
            "browser_median_ratio_stalled_over_baseline": ratio,
            "quick": args.quick,
        },
        quick=args.quick,
    )
    print(f"\nwrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
