"""Benchmark of the 3D scene (docs/scene.md): cost per telemetry frame, added delay, fly-through delivery.

Setup, all on loopback, in one run:
- the real :class:`app.viewer.scene.SceneServer` (real viser 1.1.1, its own thread and port) fed telemetry at
  ``--hz`` from this process's asyncio loop, exactly as the operation site calls ``on_telemetry``;
- in the same loop and at the same instant, the 2D canvas path: the operation site's own
  :class:`app.fanout.Fanout` sending the binary frame over plain WebSockets (websockets 16);
- a separate client process holding N real viser WebSocket clients (subprotocol ``viser-v1.1.1``, decoding the
  zstd+msgpack windows, echoing their camera back at most every 20 ms as the browser does) and N canvas
  clients. Each client stamps arrival with ``time.monotonic_ns`` (system-wide CLOCK_MONOTONIC: comparable
  across the two processes).

Frame ``k`` puts the tip at x = 10 + 0.5 k mm in a straight 2 m tube (the left camera frame = world), so a
client
decodes which frame an update belongs to from the tip position (or the fly-through eye, 6 mm behind it; the
camera smoothing is off for the benchmark so the eye is exact). "Added delay" is arrival at a client minus the
moment the frame reached ``on_telemetry`` / the fan-out. "Delivered" counts (client, frame) pairs that arrived.

Runs: N = 1, 10, 50 viewers in overview; the same in fly-through (every viewer flying) on the default ``follow``
camera path (one shared eye node per frame, each page copies it into its camera); and at 50 the two per-client
paths: ``direct`` (cheap per-client camera messages) and ``handle`` (viser's public ``client.camera`` setters, the
measured baseline). For ``follow`` a "camera update delivered" is the shared eye pose reaching the socket client.

The page itself (``follow`` fly-through runs, unless ``--no-browser``): one real viser page in headless Debian
Chromium (Playwright, /usr/bin/chromium, SwiftShader: no GPU here) joins the same server and flies too. An init
script turns the follower's ``window.__telecathFly.eye`` (set by app/viewer/camera_sync.py's follower right after it
calls ``cameraControl.setLookAt``) into a hook that stamps ``performance.now()`` whenever the camera is applied at
a new frame's eye (decoded from the eye node's position). Page times are ``timeOrigin + now`` (the system wall
clock as Chromium read it at navigation) mapped onto CLOCK_MONOTONIC; ``page.evaluate`` round trips check the
mapping (its residual and the shortest half round trip, the check's bound, are reported; the bound is added to
the p99). "Page camera applied" counts every frame sent: a frame the page skipped
(newest-wins: it drew a later one first) counts with the time the page first showed that later frame, i.e.
the age of what the trainee saw; a frame never followed by any applied camera counts as lost.
Software WebGL renders this page at a few frames per second on this machine, so the figure is this machine's
page, not a GPU browser's.

Every percentile is over the samples of all passes pooled (:func:`pool_passes`), not a median of per-pass p99s.

    .venv/bin/python bench/scene.py [--quick] [--hz 30] [--seconds S] [--no-browser]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from results_io import write_results  # noqa: E402  (bench/results_io.py; this folder is on sys.path)

from app.protocol.telemetry import Relay, Telemetry, encode_telemetry, quantise_shape  # noqa: E402
from app.serving import GIL_SWITCH_INTERVAL_S  # noqa: E402

TIP0_MM, STEP_MM, BACK_MM = 10.0, 0.5, 6.0


# ------------------------------------------------------------------------------------------------ client process


def _client_main(viser_port: int, canvas_port: int, n: int, out: Any, echo_ms: float = 20.0) -> None:
    asyncio.run(_clients(viser_port, canvas_port, n, out, echo_ms))


async def _clients(viser_port: int, canvas_port: int, n: int, out: Any, echo_ms: float = 20.0) -> None:
    import websockets

    from app.scene.wire import SUBPROTOCOL, camera_message, decode_window

    tips: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    cams: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    canvas: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    stop = asyncio.Event()
    connected = 0

    async def viewer(i: int) -> None:
        nonlocal connected
        async with websockets.connect(
            f"ws://127.0.0.1:{viser_port}",
            subprotocols=[SUBPROTOCOL],
            max_size=None,
            compression=None,
            open_timeout=60,
        ) as ws:
            await ws.send(camera_message())
            connected += 1
            last_echo = 0
            while not stop.is_set():
                try:
                    data = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                t = time.monotonic_ns()
                got_cam = False
                for m in decode_window(data):
                    ty = m["type"]
                    if ty == "SetPositionMessage" and m.get("name") == "/catheter/tip":
                        tips[i].append((round((m["position"][0] - TIP0_MM) / STEP_MM), t))
                    elif (ty == "SetCameraPositionMessage" and not m.get("initial")) or (
                        ty == "SetPositionMessage" and m.get("name") == "/flythrough/wiimote"
                    ):
                        # direct/handle: this client's camera; follow: the shared eye its page copies.
                        cams[i].append((round((m["position"][0] + BACK_MM - TIP0_MM) / STEP_MM), t))
                        got_cam = True
                # The browser echoes its moved camera at most every 20 ms (viser's CameraControls throttle).
                if echo_ms > 0 and got_cam and t - last_echo > echo_ms * 1e6:
                    last_echo = t
                    await ws.send(camera_message())

    async def canvas_client(i: int) -> None:
        async with websockets.connect(f"ws://127.0.0.1:{canvas_port}", max_size=None, compression=None) as ws:
            while not stop.is_set():
                try:
                    data = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                t = time.monotonic_ns()
                if isinstance(data, bytes) and len(data) >= 8:
                    canvas[i].append((int.from_bytes(data[4:8], "little"), t))

    tasks = [asyncio.create_task(viewer(i)) for i in range(n)]
    tasks += [asyncio.create_task(canvas_client(i)) for i in range(n)]
    while connected < n:
        await asyncio.sleep(0.01)
    out.send(("connected", n))
    await asyncio.get_running_loop().run_in_executor(None, out.recv)  # "stop" from the parent
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    out.send(("done", {"tips": tips, "cams": cams, "canvas": canvas}))


# ------------------------------------------------------------------------------------------------ server side


# The page-side hook (an init script, so it exists before viser's page and the follower run): the follower keeps
# its state in window.__telecathFly and sets ``eye`` right after applying the camera; a setter on ``eye`` stamps
# the first time the camera sits at each new frame's eye (page times: timeOrigin + now, the wall clock).
_PAGE_HOOK = """
(() => {
  const st = window.__telecathFly = window.__telecathFly || {frames: 0};
  const applied = window.__benchApplied = [];
  let eye = null, lastK = null;
  Object.defineProperty(st, "eye", {
    configurable: true, enumerable: true,
    get() { return eye; },
    set(v) {
      eye = v;
      const m = window.__viserMutable, o = m && m.nodeRefFromName[st.node];
      if (!o) return;
      const k = Math.round((o.position.x + %(back)r - %(tip0)r) / %(step)r);
      if (k !== lastK) { lastK = k; applied.push([k, performance.timeOrigin + performance.now()]); }
    },
  });
})();
"""


def _browser_main(viser_port: int, conn: Any) -> None:
    """One real viser page in headless Chromium; reports the (frame, applied at CLOCK_MONOTONIC ns) pairs.

    Page times are ``performance.timeOrigin + performance.now()`` (the system's wall clock, which Chromium reads
    once at navigation), mapped onto CLOCK_MONOTONIC with this process's ``time.time_ns() - time.monotonic_ns()``;
    ``page.evaluate`` round trips check the mapping (the mapped page time must fall inside the round trip; the
    check's error bound is the shortest half round trip)."""
    from playwright.sync_api import sync_playwright

    wall_minus_mono = time.time_ns() - time.monotonic_ns()

    def check() -> tuple[float, float]:
        """(page time mapped to monotonic minus the round trip's midpoint, half round trip), ns, best of 5."""
        best = (0.0, float("inf"))
        for _ in range(5):
            a = time.monotonic_ns()
            b = page.evaluate("() => performance.timeOrigin + performance.now()")
            c = time.monotonic_ns()
            if (c - a) / 2 < best[1]:
                best = (b * 1e6 - wall_minus_mono - (a + c) / 2, (c - a) / 2)
        return best

    args = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-timer-throttling",
            "--disable-renderer-backgrounding", "--disable-backgrounding-occluded-windows"]  # fmt: skip
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path="/usr/bin/chromium", args=args, headless=True)
        try:
            page = b.new_context(viewport={"width": 480, "height": 320}).new_page()
            page.add_init_script(_PAGE_HOOK % {"back": BACK_MM, "tip0": TIP0_MM, "step": STEP_MM})
            page.goto(f"http://127.0.0.1:{viser_port}/")
            page.wait_for_function(
                "() => window.__viserMutable && window.__viserMutable.cameraControl", timeout=120_000
            )
            conn.send(("ready",))
            assert conn.recv() == "go"
            frames0, t0 = page.evaluate("() => [window.__telecathFly.frames, performance.now()]")
            c0 = check()
            assert conn.recv() == "stop"
            raw, frames1, t1 = page.evaluate(
                "() => [window.__benchApplied, window.__telecathFly.frames, performance.now()]"
            )
            c1 = check()
        finally:
            b.close()
    conn.send(
        (
            "data",
            {
                "applied": [(int(k), int(t * 1e6 - wall_minus_mono)) for k, t in raw],
                "clock_check_ms": [c0[0] / 1e6, c1[0] / 1e6],
                "clock_error_bound_ms": min(c0[1], c1[1]) / 1e6,
                "page_fps": (frames1 - frames0) / ((t1 - t0) / 1e3) if t1 > t0 else float("nan"),
            },
        )
    )


