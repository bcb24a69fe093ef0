"""Drive benchmark (issue 16): a trainee drives 10 s at 3 mm/s in headless Chromium over each impaired link.

    .venv/bin/python bench/drive.py [--quick] [--seconds S] [--presets a,b] [--modes coordinates,images]
                                    [--kernel-loss 1,3 | --no-kernel-loss] [--nice N] [--nice-process-only]
                                    [--link-in-operation-site]

For each row: a fresh surgery site in its own process (the 2D simple world with the paper's tracker, as
bench/delay.py; production safety: disarmed at start, 100 ms watchdog, 3 s hold limit; its speed limit set to
6 mm/s so that the page's key speed, half the limit, is 3 mm/s), the operation site in this process dialling it
through the link (the impairment proxy on an event loop of its own, in its own thread, as a network is not
the operation site's CPU; ``--link-in-operation-site``: on the operation site's loop, as before 2026-12-17),
and two Chromium pages on the real page: the instructor hands control to the trainee, the
trainee presses Arm and holds ↑ for ``--seconds``. Measured per row and feedback mode:

- travel achieved / commanded: the manipulator's depth change (the surgery site's status, before the key is
  pressed and 1 s after it is released) over 3 mm/s times the time the page saw the key held;
- disarms (armed -> disarmed in the surgery site's status, plus commands refused as ``not_armed``) and holds
  (``hold`` events), late commands dropped by the surgery site;
- command -> applied p50/p99 (key press in the browser -> applied by the manipulator, delay tracker; from the
  frames' MANIP section, so coordinates mode only) and
  capture -> drawn p50/p99 (every frame the trainee's page drew; frames it never drew have no figure, and the
  count of frames drawn is given);
- the page's send interval p50/p99/max;
- where the travel went (``where_lost``, bench/drive_trace.py): each hop's command intervals, each hold
  attributed to the hop that held its commands back, the time spent holding, and each process's event-loop lag
  and GC pauses.

``--nice N`` puts the bench and Chromium's processes in autogroups of their own at nice N (bench/cli_common.py:
on this kernel nice alone only ranks processes within one session); ``--nice-process-only`` is the old
behaviour, for a baseline.

Links: every preset of app/net/presets.py through the in-project proxy (app/netlab/impairment.py: loss modelled as
stalls), and ``--kernel-loss`` rows: the surgery site inside a network namespace behind a veth pair whose
receiving side drops N % of packets with nftables (app/netlab/netns.py), with the china-japan delay and jitter of
the proxy stacked on top (loss 0 in the proxy: the kernel's TCP recovers real lost packets). Those rows need
root, ``ip``/``tc``/``nft`` and app/netlab/netns.py; otherwise they are reported as skipped with the reason.

Targets: >= 98 % of the commanded travel on china-japan, >= 85 % on poor-link and at 1 % kernel loss, 0 disarms
on every row. Timing figures depend on the machine's load (the load average is written with them).
Writes bench/results/drive.json and prints the table (docs/delay.md, "Driving over the link").
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from cli_common import add_nice_argument, apply_nice, nice_descendant_autogroups  # noqa: E402  (bench/cli_common.py)
from delay import CHROMIUM_ARGS, TOKEN, Served, q, wait_for  # noqa: E402
from drive_trace import HopTimes, attribute_holds, gap_stats  # noqa: E402  (bench/drive_trace.py)
from results_io import write_results  # noqa: E402  (bench/results_io.py)

from app.interfaces import ManipulatorLimits  # noqa: E402
from app.net.link_settings import LinkSettings  # noqa: E402
from app.net.presets import PRESETS, preset  # noqa: E402
from app.netlab.dashboard import DelayMonitor, ImpairmentComponent  # noqa: E402
from app.netlab.impairment import ImpairmentProxy  # noqa: E402
from app.operation_site.server import create_app as create_operation_app  # noqa: E402
from app.operation_site.settings import OperationSettings  # noqa: E402
from app.protocol.messages import CommandMsg, StatusMsg  # noqa: E402
from app.serving import QuietServer, bound_port, make_config  # noqa: E402
from app.surgery_site.server import create_app as create_surgery_app  # noqa: E402
from app.surgery_site.settings import SurgerySettings  # noqa: E402
from app.surgery_site.world import make_tracker, make_world  # noqa: E402

SPEED_MM_S = 3.0
TRAINEE = "trainee"  # the driving page's participant name (its rows in the delay tracker)
KEY_TIMES_JS = """() => {
  if (!window.__drive) {
    const now = () => performance.now();
    const up = (e) => e.code === "ArrowUp";
    addEventListener("keydown", (e) => { if (up(e) && __drive.down === null) __drive.down = now(); }, true);
    addEventListener("keyup", (e) => { if (up(e)) __drive.up = now(); }, true);
  }
  window.__drive = { down: null, up: null };
}"""
KERNEL_DELAY_PRESET = "china-japan"
LOAD_START = os.getloadavg()  # when the bench started (the machine is shared; figures depend on it)
TARGETS = {"china-japan": 0.98, "poor-link": 0.85, "kernel-loss-1%": 0.85}
NICE = [0]  # --nice, for the autogroups of the processes Chromium starts in sessions of their own


# ---- the surgery site (its own process; inside a namespace for the kernel rows) ----------------------------------
class Probe:
    """Bench instrumentation of one process: how late its event loop wakes from a 10 ms sleep, and how long its
    garbage collections take (``gc.callbacks``): a loop that does not run cannot read a command."""

    def __init__(self) -> None:
        self.lag: list[tuple[int, float]] = []  # (when, ms late)
        self.gc: list[tuple[int, float, int]] = []  # (when, ms, generation)
        self._gc_start = 0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        now = time.monotonic_ns()
        if phase == "start":
            self._gc_start = now
        elif self._gc_start:
            self.gc.append((now, (now - self._gc_start) / 1e6, int(info.get("generation", -1))))

    async def run(self) -> None:
        while True:
            t = time.monotonic_ns()
            await asyncio.sleep(0.01)
            now = time.monotonic_ns()
            self.lag.append((now, (now - t) / 1e6 - 10.0))

    def summary(self, t0: int, t1: int) -> dict[str, Any]:
        lag = sorted(x for t, x in self.lag if t0 <= t <= t1)
        gcs = [(ms, g) for t, ms, g in self.gc if t0 <= t <= t1]
        return {
            "loop_lag_ms": {
                "n": len(lag),
                "p50": round(lag[len(lag) // 2], 1) if lag else None,
                "p99": round(lag[min(len(lag) - 1, int(len(lag) * 0.99))], 1) if lag else None,
                "max": round(lag[-1], 1) if lag else None,
                "over_50ms": sum(x > 50 for x in lag),
            },
            "gc": {
                "n": len(gcs),
                "total_ms": round(sum(ms for ms, _ in gcs), 1),
                "max_ms": round(max((ms for ms, _ in gcs), default=0.0), 1),
                "gen2": sum(g == 2 for _, g in gcs),
            },
        }


def serve_surgery(host: str) -> int:
    """Production safety, the speed limit at 2 x 3 mm/s; prints ``PORT n`` and runs until stdin closes."""
    settings = SurgerySettings(
        link_token=TOKEN,
        host=host,
        port=0,
        fps=30.0,
        tracker="paper",
        source="simple",
        use_stereo=False,
        limits=ManipulatorLimits(max_insert_mm_s=2 * SPEED_MM_S),
    )
    world = make_world(settings)
    app = create_surgery_app(settings, world, make_tracker(settings, world), reconstructor=None)
    site = app.state.site
    probe = Probe()
    start = site.start

    async def start_probed() -> None:
        await start()
        site._tasks.append(asyncio.get_running_loop().create_task(probe.run()))

    site.start = start_probed  # bench instrumentation: the site's loop lag and GC pauses
    server = QuietServer(make_config(app, host, 0))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        if not thread.is_alive():
            return 1
        time.sleep(0.01)
    trace: list[list[Any]] = []  # per command: seq, arrived (t1), handled, t_forwarded, moving, late
    apply = site.apply

    def traced(msg: Any, now_ns: int) -> None:
        late0 = site.gate.late
        try:
            apply(msg, now_ns)
        finally:
            if isinstance(msg, CommandMsg):
                moving = msg.deadman and (msg.insert_mm_s != 0.0 or msg.rotate_deg_s != 0.0)
                trace.append([msg.seq, now_ns, time.monotonic_ns(), moving, site.gate.late != late0])

    site.apply = traced  # bench instrumentation: where each command was when (bench/drive_trace.py)
    print(f"PORT {bound_port(server)}", flush=True)
    for line in sys.stdin:  # "trace T0": the commands, hold events, loop lag since T0, as one JSON line; EOF: stop
        if line.startswith("trace "):
            events = [[e.kind, e.t_ns] for e in site.stops if e.kind in ("hold", "resume", "hold_timeout")]
            since = int(line.split()[1])
            out = {"commands": trace, "events": events, "process": probe.summary(since, time.monotonic_ns())}
            print("TRACE " + json.dumps(out), flush=True)
    server.should_exit = True
    thread.join(10)
    return 0


class SurgeryProcess:
    def __init__(self, host: str = "127.0.0.1", netns: Any = None) -> None:
        argv = [sys.executable, __file__, "--role", "surgery", "--host", host]
        kw: dict[str, Any] = {"stdin": subprocess.PIPE, "stdout": subprocess.PIPE, "text": True}
        self.proc = netns.popen("a", argv, **kw) if netns is not None else subprocess.Popen(argv, **kw)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("PORT "):
            raise RuntimeError(f"surgery site did not start: {line!r}")
        self.port = int(line.split()[1])

    def trace(self, since_ns: int) -> dict[str, Any]:
        """The surgery site's command trace and hold events so far, its loop lag and GC pauses since
        ``since_ns`` (see :func:`serve_surgery`)."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"trace {since_ns}\n")
        self.proc.stdin.flush()
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError("the surgery site's process ended before it sent its trace")
            if line.startswith("TRACE "):
                out: dict[str, Any] = json.loads(line[6:])
                return out

    def stop(self) -> None:
        assert self.proc.stdin is not None
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


