"""Stage 2: frame queue and queue manager."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import TrackingError
from app.vision.frame_queue import FrameQueue

IMG = np.zeros((8, 8), np.uint8)


def test_newest_frame_wins_and_drops_are_counted() -> None:
    q = FrameQueue(history_len=3, max_pending=1)
    assert q.take() is None
    q.push(IMG, 0)
    assert q.push(IMG, 10) == 1  # the first pending frame made room
    assert q.push(IMG, 20) == 1
    f = q.take()
    assert f is not None and f.t_capture_ns == 20 and f.index == 2
    assert q.dropped == 2 and q.pending == 0


def test_falling_behind_is_flagged_and_latency_does_not_build_up() -> None:
    q = FrameQueue(history_len=3, max_pending=4)
    for t in range(5):
        q.push(IMG, t * 33)
    assert q.pending == 4  # bounded
    f = q.take()
    assert f is not None and f.t_capture_ns == 4 * 33  # the newest, not the oldest
    assert q.behind and q.dropped == 4
    q.push(IMG, 200)
    assert q.take() is not None and not q.behind


def test_old_frame_marks_behind() -> None:
    q = FrameQueue(history_len=2, max_age_ns=50)
    q.push(IMG, 100)
    q.take(now_ns=120)
    assert not q.behind
    q.push(IMG, 200)
    q.take(now_ns=300)
    assert q.behind


def test_history_is_bounded_and_previous_reaches_back() -> None:
    q = FrameQueue(history_len=3)
    for t in range(6):
        q.push(IMG, t)
        q.take()
    assert [f.t_capture_ns for f in q.history] == [3, 4, 5]
    p1, p2, p9 = q.previous(1), q.previous(2), q.previous(9)
    assert p1 is not None and p1.t_capture_ns == 4
    assert p2 is not None and p2.t_capture_ns == 3
    assert p9 is not None and p9.t_capture_ns == 3  # the oldest kept
    q.clear()
    assert q.previous(1) is None and q.history == ()


def test_bad_use_is_refused() -> None:
    with pytest.raises(TrackingError):
        FrameQueue(history_len=1)
    with pytest.raises(TrackingError):
        FrameQueue(max_pending=0)
    q = FrameQueue()
    q.push(IMG, 100)
    with pytest.raises(TrackingError, match="backwards"):
        q.push(IMG, 50)
