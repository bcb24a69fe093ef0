"""Interoperability with pyigtl, an OpenIGTLink implementation telecath did not write.

pyigtl 0.3.4 decodes TRANSFORM and POINT; its receive table has no POLYDATA (and its POLYDATA unpacker is
unfinished) and its POSITION is not the standard layout. So POLYDATA is checked against pyigtl's *encoder*:
the bytes telecath sends are the bytes pyigtl packs for the same polyline.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pyigtl

from app.igtl.handle import HandleMapping
from app.igtl.header import HEADER_SIZE
from app.igtl_server.bridge import DEVICE_POINT, DEVICE_SHAPE, DEVICE_TIP, IgtlBridge
from app.protocol.messages import CommandMsg

from .fakes import FakeSite, RawClient, shape_points, telemetry, timeout


def test_pyigtl_client_receives_frames_and_drives_the_handle() -> None:
    async def main() -> None:
        site = FakeSite()
        bridge = IgtlBridge(0, handle=HandleMapping(min_interval_ns=0, timeout_ns=10**10))
        await bridge.start(site)
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
        raw = await RawClient.connect(bridge.port)
        try:
            await asyncio.wait_for(bridge.server.wait_clients(2), timeout(10))
            pts = shape_points(90)
            tip = tuple(float(v) for v in pts[-1])
            site.push(telemetry(5, tip_mm=tip, shape=pts, offset_ns=0))
            want_tip = np.array(tip) * [-1, -1, 1]  # camera frame (no hello pose) -> RAS

            msg = await asyncio.to_thread(client.wait_for_message, DEVICE_TIP, timeout(10))
            assert msg is not None and msg.message_type == "TRANSFORM"
            np.testing.assert_allclose(msg.matrix[:3, 3], want_tip, atol=1e-3)
            r = np.asarray(msg.matrix[:3, :3], dtype=np.float64)
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
            q = telemetry(shape=pts).shape
            assert q is not None
            ras = q.points_mm * [-1, -1, 1]
            d = ras[-1] - ras[-2]
            np.testing.assert_allclose(r[:, 2], d / np.linalg.norm(d), atol=1e-5)

            pt = await asyncio.to_thread(client.wait_for_message, DEVICE_POINT, timeout(10))
            assert pt is not None and pt.message_type == "POINT" and pt.names == ["tip"]
            np.testing.assert_allclose(pt.positions[0], want_tip, atol=1e-3)

            # POLYDATA: same bytes as pyigtl's encoder for this polyline (the content after the header)
            got, _ = await raw.recv_until(DEVICE_SHAPE)
            ref = pyigtl.PolyDataMessage(points=ras, lines=np.array([90, *range(90)]), device_name=DEVICE_SHAPE)
            assert got.content == bytes(ref.pack())[HEADER_SIZE:]

            # pyigtl sends the handle: reference pose, then 7 mm along z -> 5 mm/s insert
            for z in (0.0, 7.0):
                m = np.eye(4)
                m[2, 3] = z
                sent = await asyncio.to_thread(
                    client.send_message, pyigtl.TransformMessage(m, device_name="TelecathHandle"), True
                )
                assert sent
                await site.wait_commands(1 if z == 0.0 else 2)
            (c0, origin), (c1, _) = site.commands[:2]
            assert isinstance(c0, CommandMsg) and isinstance(c1, CommandMsg)
            assert origin.startswith("igtl:127.0.0.1:")
            assert (c0.insert_mm_s, c1.insert_mm_s, c1.rotate_deg_s) == (0.0, 5.0, 0.0)
        finally:
            await asyncio.to_thread(client.stop)
            await raw.close()
            await bridge.stop()

    asyncio.run(asyncio.wait_for(main(), timeout(40)))


def test_pyigtl_reads_the_v3_timing_metadata() -> None:
    """pyigtl decodes the v3 messages (with TDATA in the stream, which it skips) and their timing metadata; its
    timestamp is the frame's capture time."""

    async def main() -> None:
        site = FakeSite()
        bridge = IgtlBridge(0, header_version=2, tdata=True)
        await bridge.start(site)
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
        try:
            await asyncio.wait_for(bridge.server.wait_clients(1), timeout(10))
            pts = shape_points(30)
            t_cap = time.monotonic_ns() - 25_000_000  # a frame captured 25 ms ago (offset 0: same clock)
            site.push(telemetry(9, tip_mm=tuple(float(v) for v in pts[-1]), shape=pts, t_capture_ns=t_cap, offset_ns=0))
            want_unix = t_cap + time.time_ns() - time.monotonic_ns()
            for device in (DEVICE_TIP, DEVICE_POINT):
                msg = await asyncio.to_thread(client.wait_for_message, device, timeout(10))
                assert msg is not None and msg.header_version == 2
                meta = msg.metadata
                assert meta["frame_id"] == "9" and meta["capture_time_source"] == "capture"
                assert abs(int(meta["capture_unix_ns"]) - want_unix) < 5_000_000  # the two clocks read apart
                assert float(meta["delay_capture_to_igtl_ms"]) >= 25.0
                assert {"delay_track_ms", "delay_send_ms", "delay_net_so_ms", "clock_offset_error_ms"} <= set(meta)
                assert abs(msg.timestamp - int(meta["capture_unix_ns"]) / 1e9) < 1e-6
        finally:
            await asyncio.to_thread(client.stop)
            await bridge.stop()

    asyncio.run(asyncio.wait_for(main(), timeout(40)))
