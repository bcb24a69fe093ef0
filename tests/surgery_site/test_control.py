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
from app.safety.guards import ReplayRefused
from app.safety.supervisor import NotArmed, SafetySupervisor
from app.safety.watchdog import Watchdog
from app.surgery_site.control import CommandGate
from app.surgery_site.server import WATCHDOG_TICK_S
from app.surgery_site.settings import DEFAULT_COAST_BUDGET_MM, DEFAULT_WATCHDOG_MS
from app.surgery_site.simple_world import SimpleWorld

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
    # Braking at the stopping deceleration (1000 mm/s^2) from the window's end: the drive's own timeout braked
    # at 500 ms (app/command_timeout.py), not at the check 1 ms later: at a standstill 110 ms after the last
    # command (this gate has the plain 100 ms window).
    assert g.world.update(509 * MS).insert_mm_s > 0 and g.world.update(510 * MS).insert_mm_s == 0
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


def production_gate(start_depth_mm: float = 100.0) -> CommandGate:
    """The gate as the server builds it: the production window and coasting budget, the default limits."""
    watchdog = Watchdog(DEFAULT_WATCHDOG_MS, DEFAULT_COAST_BUDGET_MM)
    world = SimpleWorld(now_ns=0, start_depth_mm=start_depth_mm)
    return CommandGate(world, SafetySupervisor(watchdog, 1.5, start_armed=True))


def run_supervisor(
    g: CommandGate, t: int, until: int, slip_ns: int = 0, to_hold: bool = False
) -> tuple[list[str], list[int]]:
    """The server's ``_supervise`` schedule written out: sleep the 10 ms tick or until just past the watchdog's
    deadline, whichever is first, wake ``slip_ns`` late (a busy loop), tick. Returns the time reached and
    the reasons and times of the holds (``to_hold``: return at the first)."""
    holds: list[int] = []
    reasons: list[str] = []
    while True:
        delay = WATCHDOG_TICK_S * 1e9
        deadline = g.next_check_ns(t)
        if deadline is not None and deadline > t:
            delay = min(delay, deadline - t + 200_000)
        if t + int(delay) + slip_ns > until:
            return reasons, holds
        t += int(delay) + slip_ns
        _, ev = g.tick(t)
        if ev is not None and ev.kind == "hold":
            holds.append(t)
            reasons.append(ev.reason)
            if to_hold:
                return reasons, holds


@settings(max_examples=150, deadline=None)
@given(
    st.floats(-20.0, 20.0).filter(lambda v: abs(v) >= 0.1),
    st.lists(st.integers(1, 150), min_size=1, max_size=12),
    st.integers(0, 5),
)
def test_coasting_after_the_last_fresh_command_stays_within_the_budget(
    speed: float, gaps_ms: list[int], slip_ms: int
) -> None:
    """Any speed within the limit, any gaps between commands, a supervisor waking up to 5 ms late: when the
    commands stop, the catheter covers at most the budget (0.8 mm) plus the stopping distance (v²/2·1000 mm/s²)
    plus what the late check adds (v x lag) after the last command, and is at a standstill within 150 ms of it.
    The window (:meth:`Watchdog.window_ns`) is never longer than 100 ms."""
    g = production_gate()
    lim = g.world.limits
    t = 0
    g.command(cmd(1, speed), t)
    for seq, gap in enumerate(gaps_ms, start=2):
        _, _ = run_supervisor(g, t, t + gap * MS, slip_ms * MS)
        t += gap * MS
        g.command(cmd(seq, speed), t)
    last = t
    depth0 = g.world.update(last).depth_mm
    _, holds = run_supervisor(g, last, last + 400 * MS, slip_ms * MS, to_hold=True)
    assert len(holds) == 1 and g.supervisor.armed and g.supervisor.holding
    assert g.world.update(holds[0]).commanded_insert_mm_s == 0
    rest = holds[0] + int(abs(speed) / lim.max_stop_decel_mm_s2 * 1e9) + 1000
    assert g.world.update(rest).insert_mm_s == 0 and rest - last <= 150 * MS
    _, more = run_supervisor(g, rest, last + 400 * MS, slip_ms * MS)
    assert more == [] and g.world.update(last + 400 * MS).insert_mm_s == 0  # one hold, and it stays at rest
    coast = abs(g.world.update(last + 400 * MS).depth_mm - depth0)
    lag_s = (slip_ms + 0.2) / 1e3
    bound = DEFAULT_COAST_BUDGET_MM + speed**2 / (2 * lim.max_stop_decel_mm_s2) + abs(speed) * lag_s
    assert coast <= bound + 1e-9, (coast, bound)
    assert holds[0] - last <= DEFAULT_WATCHDOG_MS * MS + (slip_ms + 0.2) * MS + 1