def page_camera_delays(arrivals: dict[int, int], applied: list[tuple[int, int]]) -> tuple[list[float], int, int]:
    """Age (ms) at which each sent frame's camera, or a newer one, was first applied in the page; with the count
    of frames applied exactly and the count never followed by any applied camera (lost)."""
    firsts: dict[int, int] = {}
    for k, t in applied:  # t: CLOCK_MONOTONIC ns
        if k in arrivals and k not in firsts:
            firsts[k] = t
    ks = sorted(firsts)
    out: list[float] = []
    lost = 0
    for k, t_sent in sorted(arrivals.items()):
        later = [firsts[j] for j in ks if j >= k and firsts[j] >= t_sent]
        if not later:
            lost += 1
            continue
        out.append((min(later) - t_sent) / 1e6)
    return out, len(firsts), lost


def _tube_tree() -> Any:
    from app.scene.vessels import Branch, VesselTree

    x = np.linspace(0.0, 2000.0, 401)
    pts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    return VesselTree([Branch("tube", pts, np.full(len(x), 15.0))])


def _frame(k: int, now_ns: int) -> Telemetry:
    tip = TIP0_MM + STEP_MM * k
    n = min(200, max(2, int(tip / 2.0)))
    xs = np.linspace(0.0, tip, n)
    shape = np.stack([xs, np.zeros(n), np.zeros(n)], axis=1)
    return Telemetry(
        frame_id=k,
        t_capture_ns=now_ns - 40_000_000,
        t_processed_ns=now_ns - 30_000_000,
        t_sent_ns=now_ns - 29_000_000,
        tip_px=(320.0, 240.0),
        speed_px_s=15.0,
        moving=True,
        velocity_px_s=(15.0, 0.0),
        speed_mm_s=15.0,
        force_n=0.3,
        tip_mm=(tip, 0.0, 0.0),
        shape=quantise_shape(shape),
        relay=Relay(now_ns, now_ns, 0, 200_000),
    )


