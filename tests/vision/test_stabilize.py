"""The view-shift measurement's fast path (compiled Gauss-Newton over all patches at once, smoothed patches
cached across frames and snapped to a grid) gives the shift the reference code gives."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.vision import fastpath
from app.vision.preprocess import Roi, Window
from app.vision.stabilize import PatchCache, StabilizeSettings, _refine, _refine_numpy, _shift_patch, view_shift

pytestmark = pytest.mark.skipif(not fastpath.AVAILABLE, reason="numba not installed")

ROI = Roi(0, 0, 320, 240)


def _texture(rng: np.random.Generator, h: int, w: int, blur: float) -> np.ndarray:
    return cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), blur)


@st.composite
def patch_sets(draw: st.DrawFn) -> tuple[list, tuple[float, float]]:
    """1-8 (current, previous, weight) pairs: 48x48 patches and maybe one window-sized one with a 0/1 weight,
    the current one the previous moved by a shift of up to 7 px (past the border the kernel samples inside),
    plus noise; and a start shift."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    d = (draw(st.floats(-7.0, 7.0)), draw(st.floats(-7.0, 7.0)))
    pairs = []
    for k in range(draw(st.integers(1, 8))):
        weighted = k == 0 and draw(st.booleans())
        h, w = (draw(st.integers(16, 90)), draw(st.integers(16, 90))) if weighted else (48, 48)
        b = (100 + 40 * _texture(rng, h, w, draw(st.sampled_from([1.0, 2.0, 4.0])))).astype(np.float32)
        a = (_shift_patch(b, d) + rng.normal(0, draw(st.sampled_from([0.0, 1.0, 3.0])), (h, w))).astype(np.float32)
        wgt = (rng.random((h, w)) > draw(st.floats(0.0, 0.8))).astype(np.float32) if weighted else None
        pairs.append((a, b, wgt))
    start = (draw(st.floats(-1.0, 1.0)), draw(st.floats(-1.0, 1.0)))
    return pairs, start


@settings(max_examples=200, deadline=None)
@given(patch_sets(), st.sampled_from([0, 1, 2, 4]))
def test_the_compiled_refinement_equals_the_numpy_reference(case: tuple, iterations: int) -> None:
    fastpath.warm_up()
    pairs, start = case
    s = StabilizeSettings(iterations=iterations)
    ref = _refine_numpy(pairs, start, s)
    got = _refine(pairs, start, s)
    assert (ref is None) == (got is None)
    if ref is None or got is None:
        return
    # the same samples of cv2.warpAffine's 1/32-px grid; only the summation order differs. The standard errors
    # of a noise-free exact shift are ~0: there float32 sums of thousands of residuals differ by ~1e-6 px
    # (hypothesis found 1.36e-6 against the 1e-6 this allowed before), still 1e-4 of the 0.01 px that matters
    assert got[0] == pytest.approx(ref[0], abs=1e-4)
    assert got[1] == pytest.approx(ref[1], rel=1e-3, abs=1e-5)