# ---- links ------------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Row:
    name: str
    link: LinkSettings
    kernel_loss_pct: float | None = None  # None: the proxy's model only


def without_loss(link: LinkSettings) -> LinkSettings:
    """The preset's delay, jitter and bandwidth with no modelled loss (the kernel supplies real loss)."""
    return dataclasses.replace(
        link,
        name=f"{link.name} (no model loss)",
        up=dataclasses.replace(link.up, loss_pct=0.0),
        down=dataclasses.replace(link.down, loss_pct=0.0),
    )


def kernel_unavailable() -> str | None:
    try:
        from app.netlab import netns
    except ImportError:
        return "app/netlab/netns.py (the kernel link helper) is not on this branch yet"
    why: str | None = netns.unavailable_reason()
    return why


@contextlib.contextmanager
def surgery_behind(row: Row) -> Iterator[tuple[SurgeryProcess, str, Any]]:
    """The surgery site, and the host:port the operation site's link proxy must dial to reach it."""
    if row.kernel_loss_pct is None:
        s = SurgeryProcess()
        try:
            yield s, f"127.0.0.1:{s.port}", None
        finally:
            s.stop()
        return
    from app.netlab.netns import kernel_link

    # Loss into both namespaces: A (the surgery site: commands arrive there) and B (telemetry arrives there).
    with kernel_link(loss_pct=row.kernel_loss_pct) as link:
        s = SurgeryProcess(host=link.a_addr, netns=link)
        try:
            port = link.forward(link.a_addr, s.port)  # 127.0.0.1:port here -> B -> lossy veth -> A
            yield s, f"127.0.0.1:{port}", link
        finally:
            s.stop()


