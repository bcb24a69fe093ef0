"""Rendering: the tube ends where the truth says, background cache, hard cases, image formats."""

from __future__ import annotations

import numpy as np
import pytest

from app.interfaces import FrameSource, Manipulator
from app.sim.catheter import rotation_for_branch
from app.sim.render import HardCases, RenderSettings
from app.sim.world import SimWorld

CLEAN = RenderSettings(noise_sigma=0.0, motion_blur=False, color=False)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    a = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    b = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return a * (1 - fy) + b * fy


def _tube_end_offset_px(img: np.ndarray, ref: np.ndarray, shape_px: np.ndarray) -> float:
    """Where, along the tip direction, the tube's darkness falls to half (0 = at the true tip)."""
    tip = shape_px[-1]
    d = shape_px[-1] - shape_px[-5]
    d /= np.linalg.norm(d)
    s = np.linspace(-6.0, 4.0, 1001)
    dark = _bilinear(ref.astype(np.float64), tip[0] + s * d[0], tip[1] + s * d[1]) - _bilinear(
        img.astype(np.float64), tip[0] + s * d[0], tip[1] + s * d[1]
    )
    inside = dark[np.searchsorted(s, -4.0)]
    assert inside > 40.0  # a dark tube is drawn behind the tip
    below = np.nonzero((dark < inside / 2) & (s > -4.0))[0]
    i = int(below[0])
    # linear interpolation of the half-darkness crossing between samples i-1 and i
    f = (dark[i - 1] - inside / 2) / (dark[i - 1] - dark[i])
    return float(s[i - 1] + f * (s[i] - s[i - 1]))


@pytest.mark.parametrize(
    ("branch", "depth"), [("descending_aorta", 90.0), ("left_common_carotid", 200.0), ("aortic_arch", 250.0)]
)
def test_rendered_tip_is_where_the_truth_says(branch: str, depth: float) -> None:
    world = SimWorld(("front", "left", "right"), render=CLEAN, initial_depth_mm=0.0)
    if branch == "aortic_arch":  # down the ascending aorta: point away from every side branch
        world.catheter.rotation_deg = rotation_for_branch(world.tree, "left_common_carotid") + 180.0
    elif branch != "descending_aorta":
        rot = rotation_for_branch(world.tree, branch)
        world.catheter.rotation_deg = rot + 180.0
        world.catheter.advance(165.0)
        world.catheter.rotation_deg = rot
    world.catheter.advance(depth - world.catheter.depth_mm)
    frame = world.grab(0)
    assert frame.truth is not None and frame.truth["branch"] == branch
    for name in world.camera_names:
        cam_truth = frame.truth["cameras"][name]  # type: ignore[index]
        off = _tube_end_offset_px(frame.images[name], world.reference_image(name), cam_truth["shape_px"])
        assert abs(off) <= 1.0, (name, off)


def test_supersampling_resolves_subpixel_motion() -> None:
    """Moving the tip by 0.1 mm (~0.15 px) moves the rendered tube end by about as much."""
    world = SimWorld(("front",), render=CLEAN, initial_depth_mm=80.0)
    a = world.grab(0)
    world.catheter.advance(0.1)
    b = world.grab(0)
    ref = world.reference_image("front")
    oa = _tube_end_offset_px(a.images["front"], ref, a.truth["cameras"]["front"]["shape_px"])  # type: ignore[index]
    ob = _tube_end_offset_px(b.images["front"], ref, b.truth["cameras"]["front"]["shape_px"])  # type: ignore[index]
    tip_a = a.truth["cameras"]["front"]["tip_px"]  # type: ignore[index]
    tip_b = b.truth["cameras"]["front"]["tip_px"]  # type: ignore[index]
    moved_truth = float(np.linalg.norm(tip_b - tip_a))
    assert 0.05 < moved_truth < 0.5
    assert abs(ob - oa) < 0.15  # both ends stay on their truths: the image moved with the truth
    assert not np.array_equal(a.images["front"], b.images["front"])


