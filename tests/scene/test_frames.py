import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import CalibrationError
from app.scene.frames import (
    T_from_row_major,
    apply_T,
    invert_T,
    look_rotation,
    make_T,
    matrix_from_quat,
    quat_conj,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_mul,
    slerp,
)

unit = st.floats(-1.0, 1.0, allow_nan=False)
quats = (
    st.tuples(unit, unit, unit, unit)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: np.asarray(q) / np.linalg.norm(q))
)
vecs = st.tuples(*(st.floats(-500, 500, allow_nan=False),) * 3).map(np.asarray)


@settings(max_examples=60, deadline=None)
@given(quats, vecs, vecs)
def test_inverse_and_composition(q, t, p):
    T = make_T(matrix_from_quat(q), t)
    assert np.allclose(invert_T(T) @ T, np.eye(4), atol=1e-9)
    T2 = make_T(matrix_from_quat(quat_mul(q, q)), -t)
    assert np.allclose(apply_T(T @ T2, p), apply_T(T, apply_T(T2, p)), atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(quats)
def test_quaternion_matrix_round_trip(q):
    q2 = quat_from_matrix(matrix_from_quat(q))
    assert np.allclose(q2, q, atol=1e-9) or np.allclose(q2, -q, atol=1e-9)
    assert np.allclose(matrix_from_quat(quat_mul(q, quat_conj(q))), np.eye(3), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(vecs.filter(lambda v: np.linalg.norm(v) > 1e-3), vecs.filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_look_rotation_is_a_camera_looking_forward(f, up):
    R = look_rotation(f, up)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
    assert np.allclose(R[:, 2], f / np.linalg.norm(f), atol=1e-9)
    # Screen-up (-y) leans towards the requested up unless up is parallel to forward.
    if abs(np.dot(f, up)) / (np.linalg.norm(f) * np.linalg.norm(up)) < 0.99:
        assert float(-R[:, 1] @ up) >= -1e-9


def test_slerp_midpoint_is_half_the_angle():
    a = quat_from_axis_angle((0, 0, 1), 0.0)
    b = quat_from_axis_angle((0, 0, 1), np.pi / 2)
    m = slerp(a, b, 0.5)
    assert np.allclose(m, quat_from_axis_angle((0, 0, 1), np.pi / 4), atol=1e-9)


def test_row_major_transform_is_checked():
    T = make_T(matrix_from_quat(quat_from_axis_angle((1, 0, 0), 0.3)), (1, 2, 3))
    assert np.allclose(T_from_row_major(T.reshape(-1).tolist()), T)
    with pytest.raises(CalibrationError, match="16"):
        T_from_row_major([1.0] * 12)
    bad = T.copy()
    bad[:3, :3] *= 2
    with pytest.raises(CalibrationError, match="rotation"):
        T_from_row_major(bad.reshape(-1).tolist())
    with pytest.raises(CalibrationError, match="16 numbers"):
        T_from_row_major(["x"] * 16)
