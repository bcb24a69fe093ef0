"""The bridge and its TCP server on 127.0.0.1 with raw clients: frames out, refusals, back-pressure, input."""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import struct
from collections.abc import Awaitable, Callable

import numpy as np
import pytest

from app.igtl.handle import HandleMapping
from app.igtl.header import Header, pack_header, pack_message, unix_ns_from_timestamp, unpack_header
from app.igtl.messages import (
    PolyData,
    Status,
    StatusCode,
    TrackingData,
    TrackingType,
    Transform,
    encode_message,
)
from app.igtl_server.bridge import (
    DEVICE_LINK,
    DEVICE_SHAPE,
    DEVICE_TDATA,
    DEVICE_TIP,
    DEVICE_TRACKING,
    TRACKING_LOST_S,
    IgtlBridge,
    timing_metadata,
)
from app.igtl_server.server import REPLY_DEVICE
from app.protocol.messages import CommandMsg, EventMsg, LinkMsg
from app.protocol.telemetry import Relay, Stages, Telemetry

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
        now = [5_000]
        bridge = await started(site, mono_ns=lambda: now[0], wall_ns=lambda: now[0] + WALL_MINUS_MONO)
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
        # 2D-only frames for TRACKING_LOST_S: no 3D messages, the tracking status turns NOT_FOUND
        now[0] += int(TRACKING_LOST_S * 1e9)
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


def test_tracking_status_is_sent_on_change_only() -> None:
    """docs/openigtlink.md: ``TelecathTracking`` is sent when 3D availability changes. With the stereo step on
    every other frame (the default ``stereo_every=2``) 3D and 2D-only frames alternate: one OK, not 30 a second;
    NOT_FOUND once 3D has been missing for TRACKING_LOST_S, OK again with the next 3D frame."""
    bridge = IgtlBridge(0)
    statuses: list[str] = []
    publish = bridge.server.publish

    def spy(key: object, data: bytes, *, sticky: bool = False) -> None:
        if key == ("STATUS", DEVICE_TRACKING):
            statuses.append(unpack_header(data).device_name)
        publish(key, data, sticky=sticky)  # type: ignore[arg-type]

    bridge.server.publish = spy  # type: ignore[method-assign]
    pts = shape_points(20)
    t = 0
    for k in range(90):  # 3 s at 30 fps, 3D on every other frame
        f = telemetry(k, tip_mm=tuple(pts[-1]), shape=pts) if k % 2 == 0 else telemetry(k)
        bridge._send_frame(f, t)
        t += 33_000_000
    assert len(statuses) == 1 and bridge._has_3d is True
    for k in range(90, 120):  # 1 s of 2D only
        bridge._send_frame(telemetry(k), t)
        t += 33_000_000
    assert len(statuses) == 2 and bridge._has_3d is False
    bridge._send_frame(telemetry(120, tip_mm=tuple(pts[-1]), shape=pts), t)
    assert len(statuses) == 3 and bridge._has_3d is True


def test_v3_every_message_carries_timing_metadata() -> None:
    """Header version 2: each message of a frame carries the frame's capture time and its measured delays
    (the same on all of them), STATUS messages when they were sent; the header timestamp is the capture time."""
    mono = 50 * 10**9
    offset = 3 * 10**9  # operation = surgery + 3 s

    async def main() -> None:
        site = FakeSite()
        bridge = await started(
            site, header_version=2, tdata=True, mono_ns=lambda: mono, wall_ns=lambda: mono + WALL_MINUS_MONO
        )
        c = await connected(bridge)
        t_cap = mono - offset - 40_000_000  # captured 40 ms before "now" on the operation clock
        f = dataclasses.replace(
            telemetry(41, tip_mm=(1.0, 2.0, 3.0), shape=shape_points(20), t_capture_ns=t_cap),
            t_processed_ns=t_cap + 4_000_000,
            t_sent_ns=t_cap + 6_000_000,
            stages=Stages(t_cap + 5_000_000),
            relay=Relay(t_cap + offset + 30_000_000, t_cap + offset + 31_000_000, offset, 250_000),
        )
        site.push(f)
        tracking, _ = await c.recv_until(DEVICE_TRACKING)  # 3D is available: a STATUS first
        assert set(tracking.metadata) == {"sent_unix_ns", "sent_time_utc"}
        got = {}
        while DEVICE_TDATA not in got:
            raw, msg = await c.recv()
            got[raw.header.device_name] = (raw, msg)
        assert list(got) == [DEVICE_TIP, "CatheterTipPoint", "CatheterTipPosition", DEVICE_SHAPE, DEVICE_TDATA]
        capture_unix = t_cap + offset + WALL_MINUS_MONO
        want = {
            "frame_id": "41",
            "capture_unix_ns": str(capture_unix),
            "capture_time_utc": "2023-11-14T22:14:09.960000Z",
            "capture_time_source": "capture",
            "delay_capture_to_operation_ms": "30.000",
            "delay_capture_to_igtl_ms": "40.000",
            "delay_track_ms": "4.000",
            "delay_reconstruct_ms": "1.000",
            "delay_send_ms": "1.000",
            "delay_net_so_ms": "24.000",
            "delay_relay_ms": "1.000",
            "clock_offset_error_ms": "0.250",
        }
        for raw, _ in got.values():
            assert raw.header.version == 2 and raw.metadata == want
            assert abs(unix_ns_from_timestamp(raw.header.timestamp) - capture_unix) <= 1
        # TDATA: the tip pose (6D) and every shape point (3D), in RAS like the other messages
        _, td = got[DEVICE_TDATA]
        _, tip = got[DEVICE_TIP]
        assert isinstance(td, TrackingData) and isinstance(tip, Transform)
        assert [e.name for e in td.elements] == ["Tip"] + [f"Shape{i:03d}" for i in range(20)]
        assert td.elements[0].type == TrackingType.SIX_D and td.elements[1].type == TrackingType.THREE_D
        np.testing.assert_allclose(td.elements[0].matrix, tip.matrix, atol=1e-4)
        _, shape = got[DEVICE_SHAPE]
        assert isinstance(shape, PolyData)
        np.testing.assert_allclose([e.matrix[:3, 3] for e in td.elements[1:]], shape.points_mm, atol=1e-4)
        # STATUS: when it was sent
        site.message(EventMsg(kind="stop", detail="operator stop"))
        raw, _ = await c.recv_until("TelecathEvent")
        assert raw.metadata == {
            "sent_unix_ns": str(mono + WALL_MINUS_MONO),
            "sent_time_utc": "2023-11-14T22:14:10.000000Z",
        }
        await c.close()
        await bridge.stop()

    run(main)


def test_timing_metadata_before_the_clock_sync_and_without_relay() -> None:
    f = telemetry(7, tip_mm=(1.0, 2.0, 3.0))  # no RELAY: stamped with its arrival
    meta = timing_metadata(f, 10**18, 10**18 + 2_000_000)
    assert meta["capture_time_source"] == "arrival" and meta["delay_capture_to_igtl_ms"] == "2.000"
    assert "delay_net_so_ms" not in meta and "clock_offset_error_ms" not in meta
    unsynced = dataclasses.replace(f, relay=Relay(5, 6, 0, -1))
    meta = timing_metadata(unsynced, 10**18, 10**18 + 2_000_000)
    assert meta["capture_time_source"] == "capture_unsynced"
    assert "delay_capture_to_igtl_ms" not in meta and "delay_capture_to_operation_ms" not in meta
    assert meta["delay_relay_ms"] == "0.000" and meta["delay_track_ms"] == "0.000"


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
