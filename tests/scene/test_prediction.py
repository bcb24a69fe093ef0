import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from app.protocol.telemetry import Relay, Telemetry
from app.scene.prediction import VelocityEstimator, frame_delay, predict_tip

finite = st.floats(-200, 200, allow_nan=False)


@settings(max_examples=80, deadline=None)
@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite), st.floats(0.0, 0.5))
def test_ghost_is_tip_plus_velocity_times_delay(tip, v, delay):
    g = predict_tip(tip, v, delay)
    assert np.allclose(g, np.asarray(tip) + np.asarray(v) * delay, atol=1e-9)


def test_horizon_is_capped_and_unknowns_leave_the_ghost_on_the_tip():
    tip = np.array([1.0, 2.0, 3.0])
    assert np.allclose(predict_tip(tip, (10.0, 0, 0), 3.0, max_horizon_s=0.5), (6.0, 2.0, 3.0))
    assert np.allclose(predict_tip(tip, (10.0, 0, 0), -1.0), tip)  # a negative age (clock error) never rewinds
    assert np.allclose(predict_tip(tip, None, 0.2), tip)
    assert np.allclose(predict_tip(tip, (1.0, 0, 0), None), tip)
    assert np.allclose(predict_tip(tip, (np.nan, 0, 0), 0.2), tip)


def _frame(t_capture_ns, relay=None):
    return Telemetry(1, t_capture_ns, t_capture_ns, t_capture_ns, (1.0, 1.0), 0.0, True, relay=relay)


def test_frame_delay_uses_the_relay_clock_offset():
    # Surgery clock 1_000 s behind: capture at surgery 5 s = operation 1005 s; received at 1005.040 s.
    f = _frame(5_000_000_000, Relay(1_005_040_000_000, 1_005_041_000_000, 1_000_000_000_000, 2_000_000))
    d = frame_delay(f, now_ns=1_005_100_000_000)
    assert d.link_ns == 40_000_000 and d.age_ns == 100_000_000 and d.offset_error_ns == 2_000_000
    assert frame_delay(_frame(5), 10).age_ns is None


def test_velocity_from_axial_speed_and_direction_else_from_motion():
    est = VelocityEstimator(window_s=0.2)
    v = est.update((0, 0, 0), 0, speed_mm_s=-5.0, tip_direction=(0, 2.0, 0))
    assert np.allclose(v, (0, -5.0, 0))
    est = VelocityEstimator(window_s=0.2)
    for k in range(10):
        v = est.update((k * 1.0, 0, 0), k * 33_333_333)  # 1 mm per 33 ms = 30 mm/s
    assert np.allclose(v, (30.0, 0, 0), rtol=1e-6)
    # Time going backwards (a new session) restarts the estimate instead of a huge velocity.
    assert est.update((0, 0, 0), 0) is None
