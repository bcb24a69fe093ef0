"""The paper's transmission experiment (III.D, Fig. 12) on the simulator, through the impairment link.

The paper sent 100 camera images (about 90,939 B each) and their coordinates (about 17,038 B each) from
Takamatsu to Beijing, five times, and compared the images' transmission time with the *sum* of coordinate
extraction and coordinate transmission. Here, per run:

* ``images``: each frame is JPEG-encoded and sent; a frame's time is encoding + transmission (the paper's
  images already existed; here the camera's frame must be encoded before it can go, so encoding is counted);
* ``coordinates``: the 2D tracker runs on the frame (extraction, counted), the tip, speed and velocity are
  packed as a telemetry frame (no 3D shape) and sent;
* ``coordinates_3d`` (simulator source): the same plus the stereo step the surgery site runs, the sparse
  reconstruction from the left/right pair with ``calibration/sim_stereo.yaml`` and its wire encoding (counted),
  the tip and the 3D shape packed and sent.

Compute (encoding, extraction, stereo) is timed as CPU time of the thread (``time.thread_time``: what it costs on
one core, whatever else the machine runs; its wall time is recorded beside it, ``*_wall_ms``), transmission as
wall time (the link's delay is the point). Each mode's ratio against images is its own (``ratio_time`` for
``coordinates``, ``ratio_time_3d`` for ``coordinates_3d``), never a payload with the shape and one without in one
figure. A frame where the stereo step found no shape is counted (``frames_without_shape``) and left out of the 3D
ratio, on both sides, rather than sent as a 2D payload inside the 3D figures.

Every message crosses a real TCP connection through :class:`~app.netlab.impairment.ImpairmentProxy` on loopback,
one at a time (stop-and-wait, as files are sent one after another); a frame's transmission time is from the
first byte written to the last byte read by the receiver (one process: one clock). The pure parts
(:func:`summarise`, :func:`format_table`, :func:`bar_chart`) are separate from the asyncio runner.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import statistics
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import ConfigError
from app.net.jpeg_feedback import DEFAULT_QUALITY, encode_jpeg
from app.net.link_settings import LinkSettings
from app.netlab.impairment import ImpairmentProxy
from app.protocol.telemetry import Telemetry, encode_telemetry

__all__ = [
    "PAPER_BYTES",
    "ExperimentConfig",
    "bar_chart",
    "format_table",
    "run_experiment",
    "summarise",
    "synthetic_frames",
]

log = logging.getLogger(__name__)

PAPER_BYTES = {"images": 90_939, "coordinates": 17_038}
_LEN = struct.Struct("<I")
Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class ExperimentConfig:
    frames: int = 100
    runs: int = 5
    link: LinkSettings = field(default_factory=LinkSettings)
    quality: int = DEFAULT_QUALITY
    seed: int = 0
    source: str = "sim"  # "sim" (app.sim.world.SimWorld) or "synthetic"

    def __post_init__(self) -> None:
        if not 1 <= self.frames <= 100_000:
            raise ConfigError(f"--frames must be in 1..100000, got {self.frames}")
        if not 1 <= self.runs <= 1000:
            raise ConfigError(f"--runs must be in 1..1000, got {self.runs}")
        if self.source not in ("sim", "synthetic"):
            raise ConfigError(f"--source must be sim or synthetic, got {self.source!r}")


@dataclass(frozen=True, slots=True)
class _Frame:
    image: Image
    t_capture_ns: int
    stereo: tuple[Image, Image] | None = None  # left, right images (simulator source)


# ---- frames ---------------------------------------------------------------------------------------------------


def synthetic_frames(n: int, seed: int = 0, size: tuple[int, int] = (640, 480)) -> Iterator[_Frame]:
    """Textured grey frames with a dark catheter advancing along a curve (when the simulator is absent)."""
    w, h = size
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = (150 + 30 * np.sin(xx / 37.0) * np.cos(yy / 53.0) + rng.normal(0, 6, (h, w))).clip(0, 255)
    for i in range(n):
        img = base.astype(np.uint8)
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        length = 100 + 3 * i
        pts = np.array([(50 + t, h // 2 + 60 * math.sin(t / 90.0)) for t in range(0, length, 4)], np.int32)
        cv2.polylines(img, [pts], False, (30, 30, 30), 5)
        yield _Frame(img, i * 33_333_333)


def sim_frames(n: int, seed: int = 0) -> Iterator[_Frame]:
    """Frames of the simulator's front camera and its stereo pair while the catheter is inserted at 5 mm/s
    (30 fps sim time)."""
    from app.sim.world import SimWorld  # lazy: the simulator is optional for this module

    world = SimWorld(cameras=("front", "left", "right"), seed=seed)
    world.command(5.0, 0.0, 0)
    for i in range(n):
        t = i * 33_333_333
        world.update(t)
        f = world.grab(t)
        stereo = (np.asarray(f.images["left"]), np.asarray(f.images["right"]))
        yield _Frame(np.asarray(f.images["front"]), t, stereo)


def _tracker() -> Callable[[Image, int], Any]:
    from app.vision.tracker import PaperTracker  # lazy: numba compiles its kernels on first use

    return PaperTracker().track


def _stereo() -> Callable[[Image, Image], Any]:
    """The surgery site's stereo step for the simulator's pair: sparse reconstruction, then the wire form."""
    from app.stereo.reconstruct import sim_reconstructor
    from app.stereo.wire import to_wire

    rec = sim_reconstructor()

    def step(left: Image, right: Image) -> Any:
        shape = rec.reconstruct(left, right)
        return None if shape is None else to_wire(shape)

    return step


def coordinates_payload(obs: Any, frame_id: int, f: _Frame, wire: Any = None) -> bytes:
    """The coordinates message of one frame as a telemetry frame: tip, speed, velocity, and with ``wire``
    (``(Shape, tip_mm)`` from :func:`app.stereo.wire.to_wire`) the 3D tip and shape."""
    return encode_telemetry(
        Telemetry(
            frame_id=frame_id,
            t_capture_ns=f.t_capture_ns,
            t_processed_ns=f.t_capture_ns,
            t_sent_ns=0,
            tip_px=obs.tip_px,
            speed_px_s=float(obs.speed_px_s),
            moving=bool(obs.moving),
            velocity_px_s=obs.velocity_px_s,
            tip_mm=None if wire is None else tuple(float(v) for v in wire[1]),
            shape=None if wire is None else wire[0],
        )
    )


# ---- transport (asyncio adapter) ------------------------------------------------------------------------------


class _Receiver:
    """A loopback TCP server reading length-prefixed messages and stamping when each one is complete."""

    def __init__(self) -> None:
        self.done: asyncio.Queue[tuple[int, int]] = asyncio.Queue()
        self.server: asyncio.Server | None = None

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        return int(self.server.sockets[0].getsockname()[1])

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readexactly(_LEN.size)
                (n,) = _LEN.unpack(head)
                await reader.readexactly(n)
                self.done.put_nowait((time.perf_counter_ns(), n))
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()

    async def stop(self) -> None:
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()


async def _send_all(payloads: list[bytes], port: int, recv: _Receiver, tick: Callable[[], None]) -> list[float]:
    """Send each payload, waiting until the receiver has it all; returns per-message times (ms)."""
    _reader, writer = await asyncio.open_connection("127.0.0.1", port)
    times = []
    try:
        for p in payloads:
            t0 = time.perf_counter_ns()
            writer.write(_LEN.pack(len(p)) + p)
            await writer.drain()
            t_done, n = await asyncio.wait_for(recv.done.get(), 120)
            assert n == len(p)
            times.append((t_done - t0) / 1e6)
            tick()
    finally:
        writer.close()
    return times


async def _run_async(cfg: ExperimentConfig, frames: list[_Frame], tick: Callable[[], None]) -> dict[str, Any]:
    recv = _Receiver()
    port = await recv.start()
    runs: list[dict[str, Any]] = []
    try:
        async with ImpairmentProxy("127.0.0.1", port, cfg.link, seed=cfg.seed) as proxy:
            for _run in range(cfg.runs):
                # images: encode (reported apart), then transmit
                jpegs, enc_ms = [], []
                enc_wall: list[float] = []
                for f in frames:
                    t0, w0 = time.thread_time_ns(), time.perf_counter_ns()
                    jpegs.append(encode_jpeg(f.image, cfg.quality))
                    enc_ms.append((time.thread_time_ns() - t0) / 1e6)
                    enc_wall.append((time.perf_counter_ns() - w0) / 1e6)
                img_tx = await _send_all(jpegs, proxy.port, recv, tick)
                # coordinates: extract (tracker, counted) + pack, then transmit
                track = _tracker()
                coords, ext_ms, ext_wall = [], [], []
                for i, f in enumerate(frames):
                    t0, w0 = time.thread_time_ns(), time.perf_counter_ns()
                    obs = track(f.image, f.t_capture_ns)
                    coords.append(coordinates_payload(obs, i, f))
                    ext_ms.append((time.thread_time_ns() - t0) / 1e6)
                    ext_wall.append((time.perf_counter_ns() - w0) / 1e6)
                co_tx = await _send_all(coords, proxy.port, recv, tick)
                run: dict[str, Any] = {
                    "images": {
                        "bytes": [len(j) for j in jpegs],
                        "encode_ms": enc_ms,
                        "encode_wall_ms": enc_wall,
                        "transmit_ms": img_tx,
                    },
                    "coordinates": {
                        "bytes": [len(c) for c in coords],
                        "extract_ms": ext_ms,
                        "extract_wall_ms": ext_wall,
                        "transmit_ms": co_tx,
                    },
                }
                if all(f.stereo is not None for f in frames):
                    # coordinates_3d: extract + stereo reconstruction + wire encoding + pack (counted), transmit
                    track, stereo = _tracker(), _stereo()
                    c3, e3, s3, s3_wall, has = [], [], [], [], []
                    for i, f in enumerate(frames):
                        assert f.stereo is not None
                        t0 = time.thread_time_ns()
                        obs = track(f.image, f.t_capture_ns)
                        t1, w1 = time.thread_time_ns(), time.perf_counter_ns()
                        wire = stereo(*f.stereo)
                        c3.append(coordinates_payload(obs, i, f, wire))
                        t2, w2 = time.thread_time_ns(), time.perf_counter_ns()
                        e3.append((t1 - t0) / 1e6)
                        s3.append((t2 - t1) / 1e6)
                        s3_wall.append((w2 - w1) / 1e6)
                        has.append(wire is not None)
                    c3_tx = await _send_all(c3, proxy.port, recv, tick)
                    run["coordinates_3d"] = {
                        "bytes": [len(c) for c in c3],
                        "extract_ms": e3,
                        "stereo_ms": s3,
                        "stereo_wall_ms": s3_wall,
                        "transmit_ms": c3_tx,
                        "has_shape": has,
                    }
                runs.append(run)
    finally:
        await recv.stop()
    return {"runs": runs}


def run_experiment(cfg: ExperimentConfig, progress: bool = True) -> dict[str, Any]:
    """Run the experiment; returns the JSON-ready result (see :func:`summarise`)."""
    from tqdm import tqdm

    source = cfg.source
    if source == "sim":
        try:
            frames = list(sim_frames(cfg.frames, cfg.seed))
        except ImportError as exc:
            log.warning("simulator unavailable (%s); using synthetic frames", exc)
            source = "synthetic"
    if source == "synthetic":
        frames = list(synthetic_frames(cfg.frames, cfg.seed))
    modes = 3 if all(f.stereo is not None for f in frames) else 2
    bar = tqdm(total=modes * cfg.frames * cfg.runs, desc="transmission", unit="msg", disable=not progress, leave=False)
    try:
        raw = asyncio.run(_run_async(cfg, frames, lambda: bar.update(1)))
    finally:
        bar.close()
    return summarise(raw, cfg, source)


# ---- pure summaries -------------------------------------------------------------------------------------------


def _stats(v: list[float]) -> dict[str, float]:
    s = sorted(v)
    return {
        "median": statistics.median(s),
        "p99": s[min(len(s) - 1, math.ceil(0.99 * len(s)) - 1)],
        "mean": statistics.fmean(s),
    }


def summarise(raw: dict[str, Any], cfg: ExperimentConfig, source: str) -> dict[str, Any]:
    """Per run and per mode: bytes per frame, per-frame and total times (each mode's own compute counted on its
    side: images encoding, coordinates extraction, the 3D mode also the stereo step); the paper's figures beside.
    Each coordinates mode has its own ratio against images; the 3D ratio is over the frames that had a shape,
    on both sides."""
    runs: list[dict[str, Any]] = []
    for r in raw["runs"]:
        im, co = r["images"], r["coordinates"]
        img_frame = [a + b for a, b in zip(im["encode_ms"], im["transmit_ms"], strict=True)]
        co_frame = [a + b for a, b in zip(co["extract_ms"], co["transmit_ms"], strict=True)]
        img_total, co_total = sum(img_frame), sum(co_frame)
        run: dict[str, Any] = {
            "images": {
                "bytes_per_frame": statistics.fmean(im["bytes"]),
                "total_ms": img_total,
                "per_frame_ms": [round(x, 3) for x in img_frame],
                "encode_ms_total": sum(im["encode_ms"]),
                "encode_wall_ms_total": sum(im.get("encode_wall_ms", [])),
                "transmit_ms_total": sum(im["transmit_ms"]),
            },
            "coordinates": {
                "bytes_per_frame": statistics.fmean(co["bytes"]),
                "total_ms": co_total,
                "extract_ms_total": sum(co["extract_ms"]),
                "extract_wall_ms_total": sum(co.get("extract_wall_ms", [])),
                "transmit_ms_total": sum(co["transmit_ms"]),
                "per_frame_ms": [round(x, 3) for x in co_frame],
            },
            "ratio_time": img_total / co_total if co_total else math.inf,
        }
        c3 = r.get("coordinates_3d")
        if c3 is not None:
            keep = [i for i, h in enumerate(c3["has_shape"]) if h]
            c3_frame = [a + b + c for a, b, c in zip(c3["extract_ms"], c3["stereo_ms"], c3["transmit_ms"], strict=True)]
            c3_total = sum(c3_frame[i] for i in keep)
            img_kept = sum(img_frame[i] for i in keep)
            run["coordinates_3d"] = {
                "bytes_per_frame": statistics.fmean(c3["bytes"][i] for i in keep) if keep else math.nan,
                "total_ms": c3_total,
                "extract_ms_total": sum(c3["extract_ms"][i] for i in keep),
                "stereo_ms_total": sum(c3["stereo_ms"][i] for i in keep),
                "stereo_wall_ms_total": sum(c3.get("stereo_wall_ms", c3["stereo_ms"])[i] for i in keep),
                "transmit_ms_total": sum(c3["transmit_ms"][i] for i in keep),
                "per_frame_ms": [round(c3_frame[i], 3) for i in keep],
                "frames_without_shape": len(c3["has_shape"]) - len(keep),
                "images_total_ms_same_frames": img_kept,
            }
            run["ratio_time_3d"] = img_kept / c3_total if c3_total else math.inf
        runs.append(run)
    modes: dict[str, Any] = {}
    for mode in ("images", "coordinates", "coordinates_3d"):
        if mode not in runs[0]:
            continue
        per = [x for r in runs for x in r[mode]["per_frame_ms"]]
        modes[mode] = {
            "bytes_per_frame": statistics.fmean(r[mode]["bytes_per_frame"] for r in runs),
            "total_ms_per_run": [round(r[mode]["total_ms"], 3) for r in runs],
            "per_frame_ms": _stats(per) if per else None,
            "paper_bytes_per_frame": PAPER_BYTES["coordinates" if mode != "images" else "images"],
        }
    if "coordinates_3d" in modes:
        modes["coordinates_3d"]["frames_without_shape"] = sum(r["coordinates_3d"]["frames_without_shape"] for r in runs)
        modes["coordinates_3d"]["ratio_time_per_run"] = [round(r["ratio_time_3d"], 4) for r in runs]
    modes["coordinates"]["ratio_time_per_run"] = [round(r["ratio_time"], 4) for r in runs]
    out: dict[str, Any] = {
        "experiment": "transmission (paper III.D, Fig. 12)",
        "frames": cfg.frames,
        "runs_count": cfg.runs,
        "source": source,
        "jpeg_quality": cfg.quality,
        "link": cfg.link.to_dict(),
        "counted": {
            "timing": "compute as CPU time of its thread (time.thread_time; wall time in *_wall_ms), transmission "
            "as wall time from the first byte written to the last byte read",
            "images": "JPEG encoding + transmission",
            "coordinates": "2D extraction + packing + transmission; tip, speed, velocity, no 3D shape",
            "coordinates_3d": "2D extraction + stereo reconstruction + wire encoding + packing + transmission; "
            "tip and 3D shape (frames without a shape left out of its ratio on both sides)",
        },
        **modes,
        "bytes_ratio": modes["images"]["bytes_per_frame"] / modes["coordinates"]["bytes_per_frame"],
        "paper_bytes_ratio": PAPER_BYTES["images"] / PAPER_BYTES["coordinates"],
        "runs": runs,
    }
    if "coordinates_3d" in modes:
        out["bytes_ratio_3d"] = modes["images"]["bytes_per_frame"] / modes["coordinates_3d"]["bytes_per_frame"]
    return out


def format_table(result: dict[str, Any]) -> str:
    """The result as a plain-text table (one line per run, then bytes and per-frame medians)."""
    has3 = "coordinates_3d" in result
    head = f"{'run':>4} {'images total s':>15} {'(encode s)':>11} {'coords 2D s':>12} {'(extract s)':>12}"
    head += f" {'images/2D':>10}"
    if has3:
        head += f" {'coords 3D s':>12} {'(stereo s)':>11} {'images/3D':>10}"
    lines = [
        f"transmission experiment: {result['frames']} frames x {result['runs_count']} runs, "
        f"link {result['link']['name']}, source {result['source']}, JPEG q{result['jpeg_quality']}",
        "each side counts its own compute (CPU time of one core): images encode + send; 2D extract + send; "
        "3D extract + stereo + send",
        head,
    ]
    for i, r in enumerate(result["runs"], 1):
        line = (
            f"{i:>4} {r['images']['total_ms'] / 1e3:>15.3f} {r['images']['encode_ms_total'] / 1e3:>11.3f} "
            f"{r['coordinates']['total_ms'] / 1e3:>12.3f} "
            f"{r['coordinates']['extract_ms_total'] / 1e3:>12.3f} {r['ratio_time']:>10.2f}"
        )
        if has3:
            c3 = r["coordinates_3d"]
            line += f" {c3['total_ms'] / 1e3:>12.3f} {c3['stereo_ms_total'] / 1e3:>11.3f} {r['ratio_time_3d']:>10.2f}"
        lines.append(line)
    im, co = result["images"], result["coordinates"]
    b = (
        f"bytes/frame: images {im['bytes_per_frame']:,.0f} B, coordinates 2D {co['bytes_per_frame']:,.0f} B "
        f"(ratio {result['bytes_ratio']:.1f}x)"
    )
    if has3:
        c3 = result["coordinates_3d"]
        b += (
            f", coordinates 3D {c3['bytes_per_frame']:,.0f} B (ratio {result['bytes_ratio_3d']:.1f}x; "
            f"{c3['frames_without_shape']} frame(s) without a shape left out)"
        )
    lines.append(b + f"; paper 90,939 B vs 17,038 B = {result['paper_bytes_ratio']:.1f}x")
    per = (
        f"per frame: images (encode + send) median {im['per_frame_ms']['median']:.2f} ms "
        f"p99 {im['per_frame_ms']['p99']:.2f} ms; coordinates 2D (extract + send) median "
        f"{co['per_frame_ms']['median']:.2f} ms p99 {co['per_frame_ms']['p99']:.2f} ms"
    )
    if has3 and result["coordinates_3d"]["per_frame_ms"]:
        p3 = result["coordinates_3d"]["per_frame_ms"]
        per += f"; 3D (extract + stereo + send) median {p3['median']:.2f} ms p99 {p3['p99']:.2f} ms"
    lines.append(per)
    return "\n".join(lines)


def bar_chart(result: dict[str, Any], size: tuple[int, int] = (900, 520)) -> Image:
    """A Fig. 12-like bar chart (BGR image): per run, images' encoding + transmission time beside the coordinates'
    extraction + transmission time (and, when measured, the 3D coordinates' extraction + stereo + transmission),
    in seconds."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 80, 20, 60, 70
    runs = result["runs"]
    modes = [m for m in ("images", "coordinates", "coordinates_3d") if m in runs[0]]
    vmax = max(r[m]["total_ms"] for r in runs for m in modes) / 1e3 or 1.0
    vmax *= 1.15
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, f"Transmission of {result['frames']} frames, link {result['link']['name']}", (left, 30),
                font, 0.65, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    y0, y1 = h - bottom, top
    cv2.line(img, (left, y0), (w - right, y0), (0, 0, 0), 1)
    cv2.line(img, (left, y0), (left, y1), (0, 0, 0), 1)
    for k in range(6):
        v = vmax * k / 5
        y = int(y0 - (y0 - y1) * k / 5)
        cv2.line(img, (left - 5, y), (left, y), (0, 0, 0), 1)
        cv2.putText(img, f"{v:.2f}", (8, y + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "s", (left - 30, y1 - 10), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    group = (w - left - right) / len(runs)
    bw = max(4, int(group * 0.6 / len(modes)))
    colours = {"images": (180, 110, 40), "coordinates": (60, 160, 240), "coordinates_3d": (60, 170, 60)}
    for i, r in enumerate(runs):
        cx = left + group * (i + 0.5)
        for j, mode in enumerate(modes):
            v = r[mode]["total_ms"] / 1e3
            x = int(cx + (j - len(modes) / 2) * (bw + 4))
            y = int(y0 - (y0 - y1) * v / vmax)
            cv2.rectangle(img, (x, y), (x + bw, y0), colours[mode], -1)
        cv2.putText(img, f"run {i + 1}", (int(cx - 25), y0 + 22), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    labels = {"images": "images (encode+send)", "coordinates": "2D coords (extract+send)",
              "coordinates_3d": "3D coords (+stereo)"}  # fmt: skip
    for j, mode in enumerate(modes):
        x = left + 10 + j * 250
        cv2.rectangle(img, (x, h - 30), (x + 18, h - 14), colours[mode], -1)
        cv2.putText(img, labels[mode], (x + 24, h - 16), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def write_outputs(result: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    """Write ``transmission.json`` and ``transmission.png`` into ``out_dir``; returns both paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    jpath, ppath = out_dir / "transmission.json", out_dir / "transmission.png"
    import datetime as dt
    import os
    import sys

    run = {  # the same run block as bench/results_io.py writes (bench/readme_table.py prints it)
        "date_utc": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "quick": False,
        "argv": sys.argv[1:],
        "cpus": os.cpu_count(),
    }
    jpath.write_text(json.dumps({**result, "run": run}, indent=1))
    if not cv2.imwrite(str(ppath), bar_chart(result)):
        raise ConfigError(f"cannot write {ppath}; check that --out is a writable folder")
    return jpath, ppath
