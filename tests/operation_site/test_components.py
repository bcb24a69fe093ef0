"""A component that fails is isolated: the others and the browsers keep their frames and messages, and a
component whose ``stop`` raises does not keep the others from stopping. A master attached to the site
(``send_command``, through the sessions' ``local_master``) may always stop and is held to the limits."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

import pytest
from pydantic import BaseModel
from websockets.sync.client import connect

from app.errors import SafetyError
from app.protocol.messages import CommandMsg, JoinMsg, StopMsg, dump_message
from app.protocol.telemetry import Telemetry
from app.sessions.roles import PermissionDenied


class Counting:
    """A well-behaved component: counts what reaches it."""

    name = "counting"

    def __init__(self) -> None:
        self.frames = 0
        self.messages = 0
        self.stopped = False

    async def start(self, ctx: Any) -> None:
        ctx.subscribe(self)

    async def stop(self) -> None:
        self.stopped = True

    def on_telemetry(self, frame: Telemetry, raw: bytes) -> None:
        self.frames += 1

    def on_message(self, msg: BaseModel) -> None:
        self.messages += 1


class Failing(Counting):
    """Raises on every frame, every message and at stop."""

    name = "failing"

    def on_telemetry(self, frame: Telemetry, raw: bytes) -> None:
        super().on_telemetry(frame, raw)
        raise RuntimeError("failing component: on_telemetry")

    def on_message(self, msg: BaseModel) -> None:
        super().on_message(msg)
        raise RuntimeError("failing component: on_message")

    async def stop(self) -> None:
        await super().stop()
        raise RuntimeError("failing component: stop")


def test_a_failing_component_does_not_reach_the_others_or_the_browsers(
    surgery: Callable[..., Any],
    operation: Callable[..., Any],
    wait: Callable[..., Any],
    tmo: Callable[[float], float],
    caplog: pytest.LogCaptureFixture,
) -> None:
    failing, counting = Failing(), Counting()  # the failing one first: it runs before the other on each frame
    s = surgery()
    o = operation(s, components=(failing, counting))
    with caplog.at_level(logging.ERROR, logger="app.operation_site.server"):
        wait(lambda: o.site.link.up and counting.frames >= 10 and failing.frames >= 10, 10, "frames to both")
        with connect(o.ws_url + "/ws", open_timeout=tmo(5)) as ws:
            ws.send(dump_message(JoinMsg(token=o.tokens["observer"], name="observer")))
            binary = 0
            while binary < 5:  # the browser still gets telemetry
                binary += isinstance(ws.recv(timeout=tmo(5)), bytes)
        assert counting.messages >= 1 and failing.messages >= 1  # hello/chart/link reached both
        assert any("failed on a frame" in r.getMessage() for r in caplog.records)
    assert o.site.link.up
    s.stop()
    o.stop()  # the failing component's stop raises; the site still stops the other one and itself
    assert failing.stopped and counting.stopped


class LocalMaster:
    """A master attached to the operation site (as the Wiimote handle and OpenIGTLink are): keeps its context and
    loop so the test can send through ``ctx.send_command`` on the site's loop."""

    name = "local-master"

    async def start(self, ctx: Any) -> None:
        self.ctx = ctx
        self.loop = asyncio.get_running_loop()

    async def stop(self) -> None:
        pass

    def send(self, msg: CommandMsg | StopMsg, timeout_s: float) -> None:
        fut = asyncio.run_coroutine_threadsafe(self.ctx.send_command(msg, origin="handle"), self.loop)
        fut.result(timeout_s)


def test_a_local_master_stops_without_control_and_is_held_to_the_limits(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    master = LocalMaster()
    s = surgery()
    o = operation(s, components=(master,))
    wait(lambda: o.site.link.up, 10, "the link")
    before = o.site.commands_forwarded
    # nobody holds control: a move is refused, a stop always goes through
    with pytest.raises(PermissionDenied, match="nobody holds control"):
        master.send(CommandMsg(seq=1, insert_mm_s=1.0, rotate_deg_s=0.0, t_client_ns=1), tmo(5))
    master.send(StopMsg(seq=1, reason="local master stop"), tmo(5))
    assert o.site.commands_forwarded == before + 1
    wait(lambda: "local master stop" in (s.site.world.update(time.monotonic_ns()).stopped_reason or ""), 10, "stop")
    with connect(o.ws_url + "/ws", open_timeout=tmo(5)) as ws:
        ws.send(dump_message(JoinMsg(token=o.tokens["instructor"], name="instructor")))
        wait(lambda: o.site.sessions.registry.sessions()[0].controller is not None, 10, "the instructor")
        limit = o.site.sessions.limits.max_rotate_deg_s
        with pytest.raises(SafetyError, match="beyond the limit"):
            master.send(CommandMsg(seq=2, insert_mm_s=0.0, rotate_deg_s=limit + 1, t_client_ns=2), tmo(5))
        assert o.site.commands_forwarded == before + 1  # the over-limit rotation was not forwarded
        master.send(CommandMsg(seq=3, insert_mm_s=0.0, rotate_deg_s=limit, t_client_ns=3), tmo(5))
        assert o.site.commands_forwarded == before + 2  # at the limit it is
