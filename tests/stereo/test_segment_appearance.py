"""Issue 17 item 1 for stereo: the segmentation assumes no catheter grey level (black to ~20 % contrast, uneven
light, textured walls, noise), a fixed threshold is only an expert override, and finding nothing says why."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.cli import main
from app.errors import ConfigError
from app.sim.render import RenderSettings
from app.sim.world import SimWorld
from app.stereo.reconstruct import StereoReconstructor, sim_reconstructor
from app.stereo.segment import SegmentParams, catheter_mask, mask_diagnosis, trace_centerline
from app.stereo.sparse import SparseParams

from ..vision.synth import CURVE, background, render

SIM_STEREO = str(Path(__file__).resolve().parents[2] / "calibration" / "sim_stereo.yaml")
# uneven light (+-30 grey levels across the view), a textured phantom (+-10 %), noise sigma 5
HARD_LOOK = {"light_gradient": 60.0, "wall_texture": 0.10, "noise_sigma": 5.0}


def _pair(contrast: float | None, seed: int = 4, **look: float) -> object:
    world = SimWorld(
        cameras=("left", "right"),
        initial_depth_mm=150.0,
        seed=seed,
        render=RenderSettings(catheter_contrast=contrast, **look),
    )
    world.command(12.0, 30.0, 0)
    world.update(500_000_000)
    return world.grab(500_000_000)


@pytest.mark.parametrize(
    ("contrast", "look"),
    [
        (None, {}),
        (0.5, HARD_LOOK),
        (0.3, {}),
        (0.3, HARD_LOOK),
        (0.25, {"wall_texture": 0.1}),
    ],
    ids=["black", "half-hard", "grey30", "grey30-hard", "grey25-textured"],
)
def test_grey_catheters_are_reconstructed_with_the_adaptive_segmentation(contrast, look) -> None:
    # (20 % contrast on the stereo views' ~2 px tube is not always held: bench/stereo.py's matrix reports it)
    f = _pair(contrast, **look)
    shape = sim_reconstructor().reconstruct(f.images["left"], f.images["right"])
    assert shape is not None, mask_diagnosis(f.images["left"])
    assert np.linalg.norm(np.asarray(shape.tip_mm) - np.asarray(f.truth["tip_mm"])) < 1.5


def test_the_old_fixed_threshold_loses_a_mid_grey_catheter_and_remains_an_override() -> None:
    # the case: a catheter ~30 % darker than the lumen is brighter than the old dark_max 90
    grey = _pair(0.3)
    fixed = StereoReconstructor(SIM_STEREO, sparse=SparseParams(segment=SegmentParams(dark_max=90)))
    assert fixed.reconstruct(grey.images["left"], grey.images["right"]) is None
    assert "dark_max 90" in mask_diagnosis(grey.images["left"], SegmentParams(dark_max=90))
    black = _pair(None)
    assert fixed.reconstruct(black.images["left"], black.images["right"]) is not None


def test_black_and_grey_catheters_give_the_same_mask() -> None:
    masks = [catheter_mask(_pair(c).images["left"]) for c in (None, 0.3)]
    assert all(m is not None for m in masks)
    a, b = (m.full() > 0 for m in masks)  # type: ignore[union-attr]
    assert np.count_nonzero(a & b) / np.count_nonzero(a | b) > 0.8


@settings(max_examples=15, deadline=None)
@given(
    contrast=st.floats(0.25, 0.9),  # at 20 % the traced tip can end a few px short (docs/stereo.md)
    noise=st.floats(0.0, 5.0),
    width=st.floats(3.0, 6.0),
    length=st.floats(300.0, 420.0),
    seed=st.integers(0, 2**16),
)
def test_any_contrast_from_black_to_25_percent_is_segmented_to_its_tip(contrast, noise, width, length, seed) -> None:
    img, tip = render(
        CURVE, length, bg=BG, contrast=contrast, noise=noise, width=width, rng=np.random.default_rng(seed)
    )
    blob = catheter_mask(img)
    assert blob is not None, mask_diagnosis(img)
    cl = trace_centerline(img, blob)
    assert cl is not None
    # the traced apex is the tube's round end: half a width beyond the centreline's end
    assert np.hypot(*(cl.points_px[-1] - np.asarray(tip))) < width / 2 + 2.0


BG = background()


def test_nothing_found_says_what_was_seen_and_what_to_try() -> None:
    flat = np.full((480, 640, 3), 210, np.uint8)
    assert catheter_mask(flat) is None
    msg = mask_diagnosis(flat)
    assert msg.startswith("no catheter") and "grey levels below its local background" in msg and "Try" in msg
    # a faint smudge (5 % contrast, under the noise floor) is not a catheter either, and the message says so
    smudge, _ = render(CURVE, 380.0, bg=BG, contrast=0.05, noise=5.0)
    assert catheter_mask(smudge) is None
    assert "noise sigma" in mask_diagnosis(smudge)
    found, _ = render(CURVE, 380.0, bg=BG, contrast=0.3, noise=2.0)
    assert "was found" in mask_diagnosis(found)


def test_bad_overrides_are_refused_clearly() -> None:
    with pytest.raises(ConfigError, match=r"dark_max must be a brightness in 1\.\.254"):
        SegmentParams(dark_max=300)
    with pytest.raises(ConfigError, match="contrast_fraction"):
        SegmentParams(contrast_fraction=1.5)


def test_reconstruct_command_says_why_nothing_was_found_and_takes_the_override(tmp_path: Path, capsys) -> None:
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), np.full((480, 640, 3), 210, np.uint8))
    cv2.imwrite(str(b), np.full((480, 640, 3), 210, np.uint8))
    out = tmp_path / "o.jsonl"
    rc = main(["reconstruct", "--stereo", SIM_STEREO, "--left", str(a), "--right", str(b), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "catheter found in 0" in err and "left: no catheter" in err and "Try" in err
    assert json.loads(out.read_text())["tip_mm"] is None
    f = _pair(0.3)
    cv2.imwrite(str(a), f.images["left"])
    cv2.imwrite(str(b), f.images["right"])
    for extra, want in (([], 0), (["--dark-max", "90"], 1)):
        rc = main(
            ["reconstruct", "--stereo", SIM_STEREO, "--left", str(a), "--right", str(b), "--out", str(out), *extra]
        )
        assert rc == want, capsys.readouterr().err
    assert "dark_max 90" in capsys.readouterr().err
    rc = main(["reconstruct", "--stereo", SIM_STEREO, "--left", str(a), "--right", str(b), "--dark-max", "999"])
    assert rc == 2 and "dark_max must be a brightness" in capsys.readouterr().err


@pytest.mark.parametrize("contrast", [0.5, 0.3])
def test_block_matching_path_segments_grey_catheters_too(contrast: float) -> None:
    # (with noise sigma 5 on a textured phantom StereoBM itself finds no unique match on a faint tube; the
    # stereo bench's matrix reports that row; the sparse default holds there, see above)
    f = _pair(contrast)
    shape = StereoReconstructor(SIM_STEREO, method="bm").reconstruct(f.images["left"], f.images["right"])
    assert shape is not None
    assert np.linalg.norm(np.asarray(shape.tip_mm) - np.asarray(f.truth["tip_mm"])) < 2.5


def _bench_frame(look: dict[str, float], seed: int, index: int) -> object:
    """Frame ``index`` of bench/stereo_matrix.py's sequence (paper rig, 90 mm in, 12 mm/s, bending +-45 deg)."""
    world = SimWorld(cameras=("left", "right"), initial_depth_mm=90.0, seed=seed, render=RenderSettings(**look))
    t, frame = 0, None
    for i in range(index + 1):  # every frame grabbed, as the bench does (the sensor noise's draws follow them)
        world.command(12.0, 45.0 if (i // 4) % 2 == 0 else -45.0, t)
        t += 250_000_000
        world.update(t)
        frame = world.grab(t)
    return frame


def _off_truth_px(points: np.ndarray, truth_px: np.ndarray) -> float:
    """The largest distance (px) from a traced point to the true 2D centerline (densified)."""
    seg = np.linalg.norm(np.diff(truth_px, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    t = np.arange(0.0, s[-1], 0.25)
    dense = np.stack([np.interp(t, s, truth_px[:, k]) for k in range(2)], axis=1)
    return float(np.min(np.linalg.norm(points[:, None, :] - dense[None], axis=2), axis=1).max())


def test_a_20_percent_grey_catheter_is_not_taken_for_the_vessel_outline_around_it() -> None:
    # Tuning seed 4, frame 7 of the stereo bench: in the left view the aorta's dark outline is 0.68 of the faint
    # tube's contrast and 12x its area; the growth from the tube reached it and the trace ran along the wall
    # (the views' tip ends 230 rectified rows apart: the pair was rejected, "not found").
    f = _bench_frame({"catheter_contrast": 0.2}, seed=4, index=7)
    img = f.images["left"]
    truth = np.asarray(f.truth["cameras"]["left"]["shape_px"])
    truth = truth[(truth[:, 1] >= 0) & (truth[:, 1] < 480)]
    blob = catheter_mask(img)
    assert blob is not None
    cl = trace_centerline(img, blob)
    assert cl is not None and _off_truth_px(cl.points_px, truth) < 3.0
    assert np.hypot(*(cl.points_px[-1] - np.asarray(f.truth["cameras"]["left"]["tip_px"]))) < 2.0
    # without the fainter-piece test (wall_darkness 0) the mask is the outline, the larger structure
    loose = SegmentParams(wall_darkness=0.0)
    wall = catheter_mask(img, loose)
    assert wall is not None and np.count_nonzero(wall.mask) > 5 * np.count_nonzero(blob.mask)
    wall_cl = trace_centerline(img, wall, loose)
    assert wall_cl is not None and _off_truth_px(wall_cl.points_px, truth) > 30.0
    shape = sim_reconstructor().reconstruct(f.images["left"], f.images["right"])
    assert shape is not None
    assert np.linalg.norm(np.asarray(shape.tip_mm) - np.asarray(f.truth["tip_mm"])) < 1.5


def test_a_wall_bridged_to_a_faint_tip_does_not_cut_the_traced_tip_short() -> None:
    # Evaluation seed 41, frames 3 and 4 of the stereo bench's hardest row (where it was diagnosed): in the right
    # view a few px of vessel wall (0.40-0.44 of the tube's contrast) were bridged to the tube's tip, the skeleton
    # took them instead of the tip's last px and the trace ended 4-7 px short (tip 3.2 and 4.5 mm off).
    look = {"catheter_contrast": 0.3, **HARD_LOOK}
    for index in (3, 4):
        f = _bench_frame(look, seed=41, index=index)
        for cam in ("left", "right"):
            img = f.images[cam]
            blob = catheter_mask(img)
            assert blob is not None
            cl = trace_centerline(img, blob)
            assert cl is not None
            assert np.hypot(*(cl.points_px[-1] - np.asarray(f.truth["cameras"][cam]["tip_px"]))) < 1.5, (index, cam)
