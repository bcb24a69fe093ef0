"""The drive's own command timeout (app/command_timeout.py): a setpoint drives only until its expiry, then the
axis brakes at the stopping deceleration, whatever the times at which it is updated; both simulated drives
(app/surgery_site/simple_world.py, app/sim/catheter.py) obey it, so a stall of the process that updates them
cannot make the catheter coast further."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.command_timeout import EXPIRED_REASON, Setpoint, advance, at_rest_by_ns, coast_bound
from app.interfaces import ManipulatorLimits
from app.sim.catheter import Catheter, SimManipulator
from app.sim.phantom import default_phantom
from app.surgery_site.simple_world import SimpleWorld

MS = 1_000_000
LIM = ManipulatorLimits()
ACC, DEC = LIM.max_insert_accel_mm_s2, LIM.max_stop_decel_mm_s2

# A command: (ms after the previous one, speed mm/s, window ms; 0: a zero command without expiry).
commands = st.lists(
    st.tuples(st.integers(0, 200), st.floats(-20.0, 20.0), st.integers(0, 150)), min_size=1, max_size=10
)
# When the drive gets updated: ms between updates, stalls of up to half a second among them.
updates = st.lists(st.integers(0, 500), min_size=1, max_size=30)


def _run(
    cmds: list[tuple[int, float, int]], steps_ms: list[int]
) -> tuple[list[tuple[int, float, float]], int, float, float, int | None]:
    """Drive one axis through ``cmds`` while updating it at ``steps_ms`` (and at each command, as a drive
    does). Returns the (time, position, speed) at every update after the last command, that command's time,
    the position and the larger of its speed and the speed then, and its expiry."""
    v = x = 0.0
    t = 0
    sp = Setpoint()
    times = []
    at = 0
    for gap, _speed, _window in cmds:
        at += gap * MS
        times.append(at)
    last_t = times[-1]
    update_at = []
    u = 0
    for s in steps_ms:
        u += s * MS
        update_at.append(u)
    update_at.append(20_000 * MS)  # and long after (past every command and update)
    events = sorted([(c, 0, i) for i, c in enumerate(times)] + [(u, 1, -1) for u in update_at])
    after: list[tuple[int, float, float]] = []
    x_last = v_last = 0.0
    for when, kind, i in events:
        v, d = advance(v, sp, ACC, DEC, t, when)
        x, t = x + d, max(t, when)
        if kind == 0:
            _gap, speed, window = cmds[i]
            x_last, v_last = x, max(abs(speed), abs(v))
            sp = Setpoint(speed, when + window * MS) if window else Setpoint(0.0)
        elif when >= last_t:
            after.append((when, x, v))
    return after, last_t, x_last, v_last, sp.expires_ns


@settings(max_examples=300, deadline=None)
@given(commands, updates)
def test_position_never_exceeds_the_bound_and_the_axis_rests_by_expiry_plus_v_over_decel(
    cmds: list[tuple[int, float, int]], steps_ms: list[int]
) -> None:
    """For any sequence of setpoints and any update times (stalls included): after the last command the axis
    covers at most the window at the larger speed plus the stopping distance, and is at rest from the expiry
    + v/decel on."""
    after, last_t, x_last, v_max, expires = _run(cmds, steps_ms)
    if expires is None:  # a zero last command: no expiry, the axis only brakes
        bound, rest_by = v_max**2 / (2 * DEC), last_t + int(v_max / DEC * 1e9) + 1
    else:
        bound, rest_by = coast_bound(v_max, expires - last_t, DEC), at_rest_by_ns(v_max, expires, DEC)
    for when, x, v in after:
        assert abs(x - x_last) <= bound + 1e-9, (when, x - x_last, bound)
        if when >= rest_by:
            assert v == 0.0, (when, v)


@settings(max_examples=200, deadline=None)
@given(commands, updates, updates)
def test_the_result_does_not_depend_on_when_the_drive_is_updated(
    cmds: list[tuple[int, float, int]], steps_a: list[int], steps_b: list[int]
) -> None:
    """A stalled process updating the drive late gets the same position as one updating it often: the expiry
    is applied analytically, from the timestamps."""
    a, _, _, _, _ = _run(cmds, steps_a)
    b, _, _, _, _ = _run(cmds, steps_b)
    assert a[-1][0] == b[-1][0]
    assert a[-1][1] == pytest.approx(b[-1][1], abs=1e-9) and a[-1][2] == b[-1][2] == 0.0


def test_a_setpoint_before_and_after_its_expiry() -> None:
    sp = Setpoint(10.0, 80 * MS)
    assert sp.target_at(79 * MS) == 10.0 and sp.target_at(80 * MS) == 0.0
    assert not sp.expired(79 * MS) and sp.expired(80 * MS) and not Setpoint(0.0, 0).expired(MS)
    assert Setpoint(5.0).target_at(10**15) == 5.0  # no expiry: until replaced
    v, d = advance(10.0, sp, ACC, DEC, 0, 500 * MS)  # one late update, 420 ms after the expiry
    assert v == 0.0 and d == pytest.approx(0.8 + 0.05)  # 80 ms at 10 mm/s, then 10 ms of braking
    assert advance(3.0, sp, ACC, DEC, 10 * MS, 10 * MS) == (3.0, 0.0)


def _sim() -> SimManipulator:
    return SimManipulator(Catheter(default_phantom(), None, 40.0, 0.0))


@pytest.mark.parametrize("make", [lambda: SimpleWorld(now_ns=0, start_depth_mm=40.0), _sim], ids=["simple", "sim"])
@settings(max_examples=25, deadline=None)
@given(speed=st.floats(1.0, 20.0), stall_ms=st.integers(0, 600), window_ms=st.integers(20, 100))
def test_both_drives_brake_at_the_expiry_even_when_updated_late(
    make: object, speed: float, stall_ms: int, window_ms: int
) -> None:
    """The catheter at speed, the last command with its expiry, then nothing calls the drive for
    ``stall_ms``: on the first update after the stall it has covered at most window x v + v²/2d and is at
    rest (when the stall outlasted the expiry + v/d), exactly where a drive updated every ms would be."""
    assert callable(make)
    late, often = make(), make()
    t = 0
    while t < 300 * MS:  # reach the speed (100 mm/s^2: 200 ms at most)
        for w in (late, often):
            w.command(speed, 0.0, t, t + window_ms * MS)
        t += 30 * MS
    for w in (late, often):
        w.command(speed, 0.0, t, t + window_ms * MS)
    x0 = late.update(t).depth_mm
    for k in range(1, stall_ms + 1):
        often.update(t + k * MS)
    st_late, st_often = late.update(t + stall_ms * MS), often.update(t + stall_ms * MS)
    assert st_late.depth_mm - x0 <= coast_bound(speed, window_ms * MS, DEC) + 1e-6
    assert st_late.depth_mm == pytest.approx(st_often.depth_mm, abs=1e-6)
    if stall_ms * MS >= at_rest_by_ns(speed, window_ms * MS, DEC):
        assert st_late.insert_mm_s == 0.0 and st_late.stopped_reason == EXPIRED_REASON
    assert st_late.command_expires_ns == t + window_ms * MS