class _Site:
    def __init__(self, hello: Any) -> None:
        self.hello = hello

    def subscribe(self, s: Any) -> None: ...

    def unsubscribe(self, s: Any) -> None: ...

    async def send_command(self, msg: Any, *, origin: str) -> None: ...

    def latest_hello(self) -> Any:
        return self.hello

    def latest_chart(self) -> None:
        return None


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of a process (Linux /proc), seconds."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


async def run_config(
    n: int, mode: str, camera_path: str, hz: float, seconds: float, echo_ms: float = 20.0, browser: bool = False
) -> dict[str, Any]:
    import websockets

    from app.fanout import Fanout
    from app.protocol.messages import HelloMsg
    from app.scene.flythrough import FlyThroughConfig
    from app.scene.vessels import tube_mesh
    from app.viewer.scene import SceneServer, SceneSettings

    eye = [float(v) for v in np.eye(4).reshape(-1)]
    hello = HelloMsg(
        site="surgery",
        image_size=(640, 480),
        fps=hz,
        camera_models={
            "left": {
                "K": [800, 0, 320, 0, 800, 240, 0, 0, 1.0],
                "dist": [0.0] * 5,
                "size": [640, 480],
                "T_world_camera": eye,
            }
        },
    )
    tree = _tube_tree()
    settings = SceneSettings(camera_path=camera_path, flythrough=FlyThroughConfig(tau_s=0.0, back_mm=BACK_MM))  # type: ignore[arg-type]
    sc = SceneServer(settings, phantom=tree, mesh=tube_mesh(tree, sides=12))
    await sc.start(_Site(hello))
    fan = Fanout()

    async def canvas_handler(ws: Any) -> None:
        c = fan.add(ws.send, ws.send, name="canvas")
        try:
            await ws.wait_closed()
        finally:
            await fan.remove(c)

    canvas_server = await websockets.serve(canvas_handler, "127.0.0.1", 0, compression=None)
    canvas_port = canvas_server.sockets[0].getsockname()[1]
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_client_main, args=(sc.port, canvas_port, n, child, echo_ms), daemon=True)
    proc.start()
    loop = asyncio.get_running_loop()
    msg = await loop.run_in_executor(None, parent.recv)
    assert msg[0] == "connected"
    page = page_proc = None
    if browser:
        page, page_child = ctx.Pipe()
        page_proc = ctx.Process(target=_browser_main, args=(sc.port, page_child), daemon=True)
        page_proc.start()
        assert (await loop.run_in_executor(None, page.recv))[0] == "ready"
    t0 = time.monotonic()
    while len(sc._clients) < n + (1 if browser else 0) or len(fan.clients) < n:
        if time.monotonic() - t0 > 60:
            raise RuntimeError(f"only {len(sc._clients)} viser / {len(fan.clients)} canvas clients registered")
        await asyncio.sleep(0.01)
    if mode == "fly-through":
        for cid in sc.viewer_ids:
            sc.set_view_mode(cid, "fly-through")
    await asyncio.sleep(0.5)  # let the replay of late joiners drain
    if page is not None:
        page.send("go")
    sc.stats.tick_ms.clear()
    sc.stats.camera_ms.clear()
    arrivals: dict[int, int] = {}
    publish_us: list[float] = []
    period = 1.0 / hz
    n_frames = int(seconds * hz)
    cpu0, child0 = time.process_time(), _proc_cpu_s(proc.pid)
    start = time.monotonic()
    for k in range(n_frames):
        target = start + k * period
        dt = target - time.monotonic()
        if dt > 0:
            await asyncio.sleep(dt)
        now = time.monotonic_ns()
        fr = _frame(k, now)
        raw = encode_telemetry(fr)
        t_a = time.monotonic_ns()
        arrivals[k] = t_a
        sc.on_telemetry(fr, raw)
        fan.publish_frame(raw)
        publish_us.append((time.monotonic_ns() - t_a) / 1e3)
    wall = time.monotonic() - start
    cpu_server = (time.process_time() - cpu0) / wall
    cpu_clients = (_proc_cpu_s(proc.pid) - child0) / wall
    await asyncio.sleep(1.0)  # drain
    page_data: dict[str, Any] | None = None
    if page is not None and page_proc is not None:
        page.send("stop")
        _t, page_data = await loop.run_in_executor(None, page.recv)
        page_proc.join(30)
    parent.send("stop")
    _tag, data = await loop.run_in_executor(None, parent.recv)
    proc.join(10)
    tick_ms = list(sc.stats.tick_ms)
    cam_ms = list(sc.stats.camera_ms)
    await sc.stop()
    canvas_server.close()
    await canvas_server.wait_closed()
    await fan.aclose()

    def delays(per_client: list[list[tuple[int, int]]]) -> tuple[list[float], float]:
        ds: list[float] = []
        got = 0
        for recs in per_client:
            seen: dict[int, int] = {}
            for fid, t in recs:
                if fid in arrivals and fid not in seen:
                    seen[fid] = t
            got += len(seen)
            ds.extend((t - arrivals[f]) / 1e6 for f, t in seen.items())
        return ds, got / (n_frames * n)

    page_d: list[float] = []
    page_exact = page_lost = 0
    if page_data is not None:
        page_d, page_exact, page_lost = page_camera_delays(arrivals, page_data["applied"])
    tip_d, tip_share = delays(data["tips"])
    cam_d, cam_share = delays(data["cams"])
    can_d, can_share = delays(data["canvas"])
    # follow: the eye-node update is part of the tick; direct/handle: the per-client pushes come after it.
    if mode == "fly-through" and camera_path != "follow":
        total = [a + b for a, b in zip(tick_ms, cam_ms, strict=False)]
    else:
        total = tick_ms
    return {
        "clients": n,
        "mode": mode,
        "camera_path": camera_path,
        "hz": hz,
        "echo_ms": echo_ms,
        "frames": n_frames,
        "tick_ms_median": statistics.median(tick_ms) if tick_ms else None,
        "tick_ms_p99": _pct(tick_ms, 99),
        "camera_ms_median": statistics.median(cam_ms) if cam_ms else None,
        "camera_ms_p99": _pct(cam_ms, 99) if cam_ms else None,
        "update_ms_median": statistics.median(total) if total else None,
        "update_ms_p99": _pct(total, 99),
        "scene_delay_ms_median": _pct(tip_d, 50),
        "scene_delay_ms_p99": _pct(tip_d, 99),
        "scene_delivered": tip_share,
        "camera_delay_ms_median": _pct(cam_d, 50) if mode == "fly-through" else None,
        "camera_delay_ms_p99": _pct(cam_d, 99) if mode == "fly-through" else None,
        "camera_delivered": cam_share if mode == "fly-through" else None,
        "canvas_delay_ms_median": _pct(can_d, 50),
        "canvas_delay_ms_p99": _pct(can_d, 99),
        "canvas_delivered": can_share,
        "canvas_publish_us_median": statistics.median(publish_us),
        "added_vs_2d_ms_median": _pct(tip_d, 50) - _pct(can_d, 50),
        "added_vs_2d_ms_p99": _pct(tip_d, 99) - _pct(can_d, 99),
        "page_camera_applied_ms_median": _pct(page_d, 50) if page_data else None,
        "page_camera_applied_ms_p99": _pct(page_d, 99) if page_data else None,
        "page_frames_applied_exactly": page_exact / n_frames if page_data else None,
        "page_frames_lost": page_lost if page_data else None,
        "page_clock_error_bound_ms": page_data["clock_error_bound_ms"] if page_data else None,
        "page_clock_check_ms": page_data["clock_check_ms"] if page_data else None,
        "page_fps": page_data["page_fps"] if page_data else None,
        "cpu_server_cores": cpu_server,
        "cpu_clients_cores": cpu_clients,
        "loadavg_1min": os.getloadavg()[0],
        # the samples behind the percentiles, pooled across passes by pool_passes (not written to scene.json)
        "_samples": {
            "tick_ms": tick_ms,
            "camera_ms": cam_ms,
            "update_ms": total,
            "scene_delay_ms": tip_d,
            "camera_delay_ms": cam_d if mode == "fly-through" else [],
            "canvas_delay_ms": can_d,
            "page_camera_applied_ms": page_d,
        },
    }


