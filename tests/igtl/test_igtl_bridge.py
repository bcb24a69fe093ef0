"""The bridge and its TCP server on 127.0.0.1 with raw clients: frames out, refusals, back-pressure, input."""

from __future__ import annotations

import asyncio
import socket
import struct
from collections.abc import Awaitable, Callable

import numpy as np
import pytest

from app.igtl.bridge import DEVICE_LINK, DEVICE_SHAPE, DEVICE_TIP, DEVICE_TRACKING, IgtlBridge
from app.igtl.handle import HandleMapping
from app.igtl.header import Header, pack_header, pack_message, unix_ns_from_timestamp
from app.igtl.messages import PolyData, Status, StatusCode, Transform, encode_message
from app.igtl.server import REPLY_DEVICE
from app.protocol.messages import CommandMsg, EventMsg, LinkMsg
from app.protocol.telemetry import Telemetry

from .fakes import FakeSite, RawClient, shape_points, telemetry, timeout

WALL_MINUS_MONO = 1_700_000_000 * 10**9


def run(coro_fn: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(asyncio.wait_for(coro_fn(), timeout(30)))


async def started(site: FakeSite, **kw: object) -> IgtlBridge:
    bridge = IgtlBridge(0, **kw)  # type: ignore[arg-type]
    await bridge.start(site)
    site.message(LinkMsg(state="up", surgery="sim"))  # sticky: every client gets it first on connect
    return bridge


async def connected(bridge: IgtlBridge, **kw: object) -> RawClient:
    c = await RawClient.connect(bridge.port, **kw)
    _raw, msg = await c.recv_until(DEVICE_LINK)
    assert msg == Status(int(StatusCode.OK), 0, "up", "sim")
    return c


def test_frame_messages_reach_a_client_with_capture_timestamps() -> None:
    async def main() -> None:
        site = FakeSite()
        bridge = await started(site, mono_ns=lambda: 5_000, wall_ns=lambda: 5_000 + WALL_MINUS_MONO)
        c = await connected(bridge)
        pts = shape_points(90)
        site.push(telemetry(7, tip_mm=tuple(pts[-1]), shape=pts, t_capture_ns=10**9, offset_ns=2 * 10**9))
        raw, st = await c.recv()  # the 3D availability status comes first, then the frame's messages
        assert raw.header.device_name == DEVICE_TRACKING
        assert isinstance(st, Status) and st.code == StatusCode.OK
        raw, tip = await c.recv()
        assert raw.header.device_name == DEVICE_TIP and isinstance(tip, Transform)
        np.testing.assert_allclose(tip.matrix[:3, 3], pts[-1] * [-1, -1, 1], atol=1e-4)
        assert unix_ns_from_timestamp(raw.header.timestamp) == pytest.approx(WALL_MINUS_MONO + 3 * 10**9, abs=1)
        assert raw.header.version == 1
        devices = [raw.header.device_name]
        while DEVICE_SHAPE not in devices:
            r, m = await c.recv()
            devices.append(r.header.device_name)
            assert r.header.timestamp == raw.header.timestamp  # one timestamp per frame
        assert devices == [DEVICE_TIP, "CatheterTipPoint", "CatheterTipPosition", DEVICE_SHAPE]
        assert isinstance(m, PolyData) and len(m.points_mm) == 90
        # 2D-only frame: no 3D messages, the tracking status turns NOT_FOUND
        site.push(telemetry(8))
        raw, st = await c.recv()
        assert raw.header.device_name == DEVICE_TRACKING
        assert isinstance(st, Status) and st.code == StatusCode.NOT_FOUND
        site.message(EventMsg(kind="stop", detail="operator stop"))
        raw, st = await c.recv()
        assert raw.header.device_name == "TelecathEvent"
        assert st == Status(int(StatusCode.PANIC), 0, "stop", "operator stop")
        await c.close()
        await bridge.stop()

    run(main)


def test_v3_headers_carry_frame_id_metadata() -> None:
    async def main() -> None:
        site = FakeSite()
        bridge = await started(site, header_version=2)
        c = await connected(bridge)
        site.push(telemetry(41, tip_mm=(1.0, 2.0, 3.0)))
        raw, _ = await c.recv_until(DEVICE_TIP)
        assert raw.header.version == 2 and raw.metadata == {"frame_id": "41"}
        await c.close()
        await bridge.stop()

    run(main)


def encode_nan(m: np.ndarray) -> bytes:
    """TRANSFORM content with non-finite values (telecath's encoder refuses to make one)."""
    return struct.pack(">12f", *m[:3, 0], *m[:3, 1], *m[:3, 2], *m[:3, 3])


def _handle(z: float) -> bytes:
    m = np.eye(4)
    m[2, 3] = z
    return encode_message(Transform(m), "TelecathHandle")


def test_bad_messages_refused_with_status_and_connection_survives() -> None:
    async def main() -> None:
        site = FakeSite()
        bridge = await started(site, handle=HandleMapping(min_interval_ns=0))
        c = await connected(bridge)
        good = _handle(0.0)
        cases = [
            (b"\x00\x05" + good[2:], "bad_header", StatusCode.UNKNOWN_ERROR),  # header version 5
            (pack_message("TRANSFORM", "TelecathHandle", b"\x00" * 40), "bad_body_size", StatusCode.UNKNOWN_ERROR),
            (good[:-1] + bytes([good[-1] ^ 0x55]), "bad_crc", StatusCode.CHECKSUM_ERROR),
            (pack_message("NOSUCHTYPE", "x", b"abc"), "unknown_type", StatusCode.UNKNOWN_INSTRUCTION),
            (pack_header(Header(1, "TRANSFORM", "x", 0, 10**12, 0)), "too_large", StatusCode.OVERFLOW),
        ]
        for n, (data, code, status) in enumerate(cases[:4], start=1):
            await c.send(data)
            raw, st = await c.recv()
            assert raw.header.device_name == REPLY_DEVICE
            assert isinstance(st, Status) and (st.error_name, st.code, st.subcode) == (code, status, n), st
        # the link survives: a good handle transform still becomes a command, frames still arrive
        await c.send(good)
        cmds = await site.wait_commands(1)
        assert isinstance(cmds[0][0], CommandMsg) and cmds[0][1].startswith("igtl:127.0.0.1:")
        # a v3 message (extended header + metadata) is understood as well: 7 mm along z -> 5 mm/s
        m = np.eye(4)
        m[2, 3] = 7.0
        await c.send(encode_message(Transform(m), "TelecathHandle", version=2, metadata={"tool": "stylus"}))
        cmds = await site.wait_commands(2)
        assert isinstance(cmds[1][0], CommandMsg) and cmds[1][0].insert_mm_s == 5.0
        site.push(telemetry(3, tip_mm=(0.0, 0.0, 50.0)))
        raw, _ = await c.recv_until(DEVICE_TIP)
        # values that decode but make no pose: a zero quaternion, a NaN matrix
        await c.send(pack_message("POSITION", "TelecathHandle", b"\x00" * 28))
        raw, st = await c.recv_until(REPLY_DEVICE)
        assert isinstance(st, Status) and st.error_name == "bad_value"
        nan = np.eye(4)
        nan[0, 3] = np.nan
        await c.send(pack_message("TRANSFORM", "FlyCamera", encode_nan(nan)))
        raw, st = await c.recv_until(REPLY_DEVICE)
        assert isinstance(st, Status) and st.error_name == "bad_value"
        # an absurd body size is refused too (what follows it is then skipped, by design)
        await c.send(cases[4][0])
        raw, st = await c.recv_until(REPLY_DEVICE)
        assert isinstance(st, Status) and st.code == StatusCode.OVERFLOW
        await c.close()
        await bridge.stop()

    run(main)


def test_handle_commands_deadman_and_refusal() -> None:
    async def main() -> None:
        site = FakeSite(
            hello=None,
        )
        bridge = await started(site, handle=HandleMapping(min_interval_ns=0, timeout_ns=100_000_000))
        c = await connected(bridge)
        await c.send(_handle(0.0) + _handle(7.0))
        cmds = await site.wait_commands(2)
        speeds = [(m.insert_mm_s, m.rotate_deg_s) for m, _ in cmds if isinstance(m, CommandMsg)]
        assert speeds == [(0.0, 0.0), (5.0, 0.0)]
        # poses stop arriving -> the dead-man sends one zero-speed command
        cmds = await site.wait_commands(3)
        last = cmds[2][0]
        assert isinstance(last, CommandMsg) and (last.insert_mm_s, last.rotate_deg_s) == (0.0, 0.0)
        assert [m.seq for m, _ in cmds] == [1, 2, 3]
        # a refused command is answered with ACCESS_DENIED
        site.refuse = "not the operator"
        await c.send(_handle(0.0))
        _raw, st = await c.recv_until(REPLY_DEVICE)
        assert isinstance(st, Status) and st.code == StatusCode.ACCESS_DENIED and "not the operator" in st.text
        site.refuse = None
        await c.send(_handle(0.0))
        await site.wait_commands(4)
        # disconnecting while engaged stops the slave
        await c.close()
        cmds = await site.wait_commands(5)
        assert isinstance(cmds[4][0], CommandMsg) and cmds[4][0].insert_mm_s == 0.0
        await bridge.stop()

    run(main)


def test_other_transforms_reach_the_pose_hook_in_world_frame() -> None:
    async def main() -> None:
        got: asyncio.Queue[tuple[str, np.ndarray]] = asyncio.Queue()
        site = FakeSite()
        bridge = await started(site, on_pose=lambda dev, t: got.put_nowait((dev, t)))
        c = await connected(bridge)
        m = np.eye(4)
        m[:3, 3] = [10.0, 20.0, 30.0]  # RAS
        await c.send(encode_message(Transform(m), "FlyCamera"))
        dev, t = await asyncio.wait_for(got.get(), timeout(5))
        assert dev == "FlyCamera"
        np.testing.assert_allclose(t[:3, 3], [-10.0, -20.0, 30.0])  # world (LPS)
        assert site.commands == []
        await c.close()
        await bridge.stop()

    run(main)


def test_client_that_stops_reading_delays_nobody() -> None:
    """A stalled client: every frame still reaches, in order, the subscriber called right after the bridge (during
    the same push) and a reading client (before the next frame is pushed); the stalled client's buffer stays
    bounded and, when it reads again, it gets the newest frame, not a backlog. What happened is checked (frames,
    order, counts), not how long a push took: timings are in bench/igtl.py."""

    async def main() -> None:
        site = FakeSite()
        arrivals: list[int] = []

        class Browser:  # the browsers' stand-in: another subscriber on the same loop, called after the bridge
            def on_telemetry(self, frame: Telemetry, raw: bytes) -> None:
                arrivals.append(frame.frame_id)

            def on_message(self, msg: object) -> None:
                pass

        bridge = await started(site)
        site.subscribe(Browser())
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", bridge.port))
        stalled.setblocking(False)
        await bridge.server.wait_clients(1)
        fast = await connected(bridge)
        pts = shape_points(90)
        n_frames = 400
        for i in range(1, n_frames + 1):
            site.push(telemetry(i, tip_mm=(float(i), 0.0, 100.0), shape=pts))
            # the bridge's handler returned without waiting for the stalled socket: the next subscriber already
            # has frame i, before this loop ran anything else
            assert arrivals[-1] == i
            raw, tip = await fast.recv_until(DEVICE_TIP, seconds=2)
            assert isinstance(tip, Transform) and tip.matrix[0, 3] == -float(i)  # the reading client: every frame
        assert arrivals == list(range(1, n_frames + 1))
        stats = {s["peer"]: s for s in bridge.server.stats()}
        slow = next(s for p, s in stats.items() if p.endswith(f":{stalled.getsockname()[1]}"))
        assert int(slow["overwritten"]) > 0  # stale frames were replaced, not queued
        assert int(slow["buffered"]) < 64 * 1024 + 8 * 2048  # high-water mark + one bundle
        # the stalled client reads again: it drains what the kernel held, then gets the newest frame
        r, w = await asyncio.open_connection(sock=stalled)
        reader = RawClient(r, w)
        last = None
        received = 0
        while last != -float(n_frames):
            raw, msg = await reader.recv()
            if raw.header.device_name == DEVICE_TIP:
                assert isinstance(msg, Transform)
                last = msg.matrix[0, 3]
                received += 1
        assert received < n_frames
        await reader.close()
        await fast.close()
        await bridge.stop()

    run(main)
