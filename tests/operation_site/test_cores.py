"""Pure parts of the operation site: NTP-style clock sync, the newest-wins fan-out, settings."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.errors import ConfigError
from app.fanout import Fanout
from app.net.clock import ClockSync
from app.operation_site.settings import OperationSettings

TOKEN = "test-link-token-0123456789"


@given(
    offset=st.integers(-(10**15), 10**15),
    up=st.integers(0, 10**8),
    down=st.integers(0, 10**8),
    turn=st.integers(0, 10**6),
    t0=st.integers(0, 10**15),
)
def test_clock_offset_is_within_half_the_round_trip(offset: int, up: int, down: int, turn: int, t0: int) -> None:
    """Whatever the (asymmetric) path delays, the true offset lies within error_ns of the estimate."""
    c = ClockSync()
    t1 = t0 + up + offset  # remote clock = local + offset
    t2 = t1 + turn
    t3 = t2 - offset + down
    c.add_sample(t0, t1, t2, t3)
    assert c.delay_ns == up + down
    assert abs(c.offset_ns - offset) <= c.error_ns + 1
    assert c.remote_to_local(c.local_to_remote(123)) == 123


def test_clock_keeps_the_minimum_delay_sample_of_the_window() -> None:
    c = ClockSync(window=3)
    assert not c.synced and c.offset_ns == 0 and c.error_ns is None
    c.add_sample(0, 1000 + 50, 1000 + 60, 200)  # delay 190
    c.add_sample(1000, 2000 + 10, 2000 + 20, 1030)  # delay 20, best
    c.add_sample(2000, 3000 + 400, 3000 + 410, 2900)  # delay 890
    assert c.delay_ns == 20 and c.offset_ns == 1000
    assert c.error_ns is not None and c.error_ns >= 10  # half the round trip (plus any drift allowance)
    for k in range(3):  # the best sample ages out of the window
        c.add_sample(10_000 + k, 11_000 + k + 50, 11_000 + k + 60, 10_000 + k + 110)
    assert c.delay_ns == 100
    assert c.add_sample(10, 5, 4, 20) is None  # t2 < t1: impossible, ignored


def test_fanout_stalled_client_skips_stale_frames_without_delaying_others() -> None:
    async def main() -> None:
        fast: list[bytes] = []
        texts: list[str] = []
        gate = asyncio.Event()
        stalled_sent: list[bytes] = []

        async def fast_send(b: bytes) -> None:
            fast.append(b)

        async def fast_text(t: str) -> None:
            texts.append(t)

        async def stalled_send(b: bytes) -> None:
            await gate.wait()
            stalled_sent.append(b)

        async def stalled_text(t: str) -> None:
            await gate.wait()

        fan = Fanout(max_control=5)
        a = fan.add(fast_send, fast_text, initial=["hello"])
        b = fan.add(stalled_send, stalled_text, initial=["hello"])
        await asyncio.sleep(0)
        for i in range(100):
            fan.publish_frame(bytes([i]))
            await asyncio.sleep(0)  # let the sender tasks run, as the loop would between frames
        assert len(fast) == 100 and texts == ["hello"]
        assert b.dropped_frames >= 98 and a.dropped_frames == 0
        gate.set()
        for _ in range(5):
            await asyncio.sleep(0)
        assert stalled_sent == [bytes([99])], "the stalled client must get only the newest frame"
        # Control messages are never dropped; a client too far behind on them is closed instead.
        gate.clear()
        for k in range(7):
            fan.publish_json(f"event {k}")
            await asyncio.sleep(0)
        assert b.closed.is_set() and "too slow" in b.close_reason
        assert texts[-7:] == [f"event {k}" for k in range(7)] and not a.closed.is_set()
        await fan.aclose()

    asyncio.run(main())


def test_operation_settings_validate() -> None:
    s = OperationSettings.from_env({"TELECATH_LINK_TOKEN": TOKEN}, surgery_url="ws://10.0.0.2:8700", port=None)
    assert s.telemetry_url == "ws://10.0.0.2:8700/ws/telemetry" and s.port == 8800
    for kw in ({"surgery_url": "http://x"}, {"surgery_url": "ws://"}, {"port": 70000}, {"backoff_max_s": 0.0}):
        with pytest.raises(ConfigError):
            OperationSettings(link_token=TOKEN, **kw)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="TELECATH_LINK_TOKEN"):
        OperationSettings.from_env({})


def test_the_delay_log_bound_comes_from_the_environment_to_the_dashboard() -> None:
    """TELECATH_DELAY_LOG_ROWS bounds the dashboard's delay log (bench/load.py's soak caps it, issue 21)."""
    import argparse

    from app.netlab.dashboard import DelayMonitor
    from app.operation_site.assemble import build_operation_app

    assert OperationSettings(link_token=TOKEN).delay_log_rows == 100_000
    s = OperationSettings.from_env({"TELECATH_LINK_TOKEN": TOKEN, "TELECATH_DELAY_LOG_ROWS": "2000"})
    app = build_operation_app(s, argparse.Namespace(impair=None, no_3d=True, wiimote="none", igtl_port=None))
    (monitor,) = (c for c in app.state.site.components if isinstance(c, DelayMonitor))
    assert monitor.tracker.log.maxlen == 2000
    for bad in ("50", "many"):
        with pytest.raises(ConfigError, match="TELECATH_DELAY_LOG_ROWS"):
            OperationSettings.from_env({"TELECATH_LINK_TOKEN": TOKEN, "TELECATH_DELAY_LOG_ROWS": bad})


def test_fanout_bounds_a_client_by_bytes_and_replaces_pending_snapshots() -> None:
    """Issue 15, item 4: the per-browser queue counted messages, not bytes (256 session lists of 60 kB each
    were 15 MB); and every join queued another whole copy of the session state."""

    async def main() -> None:
        gate = asyncio.Event()
        got: list[str] = []

        async def stalled_text(t: str) -> None:
            await gate.wait()
            got.append(t)

        async def no_bytes(b: bytes) -> None:
            pass

        fan = Fanout(max_control=1000, max_control_bytes=10_000)
        c = fan.add(no_bytes, stalled_text, initial=["hello"])
        await asyncio.sleep(0)  # the sender now waits inside send_text("hello")
        for k in range(500):  # 500 session states: only the newest is kept
            fan.publish_json(f"session {k} " + "x" * 1000, key="session")
        fan.publish_json("event a")
        fan.publish_json("session last", key="session")
        assert not c.closed.is_set() and c.replaced_messages == 500 and c.pending_bytes < 100
        gate.set()
        for _ in range(10):
            await asyncio.sleep(0)
        assert got == ["hello", "event a", "session last"]
        gate.clear()
        await asyncio.sleep(0)
        fan.publish_json("first")  # the sender takes it and blocks in send_text: queued from here on
        await asyncio.sleep(0)
        for k in range(9):
            fan.publish_json(f"{k}" * 1000)  # 9 kB pending: under the bound
        assert not c.closed.is_set()
        fan.publish_json("z" * 2000)  # 11 kB: beyond it
        assert c.closed.is_set() and "bytes of control messages pending" in c.close_reason
        await fan.aclose()

    asyncio.run(main())


def test_fanout_paced_stream_waits_in_its_slot_while_the_connection_is_still_sending() -> None:
    """Issue 16: an image goes out only while the connection has at most ``max_unsent`` bytes unsent; meanwhile
    newer images replace it in its slot (newest wins), and poses and control messages are never held back."""

    async def main() -> None:
        sent: list[bytes] = []
        texts: list[str] = []
        backlog = [0]  # what the fake connection has not yet put on the network

        async def send(b: bytes) -> None:
            sent.append(b)
            if b.startswith(b"img"):
                backlog[0] += 30_000  # an image stays unsent until the test "drains" the link

        async def text(t: str) -> None:
            texts.append(t)

        fan = Fanout()
        c = fan.add(send, text, unsent=lambda: backlog[0], paced=frozenset({2}), max_unsent=4096)
        await asyncio.sleep(0)
        fan.publish_frame(b"img0", 2)
        await asyncio.sleep(0)
        assert sent == [b"img0"]  # the link was idle: it goes at once
        for i in range(1, 10):
            fan.publish_frame(b"img%d" % i, 2)
            fan.publish_frame(b"pose%d" % i, 1)
            fan.publish_json(f"event {i}")
            await asyncio.sleep(0)
        assert sent == [b"img0"] + [b"pose%d" % i for i in range(1, 10)]  # poses never waited for the image
        assert texts == [f"event {i}" for i in range(1, 10)]
        assert c.dropped_frames == 8 and c.paced_waits >= 9  # img1..img8 replaced in the slot, img9 waits there
        backlog[0] = 0  # the previous image has left
        fan.publish_frame(b"pose10", 1)  # any wake (or the sender's own look again) sends the waiting image
        for _ in range(3):
            await asyncio.sleep(0)
        assert sent[-2:] == [b"pose10", b"img9"] and c.sent_frames == 12
        await fan.aclose()

    asyncio.run(main())
