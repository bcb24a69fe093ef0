"""Stages 3 and 4: time gradient around the previous tip and the post-gradient filters."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import TrackingError
from app.vision.postfilter import PostfilterSettings, postfilter
from app.vision.preprocess import PreprocessSettings, Roi, Window, preprocess
from app.vision.time_gradient import GradientSettings, search_window, time_gradient

from .synth import BAR, background, render

BG = background()
PS = PreprocessSettings()
FS = PostfilterSettings()
ROI = Roi(0, 0, 640, 480)
WIN = Window(260, 216, 340, 264)


def _pair(l0: float, l1: float, seed: int = 0) -> tuple:
    rng = np.random.default_rng(seed)
    a, _ = render(BAR, l0, bg=BG, rng=rng)
    b, _ = render(BAR, l1, bg=BG, rng=rng)
    pa, pb = preprocess(a, WIN, PS), preprocess(b, WIN, PS)
    return pa, pb, time_gradient(pb.dark, pa.dark)


def test_moving_bar_gives_positive_gradient_at_the_new_tip() -> None:
    pa, pb, g = _pair(300.0, 303.0)
    s = postfilter(g, pb.binary, pa.binary, FS)
    assert s.area > 10 and s.advance > 10 * s.retreat
    _ys, xs = np.nonzero(s.mask)
    # the bar starts at x = -10: the tip moved from x = 290 to 293; motion only where the tube arrived
    assert xs.min() + WIN.x0 >= 290 - 2 and xs.max() + WIN.x0 <= 293 + 4


def test_pull_back_gives_negative_gradient() -> None:
    pa, pb, g = _pair(303.0, 300.0)
    s = postfilter(g, pb.binary, pa.binary, FS)
    assert s.area > 10 and s.retreat > 10 * s.advance


def test_still_bar_and_noise_only_give_no_motion() -> None:
    for length in (300.0, 0.0):
        pa, pb, g = _pair(length, length, seed=5)
        assert np.abs(g).max() > 0  # the sensor noise is there...
        assert postfilter(g, pb.binary, pa.binary, FS).area == 0  # ...and filtered out


def test_noise_threshold_adapts_to_noisier_images() -> None:
    rng = np.random.default_rng(9)
    a, _ = render(BAR, 300.0, bg=BG, rng=rng, noise=8.0)  # 4x the simulator's sensor noise, still bar
    b, _ = render(BAR, 300.0, bg=BG, rng=rng, noise=8.0)
    pa, pb = preprocess(a, WIN, PS), preprocess(b, WIN, PS)
    g = time_gradient(pb.dark, pa.dark)
    fixed = PostfilterSettings(noise_sigmas=0.0)
    assert postfilter(g, pb.binary, pa.binary, fixed).area > 10  # the fixed level calls the noise motion
    assert postfilter(g, pb.binary, pa.binary, FS).area == 0  # the level measured on the tube does not
    c, _ = render(BAR, 303.0, bg=BG, rng=rng, noise=8.0)  # and a real 3 px advance is still seen
    pc = preprocess(c, WIN, PS)
    assert postfilter(time_gradient(pc.dark, pb.dark), pc.binary, pb.binary, FS).area > 5


def test_changes_away_from_the_catheter_are_suppressed() -> None:
    a, _ = render(BAR, 300.0, bg=BG, rng=np.random.default_rng(1))
    b = a.copy()
    b[250:262, 270:282] = np.clip(b[250:262, 270:282].astype(int) - 30, 0, 255).astype(np.uint8)  # a shadow
    b[220:230, 300:330] = np.clip(b[220:230, 300:330].astype(int) + 40, 0, 255).astype(np.uint8)  # a glint
    pa, pb = preprocess(a, WIN, PS), preprocess(b, WIN, PS)
    g = time_gradient(pb.dark, pa.dark)
    assert (np.abs(g) > FS.noise_level).sum() > 50  # the raw gradient sees them
    assert postfilter(g, pb.binary, pa.binary, FS).area == 0  # not on the catheter: suppressed


def test_search_window_follows_prediction_and_widens_when_lost() -> None:
    gs = GradientSettings()
    w0, full0 = search_window((320.0, 240.0), (30.0, 0.0), 1 / 30, 0, ROI, gs)
    assert not full0 and w0.x0 < 321 < w0.x1 and (w0.x0 + w0.x1) / 2 > 320  # centred ahead of the tip
    sizes = []
    for lost in range(10):
        w, full = search_window((320.0, 240.0), (0.0, 0.0), 1 / 30, lost, ROI, gs)
        sizes.append(w.width * w.height)
        if full:
            assert (w.x0, w.y0, w.x1, w.y1) == (0, 0, 640, 480)
            break
    assert full and sizes == sorted(sizes) and len(sizes) <= 6


def test_shape_mismatch_and_bad_settings() -> None:
    with pytest.raises(TrackingError):
        time_gradient(np.zeros((4, 4), np.uint8), np.zeros((4, 5), np.uint8))
    with pytest.raises(TrackingError):
        postfilter(np.zeros((4, 4), np.int16), np.zeros((4, 4), np.uint8), np.zeros((5, 4), np.uint8), FS)
    with pytest.raises(TrackingError):
        GradientSettings(span=0)
    with pytest.raises(TrackingError):
        PostfilterSettings(noise_level=0)
