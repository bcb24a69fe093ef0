import numpy as np
import pytest

from app.interfaces import ManipulatorLimits
from app.protocol.messages import CommandMsg, dump_message, parse_message
from app.scene.handle import HandleConfig, WiimoteHandle, button_pressed
from app.scene.manual_wiimote import ManualWiimote


def _step(wm, t_ms):
    return wm.sample(t_ms * 1_000_000)


def test_nothing_without_the_deadman():
    h, wm = WiimoteHandle(), ManualWiimote()
    cmds = []
    for k in range(50):
        wm.push_mm = k  # pushing and twisting hard, B not held
        wm.roll_deg = k
        cmds.append(h.update(_step(wm, k * 20)))
    assert cmds == [None] * 50
    wm.buttons.add("a")  # other buttons do not arm it either
    assert h.update(_step(wm, 2000)) is None


def test_push_and_twist_map_to_insert_and_rotate_speeds():
    h, wm = WiimoteHandle(HandleConfig()), ManualWiimote()
    wm.yaw_deg, wm.pitch_deg = 15.0, -10.0  # any neutral orientation works
    wm.buttons.add("b")
    first = h.update(_step(wm, 0))
    assert isinstance(first, CommandMsg) and (first.insert_mm_s, first.rotate_deg_s) == (0.0, 0.0)
    wm.push_mm = 8.0  # 8 mm towards the screen, 3 mm deadband, 2 mm/s per mm -> 10 mm/s
    c = h.update(_step(wm, 40))
    assert c is not None and c.insert_mm_s == pytest.approx(10.0, abs=1e-6) and c.rotate_deg_s == pytest.approx(0)
    assert c.deadman
    wm.push_mm = -8.0  # pulling retracts
    c = h.update(_step(wm, 80))
    assert c.insert_mm_s == pytest.approx(-10.0, abs=1e-6)
    wm.push_mm, wm.roll_deg = 0.0, 20.0  # clockwise twist 20 deg, 5 deg deadband, 4 deg/s/deg -> 60 deg/s
    c = h.update(_step(wm, 120))
    assert c.rotate_deg_s == pytest.approx(60.0, abs=1e-6) and c.insert_mm_s == 0.0
    assert c.source == "wiimote" and parse_message(dump_message(c)) == c  # a valid wire command


def test_speeds_saturate_at_the_manipulator_limits():
    lim = ManipulatorLimits(max_insert_mm_s=20.0, max_rotate_deg_s=180.0)
    h, wm = WiimoteHandle(HandleConfig(limits=lim)), ManualWiimote()
    wm.buttons.add("b")
    h.update(_step(wm, 0))
    wm.push_mm, wm.roll_deg = 200.0, 89.0
    c = h.update(_step(wm, 40))
    assert c.insert_mm_s == 20.0 and c.rotate_deg_s == 180.0


def test_release_or_lost_tracking_sends_one_stop_then_nothing():
    h, wm = WiimoteHandle(), ManualWiimote()
    wm.buttons.add("b")
    h.update(_step(wm, 0))
    wm.push_mm = 20
    assert h.update(_step(wm, 40)).insert_mm_s > 0
    wm.buttons.clear()
    stop = h.update(_step(wm, 80))
    assert (stop.insert_mm_s, stop.rotate_deg_s, stop.deadman) == (0.0, 0.0, False)
    assert h.update(_step(wm, 120)) is None
    # Tracking lost while held: stop too.
    wm.buttons.add("b")
    h.update(_step(wm, 200))
    s = _step(wm, 240)
    lost = type(s)(s.t_ns, s.position_mm, s.quat_wxyz, s.buttons, valid=False)
    c = h.update(lost)
    assert (c.insert_mm_s, c.rotate_deg_s) == (0.0, 0.0)
    assert not h.engaged


def test_rate_limit_and_increasing_sequence_numbers():
    h, wm = WiimoteHandle(HandleConfig(min_interval_s=0.02)), ManualWiimote()
    wm.buttons.add("b")
    out = [h.update(_step(wm, k * 5)) for k in range(40)]  # 200 Hz samples for 200 ms
    sent = [c for c in out if c is not None]
    assert 9 <= len(sent) <= 12
    seqs = [c.seq for c in sent]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_button_forms():
    assert button_pressed(frozenset({"b"}), "b") and button_pressed({"B": True}, "b")
    assert button_pressed(0x0004, "b") and not button_pressed(0x0008, "b")
    assert not button_pressed(None, "b") and not button_pressed(frozenset({"a"}), "b")


def test_works_with_the_real_pose_sample_type():
    from app.wiimote.stream import PoseSample

    h = WiimoteHandle()
    q = np.array([0.0, 1.0, 0.0, 0.0])
    assert h.update(PoseSample(0, np.array([0.0, 0.0, 1500.0]), q, frozenset({"b"}), True)).insert_mm_s == 0.0
    # Moving 10 mm towards the beacon (beacon z decreases) is a push: (10 - 3) * 2 = 14 mm/s.
    c = h.update(PoseSample(50_000_000, np.array([0.0, 0.0, 1490.0]), q, frozenset({"b"}), True))
    assert c.insert_mm_s == pytest.approx(14.0, abs=1e-6)
