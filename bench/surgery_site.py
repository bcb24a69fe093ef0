"""What the live surgery site sustains on the simulator: frames/s and capture -> sent time, stereo off vs on.

    .venv/bin/python bench/surgery_site.py            # 3 configurations x 450 frames (~1 min)
    .venv/bin/python bench/surgery_site.py --quick    # 3 x 150 frames (~20 s)

Each configuration runs the real server (uvicorn on 127.0.0.1, port 0, the capture thread, the paper's tracker,
and for stereo the sim left/right pair + :class:`app.stereo.reconstruct.StereoReconstructor`) while a client
drives the catheter at 5 mm/s and reads ``/ws/telemetry``. Baseline in the same run: stereo off (front camera
only). Reported: frames/s over the run, frames the capture loop skipped, capture -> sent (the site's own time:
render + track + 3D + hand-over + queueing), capture -> received by the client, stereo step time, and bytes
per telemetry frame with the shape. The machine's load average is printed too: on a shared 2-core machine the
figures are only comparable within one run. Writes ``bench/results/surgery_site.json``.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from results_io import write_results  # noqa: E402  (bench/results_io.py; this folder is on sys.path)
from websockets.sync.client import connect  # noqa: E402

from app.protocol.messages import CommandMsg, dump_message  # noqa: E402
from app.protocol.telemetry import decode_telemetry  # noqa: E402
from app.serving import QuietServer, bound_port, make_config  # noqa: E402
from app.surgery_site.server import create_app  # noqa: E402
from app.surgery_site.settings import SurgerySettings  # noqa: E402
from app.surgery_site.world import make_reconstructor, make_tracker, make_world  # noqa: E402

TOKEN = "bench-link-token-0123456789"
CONFIGS = (("stereo off (baseline)", False, 1), ("stereo every frame", True, 1), ("stereo every 2nd", True, 2))


def _pct(v: list[float], p: float) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, round(p * (len(s) - 1)))]


def cpu_per_frame(stereo: bool, every: int, frames: int = 60) -> dict[str, float]:
    """CPU time (``time.thread_time``, this thread only, so other processes' load does not count) of the
    capture thread's work per frame: render, track, and the stereo step when due."""
    import cv2

    cv2.setNumThreads(1)
    settings = SurgerySettings(link_token=TOKEN, port=0, use_stereo=stereo, stereo_every=every)
    world = make_world(settings)
    tracker = make_tracker(settings, world)
    rec = make_reconstructor(settings, world)
    t = time.monotonic_ns()
    world.command(5.0, 0.0, t)
    render = track = stereo_t = 0.0
    for _ in range(frames):
        t += 33_333_333
        c0 = time.thread_time()
        f = world.grab(t)
        c1 = time.thread_time()
        tracker.track(f.images["front"], f.t_capture_ns)
        c2 = time.thread_time()
        if rec is not None and f.frame_id % every == 0:
            rec.reconstruct(f.images["left"], f.images["right"])
        c3 = time.thread_time()
        render, track, stereo_t = render + c1 - c0, track + c2 - c1, stereo_t + c3 - c2
    cv2.setNumThreads(-1)
    k = 1e3 / frames
    total = (render + track + stereo_t) * k
    return {"render_ms": render * k, "track_ms": track * k, "stereo_ms": stereo_t * k, "total_ms": total,
            "one_core_capacity_fps": 1e3 / total}  # fmt: skip


def run(stereo: bool, every: int, frames: int) -> dict[str, Any]:
    settings = SurgerySettings(link_token=TOKEN, port=0, use_stereo=stereo, stereo_every=every, watchdog_ms=1000)
    world = make_world(settings)
    app = create_app(settings, world, make_tracker(settings, world))
    server = QuietServer(make_config(app, "127.0.0.1", 0))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.01)
    url = f"ws://127.0.0.1:{bound_port(server)}"
    headers = {"Authorization": f"Bearer {TOKEN}"}
    got: list[tuple[Any, int, int]] = []
    try:
        with (
            connect(url + "/ws/telemetry", additional_headers=headers, compression=None) as tel,
            connect(url + "/ws/control", additional_headers=headers, compression=None) as ctl,
        ):
            seq = 0
            while len(got) < frames:
                m = tel.recv(timeout=10)
                if not isinstance(m, bytes):
                    continue
                got.append((decode_telemetry(m), len(m), time.monotonic_ns()))
                seq += 1
                insert = 5.0 if (len(got) // 150) % 2 == 0 else -5.0  # in and back, stays in the arch
                ctl.send(
                    dump_message(
                        CommandMsg(seq=seq, insert_mm_s=insert, rotate_deg_s=0.0, t_client_ns=time.monotonic_ns())
                    )
                )
        site = app.state.site
        skipped = site._capture.skipped if site._capture is not None else 0
    finally:
        server.should_exit = True
        thread.join(10)
    fr = [g[0] for g in got[10:]]  # the first frames include start-up (first acquisition, JIT caches)
    span_s = (fr[-1].t_capture_ns - fr[0].t_capture_ns) / 1e9
    sent = [(f.t_sent_ns - f.t_capture_ns) / 1e6 for f in fr]
    recv = [(g[2] - g[0].t_capture_ns) / 1e6 for g in got[10:]]
    d3 = [(f.stages.t_3d_done_ns - f.t_processed_ns) / 1e6 for f in fr if f.shape is not None and f.stages]
    shaped = [g[1] for g in got[10:] if g[0].shape is not None]
    return {
        "fps": (len(fr) - 1) / span_s,
        "frames": len(fr),
        "skipped_by_capture_loop": int(skipped),
        "capture_to_sent_ms": {"median": statistics.median(sent), "p99": _pct(sent, 0.99)},
        "capture_to_received_ms": {"median": statistics.median(recv), "p99": _pct(recv, 0.99)},
        "stereo_step_ms_median": statistics.median(d3) if d3 else None,
        "frames_with_shape": len(shaped),
        "bytes_per_frame_with_shape": max(shaped) if shaped else None,
        "bytes_per_frame": statistics.median([g[1] for g in got[10:]]),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="150 frames per configuration instead of 450")
    args = ap.parse_args()
    n = 150 if args.quick else 450
    logging.getLogger("app").setLevel(logging.ERROR)  # each run ends with a (correct) link-drop stop warning
    load_before = os.getloadavg()[0]
    results = {name: run(stereo, every, n) for name, stereo, every in CONFIGS}
    cpu = {name: cpu_per_frame(stereo, every) for name, stereo, every in CONFIGS}
    base = results[CONFIGS[0][0]]
    print(f"surgery site on the simulator, {n} frames per configuration, load average {load_before:.1f} (2 cores)")
    print(f"{'configuration':24} {'fps':>6} {'skip':>5} {'cap->sent med/p99 ms':>22} {'cap->recv med/p99':>18} "
          f"{'3D ms':>6} {'B/frame':>8} {'x base':>7}")  # fmt: skip
    for name, r in results.items():
        cs, cr = r["capture_to_sent_ms"], r["capture_to_received_ms"]
        d3 = f"{r['stereo_step_ms_median']:.1f}" if r["stereo_step_ms_median"] is not None else "-"
        ratio = cs["median"] / base["capture_to_sent_ms"]["median"]
        size = r["bytes_per_frame_with_shape"] or r["bytes_per_frame"]
        print(
            f"{name:24} {r['fps']:6.1f} {r['skipped_by_capture_loop']:5d} {cs['median']:10.1f} / {cs['p99']:6.1f}"
            f" {cr['median']:9.1f} / {cr['p99']:6.1f} {d3:>6} {size:8.0f} {ratio:7.2f}"
        )
    print(f"\n{'CPU per frame, one core':24} {'render':>7} {'track':>6} {'stereo':>7} {'total ms':>9} {'capacity':>9}")
    for name, c in cpu.items():
        print(
            f"{name:24} {c['render_ms']:7.2f} {c['track_ms']:6.2f} {c['stereo_ms']:7.2f} {c['total_ms']:9.2f}"
            f" {c['one_core_capacity_fps']:7.0f}/s"
        )
    for name in results:
        results[name]["cpu_per_frame"] = cpu[name]
    out = ROOT / "bench" / "results" / "surgery_site.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_results(out, {"frames": n, "load_average": load_before, "results": results}, quick=args.quick)
    print(f"wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
