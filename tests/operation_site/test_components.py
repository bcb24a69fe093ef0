"""A component that fails is isolated: the others and the browsers keep their frames and messages, and a
component whose ``stop`` raises does not keep the others from stopping."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import pytest
from pydantic import BaseModel
from websockets.sync.client import connect

from app.protocol.messages import JoinMsg, dump_message
from app.protocol.telemetry import Telemetry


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
