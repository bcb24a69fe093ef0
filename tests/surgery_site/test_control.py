"""The command gate (pure, time passed in): sequence before safety, refused commands keep their number, stops
always pass, watchdog hold on commanded motion only, late commands dropped, hold limit, force limit, arm /
emergency stop, link drop."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


def test_watchdog_watches_commanded_motion_and_holds_armed() -> None:
    g = gate()
    g.command(cmd(1, 10.0), 0)
    g.command(cmd(2, 0.0), 50 * MS)  # released: the catheter decelerates, nothing is commanded
    assert g.tick(300 * MS)[1] is None and g.supervisor.armed
    g.command(cmd(3, 10.0), 400 * MS)
    assert g.tick(480 * MS)[1] is None
    state, ev = g.tick(501 * MS)
    assert ev is not None and ev.kind == "hold" and not ev.disarmed and "link stalled 101 ms" in ev.reason
    assert state.commanded_insert_mm_s == 0 and g.supervisor.armed
    # Decelerating within the acceleration limit (100 mm/s^2): at a standstill 100 ms later, i.e. 201 ms after
    # the last command (the watchdog's window plus a 20 ms tick plus the ramp from 10 mm/s).
    assert g.world.update(601 * MS).insert_mm_s == 0
    assert g.tick(620 * MS)[1] is None  # one hold per stall
    ev2 = g.command(cmd(4, 10.0), 650 * MS)  # the next fresh command resumes: no re-arm
    assert ev2 is not None and ev2.kind == "resume" and "250 ms" in ev2.reason
    assert g.world.update(660 * MS).commanded_insert_mm_s == 10.0


def fwd(seq: int, insert: float, t_forwarded_ns: int, deadman: bool = True) -> CommandMsg:
    return cmd(seq, insert, deadman=deadman).model_copy(update={"t_forwarded_ns": t_forwarded_ns})


def test_a_burst_after_a_stall_is_dropped_not_replayed() -> None:
    """Commands sent every 33 ms; the link stalls 200 ms and then delivers its backlog at once (as TCP does
    after a retransmission): the old ones are late and dropped, the hold goes on until a fresh one resumes."""
    g = gate()
    for i in range(3):
        g.command(fwd(i + 1, 10.0, i * 33 * MS), i * 33 * MS + 5 * MS)
    _, ev = g.tick(66 * MS + 105 * MS)
    assert ev is not None and ev.kind == "hold"
    before = g.commands
    burst_at = 300 * MS
    # Forwarded at 99..264 ms, all arriving at 300 ms: ages 201, 168, 135, 102, 69, 36 ms against the usual 5 ms.
    for i in range(3, 9):
        out = g.command(fwd(i + 1, 10.0, i * 33 * MS), burst_at)
        st = g.world.update(burst_at)
        if burst_at - i * 33 * MS - 5 * MS > 100 * MS:
            assert out is None and st.commanded_insert_mm_s == 0 and g.supervisor.holding, i
        else:  # the first fresh one resumes
            assert st.commanded_insert_mm_s == 10.0 and not g.supervisor.holding
    assert g.late == 3 and g.supervisor.late_dropped == 3 and g.commands == before + 3
    assert g.last_command_seq == 9  # late commands used up their numbers: they can never be replayed


def test_a_late_release_is_applied_as_zero_and_feeds_nothing() -> None:
    g = gate()
    g.command(fwd(1, 10.0, 0), 1 * MS)
    g.command(fwd(2, 10.0, 0, deadman=False), 150 * MS)  # 150 ms old: late, but a release is a stop
    assert g.world.update(151 * MS).commanded_insert_mm_s == 0 and g.late == 1 and g.supervisor.late_dropped == 0
    g.command(fwd(3, 10.0, 10 * MS), 200 * MS)  # late moving: dropped, and it does not feed the watchdog
    assert g.world.update(201 * MS).commanded_insert_mm_s == 0 and g.supervisor.watchdog.last_ns == 1 * MS


def test_a_hold_longer_than_the_limit_disarms() -> None:
    g = CommandGate(SimpleWorld(now_ns=0), SafetySupervisor(Watchdog(100), 1.5, start_armed=True, hold_limit_ms=500))
    g.command(cmd(1, 10.0), 0)
    assert g.tick(120 * MS)[1].kind == "hold"  # type: ignore[union-attr]
    for t in range(140, 500, 20):
        assert g.tick(t * MS)[1] is None
    _, ev = g.tick(520 * MS)
    assert ev is not None and ev.kind == "hold_timeout" and ev.disarmed and not g.supervisor.armed
    with pytest.raises(NotArmed):
        g.command(cmd(2, 10.0), 540 * MS)
    assert g.control(ControlMsg(action="arm"), 560 * MS).kind == "arm"  # re-arming stays explicit
    g.command(cmd(3, 10.0), 570 * MS)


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


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 400), st.integers(0, 300), st.booleans()), min_size=1, max_size=60))
def test_motion_only_on_fresh_commands_and_disarm_only_past_the_hold_limit(
    steps: list[tuple[int, int, bool]],
) -> None:
    """Any schedule of commands (gap before each, age on arrival, dead-man): the catheter is commanded to move
    only within the watchdog window plus one tick of a fresh moving command, and it disarms only when no fresh
    command came for longer than the hold limit. Fresh: at most 100 ms older than the least age of the last
    10 s (the model of :class:`Lateness` written out here)."""
    g = gate()
    t, last_fresh, last_fresh_moving = 0, 0, 0
    ages = [(0, 0)]
    g.command(fwd(1, 10.0, 0), 0)
    for seq, (gap_ms, age_ms, deadman) in enumerate(steps, start=2):
        end = t + gap_ms * MS
        while t + 20 * MS <= end:
            t += 20 * MS
            state, _ = g.tick(t)
            if state.commanded_insert_mm_s != 0:
                assert t - last_fresh_moving <= 120 * MS
            if not g.supervisor.armed:
                assert t - last_fresh > 3000 * MS
        t = end
        with contextlib.suppress(NotArmed):
            g.command(fwd(seq, 10.0, t - age_ms * MS, deadman), t)
        ages.append((t, age_ms * MS))
        usual = min(a for (ta, a) in ages if ta >= t - 10_000 * MS)
        if age_ms * MS - usual <= 100 * MS:
            last_fresh = t
            if deadman and g.supervisor.armed:
                last_fresh_moving = t
        if g.world.update(t).commanded_insert_mm_s != 0:
            assert t - last_fresh_moving <= 120 * MS


def test_coasting_after_the_last_command_at_10_mm_s_with_the_production_window() -> None:
    """The figures docs/security.md quotes ("Hold or disarm"): at 10 mm/s with the 100 ms window checked every
    20 ms (the server's tick), the hold comes 100-120 ms after the last command and the 100 mm/s^2 ramp then
    takes 100 ms: standstill <= 220 ms and <= 1.7 mm after the last command, the same as the disarm before."""
    worst_mm, worst_ms = 0.0, 0.0
    for phase_ms in range(0, 20, 2):  # where the last command falls between two ticks
        g = gate()
        t = 0
        while t < 500 * MS:  # reach 10 mm/s, commands every 33 ms
            g.command(cmd(t // (33 * MS) + 1, 10.0), t)
            t += 33 * MS
        last = t - 33 * MS
        depth0 = g.world.update(last).depth_mm
        tick = last + phase_ms * MS
        while True:
            tick += 20 * MS
            g.tick(tick)
            if g.supervisor.holding:
                break
        t_hold = tick
        while g.world.update(tick).insert_mm_s != 0:
            tick += 1 * MS
        worst_mm = max(worst_mm, g.world.update(tick).depth_mm - depth0)
        worst_ms = max(worst_ms, (tick - last) / MS)
        assert 100 * MS <= t_hold - last <= 120 * MS and g.supervisor.armed
    assert 1.5 <= worst_mm <= 1.7 and worst_ms <= 221, (worst_mm, worst_ms)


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
