"""Stage 2 of the paper's tracker (II.A, Fig. 3): the frame queue and its queue manager.

The paper's queue is "an image buffer structure managed by the queue manager block" that "provides the
appropriate input for the time-gradient algorithm". Two jobs, two parts of one small class:

- **pending**: frames handed in by the camera but not yet processed. Bounded to ``max_pending`` (1 by default:
  the newest frame wins). When processing falls behind, older pending frames are dropped, never queued up, so
  latency cannot build up; :attr:`FrameQueue.dropped` counts them and :attr:`FrameQueue.behind` says it
  happened on the last take. A frame whose age (``now_ns - t_capture_ns``) exceeds ``max_age_ns`` also counts as
  behind.
- **history**: the last ``history_len`` *processed* frames with their capture timestamps, which the
  time-gradient stage differences against.

Frames are kept by reference (no copy): callers hand in arrays they do not mutate afterwards, which is what
``cv2.VideoCapture.read()`` and the simulator do. No clock is read: times are passed in.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.errors import TrackingError

__all__ = ["FrameQueue", "QueuedFrame"]

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class QueuedFrame:
    """One time-stamped frame: ``index`` counts frames pushed into the queue (0-based)."""

    index: int
    t_capture_ns: int
    image: Image


class FrameQueue:
    """Bounded frame queue + queue manager. Not thread-safe by itself: one producer/consumer hand-over point
    (the adapter) calls it under its own lock or from one thread."""

    def __init__(self, history_len: int = 3, max_pending: int = 1, max_age_ns: int | None = None) -> None:
        if history_len < 2:
            raise TrackingError(
                f"frame queue history_len must be >= 2 (a gradient needs two frames), got {history_len}"
            )
        if max_pending < 1:
            raise TrackingError(f"frame queue max_pending must be >= 1, got {max_pending}")
        self.history_len = history_len
        self.max_pending = max_pending
        self.max_age_ns = max_age_ns
        self._pending: deque[QueuedFrame] = deque()
        self._history: deque[QueuedFrame] = deque(maxlen=history_len)
        self._pushed = 0
        self._dropped_since_take = 0
        self.dropped = 0
        self.behind = False

    def push(self, image: Image, t_capture_ns: int) -> int:
        """Hand in a new frame; returns how many older pending frames were dropped to make room (0 normally)."""
        last_t = (
            self._pending[-1].t_capture_ns
            if self._pending
            else (self._history[-1].t_capture_ns if self._history else None)
        )
        if last_t is not None and t_capture_ns < last_t:
            raise TrackingError(
                f"frame times must not go backwards: got t_capture_ns={t_capture_ns} after {last_t}; "
                "call reset() when a new stream starts"
            )
        self._pending.append(QueuedFrame(self._pushed, t_capture_ns, image))
        self._pushed += 1
        n = 0
        while len(self._pending) > self.max_pending:
            self._pending.popleft()
            n += 1
        self.dropped += n
        self._dropped_since_take += n
        return n

    def take(self, now_ns: int | None = None) -> QueuedFrame | None:
        """Take the newest pending frame into the history (dropping any older pending ones) and return it;
        ``None`` when nothing is pending. Sets :attr:`behind` when frames were skipped or the frame is older
        than ``max_age_ns`` at ``now_ns``."""
        if not self._pending:
            return None
        skipped = len(self._pending) - 1
        frame = self._pending[-1]
        self._pending.clear()
        self.dropped += skipped
        too_old = now_ns is not None and self.max_age_ns is not None and now_ns - frame.t_capture_ns > self.max_age_ns
        self.behind = skipped + self._dropped_since_take > 0 or too_old
        self._dropped_since_take = 0
        self._history.append(frame)
        return frame

    @property
    def pending(self) -> int:
        return len(self._pending)

    @property
    def history(self) -> tuple[QueuedFrame, ...]:
        """Processed frames, oldest first; the last one is the current frame."""
        return tuple(self._history)

    def previous(self, span: int) -> QueuedFrame | None:
        """The processed frame ``span`` frames before the current one (or the oldest kept), ``None`` if only
        the current frame is there."""
        n = len(self._history)
        if n < 2:
            return None
        return self._history[max(0, n - 1 - span)]

    def clear(self) -> None:
        self._pending.clear()
        self._history.clear()
        self._dropped_since_take = 0
        self.behind = False
