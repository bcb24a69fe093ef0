"""The command gate (pure, time passed in): sequence before safety, refused commands keep their number, stops
always pass, watchdog on commanded motion only, force limit, arm / emergency stop, link drop."""

from __future__ import annotations

import contextlib

import pytest

from app.errors import ProtocolError, SafetyError
from app.protocol.messages import CommandMsg, ControlMsg, StopMsg
from app.sessions.guards import ReplayRefused
from app.surgery_site.control import CommandGate
from app.surgery_site.safety import NotArmed, SafetySupervisor
from app.surgery_site.simple_world import SimpleWorld
from app.surgery_site.watchdog import Watchdog

MS = 1_000_000


def gate(force_limit_n: float = 1.5) -> CommandGate:
    return CommandGate(SimpleWorld(now_ns=0), SafetySupervisor(Watchdog(100), force_limit_n, start_armed=True))


def cmd(seq: int, insert: float, rotate: float = 0.0, deadman: bool = True) -> CommandMsg:
    return CommandMsg(seq=seq, insert_mm_s=insert, rotate_deg_s=rotate, t_client_ns=0, deadman=deadman)


def test_sequence_is_checked_first_and_a_refused_command_keeps_its_number() -> None:
    g = gate()
    with pytest.raises(ReplayRefused) as info:
        g.command(cmd(0, 1.0), 0)  # seq 0 is reserved for the operation site's safe stops
    assert info.value.code == "replayed"
    g.command(cmd(3, 1.0), 1 * MS)
    with pytest.raises(ReplayRefused):
        g.command(cmd(3, 1.0), 2 * MS)
    with pytest.raises(SafetyError) as limit:
        g.command(cmd(4, 99.0), 3 * MS)  # beyond the manipulator's limit: refused ...
    assert limit.value.code == "refused"
    g.command(cmd(4, 2.0), 4 * MS)  # ... without using up seq 4
    assert g.last_command_seq == 4 and g.commands == 2 and g.refused == 3


def test_stops_always_pass_and_never_move_the_sequence() -> None:
    g = gate()
    g.command(cmd(10, 5.0), 0)
    for seq in (0, 3, 10, 99):
        ev = g.stop(StopMsg(seq=seq, reason=f"stop {seq}"), 1 * MS)
        assert ev.kind == "stop" and ev.reason == f"stop {seq}"
    assert g.last_command_seq == 10
    g.command(cmd(11, 1.0), 2 * MS)


def test_deadman_released_applies_zero() -> None:
    g = gate()
    g.command(cmd(1, 10.0, 30.0, deadman=False), 0)
    st = g.world.update(1 * MS)
    assert (st.commanded_insert_mm_s, st.commanded_rotate_deg_s) == (0.0, 0.0)


def test_watchdog_watches_commanded_motion_and_disarms() -> None:
    g = gate()
    g.command(cmd(1, 10.0), 0)
    g.command(cmd(2, 0.0), 50 * MS)  # released: the catheter decelerates, nothing is commanded
    assert g.tick(300 * MS)[1] is None and g.supervisor.armed
    g.command(cmd(3, 10.0), 400 * MS)
    assert g.tick(480 * MS)[1] is None
    state, ev = g.tick(501 * MS)
    assert ev is not None and ev.kind == "watchdog_stop" and ev.disarmed and "re-arm" in ev.reason
    assert state.commanded_insert_mm_s == 0
    with pytest.raises(NotArmed):
        g.command(cmd(4, 10.0), 510 * MS)
    g.command(cmd(4, 0.0), 520 * MS)  # a heartbeat still passes (and takes seq 4)
    assert g.control(ControlMsg(action="arm"), 530 * MS).kind == "arm"
    g.command(cmd(5, 10.0), 540 * MS)


def test_force_limit_stops_insertion_and_keeps_rotation() -> None:
    g = gate(force_limit_n=0.1)  # the simple world reads 0.02 N per mm/s
    g.command(cmd(1, 15.0, 40.0), 0)
    state, ev = g.tick(60 * MS)  # 6 mm/s after 60 ms at 100 mm/s^2: 0.12 N
    assert ev is not None and ev.kind == "force_limit" and not ev.disarmed
    assert state.commanded_insert_mm_s == 0 and state.commanded_rotate_deg_s == 40.0
    g.command(cmd(2, -5.0), 70 * MS)  # retraction allowed
    assert g.world.update(71 * MS).commanded_insert_mm_s == -5.0


def test_emergency_stop_and_link_drop_stop_and_disarm() -> None:
    for act in ("emergency_stop", "link"):
        g = gate()
        g.command(cmd(1, 10.0), 0)
        ev = g.control(ControlMsg(action="emergency_stop"), 10 * MS) if act != "link" else g.link_down(10 * MS, "x")
        assert ev.disarmed and ev.kind == ("emergency_stop" if act != "link" else "link_stop")
        assert g.world.update(11 * MS).commanded_insert_mm_s == 0
        with pytest.raises(NotArmed):
            g.command(cmd(2, 1.0), 20 * MS)
    with pytest.raises(ProtocolError) as info:
        gate().control(ControlMsg(action="take"), 0)
    assert info.value.code == "not_allowed"


def test_a_stop_behind_a_burst_is_applied_disarmed_or_not() -> None:
    """Issue 15, item 1, the surgery site's side: after a burst of commands (accepted, replayed, beyond the
    limits) a stop of any seq is applied and the catheter comes to rest; disarmed, too."""
    g = gate()
    for seq in range(1, 101):
        with pytest.raises(SafetyError) if seq % 3 == 0 else contextlib.nullcontext():
            g.command(cmd(seq if seq % 3 else 1, 10.0 if seq % 3 else 99.0), seq * 10_000)
    assert g.world.update(2 * MS).commanded_insert_mm_s == 10.0
    g.stop(StopMsg(seq=0, reason="burst stop"), 2 * MS)
    assert g.world.update(2 * MS).commanded_insert_mm_s == 0.0
    assert g.world.update(1000 * MS).insert_mm_s == 0.0  # at rest
    g.control(ControlMsg(action="emergency_stop"), 1001 * MS)
    assert g.stop(StopMsg(seq=0), 1002 * MS).kind == "stop"  # disarmed: still applied, never refused
