"""Where a frame's 2D telemetry waits behind the stereo step on the surgery site's capture path (issue 21, B).

One process as the surgery site runs it in the default configuration (simulator: three 640x480 cameras; paper
tracker; stereo every 2nd frame), a capture thread paced at 30 Hz and an asyncio loop thread (the server's),
the frame handed to the loop with ``call_soon_threadsafe`` as app/surgery_site/capture_loop.py does. Per frame:
its age (capture to the loop running its delivery), for three arrangements of the stereo step:

* ``inline``: after the 2D tracking, before the hand-over (as app/surgery_site/pipeline.py does now);
* ``split``: the 2D telemetry handed over first, then the stereo step on the capture thread;
* ``thread``: the stereo pair given to a worker thread (newest pair wins), the 2D handed over at once.

    .venv/bin/python bench/capture_split.py {inline|split|thread} [FRAMES]

Prints one JSON line: median and p90 of the age on the loop (all frames, stereo frames, the others), the stereo
step's duration, how many stereo steps ran, the load average. A diagnostic; it writes no result file.
"""

import asyncio
import contextlib
import json
import os
import queue
import sys
import threading
import time

import numpy as np

sys.path.insert(0, str(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
os.environ.setdefault("TELECATH_LINK_TOKEN", "x" * 32)  # the settings want one; no link is opened
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.world import make_reconstructor, make_tracker, make_world

MODES = ("inline", "split", "thread")


def _med(v: list[float]) -> list[float] | None:
    return [round(float(np.median(v)), 2), round(float(np.percentile(v, 90)), 2)] if v else None


def main() -> int:
    mode = sys.argv[1] if len(sys.argv) > 1 else ""
    if mode not in MODES:
        print(__doc__)
        return 2
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 600
    settings = SurgerySettings.from_env(os.environ)
    world = make_world(settings)
    rec = make_reconstructor(settings, world)
    tracker = make_tracker(settings, world)
    assert rec is not None, "the default configuration reconstructs"
    pairs: queue.Queue[tuple[np.ndarray, np.ndarray] | None] = queue.Queue(maxsize=1)
    stereo_ms: list[float] = []

    def stereo(left: np.ndarray, right: np.ndarray) -> None:
        t = time.perf_counter_ns()
        with contextlib.suppress(Exception):  # a failed reconstruction costs its time all the same
            rec.reconstruct(left, right)
        stereo_ms.append((time.perf_counter_ns() - t) / 1e6)

    def worker() -> None:
        while (item := pairs.get()) is not None:
            stereo(*item)

    if mode == "thread":
        threading.Thread(target=worker, daemon=True).start()
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    on_loop: list[tuple[int, float]] = []  # (frame id parity, age when the loop ran its delivery)

    def deliver(fid: int, t_cap: int) -> None:
        on_loop.append((fid % 2, (time.monotonic_ns() - t_cap) / 1e6))

    world.command(5.0, 10.0, time.monotonic_ns(), None)
    period = 1_000_000_000 // 30
    t_next = time.monotonic_ns()
    for i in range(n):
        now = time.monotonic_ns()
        if i % 30 == 0:
            world.command(5.0, 10.0, now, None)
        f = world.grab(now)
        world.update(time.monotonic_ns())
        tracker.track(f.images["front"], f.t_capture_ns)
        due = f.frame_id % 2 == 0
        if mode == "inline" and due:
            stereo(f.images["left"], f.images["right"])
        loop.call_soon_threadsafe(deliver, f.frame_id, f.t_capture_ns)
        if mode == "split" and due:
            stereo(f.images["left"], f.images["right"])
        if mode == "thread" and due:
            with contextlib.suppress(queue.Full):  # the worker is busy: newest pair wins next time
                pairs.put_nowait((f.images["left"], f.images["right"]))
        t_next += period
        wait = (t_next - time.monotonic_ns()) / 1e9
        if wait > 0:
            time.sleep(wait)
        else:
            t_next = time.monotonic_ns()
    pairs.put(None)
    time.sleep(0.2)
    r = on_loop[10:]
    print(
        json.dumps(
            {
                "mode": mode,
                "age_on_loop_ms": _med([a for _, a in r]),
                "stereo_frames": _med([a for p, a in r if p == 0]),
                "other_frames": _med([a for p, a in r if p == 1]),
                "stereo_ms": _med(stereo_ms),
                "stereo_done": len(stereo_ms),
                "load": round(os.getloadavg()[0], 1),
            }
        )
    )
    loop.call_soon_threadsafe(loop.stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
