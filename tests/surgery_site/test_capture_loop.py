"""The capture thread (app/surgery_site/capture_loop.py): frames skipped, not burst, when capture falls behind;
a source that fails mid-run ends the thread after the frames it delivered and tells the loop why.

The clock is the loop's injected ``clock_ns``, stepped by the test (35 ms per reading at 100 fps): what the
pacer does is decided by those readings, not by how fast this machine runs."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from app.errors import DeviceError
from app.interfaces import Frame
from app.surgery_site.capture_loop import CaptureLoop

PERIOD_NS = 10_000_000  # 100 fps
STEP_NS = 35_000_000  # each clock reading is 3.5 periods after the one before: processing is that slow


class FailingSource:
    """Delivers ``good`` frames, then fails with ``exc`` (a camera unplugged mid-run, or a bug)."""

    camera_names = ("front",)
    fps = 1e9 / PERIOD_NS

    def __init__(self, good: int, exc: BaseException) -> None:
        self.good, self.exc, self.grabs = good, exc, 0

    def grab(self, now_ns: int) -> Frame:
        self.grabs += 1
        if self.grabs > self.good:
            raise self.exc
        return Frame(frame_id=self.grabs, t_capture_ns=now_ns, images={"front": np.zeros((2, 2), np.uint8)})

    def close(self) -> None:
        pass


async def _run(source: FailingSource) -> tuple[CaptureLoop[int], list[int], list[BaseException]]:
    t = [0]

    def clock() -> int:
        t[0] += STEP_NS
        return t[0]

    delivered: list[int] = []
    errors: list[BaseException] = []
    failed = asyncio.Event()

    def on_error(exc: BaseException) -> None:
        errors.append(exc)
        failed.set()

    loop = CaptureLoop(
        source, asyncio.get_running_loop(), lambda f: [f.frame_id], delivered.append, on_error, clock_ns=clock
    )
    loop.start()
    try:
        await asyncio.wait_for(failed.wait(), 30)
    finally:
        loop.stop()
    await asyncio.sleep(0)  # deliveries queued before the error run before it (call_soon_threadsafe is FIFO)
    return loop, delivered, errors


@pytest.mark.parametrize("exc", [DeviceError("camera unplugged"), ValueError("a bug in a vision stage")])
def test_a_source_failing_mid_run_ends_capture_after_its_frames(exc: BaseException) -> None:
    loop, delivered, errors = asyncio.run(_run(FailingSource(4, exc)))
    assert delivered == [1, 2, 3, 4] and loop.frames == 4
    assert errors == [exc]
    assert not loop.alive


def test_capture_that_falls_behind_skips_frames_instead_of_bursting() -> None:
    loop, delivered, _ = asyncio.run(_run(FailingSource(4, DeviceError("end"))))
    # Each frame takes two clock readings (grab, then the pacer's) 35 ms apart while the period is 10 ms: after
    # frame 1 (next due at 10 ms, now 70 ms) the pacer skips (70 - 10) // 10 = 6 periods, and so after each one.
    assert loop.skipped == 6 * 4
    assert delivered == [1, 2, 3, 4]  # no frame delivered twice, none invented to catch up
