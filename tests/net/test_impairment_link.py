"""The impairment proxy adds the configured delay, bandwidth and stalls to real bytes on loopback,
keeps byte order, applies back-pressure, and refuses impossible settings keeping the old ones.

When each chunk may leave is checked exactly on the pure core (:class:`app.net.shaper.Shaper`, time passed in).
On real sockets only lower bounds are checked (bytes never leave before their configured delay: a busy machine
can only make them later), never how little the proxy adds: that is a timing, measured by bench/delay.py."""

from __future__ import annotations

import asyncio
import random
import time
from collections.abc import Callable
from typing import Any

import pytest

from app.errors import ConfigError
from app.net.link_settings import DirectionSettings, LinkSettings
from app.net.presets import PRESETS, preset
from app.net.shaper import Shaper
from app.netlab.impairment import CHUNK_BYTES, ImpairmentProxy


async def _echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
    finally:
        writer.close()


async def _server(handler):  # type: ignore[no-untyped-def]
    server = await asyncio.start_server(handler, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


async def _round_trips(settings: LinkSettings, n: int, tmo: Callable[[float], float]) -> list[float]:
    server, port = await _server(_echo)
    async with server, ImpairmentProxy("127.0.0.1", port, settings, seed=1) as proxy:
        reader, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
        rtts = []
        for i in range(n):
            msg = f"ping {i:04d}\n".encode()
            t0 = time.perf_counter()
            writer.write(msg)
            got = await asyncio.wait_for(reader.readexactly(len(msg)), tmo(5))
            rtts.append((time.perf_counter() - t0) * 1e3)
            assert got == msg
        writer.close()
    return rtts


def test_shaper_schedules_delay_bandwidth_order_and_live_changes_exactly() -> None:
    """The pure core with time passed in: exact release times, no wall clock."""
    ms = 1_000_000
    delay = Shaper(DirectionSettings(delay_ms=30.0))
    assert delay.schedule(100, 5 * ms) == 35 * ms
    assert delay.schedule(100, 6 * ms) == 36 * ms  # each chunk keeps its own delay
    bw = Shaper(DirectionSettings(bandwidth_kbit_s=8000.0))  # 1 MB/s: 1000 bytes take 1 ms on the wire
    assert [bw.schedule(1000, 0) for _ in range(3)] == [1 * ms, 2 * ms, 3 * ms]  # serialised behind each other
    assert bw.schedule(256_000, 100 * ms) == 356 * ms  # 256 kB: 0.256 s, on a link idle by then
    jitter = Shaper(DirectionSettings(delay_ms=5.0, jitter_ms=5.0), rng=random.Random(3))
    releases = [jitter.schedule(5, i * ms // 10) for i in range(200)]
    assert releases == sorted(releases)  # bunching, never reordering
    assert all(r - i * ms // 10 <= 10 * ms for i, r in enumerate(releases))
    assert len({r - i * ms // 10 for i, r in enumerate(releases)}) > 50  # the delay does vary
    stall = Shaper(DirectionSettings(loss_pct=100.0, stall_ms=40.0))
    assert stall.schedule(10, 0) == 40 * ms and stall.stats().stalls == 1
    live = Shaper(DirectionSettings())
    assert live.schedule(3, 0) == 0  # transparent: leaves at once
    live.settings = DirectionSettings(delay_ms=50.0)
    assert live.schedule(3, 1 * ms) == 51 * ms


def test_adds_configured_one_way_delays(tmo: Callable[[float], float], arun: Callable[..., Any]) -> None:
    s = LinkSettings(up=DirectionSettings(delay_ms=30.0), down=DirectionSettings(delay_ms=15.0))
    rtts = arun(_round_trips(s, 8, tmo))
    assert len(rtts) == 8 and min(rtts) >= 45.0, rtts  # every echo back intact, never before 30 + 15 ms


def test_transparent_link_passes_every_byte(tmo: Callable[[float], float], arun: Callable[..., Any]) -> None:
    rtts = arun(_round_trips(LinkSettings(), 20, tmo))  # each echo checked byte for byte
    assert len(rtts) == 20


def test_bandwidth_limit_sets_the_transfer_time(tmo: Callable[[float], float], arun: Callable[..., Any]) -> None:
    payload = bytes(range(256)) * 1000  # 256 kB

    async def run() -> tuple[float, bytes]:
        async def sink(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            await reader.readexactly(1)
            writer.write(payload)
            await writer.drain()
            writer.close()

        server, port = await _server(sink)
        s = LinkSettings(down=DirectionSettings(bandwidth_kbit_s=8000.0))  # 1 MB/s
        async with server, ImpairmentProxy("127.0.0.1", port, s) as proxy:
            reader, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
            t0 = time.perf_counter()
            writer.write(b"x")
            got = await asyncio.wait_for(reader.readexactly(len(payload)), tmo(10))
            dt = time.perf_counter() - t0
            writer.close()
        return dt, got

    dt, got = arun(run())
    assert got == payload
    expected = len(payload) * 8 / 8000e3  # 0.256 s
    assert dt >= expected * 0.9, dt  # never faster than the link (the proxy's chunks may round down a little)


def test_jitter_never_reorders_bytes(tmo: Callable[[float], float], arun: Callable[..., Any]) -> None:
    async def run() -> bytes:
        async def sink(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            for i in range(200):
                writer.write(f"{i:05d}".encode())
                await writer.drain()
                await asyncio.sleep(0)
            writer.close()

        server, port = await _server(sink)
        s = LinkSettings(down=DirectionSettings(delay_ms=5.0, jitter_ms=5.0))
        async with server, ImpairmentProxy("127.0.0.1", port, s, seed=3) as proxy:
            reader, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
            got = await asyncio.wait_for(reader.readexactly(5 * 200), tmo(10))
            writer.close()
        return got

    assert arun(run()) == b"".join(f"{i:05d}".encode() for i in range(200))


def test_loss_becomes_stalls(tmo: Callable[[float], float], arun: Callable[..., Any]) -> None:
    s = LinkSettings(up=DirectionSettings(loss_pct=100.0, stall_ms=40.0))
    rtts = arun(_round_trips(s, 4, tmo))
    assert min(rtts) >= 40.0, rtts


def test_back_pressure_reaches_the_sender(tmo: Callable[[float], float], arun: Callable[..., Any]) -> None:
    """On a slow link the proxy holds at most its queue; the rest waits in the sender's buffers."""

    async def run() -> tuple[int, int, int]:
        seen: dict[str, asyncio.StreamWriter] = {}
        ready = asyncio.Event()

        async def flood(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            seen["w"] = writer
            ready.set()
            writer.write(b"\0" * 4_000_000)  # no drain: the transport buffers what the socket refuses
            await reader.read()

        server, port = await _server(flood)
        s = LinkSettings(down=DirectionSettings(bandwidth_kbit_s=800.0))  # 100 kB/s
        async with server, ImpairmentProxy("127.0.0.1", port, s, max_queued_bytes=32 * 1024) as proxy:
            reader, writer = await asyncio.open_connection("127.0.0.1", proxy.port)
            await asyncio.wait_for(ready.wait(), tmo(5))
            await asyncio.wait_for(reader.readexactly(20_000), tmo(5))  # the link moves
            c = proxy.counters["down"]
            held, taken = c["bytes_in"] - c["bytes_out"], c["bytes_in"]
            pending = seen["w"].transport.get_write_buffer_size()
            writer.close()
        return held, taken, pending

    held, taken, pending = arun(run())
    assert held <= 32 * 1024 + CHUNK_BYTES  # the proxy holds at most its queue
    assert taken < 1_000_000  # and stopped reading: most of the 4 MB never left the sender's side
    assert pending > 0  # whose own transport is back-pressured


@pytest.mark.parametrize(
    "bad",
    [
        {"down": {"delay_ms": -1}},
        {"up": {"bandwidth_kbit_s": 0}},
        {"both": {"loss_pct": 101}},
        {"down": {"jitter_ms": float("nan")}},
        {"down": {"delay_ms": "fast"}},
        {"sideways": {}},
        {"down": {"latency": 3}},
    ],
)
def test_impossible_settings_refused_and_old_kept(bad: dict[str, object], arun: Callable[..., Any]) -> None:
    async def run() -> None:
        proxy = ImpairmentProxy("127.0.0.1", 9, preset("inter-city"))
        before = proxy.settings
        with pytest.raises(ConfigError) as err:
            proxy.update(bad)
        proxy.close()
        assert str(err.value)  # names what was wrong
        assert proxy.settings == before
        assert proxy._down.settings == before.down and proxy._up.settings == before.up

    arun(run())


def test_error_messages_name_the_field() -> None:
    proxy = ImpairmentProxy("127.0.0.1", 9)
    with pytest.raises(ConfigError, match=r"down\.delay_ms must be in \[0"):
        proxy.update({"down": {"delay_ms": -5}})
    proxy.close()
    with pytest.raises(ConfigError, match="bandwidth_kbit_s must be in"):
        DirectionSettings(bandwidth_kbit_s=0)
    with pytest.raises(ConfigError, match="loss_pct"):
        DirectionSettings(loss_pct=150)


def test_live_update_applies_and_listens_on_loopback_only(
    tmo: Callable[[float], float], arun: Callable[..., Any]
) -> None:
    with pytest.raises(ConfigError, match="loopback"):
        ImpairmentProxy("127.0.0.1", 9, listen_host="0.0.0.0")

    async def run() -> tuple[float, float]:
        server, port = await _server(_echo)
        async with server, ImpairmentProxy("127.0.0.1", port) as proxy:
            reader, writer = await asyncio.open_connection("127.0.0.1", proxy.port)

            async def rtt() -> float:
                t0 = time.perf_counter()
                writer.write(b"abc")
                await asyncio.wait_for(reader.readexactly(3), tmo(5))
                return (time.perf_counter() - t0) * 1e3

            before = proxy.settings.down.delay_ms
            await rtt()
            proxy.update({"down": {"delay_ms": 50}})
            slow = await rtt()
            writer.close()
        return before, slow

    before, slow = arun(run())
    assert before == 0 and slow >= 50.0  # the live update reached bytes already flowing


def test_presets_are_valid_and_named() -> None:
    assert {"same-building", "inter-city", "china-japan", "poor-link"} <= set(PRESETS)
    cj = preset("China Japan")
    assert 55 <= cj.up.delay_ms + cj.down.delay_ms <= 65 and cj.down.jitter_ms > 0
    poor = preset("poor link")
    assert poor.down.bandwidth_kbit_s == 2000 and poor.down.loss_pct == 1.0
    with pytest.raises(ConfigError, match="unknown link preset"):
        preset("mars")


def test_for_url_puts_the_proxy_in_front_of_a_ws_url() -> None:
    proxy, url = ImpairmentProxy.for_url("ws://127.0.0.1:8700/ws", preset("poor-link"))
    try:
        assert url == f"ws://127.0.0.1:{proxy.port}/ws" and proxy.target == ("127.0.0.1", 8700)
        assert proxy.settings.name == "poor-link"
    finally:
        proxy.close()
    with pytest.raises(ConfigError, match="need ws://host:port"):
        ImpairmentProxy.for_url("ws://surgery-without-port")
