"""On the real linked sites (loopback), every relayed frame's stage timestamps are complete and monotone on
one timeline (surgery times mapped by the RELAY offset, within its error bound), and the DelayMonitor turns
them into non-negative stage delays."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from websockets.sync.client import connect

from app.netlab.dashboard import DelayMonitor
from app.protocol.messages import DrawnMsg, JoinMsg, dump_message
from app.protocol.telemetry import decode_telemetry


def test_relayed_frames_have_monotone_complete_stages(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    monitor = DelayMonitor()
    s = surgery()
    o = operation(s, components=(monitor,))
    wait(lambda: o.site.link.up and o.site.link.clock.synced, 10, "the link and clock sync")
    frames = []
    with connect(f"{o.ws_url}/ws", compression=None, max_size=None, open_timeout=tmo(5)) as ws:
        ws.send(dump_message(JoinMsg(token=o.tokens["trainee"], name="stand-in")))  # the first message joins
        deadline = time.monotonic() + tmo(10)
        while len(frames) < 30 and time.monotonic() < deadline:
            msg = ws.recv(timeout=tmo(5))
            t_recv = time.monotonic_ns()  # same machine: the browser stand-in's clock is the operation clock
            if isinstance(msg, bytes) and msg[1] == 1:
                t = decode_telemetry(msg)
                frames.append((t, t_recv))
                ws.send(dump_message(DrawnMsg(frame_id=t.frame_id, t_received_ns=t_recv, t_drawn_ns=t_recv)))
        wait(lambda: len([r for r in monitor.tracker.log if r.kind == "frame"]) >= 20, 5, "drawn reports")
    assert len(frames) >= 30
    for t, t_recv in frames:
        assert t.relay is not None and t.stages is not None, "a stage is missing"
        r = t.relay
        # one machine, one monotonic clock: the true offset is 0, and the bound must cover it
        assert r.offset_error_ns >= 0 and abs(r.offset_ns) <= r.offset_error_ns
        assert t.t_capture_ns <= t.t_processed_ns <= t.stages.t_3d_done_ns <= t.t_sent_ns
        assert r.t_received_ns <= r.t_relayed_ns <= t_recv
        # the hop surgery -> operation is never negative on the common timeline, within the error bound
        assert t.t_sent_ns + r.offset_ns <= r.t_received_ns + r.offset_error_ns
    rows = [r for r in monitor.tracker.log if r.kind == "frame"]
    for row in rows:
        for name in ("track", "reconstruct", "send", "relay", "net_ob", "draw", "feedback"):
            assert row.values[name] >= -row.clock_error_ms, (name, row)
    assert {r.id for r in rows} <= {t.frame_id for t, _ in frames}  # the frames this stand-in drew