def _frames(rng: np.random.Generator, n: int, amp: float) -> tuple[list[np.ndarray], list[tuple[float, float]]]:
    base = (150 + 50 * _texture(rng, 240, 320, 3.0) / 0.1).clip(20, 235).astype(np.float32)
    base = cv2.GaussianBlur(base, (0, 0), 1.0)
    out, shifts = [], []
    for _ in range(n):
        d = (float(rng.uniform(-amp, amp)), float(rng.uniform(-amp, amp)))
        img = _shift_patch(base, d) + rng.normal(0, 2.0, base.shape).astype(np.float32)
        out.append(np.repeat(img.clip(0, 255).astype(np.uint8)[:, :, None], 3, axis=2))
        shifts.append(d)
    return out, shifts


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16), amp=st.sampled_from([0.0, 0.5, 1.5]), grid=st.sampled_from([0, 8]))
def test_the_cached_fast_view_shift_equals_the_reference_over_a_sequence(seed: int, amp: float, grid: int) -> None:
    # the tracker's way (one cache across frames, the tip's window wandering, the compiled refinement) against
    # a fresh measurement of each pair by the numpy reference
    fastpath.warm_up()
    rng = np.random.default_rng(seed)
    frames, _ = _frames(rng, 8, amp)
    s = StabilizeSettings(grid_px=grid)
    anchors = [(10, 10), (250, 170), (10, 180)]
    cache = PatchCache()
    cx, cy = 160.0, 120.0
    for k in range(1, len(frames)):
        cx, cy = cx + rng.uniform(-3, 3), cy + rng.uniform(-3, 3)
        win = Window.around(cx, cy, int(rng.integers(16, 30)), ROI)
        exclude = np.zeros((win.height, win.width), np.uint8)
        exclude[:, win.width // 2 - 2 : win.width // 2 + 2] = 1  # the catheter, left out of the window pair
        got = view_shift(frames[k], frames[k - 1], win, ROI, s, exclude, anchors, cache, (k, k - 1))
        fastpath.enabled = False
        try:
            ref = view_shift(frames[k], frames[k - 1], win, ROI, s, exclude, anchors)
        finally:
            fastpath.enabled = fastpath.AVAILABLE
        # equal, up to an axis that sits within a rounding error of the significance test
        for g, r in zip(got, ref, strict=True):
            assert g == pytest.approx(r, abs=1e-4) or (0.0 in (g, r) and abs(g - r) < 0.05), (got, ref)


@pytest.mark.parametrize("grid", [0, 8])
def test_the_view_shift_is_measured_as_accurately_on_the_grid(grid: int) -> None:
    # snapping the patches to the grid (the speed-up) keeps the shift's accuracy on a shaken textured view
    fastpath.warm_up()
    rng = np.random.default_rng(4)
    frames, shifts = _frames(rng, 12, 1.0)
    s = replace(StabilizeSettings(), grid_px=grid)
    cache = PatchCache()
    errs = []
    for k in range(1, len(frames)):
        win = Window.around(150 + 2 * k, 110 + k, 24, ROI)
        got = view_shift(frames[k], frames[k - 1], win, ROI, s, None, [(10, 10), (250, 170)], cache, (k, k - 1))
        true = (shifts[k][0] - shifts[k - 1][0], shifts[k][1] - shifts[k - 1][1])
        errs += [abs(got[0] - true[0]), abs(got[1] - true[1])]
    assert max(errs) < 0.1, max(errs)


def test_a_still_view_is_only_checked_on_every_third_frame_and_a_shake_measured_on_every_frame(monkeypatch) -> None:
    import app.vision.tracker as tracker_mod
    from app.vision.tracker import PaperTracker, TrackerSettings

    from .synth import CURVE, background, render

    calls: list[tuple[float, float]] = []  # the full measurements (on the window too), not the still checks
    real = tracker_mod.view_shift

    def counting(*args, **kwargs):
        got = real(*args, **kwargs)
        if args[4].use_window:
            calls.append(got)
        return got

    monkeypatch.setattr(tracker_mod, "view_shift", counting)
    tex = _texture(np.random.default_rng(2), 480, 640, 4.0)
    bg = (background() * (1 + 0.8 * tex)).astype(np.float32)
    rng = np.random.default_rng(1)
    tracker = PaperTracker(TrackerSettings())
    n_still, n_shake = 40, 20
    for i in range(n_still + n_shake):
        img, _ = render(CURVE, 330.0, bg=bg, rng=rng)
        if i >= n_still:  # the camera starts shaking by a pixel
            d = 1.0 if i % 2 else -1.0
            m = np.array([[1.0, 0.0, d], [0.0, 1.0, 0.5 * d]])
            img = cv2.warpAffine(img, m, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        n_before = len(calls)
        zeros = 0  # measured zero shifts in a row before this frame
        for c in reversed(calls):
            if c != (0.0, 0.0):
                break
            zeros += 1
        tracker.track(img, round(i * 1e9 / 30))
        measured = len(calls) == n_before + 1
        if i >= 1 and not measured:
            assert zeros >= 10 and tracker.last_shift == (0.0, 0.0), i  # skipped only after 10 zeros in a row
        if i == n_still - 1:
            still_calls = len(calls)
        if i >= n_still + 3:
            assert measured and tracker.last_shift != (0.0, 0.0), i  # shaking: measured on every frame
    assert still_calls < 0.6 * (n_still - 1), still_calls  # still: most frames after the first ten not measured
