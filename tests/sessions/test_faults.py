"""Fault tests with real servers (issue 9, "Reliability tests"): a surgery site killed and restarted in the
middle of a session, an operation site killed (SIGKILL) or frozen (SIGSTOP) while a controller inserts at
30 Hz, and the recording surviving that kill. A browser that stops reading is covered by
``tests/operation_site/test_relay.py::test_stalled_browser_does_not_delay_another``.

The operation site runs as a subprocess (``python -m app.cli operation-site``) where it must die; the surgery
site runs in this process, so its stop events and the commands' send times share one monotonic clock (as
they would anyway: CLOCK_MONOTONIC is shared by every process of a Linux machine).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection

from app.protocol.messages import ControlMsg, dump_message
from app.protocol.telemetry import decode_telemetry
from app.surgery_site.settings import DEFAULT_COAST_BUDGET_MM, DEFAULT_WATCHDOG_MS
from tests.wsutil import command, join, recv_frame, recv_json

STOP_LIMIT_MS = 150.0  # issue 9 target: the manipulator stops within 150 ms of the last command
KEY = "instructor-key-for-fault-tests"
STOPS = ("link_stop", "hold")
# join(..., max_queue=None): a stand-in that stops reading must still read the closing handshake at the end.


class Driver(threading.Thread):
    """The controller's hand: one command every 1/30 s (the page's rate) until stopped or the socket dies.
    ``sent`` holds each command's send time (monotonic ns). The wait between commands is pacing, not
    synchronisation."""

    def __init__(self, conn: ClientConnection, insert_mm_s: float = 8.0, first_seq: int = 1) -> None:
        super().__init__(daemon=True, name="driver")
        self.conn, self.insert, self.seq = conn, insert_mm_s, first_seq - 1
        self.sent: list[int] = []
        self.halt = threading.Event()

    def run(self) -> None:
        with contextlib.suppress(ConnectionClosed, OSError):
            while not self.halt.is_set():
                self.seq += 1
                self.conn.send(command(self.seq, self.insert))
                self.sent.append(time.monotonic_ns())
                self.halt.wait(1 / 30)

    def last_sent_before(self, t_ns: int) -> int:
        return max(t for t in self.sent if t <= t_ns)

    def close(self) -> None:
        self.halt.set()
        self.join(5)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class OperationProcess:
    """``telecath operation-site`` as a child process (relay only, no 3D view) with one session."""

    def __init__(self, surgery_ws: str, link_token: str, tmp: Path, db: Path | None, wait: Any) -> None:
        self.port = _free_port()
        self.log = tmp / f"operation-{self.port}.log"
        argv = [sys.executable, "-m", "app.cli", "operation-site", "--surgery", surgery_ws, "--port", str(self.port)]
        argv += ["--no-3d", "--wiimote", "none"] + (["--db", str(db)] if db is not None else [])
        env = {**os.environ, "TELECATH_LINK_TOKEN": link_token, "TELECATH_INSTRUCTOR_KEY": KEY}
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env)
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=5)
        try:
            wait(self._link_up, 30, f"the operation site subprocess to link up (log: {self.log})")
            r = self.http.post("/api/sessions", json={"name": "fault test"}, headers={"Authorization": f"Bearer {KEY}"})
            r.raise_for_status()
        except BaseException:
            self.close()  # a child that never linked up must not outlive the test (it kept retrying before)
            raise
        self.session_id = r.json()["session_id"]
        self.tokens = {role: link.split("#join=", 1)[1] for role, link in r.json()["links"].items()}
        self.ws_url = f"ws://127.0.0.1:{self.port}"

    def _link_up(self) -> bool:
        assert self.proc.poll() is None, f"the operation site exited: {self.log.read_text()[-2000:]}"
        try:
            return bool(self.http.get("/healthz").json().get("link") == "up")
        except httpx.HTTPError:
            return False

    def close(self) -> None:
        self.http.close()
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, signal.SIGCONT)
            self.proc.kill()
        self.proc.wait(10)


@pytest.fixture
def operation_process(tmp_path: Path, link_token: str, wait: Any) -> Iterator[Callable[..., OperationProcess]]:
    started: list[OperationProcess] = []

    def _start(surgery_ws: str, db: Path | None = None) -> OperationProcess:
        p = OperationProcess(surgery_ws, link_token, tmp_path, db, wait)
        started.append(p)
        return p

    yield _start
    for p in started:
        p.close()


def _drive_until_moved(c: ClientConnection, world: Any, seq: int, timeout: float) -> int:
    """Send one insert command per received frame (paced by the stream itself) until the catheter has moved
    1 mm; returns the next free sequence number."""
    start = world.update(time.monotonic_ns()).depth_mm
    deadline = time.monotonic() + timeout
    while world.update(time.monotonic_ns()).depth_mm < start + 1.0:
        if time.monotonic() >= deadline:
            pytest.fail("the catheter did not move")
        c.send(command(seq, 10.0))
        seq += 1
        recv_frame(c, timeout, skip_images=True)
    return seq


def _stop_after(site: Any, t_ns: int) -> Any:
    return next((e for e in site.stops if e.kind in STOPS and e.t_ns >= t_ns), None)


def test_surgery_site_restart_mid_session(
    surgery: Any, operation: Any, wait: Any, tmo: Callable[[float], float], tmp_path: Path
) -> None:
    """The surgery site stops and a fresh one comes up on the same port: both browsers see the link go down
    and up, the catheter is at rest, the session (participants, control holder, recording) goes on, and the
    controller drives again after ``arm``."""
    s1 = surgery()
    port = s1.port
    o = operation(s1, db_path=tmp_path / "rec.sqlite")
    wait(lambda: o.site.link.up, 10, "the link")
    inst, welcome = join(o.ws_url, o.tokens["instructor"], "instructor", tmo(5), max_queue=None)
    obs, _ = join(o.ws_url, o.tokens["observer"], "observer", tmo(5), max_queue=None)
    session = o.site.sessions.registry.get(welcome["session"]["session_id"])
    recorder = o.site.recorder
    try:
        assert session.controller == welcome["participant_id"]
        seq = _drive_until_moved(inst, s1.site.world, 1, tmo(5))
        s1.stop()
        for c in (inst, obs):
            recv_json(c, lambda m: m["type"] == "link" and m["state"] == "down", tmo(5))
        frames_down = recorder.frames_written

        s2 = surgery(port=port)
        for c in (inst, obs):
            recv_json(c, lambda m: m["type"] == "link" and m["state"] == "up", tmo(10))
        assert recv_frame(obs, tmo(5), skip_images=True).manip is not None
        state = s2.site.world.update(time.monotonic_ns())
        assert state.insert_mm_s == 0 and state.commanded_insert_mm_s == 0, "the catheter is at rest"

        # The session went on through the fault: same participants, same holder, still recording.
        assert {p["name"] for p in session.public()["participants"] if p["connected"]} == {"instructor", "observer"}
        assert session.controller == welcome["participant_id"]
        wait(lambda: recorder.frames_written > frames_down + 10, 5, "frames from the new surgery site recorded")

        # After an explicit arm the controller drives again (the browser's seq simply goes on).
        inst.send(dump_message(ControlMsg(action="arm")))
        _drive_until_moved(inst, s2.site.world, seq, tmo(5))
        assert o.site.link.connects == 2
    finally:
        inst.close()
        obs.close()
    db = sqlite3.connect(tmp_path / "rec.sqlite")
    kinds = {k for (k,) in db.execute("SELECT kind FROM events WHERE session_id = ?", (session.session_id,))}
    db.close()
    assert {"join", "control_change", "control.arm"} <= kinds


def test_restarted_surgery_site_refuses_motion_until_armed(surgery: Any, operation: Any, wait: Any, tmo: Any) -> None:
    s1 = surgery()
    port = s1.port
    o = operation(s1)
    wait(lambda: o.site.link.up, 10, "the link")
    inst, _ = join(o.ws_url, o.tokens["instructor"], "instructor", tmo(5), max_queue=None)
    try:
        s1.stop()
        recv_json(inst, lambda m: m["type"] == "link" and m["state"] == "down", tmo(5))
        s2 = surgery(port=port, start_armed=False)  # the production default (the fixture starts armed)
        recv_json(inst, lambda m: m["type"] == "link" and m["state"] == "up", tmo(10))
        inst.send(command(1, 10.0))
        gate = s2.site.gate
        wait(lambda: gate.commands + gate.refused >= 1, 5, "the command to reach the new surgery site")
        assert gate.refused == 1 and gate.commands == 0, "moved after the link came back, without an arm"
    finally:
        inst.close()


@pytest.mark.slow  # an operation site subprocess per test
@pytest.mark.parametrize(
    ("sig", "expected"),
    [(signal.SIGKILL, ("link_stop", "hold")), (signal.SIGSTOP, ("hold",))],
    ids=["killed", "frozen"],
)
def test_operation_site_lost_while_inserting(
    surgery: Any,
    operation_process: Callable[..., OperationProcess],
    wait: Any,
    tmo: Callable[[float], float],
    sig: signal.Signals,
    expected: tuple[str, ...],
) -> None:
    """Killed, the control socket closes (link drop: disarmed); frozen, it stays open and only the watchdog can
    act (a hold: stopped, still armed). Either way the surgery site stops within the limit of the last command
    and stays stopped."""
    s = surgery(
        watchdog_ms=DEFAULT_WATCHDOG_MS, coast_budget_mm=DEFAULT_COAST_BUDGET_MM
    )  # the production watchdog (the fixture's default is lax)
    op = operation_process(s.ws_url)
    ctl, _ = join(op.ws_url, op.tokens["instructor"], "controller", tmo(5), max_queue=None)
    driver = Driver(ctl)
    try:
        driver.start()
        site = s.site
        wait(lambda: site.gate.commands >= 15, 10, "the controller's commands to drive the catheter")
        assert site.supervisor.armed and site.world.update(time.monotonic_ns()).commanded_insert_mm_s > 0
        t_fault = time.monotonic_ns()
        os.kill(op.proc.pid, sig)
        ev = wait(lambda: _stop_after(site, t_fault), 5, f"a stop after {sig.name}")
        assert ev.kind in expected and ev.disarmed == (ev.kind == "link_stop"), ev
        # Measured from the last command the manipulator got: a command the frozen operation site never
        # forwarded is not one (from the controller's last send it can be one command period, 33 ms, more).
        last_applied = site.last_command.t_applied_ns
        # commands flowed up to the fault (at most two periods short of the last one sent), none after it
        assert driver.last_sent_before(t_fault) - 2 * 33_333_333 <= last_applied <= t_fault + 50_000_000
        after_ms = (ev.t_ns - last_applied) / 1e6
        assert after_ms <= tmo(STOP_LIMIT_MS), f"{ev.kind} {after_ms:.0f} ms after the last command: {ev.reason}"
        sent_ms = (ev.t_ns - driver.last_sent_before(t_fault)) / 1e6
        assert sent_ms <= tmo(STOP_LIMIT_MS + 1000 / 30), f"{sent_ms:.0f} ms after the controller's last command"

        # Stays stopped: over the next 15 frames the depth does not change and nothing is commanded.
        wait(lambda: site.world.update(time.monotonic_ns()).insert_mm_s == 0, 2, "the catheter to come to rest")
        depth, frames = site.world.update(time.monotonic_ns()).depth_mm, site.frames
        wait(lambda: site.frames >= frames + 15, 5, "15 more frames")
        state = site.world.update(time.monotonic_ns())
        assert state.depth_mm == depth and state.commanded_insert_mm_s == 0
        after = [e.kind for e in site.stops if e.t_ns >= t_fault]
        if sig == signal.SIGSTOP:  # frozen: a hold, armed, nothing else (the hold limit is 3 s away)
            assert site.supervisor.armed and site.supervisor.holding and after == ["hold"], after
        else:  # killed: the link drop disarms (a hold may come first if the close is seen late)
            assert not site.supervisor.armed and after in (["link_stop"], ["hold", "link_stop"]), after
    finally:
        driver.close()
        op.close()  # before closing the browser: a frozen peer would hold its closing handshake
        ctl.close()


@pytest.mark.slow
def test_recording_survives_operation_site_kill(
    surgery: Any,
    operation_process: Callable[..., OperationProcess],
    wait: Any,
    tmo: Callable[[float], float],
    tmp_path: Path,
) -> None:
    """Every frame a browser received is in the SQLite file after SIGKILL (committed before fan-out)."""
    db = tmp_path / "kill.sqlite"
    s = surgery()
    op = operation_process(s.ws_url, db=db)
    obs, _ = join(op.ws_url, op.tokens["observer"], "observer", tmo(5), max_queue=None)
    received: list[int] = []
    try:
        while len(received) < 45:  # ~1.5 s of stream
            received.append(recv_frame(obs, tmo(5), skip_images=True).frame_id)
        os.kill(op.proc.pid, signal.SIGKILL)
        with contextlib.suppress(ConnectionClosed, TimeoutError):
            while True:  # whatever was already on its way still counts: it was sent, so it must be on disk
                m = obs.recv(timeout=tmo(2))
                if isinstance(m, bytes) and m[1] == 1:
                    received.append(decode_telemetry(m).frame_id)
    finally:
        obs.close()
    op.proc.wait(10)
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    recorded = {r for (r,) in con.execute("SELECT frame_id FROM telemetry WHERE session_id = ?", (op.session_id,))}
    con.close()
    missing = sorted(set(received) - recorded)
    assert not missing, f"{len(missing)} of {len(received)} received frames are not in the recording: {missing[:10]}"
    assert len(received) >= 45
