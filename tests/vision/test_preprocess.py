"""Stage 1: pre-process filters on hand-made frames."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import TrackingError
from app.vision.preprocess import PreprocessSettings, Roi, Window, check_image, preprocess

from .synth import BAR, background, render

S = PreprocessSettings()


def test_dark_bar_is_found_and_background_is_not() -> None:
    img, _ = render(BAR, 300.0, rng=np.random.default_rng(0))
    pre = preprocess(img, Window(0, 200, 640, 280), S)
    assert pre.dark.shape == pre.binary.shape == (80, 640)
    rows = pre.binary[:, 20:280].mean(axis=1)
    assert rows[39:42].min() > 0.95  # the bar (y = 238..242 in the frame, edge rows partly covered)
    assert rows[:30].max() < 0.01 and rows[50:].max() < 0.01
    assert pre.binary[:, 320:].sum() == 0  # beyond the tip
    assert pre.dark[40, 100] > 60  # grey levels darker than the local background


def test_noise_only_gives_nothing() -> None:
    rng = np.random.default_rng(3)
    img, _ = render(BAR, 0.0, rng=rng, noise=3.0)
    pre = preprocess(img, Window(0, 0, 640, 480), S)
    assert pre.binary.sum() < 5  # faint vessel walls and noise stay below the adaptive threshold


def test_colour_frame_and_window_margin_equal_full_frame_result() -> None:
    img, _ = render(BAR, 300.0, rng=np.random.default_rng(0))
    bgr = np.repeat(img[:, :, None], 3, axis=2)
    full = preprocess(img, Window(0, 0, 640, 480), S)
    part = preprocess(bgr, Window(100, 220, 164, 260), S)
    assert np.array_equal(part.dark, full.dark[220:260, 100:164])  # no border artefacts from cropping


def test_roi_mask_forces_no_catheter_outside() -> None:
    img, _ = render(BAR, 300.0, rng=np.random.default_rng(0))
    mask = np.zeros(img.shape, np.uint8)
    mask[:, 150:] = 255
    pre = preprocess(img, Window(0, 200, 640, 280), S, roi_mask=mask)
    assert pre.binary[:, :150].sum() == 0 and pre.binary[:, 160:280].sum() > 0


def test_roi_and_window_geometry() -> None:
    roi = Roi.parse("10,20,100,50")
    assert roi == Roi(10, 20, 100, 50) and roi.contains(10, 20) and not roi.contains(110, 20)
    assert Roi(0, 0, 1000, 1000).clip(640, 480) == Roi(0, 0, 640, 480)
    w = Window.around(12, 22, 8, roi)
    assert (w.x0, w.y0, w.x1, w.y1) == (10, 20, 21, 31)
    w = Window.around(500, 500, 8, roi)  # far outside: clipped into the ROI, never empty
    assert w.width >= 1 and w.height >= 1 and w.x1 <= 110 and w.y1 <= 70
    for bad in ("1,2,3", "a,b,c,d", "0,0,0,5"):
        with pytest.raises(TrackingError):
            Roi.parse(bad)
    with pytest.raises(TrackingError):
        Roi(700, 0, 10, 10).clip(640, 480)


@pytest.mark.parametrize(
    "bad", [np.zeros((10, 10), np.float32), np.zeros((4, 4), np.uint8), np.zeros((10, 10, 2), np.uint8), "x"]
)
def test_check_image_rejects_bad_input(bad: object) -> None:
    with pytest.raises(TrackingError):
        check_image(bad)


def test_settings_are_validated() -> None:
    with pytest.raises(TrackingError):
        PreprocessSettings(blur_ksize=2)
    with pytest.raises(TrackingError):
        PreprocessSettings(threshold=0)


def test_background_is_smooth_enough_for_the_threshold() -> None:
    # the uneven lighting alone (no noise, no catheter) never crosses the adaptive threshold
    img = np.clip(background(vessels=False), 0, 255).astype(np.uint8)
    assert preprocess(img, Window(0, 0, 640, 480), S).binary.sum() == 0
