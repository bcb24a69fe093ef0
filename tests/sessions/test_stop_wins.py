"""Stopping always wins, through real servers (issue 15, items 1 and 3): a stop sent right behind a burst of
100 commands during a 10 mm/s insert is recorded accepted, reaches the surgery site and stops the catheter
there, and no command of the burst is applied after it; a seq-0 stop is accepted; a re-arm from another
session is refused and the surgery site's log names who armed it.

The coast distance (depth from the moment the burst starts until the catheter rests) is printed (``-s``); the
review measured 2.1 mm (the stop refused, the 100 ms watchdog stopping it) against 0.9 mm for a stop applied at
once. It is a figure, not an assertion: it depends on the machine's load."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from app.protocol.messages import ControlMsg, PingMsg, StopMsg, dump_message
from tests.wsutil import command, join, recv_frame, recv_json, recv_type

INSERT_MM_S = 10.0


@pytest.fixture
def rig(surgery: Any, operation: Any, wait: Any, tmp_path: Path) -> tuple[Any, Any]:
    s = surgery()
    o = operation(s, db_path=tmp_path / "rec.sqlite")
    wait(lambda: o.site.link.up, 10, "the link")
    return s, o


def _stops(db_path: Path, session_id: str) -> list[tuple[int, int, str]]:
    db = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    try:
        q = "SELECT seq, accepted, reason FROM commands WHERE session_id = ? AND kind = 'stop' ORDER BY id"
        return [tuple(r) for r in db.execute(q, (session_id,))]
    finally:
        db.close()


def _pong(c: Any, tmo: Callable[[float], float], ping_id: int) -> list[dict[str, Any]]:
    """Ping and read to its pong: every message of ours before it has been handled. Returns the errors."""
    c.send(dump_message(PingMsg(id=ping_id, t0_ns=0)))
    errors: list[dict[str, Any]] = []
    recv_json(c, lambda m: (m["type"] == "error" and errors.append(m) is not None) or m.get("id") == ping_id, tmo(5))
    return errors


def test_stop_after_a_burst_of_100_commands_stops_the_catheter(
    rig: tuple[Any, Any], tmo: Callable[[float], float], wait: Any
) -> None:
    s, o = rig
    world, session_id = s.site.world, o.site.sessions.registry.sessions()[0].session_id
    c, _ = join(o.ws_url, o.tokens["instructor"], "Dr I", tmo(5))  # the first instructor holds control
    with c:
        seq = 0
        while world.update(time.monotonic_ns()).insert_mm_s < INSERT_MM_S:  # up to speed, one command a frame
            seq += 1
            c.send(command(seq, INSERT_MM_S))
            recv_frame(c, tmo(5))
        t_burst = time.monotonic_ns()
        depth_at_stop = world.update(t_burst).depth_mm
        for _ in range(100):  # one burst: the rate limiter refuses most of it
            seq += 1
            c.send(command(seq, INSERT_MM_S))
        t_stop = time.monotonic_ns()
        # Three stops right behind it (one could find a token the limiter refilled meanwhile; three cannot all).
        for i in (1, 2, 3):
            c.send(dump_message(StopMsg(seq=seq + i, reason=f"burst stop {i}")))
        ev = wait(lambda: next((e for e in s.site.stops if e.reason == "burst stop 1"), None), 5, "the stop there")
        stop_after_ms = (ev.t_ns - t_stop) / 1e6
        wait(lambda: sum(e.reason.startswith("burst stop") for e in s.site.stops) == 3, 5, "all three stops")
        rest = wait(lambda: (st := world.update(time.monotonic_ns())).insert_mm_s == 0.0 and st, 5, "standstill")
        coast_mm = rest.depth_mm - depth_at_stop
        errors = _pong(c, tmo, 1)
        assert {e["code"] for e in errors} <= {"rate_limited"}  # commands may be refused, never a stop
        # Nothing of the burst reached the manipulator after the stop: still commanded to zero, a few frames on.
        for _ in range(5):
            recv_frame(c, tmo(5))
        state = world.update(time.monotonic_ns())
        assert state.commanded_insert_mm_s == 0.0 and state.depth_mm == rest.depth_mm
        assert s.site.supervisor.armed and not [ev for ev in s.site.stops if ev.kind == "watchdog_stop"]
    stops = wait(
        lambda: len(_stops(o.site.settings.db_path, session_id)) == 3 and _stops(o.site.settings.db_path, session_id),
        5,
        "the stops in the recording",
    )
    assert [r[:2] for r in stops] == [(seq + 1, 1), (seq + 2, 1), (seq + 3, 1)], stops  # recorded accepted
    # Each command of the burst is recorded: accepted, refused by the rate limit, or overtaken by the stops
    # before it was handled (app/inbound.py: never applied).
    db = sqlite3.connect(f"file:{o.site.settings.db_path}?mode=ro", uri=True)
    burst = db.execute(
        "SELECT accepted, reason FROM commands WHERE session_id = ? AND kind = 'command' AND seq > ?",
        (session_id, seq - 100),
    ).fetchall()
    db.close()
    assert len(burst) == 100
    outcome = {"accepted": 0, "rate limited": 0, "superseded": 0}
    for accepted, reason in burst:
        key = "accepted" if accepted else "superseded" if "superseded" in reason else "rate limited"
        assert accepted or "superseded" in reason or "commands/s" in reason, reason
        outcome[key] += 1
    # A figure, not a check (timings live in benchmarks): it depends on the machine's load.
    print(
        f"\ncoast after a stop sent behind 100 commands during a {INSERT_MM_S:g} mm/s insert: {coast_mm:.2f} mm "
        f"(burst sent in {(t_stop - t_burst) / 1e6:.1f} ms, stop applied {stop_after_ms:.1f} ms after it was sent; "
        f"burst: {outcome})"
    )


def test_a_seq_0_stop_is_accepted(rig: tuple[Any, Any], tmo: Callable[[float], float], wait: Any) -> None:
    s, o = rig
    session_id = o.site.sessions.registry.sessions()[0].session_id
    c, _ = join(o.ws_url, o.tokens["instructor"], "Dr I", tmo(5))
    with c:
        for seq in (1, 2, 3):
            c.send(command(seq, INSERT_MM_S))
        c.send(dump_message(StopMsg(seq=0, reason="seq zero stop")))
        assert _pong(c, tmo, 7) == []  # no error: not "replayed"
        wait(lambda: any(ev.reason == "seq zero stop" for ev in s.site.stops), 5, "the stop at the surgery site")
        c.send(command(4, INSERT_MM_S))  # the stop did not use up sequence numbers
        assert _pong(c, tmo, 8) == []
    stops = wait(lambda: _stops(o.site.settings.db_path, session_id), 5, "the stop in the recording")
    assert stops == [(0, 1, "seq zero stop")]


def test_arm_from_another_session_refused_and_the_log_names_who_armed(
    rig: tuple[Any, Any], tmo: Callable[[float], float], wait: Any, caplog: pytest.LogCaptureFixture
) -> None:
    s, o = rig
    _, links_b = o.site.sessions.create("B", time.monotonic_ns())
    ia, _ = join(o.ws_url, o.tokens["instructor"], "Dr A", tmo(5))
    tr, welcome = join(o.ws_url, o.tokens["trainee"], "Trainee A", tmo(5))
    ib, _ = join(o.ws_url, links_b["instructor"].split("#join=")[1], "Dr B", tmo(5))
    with ia, tr, ib:
        ia.send(dump_message(ControlMsg(action="grant", target=welcome["participant_id"])))
        recv_json(
            tr, lambda m: m["type"] == "session" and m["state"]["controller"] == welcome["participant_id"], tmo(5)
        )
        tr.send(dump_message(ControlMsg(action="emergency_stop")))  # the mover may emergency-stop (item 2)
        wait(lambda: not s.site.supervisor.armed, 5, "the emergency stop to disarm")
        assert "Trainee A (trainee" in s.site.stops[-1].reason
        ib.send(dump_message(ControlMsg(action="arm")))
        err = recv_type(ib, "error", tmo(5))
        assert err["code"] == "forbidden" and "another session" in err["detail"]
        assert _pong(ib, tmo, 9) == [] and not s.site.supervisor.armed
        with caplog.at_level("WARNING", logger="app.surgery_site.server"):
            ia.send(dump_message(ControlMsg(action="arm")))
            wait(lambda: s.site.supervisor.armed, 5, "the re-arm from session A")
        assert any("armed by Dr A (instructor" in r.getMessage() for r in caplog.records)
