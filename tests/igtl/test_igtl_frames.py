"""Coordinate frames, tip pose, quaternions, the per-frame message set, and the handle mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.errors import ProtocolError
from app.igtl import frames
from app.igtl.handle import HandleMapper, HandleMapping
from app.igtl.messages import Points, PolyData, Position, Transform
from app.igtl_server.bridge import (
    DEVICE_POINT,
    DEVICE_POSITION,
    DEVICE_SHAPE,
    DEVICE_TIP,
    capture_unix_ns,
    event_code,
    frame_messages,
)

from .fakes import shape_points, telemetry

unit = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)


@given(unit)
def test_rotation_z_to_is_a_rotation_with_z_along_direction(v: tuple[float, float, float]) -> None:
    d = np.asarray(v) / np.linalg.norm(v)
    r = frames.rotation_z_to(d)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r[:, 2], d, atol=1e-9)


def test_rotation_z_to_antiparallel() -> None:
    r = frames.rotation_z_to([0, 0, -1])
    np.testing.assert_allclose(r[:, 2], [0, 0, -1])
    assert np.linalg.det(r) == pytest.approx(1.0)


@given(unit, st.floats(-math.pi, math.pi))
def test_quaternion_round_trip(axis: tuple[float, float, float], angle: float) -> None:
    a = np.asarray(axis) / np.linalg.norm(axis)
    q = (*(a * math.sin(angle / 2)), math.cos(angle / 2))
    r = frames.matrix_from_quaternion_xyzw(q)
    q2 = frames.quaternion_xyzw_from_matrix(r)
    np.testing.assert_allclose(frames.matrix_from_quaternion_xyzw(q2), r, atol=1e-9)
    assert q2[3] >= 0


def test_tip_direction_from_last_segment() -> None:
    pts = np.array([[0, 0, 0], [0, 0, 10], [0, 10, 10], [0, 10, 10]])  # duplicated tip point
    np.testing.assert_allclose(frames.tip_direction(pts), [0, 1, 0])
    assert frames.tip_direction(pts[:1]) is None
    t, has = frames.tip_pose([1, 2, 3], pts)
    assert has and np.allclose(t[:3, 3], [1, 2, 3]) and np.allclose(t[:3, 2], [0, 1, 0])
    t, has = frames.tip_pose([1, 2, 3], None)
    assert not has and np.allclose(t[:3, :3], np.eye(3))


def test_t_world_camera_from_hello() -> None:
    rot = frames.rotation_z_to([1, 0, 0])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, [100, 0, -50]
    models = {"left": {"K": [1] * 9, "T_world_camera": m.ravel().tolist()}}
    np.testing.assert_allclose(frames.t_world_camera_from_hello(models), m)
    assert frames.t_world_camera_from_hello({}) is None
    with pytest.raises(ProtocolError):
        frames.t_world_camera_from_hello({"left": {"T_world_camera": [1, 2, 3]}})
    with pytest.raises(ProtocolError):
        frames.t_world_camera_from_hello({"left": {"T_world_camera": (2 * np.eye(4)).ravel().tolist()}})


def test_frame_messages_in_ras() -> None:
    """Camera -> world (hello pose) -> RAS (LPS flip): values checked point by point against the chain."""
    t_world_camera = np.eye(4)
    t_world_camera[:3, 3] = [5, 6, 7]
    t_ras_camera = frames.RAS_FROM_LPS @ t_world_camera
    pts = shape_points(90)
    tip = tuple(float(v) for v in pts[-1])
    msgs = dict(frame_messages(telemetry(tip_mm=tip, shape=pts), t_ras_camera))
    assert list(msgs) == [DEVICE_TIP, DEVICE_POINT, DEVICE_POSITION, DEVICE_SHAPE]
    expect_tip = np.array([-(tip[0] + 5), -(tip[1] + 6), tip[2] + 7])
    tr = msgs[DEVICE_TIP]
    assert isinstance(tr, Transform)
    np.testing.assert_allclose(tr.matrix[:3, 3], expect_tip, atol=1e-4)
    shape = msgs[DEVICE_SHAPE]
    assert isinstance(shape, PolyData)
    q = telemetry(shape=pts).shape
    assert q is not None
    ras_shape = q.points_mm * [-1, -1, 1] + [-5, -6, 7]
    np.testing.assert_allclose(shape.points_mm, ras_shape, atol=1e-9)
    assert shape.lines == (tuple(range(90)),)
    d = ras_shape[-1] - ras_shape[-2]
    np.testing.assert_allclose(tr.matrix[:3, 2], d / np.linalg.norm(d), atol=1e-9)
    pos = msgs[DEVICE_POSITION]
    assert isinstance(pos, Position)
    np.testing.assert_allclose(frames.matrix_from_quaternion_xyzw(pos.quaternion_xyzw), tr.matrix[:3, :3], atol=1e-9)
    pt = msgs[DEVICE_POINT]
    assert isinstance(pt, Points) and pt.items[0].name == "tip"


def test_frame_messages_2d_only_and_tip_only() -> None:
    assert frame_messages(telemetry(), np.eye(4)) == []
    msgs = dict(frame_messages(telemetry(tip_mm=(1.0, 2.0, 3.0)), np.eye(4)))
    assert DEVICE_SHAPE not in msgs
    tr = msgs[DEVICE_TIP]
    assert isinstance(tr, Transform) and np.allclose(tr.matrix[:3, :3], np.eye(3))


def test_capture_unix_ns_uses_relay_offset() -> None:
    f = telemetry(t_capture_ns=1_000, offset_ns=500)
    assert capture_unix_ns(f, arrival_mono_ns=9_999, wall_minus_mono_ns=10**18) == 10**18 + 1_500
    assert capture_unix_ns(telemetry(), arrival_mono_ns=9_999, wall_minus_mono_ns=10**18) == 10**18 + 9_999


def _pose(z_mm: float = 0.0, twist_deg: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    a = math.radians(twist_deg)
    m[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = [3.0, 4.0, z_mm]
    return m


def test_handle_mapping_deadband_gain_clamp() -> None:
    h = HandleMapper(HandleMapping(min_interval_ns=0))
    assert h.update(_pose(), 0) == (0.0, 0.0)  # reference
    assert h.update(_pose(1.5), 10) == (0.0, 0.0)  # inside the deadband
    ins, rot = h.update(_pose(7.0, 25.0), 20)  # type: ignore[misc]
    assert ins == pytest.approx(5.0) and rot == pytest.approx(40.0)
    ins, rot = h.update(_pose(-100.0, -170.0), 30)  # type: ignore[misc]
    assert ins == -10.0 and rot == -90.0


def test_handle_deadman_and_rate_limit() -> None:
    cfg = HandleMapping(timeout_ns=100, min_interval_ns=20)
    h = HandleMapper(cfg)
    assert h.update(_pose(), 0) == (0.0, 0.0)
    assert h.update(_pose(10), 5) is None  # rate limited
    assert h.update(_pose(10), 25) is not None
    assert not h.poll(100)
    assert h.poll(126) and not h.engaged
    assert not h.poll(500)  # only once
    assert h.update(_pose(10), 600) == (0.0, 0.0)  # re-engage: the new pose is the reference, no jump
    assert h.release() and not h.release()


def test_event_codes() -> None:
    from app.igtl.messages import StatusCode

    assert event_code("stop") == event_code("watchdog_stop") == StatusCode.PANIC
    assert event_code("source_failed") == StatusCode.UNKNOWN_ERROR
    assert event_code("control") == StatusCode.OK
