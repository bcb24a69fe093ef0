"""Camera models: our projection equals cv2.projectPoints; the paper's stereo pair; hello round trip."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.protocol.messages import HelloMsg, dump_message, parse_message
from app.sim.cameras import (
    CameraModel,
    distort_normalized,
    front_camera,
    paper_stereo_pair,
    project_points,
    undistort_normalized,
)
from app.sim.world import SimWorld, default_cameras

CAMS = default_cameras()


@pytest.mark.parametrize("name", sorted(CAMS))
def test_projection_equals_cv2_project_points(name: str) -> None:
    cam = CAMS[name]
    rng = np.random.default_rng(3)
    pts = rng.uniform([-60, -110, -40], [60, 140, 40], size=(500, 3))
    ours, z = project_points(cam, pts)
    rvec, tvec, K, dist = cam.to_opencv()
    ref, _ = cv2.projectPoints(pts, rvec, tvec, K, dist)
    assert np.all(z > 0)
    assert np.abs(ours - ref.reshape(-1, 2)).max() < 0.01


def test_truth_2d_equals_cv2_projection_of_truth_3d() -> None:
    world = SimWorld(("front", "left", "right"), initial_depth_mm=200.0)
    truth = world.truth(0)
    shape_world = truth["shape_world_mm"]
    for name, cam_truth in truth["cameras"].items():  # type: ignore[attr-defined]
        cam = CameraModel.from_hello(name, cam_truth["model"])
        rvec, tvec, K, dist = cam.to_opencv()
        ref, _ = cv2.projectPoints(np.asarray(shape_world), rvec, tvec, K, dist)
        assert np.abs(cam_truth["shape_px"] - ref.reshape(-1, 2)).max() < 0.01
        assert np.abs(cam_truth["tip_px"] - ref.reshape(-1, 2)[-1]).max() < 0.01
        # and the camera-frame 3D truth is consistent with the world truth
        ref_cam = np.asarray(shape_world) @ cam.T_camera_world[:3, :3].T + cam.T_camera_world[:3, 3]
        assert np.allclose(cam_truth["shape_cam_mm"], ref_cam)
    left = CAMS["left"]
    assert np.allclose(truth["tip_mm"], left.world_to_camera(np.asarray(truth["tip_world_mm"])[None])[0])


@settings(max_examples=50, deadline=None)
@given(st.floats(-0.35, 0.35), st.floats(-0.27, 0.27))
def test_undistort_inverts_distort(x: float, y: float) -> None:
    for cam in CAMS.values():
        xd, yd = distort_normalized(np.array([x]), np.array([y]), cam.dist)
        xu, yu = undistort_normalized(xd, yd, cam.dist)
        assert abs(xu[0] - x) < 1e-9 and abs(yu[0] - y) < 1e-9


def test_paper_stereo_pair_matches_tables_and_geometry() -> None:
    left, right = paper_stereo_pair()
    assert left.K[0, 0] == left.K[1, 1] == 991.74 and right.K[0, 0] == right.K[1, 1] == 1028.0
    assert left.K[0, 2] == right.K[0, 2] == 319.5 and left.K[1, 2] == right.K[1, 2] == 239.5
    assert list(left.dist[:4]) == [-0.197, 0.628, 0.0, 0.0]
    assert list(right.dist[:4]) == [-0.2443, 0.8192, 0.0, 0.0]
    assert left.size == right.size == (640, 480) and left.fps == 30.0
    za, zb = left.T_world_camera[:3, 2], right.T_world_camera[:3, 2]
    angle = math.degrees(math.acos(float(za @ zb)))
    assert 15.0 <= angle <= 30.0  # non-parallel
    for cam in (left, right):
        assert 400.0 <= float(np.linalg.norm(cam.center_world_mm)) <= 600.0
    assert left.center_world_mm[0] < right.center_world_mm[0]  # left is on the left
    aligned_l, aligned_r = paper_stereo_pair(epipolar_aligned=True)
    assert abs(aligned_l.center_world_mm[1] - aligned_r.center_world_mm[1]) < 1e-9


def test_hello_round_trip_is_accepted_by_the_protocol() -> None:
    world = SimWorld(("front", "left", "right"))
    models = world.hello_camera_models()
    msg = HelloMsg(
        site="surgery",
        image_size=(640, 480),
        fps=30.0,
        cameras=world.camera_names,
        camera_models=models,
        phantom=world.phantom_name,
    )
    back = parse_message(dump_message(msg))
    assert isinstance(back, HelloMsg)
    for name, d in back.camera_models.items():
        assert len(d["K"]) == 9 and len(d["T_world_camera"]) == 16 and d["size"] == [640, 480]
        cam = CameraModel.from_hello(name, d)
        assert np.allclose(cam.T_camera_world, CAMS[name].T_camera_world)
        # T_world_camera is camera -> world: the camera centre is its translation
        assert np.allclose(np.asarray(d["T_world_camera"]).reshape(4, 4)[:3, 3], CAMS[name].center_world_mm)
    assert front_camera().name == "front"