# ---- one row ----------------------------------------------------------------------------------------------------
def _open(browser: Any, url: str) -> Any:
    page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
    page.goto(url)
    return page


def _pct(values: list[float], p: float) -> float | None:
    return round(q(values, p), 1) if values else None


class StatusTap:
    """A subscriber of the operation site that keeps the surgery site's latest ``status`` (2 Hz, and at once on
    arm / hold / resume): the depth comes from it in both feedback modes (image mode has no MANIP section)."""

    name = "status-tap"

    def __init__(self) -> None:
        self.state: dict[str, Any] = {}
        self.received = 0
        self.probe = Probe()  # the operation site's loop (this process)
        self._probe_task: asyncio.Task[None] | None = None

    async def start(self, ctx: Any) -> None:
        ctx.subscribe(self)
        self._probe_task = asyncio.get_running_loop().create_task(self.probe.run())

    async def stop(self) -> None:
        if self._probe_task is not None:
            self._probe_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._probe_task

    def on_telemetry(self, frame: Any, raw: bytes) -> None:
        pass

    def on_message(self, msg: Any) -> None:
        if isinstance(msg, StatusMsg):
            self.state, self.received = dict(msg.state), self.received + 1

    def depth_after(self, n: int) -> float:
        """The depth from a status sent after the ``n``-th one (waits for it)."""
        # 30 s: images through a 2 Mbit/s link (poor-link) queue the status behind them for seconds
        wait_for(lambda: self.received > n, 30, "a status from the surgery site")
        return float(self.state["depth_mm"])


