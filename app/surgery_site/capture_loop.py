"""The capture thread: the frame source runs in its own thread, paced at its fps, and each result is handed to
the asyncio loop with exactly one ``loop.call_soon_threadsafe``: the one place where this thread meets asyncio.

``process`` (frame -> results, e.g. the tracking pipeline's) also runs on this thread, so slow vision work never
blocks the server's loop. It yields its results (a generator, or any iterable): each is handed over as soon as
it is produced, so a result that is ready early (image mode's JPEG) need not wait for the slower ones (the
tracking). When processing falls behind, the pacer skips ahead instead of bursting.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Generic, TypeVar

from app.errors import TelecathError
from app.interfaces import Frame, FrameSource

__all__ = ["CaptureLoop"]

log = logging.getLogger(__name__)
T = TypeVar("T")


class CaptureLoop(Generic[T]):
    """Runs ``source.grab`` at ``source.fps`` on a daemon thread; ``deliver(result)`` runs on ``loop`` for each
    result ``process(frame)`` yields, in order.

    ``on_error(exc)`` (on the loop) is told when the source fails; the thread then ends.
    """

    def __init__(
        self,
        source: FrameSource,
        loop: asyncio.AbstractEventLoop,
        process: Callable[[Frame], Iterable[T]],
        deliver: Callable[[T], None],
        on_error: Callable[[BaseException], None] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.source = source
        self.loop = loop
        self.process = process
        self.deliver = deliver
        self.on_error = on_error
        self.clock_ns = clock_ns
        self.frames = 0
        self.skipped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="telecath-capture", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the thread to end and wait for it (it finishes the frame in hand)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        period = int(1e9 / self.source.fps)
        next_t = self.clock_ns()
        while not self._stop.is_set():
            try:
                frame = self.source.grab(self.clock_ns())
                for result in self.process(frame):
                    if not self._hand_over(self.deliver, result):
                        return
            except TelecathError as exc:
                log.error("capture stopped: %s", exc)
                if self.on_error is not None:
                    self._hand_over(self.on_error, exc)
                return
            except Exception as exc:  # a bug in a vision stage must not kill the site silently
                log.exception("capture stopped by an unexpected error")
                if self.on_error is not None:
                    self._hand_over(self.on_error, exc)
                return
            self.frames += 1
            next_t += period
            now = self.clock_ns()
            if now > next_t + period:  # fell behind by more than a frame: skip, do not burst
                missed = (now - next_t) // period
                self.skipped += int(missed)
                next_t += missed * period
            wait_s = (next_t - now) / 1e9
            if wait_s > 0 and self._stop.wait(wait_s):
                return

    def _hand_over(self, fn: Callable[[T], None] | Callable[[BaseException], None], arg: object) -> bool:
        try:
            self.loop.call_soon_threadsafe(fn, arg)
        except RuntimeError:  # the loop is closed: the server is shutting down
            return False
        return True
