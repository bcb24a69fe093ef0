import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from app.scene.flythrough import FlyThroughCamera, FlyThroughConfig, WiimoteSteering, steer_direction
from app.scene.frames import matrix_from_quat
from app.scene.manual_wiimote import ManualWiimote
from app.scene.vessels import demo_tree


def _angle_deg(a, b):
    return math.degrees(math.acos(float(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_camera_sits_behind_the_tip_and_looks_down_the_vessel():
    cfg = FlyThroughConfig(back_mm=6.0, look_ahead_mm=25.0, tau_s=0.0)
    cam = FlyThroughCamera(cfg, demo_tree())
    tip, d = np.array([40.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    pose = cam.update(tip, d, 0.0, 0.0, now_ns=0)
    assert np.allclose(pose.position, tip - 6.0 * d)
    assert np.allclose(pose.look_at, pose.position + 25.0 * d)
    R = matrix_from_quat(pose.wxyz)  # R_world_camera, OpenCV: z forward, -y = screen up
    assert np.allclose(R[:, 2], d, atol=1e-9)
    assert np.allclose(-R[:, 1], (0, -1, 0), atol=1e-9)  # the simulator's world is y-down: up = -y
    # The camera follows the tip.
    step = np.array([10.0, 0.0, 0.0])
    pose2 = cam.update(tip + step, d, 0.0, 0.0, now_ns=33_000_000)
    assert np.allclose(pose2.position, pose.position + step)


def test_view_turns_with_a_simulated_wiimote_relative_to_its_neutral():
    wm = ManualWiimote()
    steer = WiimoteSteering()
    wm.yaw_deg, wm.pitch_deg = 10.0, -5.0  # the user holds it crooked when pressing "neutral"
    steer.set_neutral(wm.sample(0).quat_wxyz)
    wm.yaw_deg += 30.0
    yaw, pitch = steer.update(wm.sample(1).quat_wxyz)
    # (yaw about the hand's tilted axis shows a little pitch in the neutral frame: within 1 degree)
    assert abs(yaw - 30.0) < 1.0 and abs(pitch) < 1.0
    cam = FlyThroughCamera(FlyThroughConfig(tau_s=0.0))
    d = np.array([1.0, 0.0, 0.0])
    pose = cam.update((0.0, 0.0, 0.0), d, yaw, pitch, 0)
    assert abs(_angle_deg(pose.forward, d) - 30.0) < 0.5
    # Right, as the camera sees it: facing +x with up -y, right is -z.
    assert pose.forward[2] < 0
    wm.yaw_deg -= 30.0
    wm.pitch_deg += 20.0
    yaw, pitch = steer.update(wm.sample(2).quat_wxyz)
    pose = cam.update((0.0, 0.0, 0.0), d, yaw, pitch, 1)
    assert abs(pitch - 20.0) < 0.5 and pose.forward[1] < 0  # nose up -> looks up (-y)


def test_steering_is_clamped_and_smoothing_converges():
    cfg = FlyThroughConfig(max_yaw_deg=40.0, tau_s=0.1)
    cam = FlyThroughCamera(cfg)
    d = np.array([0.0, 0.0, 1.0])
    cam.update((0, 0, 0), d, 0.0, 0.0, 0)
    p1 = cam.update((0, 0, 0), d, 90.0, 0.0, 10_000_000)  # 10 ms after: moved only part of the way
    assert 0.5 < _angle_deg(p1.forward, d) < 20.0
    for k in range(2, 200):
        p = cam.update((0, 0, 0), d, 90.0, 0.0, k * 10_000_000)
    assert abs(_angle_deg(p.forward, d) - 40.0) < 0.1  # clamped to max_yaw_deg


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 108), st.floats(-75, 75), st.floats(-60, 60), st.floats(0.0, 30.0))
def test_eye_never_leaves_the_lumen_when_the_tip_is_inside(i, yaw, pitch, back):
    tree = demo_tree()
    cam = FlyThroughCamera(FlyThroughConfig(back_mm=back, tau_s=0.05, lumen_margin_mm=1.0), tree)
    # Jump from one tip to another (smoothing cuts the corner) and check every pose.
    for k, j in enumerate((i, (i * 7) % 108 + 1, i)):
        pose = cam.update(tree.points[j], tree.tangent(j), yaw, pitch, k * 20_000_000)
        assert tree.inside(pose.position, margin_mm=0.999)


def test_steer_direction_is_orthonormal():
    f, u = steer_direction((1, 0, 0), (0, -1, 0), 33.0, -21.0)
    assert abs(np.linalg.norm(f) - 1) < 1e-12 and abs(np.dot(f, u)) < 1e-12