def trace_forwarding(site: Any) -> list[tuple[int, int, int]]:
    """Bench instrumentation of the operation site: (site-link seq, the page's stamp, received) of every moving
    command it forwards (the seq is the one :meth:`OperationSite.forward` gives it)."""
    out: list[tuple[int, int, int]] = []
    forward = site.forward

    async def traced(msg: Any, *, origin: str) -> None:
        seq, t = site._next_seq, site.clock_ns()
        await forward(msg, origin=origin)
        if isinstance(msg, CommandMsg) and msg.deadman and (msg.insert_mm_s != 0.0 or msg.rotate_deg_s != 0.0):
            out.append((seq, msg.t_client_ns, t))

    site.forward = traced
    return out


def where_lost(forwarded: list[tuple[int, int, int]], surgery: dict[str, Any], t0: int, t1: int) -> dict[str, Any]:
    """Each hop's intervals and each hold's hop (bench/drive_trace.py) for the commands forwarded in [t0, t1]."""
    window_ms = 100.0
    at_site = {c[0]: c for c in surgery["commands"]}
    cmds = []
    for seq, t_client, op_ns in forwarded:
        if not t0 <= op_ns <= t1:
            continue
        c = at_site.get(seq)
        cmds.append(HopTimes(seq, t_client, op_ns, c[1] if c else None, c[2] if c else None, bool(c and c[4])))
    holds: list[tuple[int, int | None]] = []
    for kind, t in surgery["events"]:
        if kind == "hold" and t0 <= t <= t1:
            holds.append((t, None))
        elif kind in ("resume", "hold_timeout") and holds and holds[-1][1] is None:
            holds[-1] = (holds[-1][0], t)
    by_hop, records = attribute_holds(cmds, holds, window_ms)
    held = sorted(r["held_ms"] for r in records if r["held_ms"] is not None)
    fresh = [c.handled_ns for c in cmds if c.handled_ns is not None and not c.late]
    return {
        "commands": len(cmds),
        "intervals_ms": {
            "page": gap_stats([c.t_client_ns for c in cmds], window_ms),
            "received_by_operation_site": gap_stats([c.op_ns for c in cmds], window_ms),
            "received_by_surgery_site": gap_stats([c.arrived_ns for c in cmds if c.arrived_ns is not None], window_ms),
            "applied_fresh": gap_stats([t for t in fresh if t is not None], window_ms),
        },
        "holds_by_hop": by_hop,
        "time_holding_ms": round(sum(held), 1),
        "hold_ms_p50_max": [held[len(held) // 2], held[-1]] if held else None,
        "holds": records,
    }


def drive_once(
    op: Served,
    monitor: DelayMonitor,
    tap: StatusTap,
    trainee: Any,
    inst: Any,
    mode: str,
    seconds: float,
    surgery: SurgeryProcess,
    forwarded: list[tuple[int, int, int]],
) -> dict[str, Any]:
    site = op.app.state.site
    ctl = monitor.control
    if mode != "coordinates":
        inst.click(f"button[data-mode='{mode}']")
        wait_for(lambda: monitor.mode == mode, 10, f"the {mode} feedback mode")
        time.sleep(1.0)  # the stream has switched (settling, not synchronisation)
        # The click focused the instructor's page; an unfocused page releases the dead-man (app.js), so the
        # trainee's page must be in front again or it would never send a moving command.
        trainee.bring_to_front()
        with contextlib.suppress(Exception):  # headless Chromium may not report focus; the drive shows it
            trainee.wait_for_function("() => document.hasFocus()", timeout=5000)
    depth0 = tap.depth_after(tap.received)
    holds0, disarms0, late0 = ctl.holds, ctl.disarms, ctl.late_dropped
    refused0 = trainee.evaluate("() => telecath.errors.filter(e => e.code === 'not_armed').length")
    n_send0 = trainee.evaluate("() => telecath.sender.intervals.length")
    n_log0 = len(monitor.tracker.log)
    frames0 = site.frames_relayed if mode == "coordinates" else site.images_relayed
    # How long the key was held as the page saw it (its own keydown / keyup), not as this process sent them.
    trainee.evaluate(KEY_TIMES_JS)
    t_start = time.monotonic_ns()
    trainee.keyboard.down("ArrowUp")
    time.sleep(seconds)  # the trainee holds the key: the measuring window, not synchronisation
    trainee.keyboard.up("ArrowUp")
    trainee.wait_for_function("() => window.__drive.up !== null", timeout=10000)
    held_s = trainee.evaluate("() => (window.__drive.up - window.__drive.down) / 1000")
    time.sleep(1.0)  # commands in flight arrive, the catheter comes to rest
    depth1 = tap.depth_after(tap.received)
    t_end = time.monotonic_ns()
    at_site = surgery.trace(t_start)
    lost = where_lost(forwarded, at_site, t_start, t_end)
    lost["surgery_process"] = at_site["process"]
    lost["operation_process"] = tap.probe.summary(t_start, t_end)
    frames_relayed = (site.frames_relayed if mode == "coordinates" else site.images_relayed) - frames0
    speed = trainee.evaluate("() => (telecath.hello.limits.max_insert_mm_s || 0) * 0.5")
    rows = list(monitor.tracker.log)[n_log0:]
    mine = [r for r in rows if r.trainee == TRAINEE]
    frames = [r.values["feedback"] for r in mine if r.kind == "frame" and "feedback" in r.values]
    commands = [r.values["command"] for r in mine if r.kind == "command" and "command" in r.values]
    intervals = trainee.evaluate(f"() => telecath.sender.intervals.slice({n_send0})")
    refused = trainee.evaluate("() => telecath.errors.filter(e => e.code === 'not_armed').length") - refused0
    commanded = speed * held_s
    return {
        "mode": mode,
        "held_s": round(held_s, 2),
        "travel_mm": round(depth1 - depth0, 2),
        "commanded_mm": round(commanded, 2),
        "travel_ratio": round((depth1 - depth0) / commanded, 4) if commanded > 0 else None,
        "disarms": (ctl.disarms - disarms0) + refused,
        "not_armed_refusals": refused,
        "holds": ctl.holds - holds0,
        "late_dropped": int(ctl.late_dropped - late0),
        "command_applied_ms": {"n": len(commands), "p50": _pct(commands, 50), "p99": _pct(commands, 99)},
        # n: frames the trainee's page drew (and reported) of ``relayed``: a frame never drawn has no figure
        "capture_drawn_ms": {
            "n": len(frames),
            "relayed": frames_relayed,
            "p50": _pct(frames, 50),
            "p99": _pct(frames, 99),
        },
        "send_interval_ms": {
            "n": len(intervals),
            "p50": _pct(intervals, 50),
            "p99": _pct(intervals, 99),
            "max": round(max(intervals), 1) if intervals else None,
        },
        "where_lost": lost,
    }


class LinkThread:
    """The impairment proxy on an event loop of its own, in its own thread: the link's delay and jitter do not
    wait for the operation site's loop (a network does not share the operation site's CPU). The operation
    site's dashboard still reads its settings and counters."""

    def __init__(self, proxy: ImpairmentProxy) -> None:
        self.proxy = proxy
        self._loop = asyncio.new_event_loop()
        self._done: asyncio.Event | None = None
        started = threading.Event()

        def run() -> None:
            asyncio.set_event_loop(self._loop)

            async def main() -> None:
                self._done = asyncio.Event()
                await proxy.start()
                started.set()
                await self._done.wait()
                await proxy.stop()

            self._loop.run_until_complete(main())
            self._loop.close()

        self.thread = threading.Thread(target=run, name="link-proxy", daemon=True)
        self.thread.start()
        if not started.wait(30):
            raise RuntimeError("the link proxy did not start")

    def stop(self) -> None:
        if self._done is not None:
            self._loop.call_soon_threadsafe(self._done.set)
        self.thread.join(10)


def run_row(row: Row, modes: list[str], seconds: float, browser: Any, link_in_operation_site: bool) -> dict[str, Any]:
    with surgery_behind(row) as (surgery, target, netns):
        host, port = target.rsplit(":", 1)
        proxy = ImpairmentProxy(host, int(port), row.link, seed=1)
        link = None if link_in_operation_site else LinkThread(proxy)
        op_box: list[Served] = []

        async def send_mode(msg: Any) -> None:  # the dashboard's mode switch reaches the surgery site (assemble.py)
            await op_box[0].app.state.site.link.send(msg)

        monitor = DelayMonitor(proxy=proxy, send_feedback_mode=send_mode)
        tap = StatusTap()
        op = Served(
            create_operation_app(
                OperationSettings(link_token=TOKEN, surgery_url=f"ws://{proxy.url_host_port}", port=0),
                ((ImpairmentComponent(proxy),) if link is None else ()) + (monitor, tap),
            )
        )
        op_box.append(op)
        pages: list[Any] = []
        try:
            site = op.app.state.site
            fwd = trace_forwarding(site)
            wait_for(lambda: site.link.up and site.latest is not None, 30, "the link")
            _, links = site.sessions.create("drive bench", time.monotonic_ns())
            base = f"http://127.0.0.1:{op.port}"
            url = {role: base + "/#" + link.split("/#", 1)[1] for role, link in links.items()}
            inst = _open(browser, url["instructor"])
            pages.append(inst)
            inst.wait_for_function("() => telecath.hasControl === true && telecath.link === 'up'", timeout=30000)
            trainee = _open(browser, url["trainee"] + f"&name={TRAINEE}")
            pages.append(trainee)
            trainee.wait_for_function("() => telecath.role === 'trainee' && telecath.framesReceived > 5", timeout=30000)
            autogroups = nice_descendant_autogroups(NICE[0])  # the pages' renderers are in Chromium's session
            inst.click(f"button[data-grant='{trainee.evaluate('() => telecath.participantId')}']")
            trainee.wait_for_function("() => telecath.hasControl === true", timeout=30000)
            trainee.click("#arm")  # the control holder arms (production sites start disarmed)
            wait_for(lambda: monitor.control.armed is True, 10, "the surgery site to be armed")
            trainee.bring_to_front()
            drops0 = netns.dropped() if netns is not None else None
            out = {
                "row": row.name,
                "link": row.link.to_dict(),
                "kernel_loss_pct": row.kernel_loss_pct,
                "chromium_autogroups": autogroups,
                "link_in": "the operation site's event loop" if link is None else "a thread of its own",
                "modes": [],
            }
            for m in modes:  # a mode that cannot run (e.g. images through 2 Mbit/s) keeps the others' figures
                try:
                    out["modes"].append(drive_once(op, monitor, tap, trainee, inst, m, seconds, surgery, fwd))
                except Exception as exc:
                    out.setdefault("modes_skipped", {})[m] = f"{type(exc).__name__}: {exc}"[:500]
            if netns is not None and drops0 is not None:
                d = netns.dropped()
                out["kernel_dropped_packets"] = {k: d[k] - drops0[k] for k in d}
                out["kernel_tcp_retrans_segs"] = {s: netns.tcp_stats(s).get("RetransSegs") for s in ("a", "b")}
            return out
        finally:
            for p in pages:
                with contextlib.suppress(Exception):
                    p.context.close()
            op.stop()
            if link is not None:
                link.stop()


# ---- table ------------------------------------------------------------------------------------------------------
def table(results: list[dict[str, Any]]) -> str:
    head = (
        "| link | feedback | travel / commanded | disarms | holds | late dropped | command → applied p50 / p99 ms "
        "| capture → drawn p50 / p99 ms (frames drawn of relayed) | send interval p50 / p99 / max ms |"
    )
    lines = [head, "|" + "---|" * 9]
    for r in results:
        if "skipped" in r:
            lines.append(f"| {r['row']} | — | skipped: {r['skipped']} | | | | | | |")
            continue
        for mode, why in r.get("modes_skipped", {}).items():
            lines.append(f"| {r['row']} | {mode} | skipped: {why} | | | | | | |")
        for m in r["modes"]:
            c, f, s = m["command_applied_ms"], m["capture_drawn_ms"], m["send_interval_ms"]
            ratio = f"{100 * m['travel_ratio']:.1f} %" if m["travel_ratio"] is not None else "—"
            lines.append(
                f"| {r['row']} | {m['mode']} | {m['travel_mm']:.1f} / {m['commanded_mm']:.1f} mm ({ratio}) "
                f"| {m['disarms']} | {m['holds']} | {m['late_dropped']} | {c['p50']} / {c['p99']} "
                f"| {f['p50']} / {f['p99']} ({f['n']} of {f['relayed']}) | {s['p50']} / {s['p99']} / {s['max']} |"
            )
    return "\n".join(lines)


def check_targets(results: list[dict[str, Any]]) -> list[str]:
    """What missed a target (empty: all met)."""
    missed = []
    for r in results:
        if r["row"] in TARGETS and ("skipped" in r or "coordinates" in r.get("modes_skipped", {})):
            missed.append(f"{r['row']}: not measured")
        for m in r.get("modes", []):
            if m["disarms"]:
                missed.append(f"{r['row']} ({m['mode']}): {m['disarms']} disarms")
            want = TARGETS.get(r["row"])
            if want is not None and m["mode"] == "coordinates" and (m["travel_ratio"] or 0) < want:
                missed.append(f"{r['row']}: travel {100 * (m['travel_ratio'] or 0):.1f} % < {100 * want:.0f} %")
    return missed


def write(
    path: str, seconds: float, results: list[dict[str, Any]], partial: bool, nice: dict[str, Any]
) -> dict[str, Any]:
    out = {
        "seconds": seconds,
        "speed_mm_s": SPEED_MM_S,
        "load_average_start": LOAD_START,
        "load_average": os.getloadavg(),  # at the time of writing (the end of the run)
        "cpus": os.cpu_count(),
        "nice": nice["nice"],
        "autogroup": nice["autogroup"],
        "partial": partial,
        "results": results,
        "targets_missed": check_targets(results),
    }
    write_results(path, out, quick=seconds < 10.0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    ap.add_argument("--role", default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--host", default="127.0.0.1", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="5 s drives, coordinates only")
    ap.add_argument("--seconds", type=float, default=None, help="how long the trainee holds the key (default 10)")
    ap.add_argument("--presets", default=",".join(PRESETS), help="comma-separated presets (default: all)")
    ap.add_argument("--modes", default=None, help="coordinates,images (default both; --quick: coordinates)")
    ap.add_argument(
        "--kernel-loss",
        default="1,3",
        help=f"comma-separated kernel loss percentages under the {KERNEL_DELAY_PRESET} delay (default 1,3)",
    )
    ap.add_argument("--no-kernel-loss", action="store_true", help="skip the kernel-loss rows")
    ap.add_argument(
        "--link-in-operation-site",
        action="store_true",
        help="run the impairment proxy on the operation site's event loop (as before 2026-12-17) instead of a "
        "thread of its own",
    )
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "drive.json"))
    add_nice_argument(ap)
    args = ap.parse_args()
    if args.role == "surgery":
        return serve_surgery(args.host)
    niced = apply_nice(args.nice, args.nice_process_only)  # inherited by the surgery site's process and Chromium
    NICE[0] = 0 if args.nice_process_only else args.nice
    seconds = args.seconds or (5.0 if args.quick else 10.0)
    modes = (args.modes or ("coordinates" if args.quick else "coordinates,images")).split(",")
    rows = [Row(name, preset(name)) for name in args.presets.split(",") if name]
    kernel = [] if args.no_kernel_loss else [float(x) for x in args.kernel_loss.split(",") if x]
    why = kernel_unavailable() if kernel else None
    for pct in kernel:
        rows.append(Row(f"kernel-loss-{pct:g}%", without_loss(preset(KERNEL_DELAY_PRESET)), kernel_loss_pct=pct))

    from playwright.sync_api import sync_playwright

    results: list[dict[str, Any]] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
        try:
            for row in rows:
                if row.kernel_loss_pct is not None and why is not None:
                    results.append({"row": row.name, "skipped": why})
                    continue
                print(f"driving over {row.name} ...", flush=True)
                try:
                    results.append(run_row(row, modes, seconds, browser, args.link_in_operation_site))
                except Exception as exc:  # a row that could not run (e.g. a page timing out) is reported
                    results.append({"row": row.name, "skipped": f"{type(exc).__name__}: {exc}"[:500]})
                # a long run keeps what it measured so far
                write(args.out, seconds, results, partial=True, nice=niced)
        finally:
            browser.close()
    out = write(args.out, seconds, results, partial=False, nice=niced)
    missed = out["targets_missed"]
    print(table(results))
    print(f"load average {out['load_average'][0]:.1f} on {out['cpus']} CPUs; wrote {args.out}")
    print("targets: all met" if not missed else "targets missed: " + "; ".join(missed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
