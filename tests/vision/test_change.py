"""Issue 17: did the image change along a tip's move (:mod:`app.vision.change`)? Darkness windows drawn by hand:
a tube 30 grey levels dark, 3 px wide, on a lumen at 0."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import TrackingError
from app.vision.change import change_profile, front, reaches, segment_window
from app.vision.preprocess import Window

BOUNDS = Window(0, 0, 200, 200)
LEVEL = 12.0  # 0.4 x the tube's 30 grey levels, as the tracker sets it


def _tube(end: tuple[float, float], angle: float, wall: tuple[tuple[float, float], tuple[float, float]] | None = None):
    """A darkness image: the tube coming in from 60 px behind ``end`` along ``angle``; a still wall segment."""
    img = np.zeros((200, 200), np.uint8)
    back = (end[0] - 60 * math.cos(angle), end[1] - 60 * math.sin(angle))
    cv2.line(img, (round(back[0]), round(back[1])), (round(end[0]), round(end[1])), 30, 3)
    if wall is not None:
        cv2.line(img, tuple(round(v) for v in wall[0]), tuple(round(v) for v in wall[1]), 30, 3)
    return img


def _profile(now: np.ndarray, before: np.ndarray, a: tuple[float, float], b: tuple[float, float]):
    w = segment_window(a, b, 2, BOUNDS)
    crop = (slice(w.y0, w.y1), slice(w.x0, w.x1))
    return change_profile(now[crop], before[crop], w, a, b, LEVEL)


def _at(p: tuple[float, float], angle: float, r: float) -> tuple[float, float]:
    return p[0] + r * math.cos(angle), p[1] + r * math.sin(angle)


@settings(max_examples=40, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), move=st.floats(4.0, 30.0), back=st.booleans())
def test_a_tip_that_moved_changed_the_image_all_the_way(angle: float, move: float, back: bool) -> None:
    a = (100.0, 100.0)
    b = _at(a, angle, move)
    first, second = _tube(a, angle), _tube(b, angle)
    before, now = (second, first) if back else (first, second)  # pulled back from b to a, or advanced to b
    dist, changed = _profile(now, before, b if back else a, a if back else b)
    assert reaches(dist, changed, 0.5)
    assert front(dist, changed) >= dist[-1] - 1.0


@settings(max_examples=40, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), real=st.floats(0.0, 12.0), past=st.floats(6.0, 40.0))
def test_a_fix_run_on_along_a_still_wall_is_not_reached_and_the_front_is_the_real_tip(
    angle: float, real: float, past: float
) -> None:
    # the tip moved ``real`` px from the anchor a and stopped against a wall that runs on in line with it; the
    # tube's end fit ran ``past`` px farther along the wall, which was there before and after
    a = (100.0, 100.0)
    tip = _at(a, angle, real)
    fix = _at(tip, angle, past)
    wall = (_at(tip, angle, 2.0), _at(fix, angle, 3.0))
    dist, changed = _profile(_tube(tip, angle, wall), _tube(a, angle, wall), a, fix)
    assert not reaches(dist, changed, 0.5)
    assert abs(front(dist, changed) - real) <= 3.0 or (real < 3.0 and front(dist, changed) <= 3.0)


def test_nothing_changed_means_no_front_and_a_short_move_has_nothing_to_check() -> None:
    still = _tube((100.0, 100.0), 0.3)
    dist, changed = _profile(still, still, (100.0, 100.0), (120.0, 110.0))
    assert dist.size > 10 and not changed.any()
    assert not reaches(dist, changed, 0.5) and front(dist, changed) == 0.0
    dist, changed = _profile(still, still, (100.0, 100.0), (101.5, 100.0))
    assert dist.size == 0 and reaches(dist, changed, 0.5) and front(dist, changed) == 0.0


def test_windows_that_do_not_match_are_a_clear_error() -> None:
    w = Window(0, 0, 10, 10)
    with pytest.raises(TrackingError, match="do not match"):
        change_profile(np.zeros((10, 10), np.uint8), np.zeros((10, 9), np.uint8), w, (1.0, 1.0), (8.0, 8.0), 5.0)