def test_coasting_after_the_last_command_at_10_mm_s_with_the_production_window() -> None:
    """The figures docs/security.md quotes ("Hold or disarm"): at 10 mm/s (commands every 33 ms) the window
    is 80 ms (0.8 mm / 10 mm/s), checked at its deadline; the 1000 mm/s² stop then takes 10 ms over 0.05 mm:
    standstill 90 ms and 0.85 mm after the last command (before: 100-120 ms to the hold, 100 ms of ramp,
    1.5-1.7 mm)."""
    for phase_ms in range(0, 10, 2):  # where the last command falls between two ticks
        g = production_gate(15.0)
        t = 0
        while t < 500 * MS:  # reach 10 mm/s
            g.command(cmd(t // (33 * MS) + 1, 10.0), t)
            t += 33 * MS
        last = t - 33 * MS
        depth0 = g.world.update(last).depth_mm
        reasons, holds = run_supervisor(g, last + phase_ms * MS, last + 300 * MS, to_hold=True)
        assert len(holds) == 1 and g.supervisor.armed
        assert 80 * MS <= holds[0] - last <= 81 * MS
        assert "80 ms watchdog window" in reasons[0], reasons
        rest = holds[0] + 10 * MS
        assert g.world.update(rest - 1 * MS).insert_mm_s > 0  # braking: 1 mm/s left 1 ms before
        assert g.world.update(rest).insert_mm_s == 0
        coast = g.world.update(last + 300 * MS).depth_mm - depth0
        assert 0.8 <= coast <= 0.86, coast


@settings(max_examples=100, deadline=None)
@given(st.floats(-20.0, 20.0).filter(lambda v: abs(v) >= 0.5), st.integers(0, 600))
def test_a_stalled_surgery_site_cannot_make_the_catheter_coast_further(speed: float, stall_ms: int) -> None:
    """The drive's own command timeout through the gate (app/command_timeout.py): after the last command the
    surgery site's process is not scheduled for ``stall_ms`` (its supervisor does not run); when it runs again
    the hold comes late, but the catheter has covered at most the budget plus the stopping distance, and it is
    at rest from the window + v/decel after the last command on: no ``v x lag`` term any more."""
    g = production_gate()
    lim = g.world.limits
    t, seq = 0, 1
    while t < 300 * MS:  # up to speed (100 mm/s^2)
        g.command(cmd(seq, speed), t)
        seq, t = seq + 1, t + 33 * MS
    last = t - 33 * MS
    state = g.world.update(last)
    window = g.supervisor.watchdog.window_ns(max(abs(speed), abs(state.insert_mm_s)))
    assert state.command_expires_ns == last + window
    depth0 = state.depth_mm
    state, ev = g.tick(last + stall_ms * MS)  # the first tick after the stall
    coast = abs(state.depth_mm - depth0)
    assert coast <= DEFAULT_COAST_BUDGET_MM + speed**2 / (2 * lim.max_stop_decel_mm_s2) + 1e-9, coast
    rest_ns = window + int(abs(speed) / lim.max_stop_decel_mm_s2 * 1e9) + 1
    if stall_ms * MS >= rest_ns:
        assert state.insert_mm_s == 0.0 and rest_ns <= 110 * MS  # the target: 150 ms
    if stall_ms * MS >= window:  # the supervisor still records the hold, when it runs
        assert ev is not None and ev.kind == "hold" and f"link stalled {stall_ms} ms" in ev.reason
        assert g.supervisor.armed and g.supervisor.holding
    else:
        assert ev is None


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
