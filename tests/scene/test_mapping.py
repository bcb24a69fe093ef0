"""Telemetry -> world catheter, scored against the simulator's own geometry (ground truth), not against itself."""

import numpy as np
import pytest

from app.errors import CalibrationError
from app.protocol.messages import HelloMsg
from app.scene.mapping import TelemetryMapper, camera_infos
from app.scene.vessels import tree_from_phantom
from app.sim import cameras as sim_cameras
from app.sim import phantom as sim_phantom
from tests.scene.scene_fakes import telemetry


@pytest.fixture(scope="module")
def world():
    left, _right = sim_cameras.paper_stereo_pair()
    front = sim_cameras.front_camera()
    hello = HelloMsg(
        site="surgery",
        image_size=(640, 480),
        fps=30.0,
        camera_models={"left": left.to_hello(), "front": front.to_hello()},
    )
    tree = tree_from_phantom(sim_phantom.default_phantom())
    return left, front, hello, tree


def test_stereo_shape_in_the_left_camera_frame_lands_on_the_world_truth(world):
    left, _front, hello, tree = world
    truth = tree.points[tree.path_to(300)]  # a catheter along the centerline to point 300 (world mm)
    in_left = left.world_to_camera(truth)
    mapper = TelemetryMapper(camera_infos(hello.camera_models), tree)
    view = mapper.map(telemetry(1, tip=tuple(in_left[-1]), shape=in_left))
    assert view.source == "stereo_shape"
    assert np.abs(view.shape - truth).max() < 0.05  # int16 quantum 0.05 mm
    assert np.linalg.norm(view.tip - truth[-1]) < 1e-3
    assert np.dot(view.tip_dir, tree.tangent(300)) > 0.9
    # Only the distal part seen by the pair: the rest is drawn from the insertion point along the centerline.
    seen = in_left[len(in_left) // 2 :]
    part = mapper.map(telemetry(3, tip=tuple(seen[-1]), shape=seen))
    assert np.allclose(part.shape[0], tree.points[0]) and np.allclose(part.shape[-1], truth[-1], atol=0.05)
    assert abs(len(part.shape) - len(truth)) <= 1
    # The 2D chart's tip beside it (same frame): the front-camera pixel of the same tip, lifted onto the tree.
    _l, front, *_ = world
    px, _z = sim_cameras.project_points(front, truth[-1:])
    v2 = mapper.map_2d(telemetry(2, tip_px=(float(px[0, 0]), float(px[0, 1]))))
    assert v2.source == "centerline_2d" and np.linalg.norm(v2.tip - truth[-1]) < 3.0


def test_2d_tip_is_lifted_onto_the_centerline_through_the_front_camera(world):
    _left, front, hello, tree = world
    cams = camera_infos({"front": hello.camera_models["front"]})
    mapper = TelemetryMapper(cams, tree)
    errors = []
    for i in range(5, len(tree.points), 37):
        px, _z = sim_cameras.project_points(front, tree.points[i : i + 1])  # truth pixel (distorted)
        view = mapper.map(telemetry(i, tip=None, tip_px=(float(px[0, 0]), float(px[0, 1]))))
        assert view.source == "centerline_2d"
        assert view.shape[0] == pytest.approx(tree.points[0]) and np.allclose(view.shape[-1], view.tip)
        mapper.reset()
        errors.append(float(np.linalg.norm(view.tip - tree.points[i])))
    # Where branches overlap in the front view the depth is ambiguous; most points come back exactly.
    assert np.median(errors) < 1.0 and np.mean(np.asarray(errors) < 15.0) > 0.8


def test_without_camera_models_a_frame_maps_to_nothing(world):
    *_, tree = world
    assert TelemetryMapper({}, tree).map(telemetry(1, tip=(1.0, 2.0, 3.0))).source == "none"


def test_bad_camera_models_are_refused_with_the_camera_named():
    with pytest.raises(CalibrationError, match="'left'"):
        camera_infos({"left": {"K": [1, 2, 3], "size": [640, 480], "T_world_camera": [0] * 16}})
    with pytest.raises(CalibrationError, match=r"'front'.*T_world_camera"):
        camera_infos({"front": {"K": [800, 0, 320, 0, 800, 240, 0, 0, 1], "size": [640, 480]}})


def test_non_finite_coordinates_map_to_nothing():
    from tests.scene.scene_fakes import identity_hello

    mapper = TelemetryMapper(camera_infos(identity_hello().camera_models), None)
    assert mapper.map(telemetry(1, tip=(float("nan"), 0.0, 0.0))).source == "none"
    assert mapper.map(telemetry(2, tip=(1.0, 2.0, 3.0))).source == "stereo_tip"
