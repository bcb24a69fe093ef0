"""Stage 5 (tip, speed, motion flag) and the automatic acquisition on hand-made frames."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import TrackingError
from app.vision.acquire import AcquireSettings, acquire
from app.vision.motion import MotionEstimator, MotionSettings, TipFix, TipSettings, locate_tip
from app.vision.postfilter import GradientSummary
from app.vision.preprocess import PreprocessSettings, Roi, Window, preprocess

from .synth import BAR, CURVE, background, render

BG = background()
ROI = Roi(0, 0, 640, 480)


@pytest.mark.parametrize("length", [300.0, 300.25, 300.5, 300.75])
def test_tip_is_subpixel_on_a_still_bar(length: float) -> None:
    img, truth = render(BAR, length, bg=BG, rng=np.random.default_rng(2))
    pre = preprocess(img, Window.around(truth[0], truth[1], 24, ROI), PreprocessSettings())
    fix = locate_tip(pre, (truth[0] - 3, truth[1] + 1), (1.0, 0.0), TipSettings(tip_offset_px=0.0))
    assert fix is not None
    # the half-darkness end of a round-capped 4 px tube lies ~1.4 px beyond the centreline end
    assert abs(fix.tip[0] - truth[0] - 1.4) < 0.35
    assert abs(fix.tip[1] - truth[1]) < 0.3
    assert fix.axis[0] > 0.99


def test_tip_without_a_prior_axis_and_nothing_near() -> None:
    img, truth = render(CURVE, 420.0, bg=BG, rng=np.random.default_rng(2))
    pre = preprocess(img, Window.around(truth[0], truth[1], 24, ROI), PreprocessSettings())
    fix = locate_tip(pre, truth, None, TipSettings())
    assert fix is not None and np.hypot(fix.tip[0] - truth[0], fix.tip[1] - truth[1]) < 2.5
    empty, _ = render(CURVE, 0.0, bg=BG, rng=np.random.default_rng(2))
    pre = preprocess(empty, Window.around(truth[0], truth[1], 24, ROI), PreprocessSettings())
    assert locate_tip(pre, truth, None, TipSettings()) is None


def test_a_bubble_next_to_the_tip_is_not_taken_for_it() -> None:
    # a compact dark blob (bubble/glint) 5 px ahead of the tip, nearer to the prediction than the tube
    img, truth = render(BAR, 300.0, bg=BG, rng=np.random.default_rng(2), blobs=[(truth_x := 290.0 + 6.0, 236.0, 1.6)])
    pre = preprocess(img, Window.around(truth[0], truth[1], 24, ROI), PreprocessSettings())
    fix = locate_tip(pre, (truth_x, 236.0), (1.0, 0.0), TipSettings(tip_offset_px=0.0), gate_px=24)
    assert fix is not None and abs(fix.tip[0] - truth[0] - 1.4) < 0.5 and abs(fix.tip[1] - truth[1]) < 0.5


def _fix(x: float) -> TipFix:
    return TipFix(tip=(x, 100.0), axis=(1.0, 0.0), level=100.0, end=(x, 100.0))


def test_speed_along_axis_and_motion_flag() -> None:
    est = MotionEstimator(MotionSettings(mm_per_px=0.5))
    still = GradientSummary(mask=np.zeros((2, 2), np.uint8), area=0, advance=0.0, retreat=0.0)
    moving = GradientSummary(mask=np.ones((2, 2), np.uint8), area=12, advance=500.0, retreat=0.0)
    out = None
    for i in range(6):  # 30 px/s forward, 30 fps
        out = est.update(int(i * 1e9 / 30), _fix(100 + i), moving)
    assert out is not None and out.speed_px_s == pytest.approx(30.0, abs=1e-6)
    assert out.speed_mm_s == pytest.approx(15.0) and out.moving
    est.reset()
    for i in range(6):  # still: flag drops, speed 0
        out = est.update(int(i * 1e9 / 30), _fix(100), still)
    assert out is not None and out.speed_px_s == 0.0 and not out.moving
    est.reset()
    for i in range(6):  # pulled back slowly (under the gradient noise): the speed alone raises the flag
        out = est.update(int(i * 1e9 / 30), _fix(100 - 0.3 * i), still)
    assert out is not None and out.speed_px_s == pytest.approx(-9.0) and out.moving
    with pytest.raises(TrackingError):
        MotionSettings(fit_frames=1)


def test_acquire_finds_the_free_end_not_the_entry_nor_a_blob() -> None:
    img, truth = render(CURVE, 420.0, bg=BG, rng=np.random.default_rng(4), blobs=[(520, 120, 9), (150, 400, 6)])
    acq = acquire(img, ROI, AcquireSettings())
    assert acq is not None
    assert np.hypot(acq.tip[0] - truth[0], acq.tip[1] - truth[1]) < 4
    assert acq.axis[1] > 0.5  # the CURVE heads down into its branch at the tip
    assert acq.length_px > 300


def test_acquire_on_noise_only_and_with_the_tip_outside_the_roi() -> None:
    img, _ = render(CURVE, 0.0, bg=BG, rng=np.random.default_rng(4), noise=3.0)
    assert acquire(img, ROI, AcquireSettings()) is None
    img, _ = render(BAR, 700.0, bg=BG, rng=np.random.default_rng(4))  # crosses the whole frame
    assert acquire(img, ROI, AcquireSettings()) is None
    assert acquire(img, Roi(0, 0, 400, 480), AcquireSettings()) is None  # enters and leaves the ROI


NO_GRADIENT = GradientSummary(mask=np.zeros((2, 2), np.uint8), area=0, advance=0.0, retreat=0.0)


def _flags(xs: list[float], settings: MotionSettings | None = None) -> list[bool]:
    """The motion flag per fix of a tip at ``xs`` (px, 30 fps, along its axis), with no gradient at all."""
    est = MotionEstimator(settings or MotionSettings())
    return [est.update(int(i * 1e9 / 30), _fix(x), NO_GRADIENT).moving for i, x in enumerate(xs)]


@settings(max_examples=40, deadline=None)
@given(
    speed=st.floats(3.5, 5.0),  # px/s: under min_speed_px_s (6), too slow for the 3-fix speed alone
    sign=st.sampled_from([-1.0, 1.0]),
    seed=st.integers(0, 2**32 - 1),
)
def test_a_slow_steady_drift_is_motion_and_its_stop_ends_the_flag_within_the_tail(
    speed: float, sign: float, seed: int
) -> None:
    """A slow pull-back whose frame-to-frame change no gradient shows: flagged once the long window has it, and
    no longer flagged a few frames after it stopped (not after the whole long window)."""
    rng = np.random.default_rng(seed)
    s = MotionSettings()
    moving = [100.0 + sign * speed * i / 30 for i in range(40)]
    still = [moving[-1]] * 20
    xs = [x + float(rng.normal(0, 0.02)) for x in moving + still]
    flags = _flags(xs)
    assert all(flags[s.slow_frames : 40]), flags[:40]  # every frame once the long window is full
    assert not any(flags[40 + s.slow_tail_frames + 1 :]), flags[40:]
    # without the test the 3-fix speed alone misses most of it
    assert sum(_flags(xs, MotionSettings(slow_frames=0))[s.slow_frames : 40]) < (40 - s.slow_frames) / 2


def test_a_slow_drift_hidden_in_large_fix_noise_is_not_motion() -> None:
    """The bar is the fit's own standard error: under 1 px of fix noise (a view shaking, a faint tube) the same
    4 px/s drift is flagged by the slow test (the 3-fix speed switched off to see it alone) in a small share of
    frames, far fewer than with a fixed speed bar; a still tip without noise never."""
    rng = np.random.default_rng(7)
    drift = [100.0 + 4.0 * i / 30 + float(rng.normal(0, 1.0)) for i in range(300)]
    with_bar = sum(_flags(drift, MotionSettings(min_speed_px_s=1e9)))
    fixed_bar = sum(_flags(drift, MotionSettings(min_speed_px_s=1e9, slow_sigmas=0.0)))
    assert with_bar <= 0.15 * len(drift) and with_bar < fixed_bar / 2, (with_bar, fixed_bar)
    assert sum(_flags([100.0] * 50)) == 0
    with pytest.raises(TrackingError, match="slow_tail_frames"):
        MotionSettings(slow_frames=4, slow_tail_frames=4)