#: Figure key -> (sample list, percentile): recomputed over the samples of every pass pooled.
POOLED = {
    f"{name}_{stat}": (name, q)
    for name in (
        "tick_ms",
        "camera_ms",
        "update_ms",
        "scene_delay_ms",
        "camera_delay_ms",
        "canvas_delay_ms",
        "page_camera_applied_ms",
    )
    for stat, q in (("median", 50), ("p99", 99))
}


def pool_passes(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """One configuration's figures over all its passes: every delay percentile over the samples of all passes
    pooled (a p99 over all frames, not the median of each pass's p99); other numbers the median over passes
    (the machine is shared: passes differ); the added-vs-2D figures from the pooled percentiles."""
    agg: dict[str, Any] = {k: v for k, v in rows[0].items() if k != "_samples"}
    for k, v in rows[0].items():
        if k == "_samples" or k in POOLED:
            continue
        if isinstance(v, float) or (v is None and any(isinstance(r[k], float) for r in rows)):
            vals = [r[k] for r in rows if isinstance(r[k], float) and not np.isnan(r[k])]
            agg[k] = float(np.median(vals)) if vals else None
    for k, (name, q) in POOLED.items():
        if rows[0].get(k) is None:
            continue  # not measured in this configuration (e.g. no camera in overview)
        pooled = [x for r in rows for x in r["_samples"][name]]
        agg[k] = _pct(pooled, q) if pooled else None
    if agg.get("scene_delay_ms_median") is not None and agg.get("canvas_delay_ms_median") is not None:
        agg["added_vs_2d_ms_median"] = agg["scene_delay_ms_median"] - agg["canvas_delay_ms_median"]
        agg["added_vs_2d_ms_p99"] = agg["scene_delay_ms_p99"] - agg["canvas_delay_ms_p99"]
    if agg.get("page_frames_lost") is not None:
        agg["page_frames_lost"] = sum(r["page_frames_lost"] or 0 for r in rows)  # a count: summed, not a median
        agg["page_clock_error_bound_ms"] = max(r["page_clock_error_bound_ms"] or 0.0 for r in rows)
        if agg.get("page_camera_applied_ms_p99") is not None:
            # the page's clock is known to +- its bound: the p99 a user could see is at most this much later
            agg["page_camera_applied_ms_p99_plus_bound"] = (
                agg["page_camera_applied_ms_p99"] + agg["page_clock_error_bound_ms"]
            )
    agg["passes"] = len(rows)
    agg["samples_pooled"] = {name: sum(len(r["_samples"][name]) for r in rows) for name in rows[0]["_samples"]}
    return agg


def _fmt(v: Any, spec: str = ".2f") -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "–"
    return format(v, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 s per run, one pass (default: 5 s, two passes)")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--repeats", type=int, default=None, help="passes over all configurations, interleaved")
    ap.add_argument("--hz", type=float, default=30.0)
    ap.add_argument("--clients", type=str, default="1,10,50")
    ap.add_argument(
        "--echo-ms",
        type=float,
        default=20.0,
        help="fake browsers echo their camera at most this often after a camera update (0 = never)",
    )
    ap.add_argument("--only", type=str, default=None, help="run one configuration, e.g. 50:fly-through:follow")
    ap.add_argument(
        "--switch-interval-ms",
        type=float,
        default=GIL_SWITCH_INTERVAL_S * 1000,
        help="sys.setswitchinterval for the server process (default: what the operation site sets with the 3D "
        "view, app.serving.GIL_SWITCH_INTERVAL_S; Python's own default is 5 ms)",
    )
    ap.add_argument(
        "--no-browser", action="store_true", help="skip the headless Chromium page in the fly-through follow runs"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "scene.json")
    args = ap.parse_args(argv)
    if args.switch_interval_ms is not None:
        sys.setswitchinterval(args.switch_interval_ms / 1000.0)
    seconds = args.seconds or (3.0 if args.quick else 5.0)
    repeats = args.repeats or (1 if args.quick else 2)
    counts = [int(c) for c in args.clients.split(",")]
    runs: list[tuple[int, str, str]] = [(n, "overview", "follow") for n in counts]
    runs += [(n, "fly-through", "follow") for n in counts]
    runs += [(max(counts), "fly-through", "direct"), (max(counts), "fly-through", "handle")]
    if args.only:
        n_s, mode_s, path_s = args.only.split(":")
        runs = [(int(n_s), mode_s, path_s)]
    passes: list[list[dict[str, Any]]] = []
    for rep in range(repeats):
        one = []
        for n, mode, path in runs:
            page = not args.no_browser and mode == "fly-through" and path == "follow"
            r = asyncio.run(run_config(n, mode, path, args.hz, seconds, args.echo_ms, browser=page))
            one.append(r)
            print(
                f"  pass {rep + 1}: {n:>2} clients {mode:<11} {path:<6}: update {_fmt(r['update_ms_median'])} ms, "
                f"3D p99 {_fmt(r['scene_delay_ms_p99'], '.1f')} ms, 2D p99 {_fmt(r['canvas_delay_ms_p99'], '.1f')}"
                f" ms, CPU server {r['cpu_server_cores']:.2f} clients {r['cpu_clients_cores']:.2f} cores, "
                f"load {r['loadavg_1min']:.1f}",
                file=sys.stderr,
            )
        passes.append(one)
    # Per configuration: percentiles over the samples of all passes pooled, other figures the median over passes.
    results = [pool_passes([p[i] for p in passes]) for i in range(len(runs))]
    hdr = (
        f"{'clients':>7} {'mode':<11} {'cam path':<8} {'update ms p50/p99':>18} {'3D delay ms p50/p99':>20} "
        f"{'3D deliv':>8} {'cam delay p50/p99':>18} {'cam deliv':>9} {'2D delay p50/p99':>17} {'2D deliv':>8} "
        f"{'load':>5}"
    )
    print(
        f"\nscene benchmark at {args.hz:g} Hz, {seconds:g} s per run, median of {repeats} interleaved pass(es) "
        f"(loopback, {os.cpu_count()} cores, 1-min load {min(r['loadavg_1min'] for r in results):.1f}-"
        f"{max(r['loadavg_1min'] for r in results):.1f})\n"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        print(
            f"{r['clients']:>7} {r['mode']:<11} {r['camera_path']:<8} "
            f"{_fmt(r['update_ms_median']):>8}/{_fmt(r['update_ms_p99']):<9} "
            f"{_fmt(r['scene_delay_ms_median'], '.1f'):>10}/{_fmt(r['scene_delay_ms_p99'], '.1f'):<9} "
            f"{_fmt(r['scene_delivered'], '.1%'):>8} "
            f"{_fmt(r['camera_delay_ms_median'], '.1f'):>8}/{_fmt(r['camera_delay_ms_p99'], '.1f'):<9} "
            f"{_fmt(r['camera_delivered'], '.1%'):>9} "
            f"{_fmt(r['canvas_delay_ms_median'], '.1f'):>8}/{_fmt(r['canvas_delay_ms_p99'], '.1f'):<8} "
            f"{_fmt(r['canvas_delivered'], '.1%'):>8} {r['loadavg_1min']:>5.1f}"
        )
    for r in results:
        if r.get("page_camera_applied_ms_median") is not None:
            print(
                f"page (headless Chromium, software WebGL, {_fmt(r['page_fps'], '.0f')} frames/s) with {r['clients']} "
                f"flying: camera applied {_fmt(r['page_camera_applied_ms_median'], '.1f')}/"
                f"{_fmt(r['page_camera_applied_ms_p99'], '.1f')} ms p50/p99 after the send "
                f"(clock bound {_fmt(r['page_clock_error_bound_ms'], '.2f')} ms), "
                f"{_fmt(r['page_frames_applied_exactly'], '.0%')} of frames applied themselves, "
                f"{r['page_frames_lost']} lost"
            )
    fly50 = next(
        (
            r
            for r in results
            if r["mode"] == "fly-through" and r["camera_path"] == "follow" and r["clients"] == max(counts)
        ),
        None,
    )
    target = None
    if fly50 is not None:
        ok = (fly50["camera_delivered"] or 0) >= 0.95 and (fly50["camera_delay_ms_p99"] or 1e9) <= 20.0
        target = {
            "clients": fly50["clients"],
            "camera_delivered": fly50["camera_delivered"],
            "camera_delay_ms_p99": fly50["camera_delay_ms_p99"],
            "met": ok,
        }
        print(
            f"\ntarget (>= 95% delivered, p99 <= 20 ms, {fly50['clients']} flying at {args.hz:g} Hz): "
            f"{'MET' if ok else 'NOT MET'} ({_fmt(fly50['camera_delivered'], '.1%')}, "
            f"p99 {_fmt(fly50['camera_delay_ms_p99'], '.1f')} ms)"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_results(
        args.out,
        {
            "hz": args.hz,
            "seconds": seconds,
            "repeats": repeats,
            "echo_ms": args.echo_ms,
            "cpu_count": os.cpu_count(),
            "runs": results,
            "passes": [[{k: v for k, v in r.items() if k != "_samples"} for r in p] for p in passes],
            "target": target,
        },
        quick=args.quick,
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
