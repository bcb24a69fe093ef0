"""The simulated Wiimote: byte-exact reports the real decoder reads, answers to the host, the sensor's quirks."""

from __future__ import annotations

import numpy as np
import pytest

from app.wiimote import reports as rp
from app.wiimote.beacon import DEFAULT_BEACON
from app.wiimote.camera import PAPER_CAMERA
from app.wiimote.simulated import SIM_CALIBRATION, HandPose, SimulatedWiimote


def _ready(sim: SimulatedWiimote, mode: int = 0x33, ir_mode: int = rp.IR_MODE_EXTENDED) -> list[bytes]:
    replies = []
    for out in rp.ir_init_sequence(ir_mode):
        replies += sim.handle_output(out)
    sim.handle_output(rp.encode_report_mode(mode))
    return replies


def test_answers_the_ir_init_with_acks_and_serves_the_calibration_block():
    sim = SimulatedWiimote()
    replies = [rp.decode_input(r) for r in _ready(sim)]
    assert [(r.acked_id, r.error) for r in replies] == [(0x13, 0), (0x1A, 0)] + [(0x16, 0)] * 5  # type: ignore[union-attr]
    assert sim.ir_mode == rp.IR_MODE_EXTENDED
    (reply,) = sim.handle_output(rp.encode_read_memory(0x0016, 10))
    rr = rp.decode_input(reply)
    assert isinstance(rr, rp.ReadReply) and rr.data == SIM_CALIBRATION and rr.address_low == 0x0016
    (bad,) = sim.handle_output(rp.encode_read_memory(0x1800, 4))
    assert rp.decode_input(bad).error == 8  # type: ignore[union-attr]


def test_status_request_pauses_streaming_until_the_mode_is_re_sent():
    sim = SimulatedWiimote()
    _ready(sim)
    assert len(sim.tick(0)) == 1
    (st,) = sim.handle_output(rp.encode_status_request())
    status = rp.decode_input(st)
    assert isinstance(status, rp.StatusReport) and status.ir
    assert sim.tick(10_000_000) == []
    sim.handle_output(rp.encode_report_mode(0x33))
    assert len(sim.tick(20_000_000)) == 1


def test_noise_free_reports_are_the_quantised_mirrored_projection():
    sim = SimulatedWiimote(noise_px=0.0)
    _ready(sim)
    sim.set_hand_pose(30.0, -20.0, -1400.0, 2.0, 3.0, -4.0)
    rep = rp.decode_input(sim.tick(0)[0])
    assert isinstance(rep, rp.DataReport) and rep.ir is not None
    uv = PAPER_CAMERA.project(sim.truth(0).inverse().transform(DEFAULT_BEACON.points))
    raw = sorted((p.x, p.y) for p in rep.ir_points)
    assert raw == sorted((round(1023 - u), round(v)) for u, v in uv)  # sensor x is mirrored


def test_blobs_come_in_no_particular_order_and_an_led_drops_out_at_the_edge():
    sim = SimulatedWiimote(noise_px=0.0, shuffle="per_frame", seed=3)
    _ready(sim)
    orders = set()
    for k in range(20):
        rep = rp.decode_input(sim.tick(k * 10_000_000)[0])
        orders.add(tuple(p.x for p in rep.ir_points))  # type: ignore[union-attr]
    assert len(orders) > 3
    sim.set_hand_pose(x_mm=-430.0, z_mm=-1000.0)  # beacon near the right edge of the view
    rep = rp.decode_input(sim.tick(10**9)[0])
    assert isinstance(rep, rp.DataReport) and 0 < len(rep.ir_points) < 4


def test_ir_is_empty_when_the_camera_mode_does_not_match_the_report():
    sim = SimulatedWiimote()
    _ready(sim, mode=0x36, ir_mode=rp.IR_MODE_EXTENDED)  # extended data cannot go in a basic report
    rep = rp.decode_input(sim.tick(0)[0])
    assert isinstance(rep, rp.DataReport) and rep.ir_points == ()
    _ready(sim, mode=0x36, ir_mode=rp.IR_MODE_BASIC)
    assert len(rp.decode_input(sim.tick(0)[0]).ir_points) == 4  # type: ignore[union-attr]


def test_full_mode_sends_the_interleaved_pair():
    sim = SimulatedWiimote()
    _ready(sim, mode=0x3E, ir_mode=rp.IR_MODE_FULL)
    a, b = (rp.decode_input(r) for r in sim.tick(0))
    assert isinstance(a, rp.DataReport) and isinstance(b, rp.DataReport)
    assert len(a.ir_points) + len(b.ir_points) == 4
    acc = rp.combine_interleaved_accel(a, b)
    cal = rp.AccelCalibration.from_bytes(SIM_CALIBRATION)
    assert cal.calibrate(acc)[2] > 0.8  # lying level: 1 g on the Wiimote's z axis


def test_steering_api():
    sim = SimulatedWiimote()
    assert sim.hand_pose() == HandPose()
    sim.nudge(dx=10, dz=5, dyaw=2)
    assert sim.hand_pose() == HandPose(10.0, 0.0, -1495.0, 0.0, 0.0, 2.0)
    sim.press("a", "b")
    sim.release("a")
    assert sim.buttons == {"b"}
    _ready(sim)
    assert rp.decode_input(sim.tick(0)[0]).buttons == {"b"}
    np.testing.assert_allclose(sim.truth(0).t, [10.0, 0.0, -1495.0])


def test_dropout_hides_one_led_in_that_share_of_frames_and_rejects_a_bad_share():
    sim = SimulatedWiimote(noise_px=0.0, seed=3, dropout=0.25)
    counts = [sum(p is not None for p in sim.observe(k * 10_000_000)[0]) for k in range(2000)]
    assert set(counts) == {3, 4}
    assert 0.21 < counts.count(3) / len(counts) < 0.29
    with pytest.raises(ValueError, match="probability"):
        SimulatedWiimote(dropout=1.5)
