"""The compiled tube-end kernel chooses the same pixels and axes as the numpy reference code it mirrors, and the
tracker built on it tracks the simulator's catheter exactly as the reference does."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from app.vision import fastpath
from app.vision.motion import TipSettings, _tube_end_numpy
from app.vision.postfilter import PostfilterSettings, _postfilter_numpy, postfilter

pytestmark = pytest.mark.skipif(not fastpath.AVAILABLE, reason="numba not installed")

S = TipSettings()


@st.composite
def windows(draw: st.DrawFn) -> tuple[np.ndarray, float, float, tuple[float, float] | None]:
    """A thresholded window: a few tubes (lines of 1-5 px) and blobs, a predicted tip and maybe an axis."""
    h, w = draw(st.integers(12, 60)), draw(st.integers(12, 80))
    img = np.zeros((h, w), np.uint8)
    for _ in range(draw(st.integers(1, 4))):
        p0 = (draw(st.integers(-5, w + 5)), draw(st.integers(-5, h + 5)))
        p1 = (draw(st.integers(-5, w + 5)), draw(st.integers(-5, h + 5)))
        cv2.line(img, p0, p1, 1, draw(st.integers(1, 5)))
    for _ in range(draw(st.integers(0, 3))):
        c = (draw(st.integers(0, w - 1)), draw(st.integers(0, h - 1)))
        cv2.circle(img, c, draw(st.integers(0, 3)), 1, -1)
    px = draw(st.floats(-5, w + 5, allow_nan=False))
    py = draw(st.floats(-5, h + 5, allow_nan=False))
    axis = None
    if draw(st.booleans()):
        a = draw(st.floats(-np.pi, np.pi, allow_nan=False))
        axis = (float(np.cos(a)), float(np.sin(a)))
    return img, px, py, axis


# found by hypothesis (2026-12-25): a 13 x 4 blob symmetric top to bottom, its covariance's zero summed in another
# order by numpy and the kernel, so the axis's x component came out +6e-17 in one and -6e-17 in the other and the
# top row's last or first pixel was taken (fastpath.TIE_PX)
_SYMMETRIC = np.zeros((13, 12), np.uint8)
_SYMMETRIC[:, :4] = 1
_SYMMETRIC[[0, 12], 3] = 0


def _both(img: np.ndarray, px: float, py: float, axis: tuple[float, float] | None, gate: float) -> tuple:
    _, labels, stats, _ = cv2.connectedComponentsWithStats(img, connectivity=8)
    ref = _tube_end_numpy(img, labels, stats, S, px, py, gate, axis)
    a0, a1 = axis or (0.0, 0.0)
    got = fastpath.tube_end(
        img, labels, stats, S.min_area_px, float(S.min_length_px**2), px, py, float(gate**2),
        a0, a1, axis is not None, float(S.axis_px**2),
    )  # fmt: skip
    return ref, got


@pytest.mark.slow  # ~45 s quiet (numba's compile plus the numpy reference per window); `-m "not slow"` skips it
@settings(max_examples=250, deadline=None)
@given(windows(), st.sampled_from([4.0, 12.0, 40.0]))
@example((_SYMMETRIC, 0.0, 0.0, None), 4.0)  # an axis along a column: its x component is +-6e-17 by rounding
def test_kernel_matches_the_numpy_reference(win: tuple, gate: float) -> None:
    fastpath.warm_up()
    img, px, py, axis = win
    ref, (status, ex, ey, a0, a1) = _both(img, px, py, axis, gate)
    assert (ref is None) == (status <= 0), (ref, status)
    if ref is None:
        return
    rx, ry, (r0, r1) = ref
    np.testing.assert_allclose((a0, a1), (r0, r1), rtol=0, atol=1e-9)  # summation order only
    if (ex, ey) != (rx, ry):  # a near-tie along the axis may break either way: both ends are as far out
        s_ref = (rx - px) * r0 + (ry - py) * r1
        s_got = (ex - px) * r0 + (ey - py) * r1
        assert abs(s_ref - s_got) < 1e-9, ((ex, ey), (rx, ry))


def test_known_tube_end_and_rejections() -> None:
    fastpath.warm_up()
    img = np.zeros((20, 40), np.uint8)
    img[9:12, 3:30] = 1  # a horizontal tube ending at x = 29
    img[2:4, 35:37] = 1  # a 4-pixel glint: too small to be the catheter
    ref, got = _both(img, 28.0, 10.0, (1.0, 0.0), 12.0)
    assert ref is not None and ref[:2] == (29.0, 9.0)  # the first pixel of the end column (row-major)
    assert got[:3] == (1, 29.0, 9.0)
    assert _both(img, 36.0, 3.0, None, 2.0)[1][0] == 0  # only the glint is near: no catheter
    two = np.zeros((21, 40), np.uint8)
    two[2:5, 5:30] = 1  # two tubes equally far (6 px) from the prediction: the first in row-major order wins
    two[16:19, 5:30] = 1
    ref, got = _both(two, 20.0, 10.0, (1.0, 0.0), 12.0)
    assert ref is not None and ref[:2] == (29.0, 2.0) and got[:3] == (1, 29.0, 2.0)
    blob = np.zeros((20, 20), np.uint8)
    cv2.circle(blob, (10, 10), 4, 1, -1)
    ref, got = _both(blob, 10.0, 10.0, None, 12.0)
    assert ref is None and got[0] == -1  # round: no axis of its own, none given


@settings(max_examples=300, deadline=None)
@given(
    st.integers(3, 50),
    st.integers(3, 60),
    st.integers(0, 2**32 - 1),
    st.integers(1, 40),
    st.sampled_from([0.0, 3.0]),
    st.integers(0, 3),
    st.integers(0, 3),
)
def test_postfilter_kernel_is_exactly_the_numpy_reference(
    h: int, w: int, seed: int, level: int, sigmas: float, dilate: int, neighbours: int
) -> None:
    fastpath.warm_up()
    rng = np.random.default_rng(seed)
    # sensor noise of a few grey levels, and some strong changes where the tube moved
    grad = np.rint(rng.normal(0, rng.uniform(0.5, 4), (h, w))).astype(np.int16)
    strong = rng.random((h, w)) < rng.uniform(0, 0.3)
    grad[strong] = rng.integers(-200, 201, int(strong.sum()))
    now = (rng.random((h, w)) < rng.random()).astype(np.uint8)
    before = (rng.random((h, w)) < rng.random()).astype(np.uint8)
    cfg = PostfilterSettings(noise_level=level, noise_sigmas=sigmas, support_dilate=dilate, min_neighbours=neighbours)
    ref = _postfilter_numpy(grad, now, before, cfg)
    got = postfilter(grad, now, before, cfg)
    assert fastpath.active()
    np.testing.assert_array_equal(got.mask, ref.mask)
    assert (got.area, got.advance, got.retreat) == (ref.area, ref.advance, ref.retreat)


def test_postfilter_noise_level_uses_the_median_of_an_even_count() -> None:
    fastpath.warm_up()
    grad = np.array([*range(19), 43], np.int16).reshape(4, 5)  # median 9.5: level 3 x 1.4826 x 9.5 = 42.3
    support = np.ones((4, 5), np.uint8)
    cfg = PostfilterSettings(noise_level=5, noise_sigmas=3.0, support_dilate=0, min_neighbours=0)
    ref = _postfilter_numpy(grad, support, support, cfg)
    got = postfilter(grad, support, support, cfg)
    assert ref.area == got.area == 1 and got.advance == 43.0  # 43 passes 42.3 (it would not pass 44.5)


def test_tracker_on_the_simulator_is_the_same_with_and_without_the_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.sim.world import SimWorld
    from app.vision.tracker import PaperTracker

    world = SimWorld(cameras=("front",))
    world.command(6.0, 30.0, 0)
    frames = []
    for i in range(60):
        t = i * 33_333_333
        world.update(t)
        frames.append((world.grab(t).images["front"], t))
    fastpath.warm_up()
    tips = {}
    for on in (True, False):
        monkeypatch.setattr(fastpath, "enabled", on)
        tr = PaperTracker()
        tips[on] = [tr.track(img, t).tip_px for img, t in frames]
    assert sum(t is not None for t in tips[True]) > 50
    for a, b in zip(tips[True], tips[False], strict=True):
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert np.hypot(a[0] - b[0], a[1] - b[1]) < 1e-6
