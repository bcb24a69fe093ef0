"""WiimotePoseStream: the simulated Wiimote's bytes through the real driver, delivered on the asyncio loop."""

from __future__ import annotations

import asyncio
import threading

import numpy as np

from app.wiimote.simulated import SimulatedWiimote
from app.wiimote.stream import PoseSample, WiimotePoseStream


def test_stream_delivers_filtered_poses_on_the_loop_and_follows_the_hand(tmo):
    async def main() -> None:
        sim = SimulatedWiimote(seed=4)
        stream = WiimotePoseStream(sim)
        loop = asyncio.get_running_loop()
        got: list[PoseSample] = []
        threads: set[int] = set()
        moved = asyncio.Event()
        first = asyncio.Event()

        def on_sample(s: PoseSample) -> None:
            threads.add(threading.get_ident())
            got.append(s)
            if s.valid:
                first.set()
            if s.valid and s.buttons == {"a"} and abs(s.position_mm[0] - 100.0) < 10.0:
                moved.set()

        stream.start(loop, on_sample)
        try:
            await asyncio.wait_for(first.wait(), tmo(5))
            s = stream.latest()
            assert s is not None and s.valid
            np.testing.assert_allclose(s.position_mm, [0.0, 0.0, -1500.0], atol=15.0)
            assert abs(s.quat_wxyz[0]) > 0.999  # neutral: identity rotation
            assert s.accel_g is not None and s.accel_g[2] > 0.8
            sim.nudge(dx=100.0, dyaw=3.0)
            sim.press("a")
            await asyncio.wait_for(moved.wait(), tmo(5))
        finally:
            stream.stop()
        assert threads == {threading.get_ident()}  # delivered on the loop's thread
        assert stream.reader.calibration is not None and stream.state == "connected"

    asyncio.run(main())


def test_stream_survives_a_disconnect(tmo):
    async def main() -> None:
        sim = SimulatedWiimote(seed=5)
        stream = WiimotePoseStream(sim)
        stream.reader.retry_s = 0.05
        ok = asyncio.Event()
        stream.start(asyncio.get_running_loop(), lambda s: ok.set() if s.valid else None)
        try:
            await asyncio.wait_for(ok.wait(), tmo(5))
            sim.disconnect()
            deadline = asyncio.get_running_loop().time() + tmo(5)
            while stream.state == "connected":  # polled with a deadline: the state is set in the reader thread
                assert asyncio.get_running_loop().time() < deadline, "disconnect not noticed"
                await asyncio.sleep(0.01)
            assert stream.state in ("disconnected", "error", "connecting")
            ok.clear()
            sim.reconnect()
            await asyncio.wait_for(ok.wait(), tmo(5))
        finally:
            stream.stop()
        assert stream.reader.connects == 2

    asyncio.run(main())