def test_world_implements_both_interfaces_and_images_look_right() -> None:
    world = SimWorld(("front", "left"), seed=1)
    assert isinstance(world, FrameSource) and isinstance(world, Manipulator)
    frame = world.grab(0)
    img = frame.images["front"]
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    ref = world.reference_image("front")
    assert ref.shape == img.shape
    # bright, unevenly lit background; a dark catheter
    grey = img[..., 0].astype(np.float64)
    assert 150 < np.median(grey) < 240 and grey.std() > 3
    assert grey.min() < 90
    assert np.median(ref[..., 0]) == pytest.approx(np.median(grey), abs=3)
    # noise differs frame to frame, geometry does not
    f2 = world.grab(1)
    assert not np.array_equal(f2.images["front"], img)
    assert f2.frame_id == frame.frame_id + 1


def test_motion_blur_and_moving_flag() -> None:
    world = SimWorld(("front",), render=RenderSettings(noise_sigma=0.0, color=False))
    world.command(20.0, 0.0, 0)
    frame = world.grab(1_000_000_000)
    assert frame.truth is not None and frame.truth["moving"] is True
    assert frame.truth["speed_mm_s"] == pytest.approx(20.0, abs=0.01)
    world.command(0.0, 0.0, 1_000_000_000)
    still = world.grab(2_000_000_000)
    assert still.truth is not None and still.truth["moving"] is False


def test_hard_cases_leave_truth_true() -> None:
    hard = HardCases(bubbles=3, timing_offset_ms=20.0, refraction=True)
    world = SimWorld(("left", "right"), hard=hard, render=RenderSettings(noise_sigma=0.0), initial_depth_mm=120.0)
    plain = SimWorld(("left", "right"), render=RenderSettings(noise_sigma=0.0), initial_depth_mm=120.0)
    for w in (world, plain):
        w.command(10.0, 0.0, 0)
    f = world.grab(1_000_000_000)
    g = plain.grab(1_000_000_000)
    assert f.truth is not None and g.truth is not None
    assert len(f.truth["cameras"]["left"]["distractors_px"]) == 3  # type: ignore[index]
    right = f.truth["cameras"]["right"]  # type: ignore[index]
    assert right["t_capture_ns"] == 1_000_000_000 - 20_000_000
    # the right camera saw the catheter 20 ms earlier: 0.2 mm less inserted
    tip_r = np.asarray(right["tip_cam_mm"])
    tip_now = np.asarray(g.truth["cameras"]["right"]["tip_cam_mm"])  # type: ignore[index]
    assert 0.15 < float(np.linalg.norm(tip_now - tip_r)) < 0.25
    assert np.allclose(f.truth["cameras"]["left"]["tip_px"], g.truth["cameras"]["left"]["tip_px"])  # type: ignore[index]
    assert not np.array_equal(f.images["left"], g.images["left"])  # bubbles and refraction change the image


def test_xray_style_and_background_cache_switch() -> None:
    xr = SimWorld(("front",), render=RenderSettings(style="xray", color=False))
    assert xr.grab(0).images["front"].ndim == 2
    a = SimWorld(("front",), render=RenderSettings(noise_sigma=0.0, cache_background=False))
    b = SimWorld(("front",), render=RenderSettings(noise_sigma=0.0))
    assert np.array_equal(a.grab(0).images["front"], b.grab(0).images["front"])


def test_world_construction_errors_and_site_extras() -> None:
    from dataclasses import dataclass, field

    from app.errors import ConfigError
    from app.interfaces import ManipulatorLimits

    with pytest.raises(ConfigError, match="unknown camera"):
        SimWorld(("top",))
    world = SimWorld(("front",))
    with pytest.raises(ConfigError, match="not rendered"):
        world.reference_image("left")
    assert world.phantom == world.phantom_name == "eve_arch"
    assert world.mm_per_px == pytest.approx(520.0 / 800.0)
    world.update(5_000)
    assert world.truth()["t_ns"] == 5_000  # no argument: the last time the world was advanced to

    @dataclass
    class Settings:  # duck-typed SurgerySettings
        use_stereo: bool = False
        fps: float = 25.0
        phantom: str = ""
        limits: ManipulatorLimits = field(default_factory=lambda: ManipulatorLimits(max_insert_mm_s=5.0))

    site_world = SimWorld.from_settings(Settings())
    assert site_world.camera_names == ("front",) and site_world.fps == 25.0
    assert site_world.limits.max_insert_mm_s == 5.0
    assert SimWorld.from_settings(Settings(use_stereo=True)).camera_names == ("front", "left", "right")
