"""Fakes and builders for the scene tests (imported as ``scene_fakes``; conftest exposes fixtures)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from app.protocol.messages import CommandMsg, HelloMsg, StopMsg
from app.protocol.telemetry import Relay, Telemetry, quantise_shape
from tests.conftest import scaled, wait_until

wait_for = wait_until  # the one shared poller; ``wait_for(pred, seconds, what)`` as before


class FakeSite:
    """What a component sees of the operation site (SiteContext): records subscriptions and commands."""

    def __init__(self, hello: HelloMsg | None = None) -> None:
        self.subscribers: list[Any] = []
        self.hello = hello
        self.commands: list[tuple[CommandMsg | StopMsg, str]] = []

    def subscribe(self, subscriber: Any) -> None:
        self.subscribers.append(subscriber)

    def unsubscribe(self, subscriber: Any) -> None:
        self.subscribers.remove(subscriber)

    async def send_command(self, msg: CommandMsg | StopMsg, *, origin: str) -> None:
        self.commands.append((msg, origin))

    def latest_hello(self) -> HelloMsg | None:
        return self.hello

    def latest_chart(self) -> None:
        return None


def identity_hello(**extra: Any) -> HelloMsg:
    """A hello whose left camera frame IS the world frame (T_world_camera = I)."""
    eye = [float(v) for v in np.eye(4).reshape(-1)]
    K = [800.0, 0.0, 320.0, 0.0, 800.0, 240.0, 0.0, 0.0, 1.0]
    models = {"left": {"K": K, "dist": [0.0] * 5, "size": [640, 480], "T_world_camera": eye}}
    models.update(extra)
    return HelloMsg(site="surgery", image_size=(640, 480), fps=30.0, camera_models=models)


def telemetry(
    frame_id: int,
    tip: tuple[float, float, float] | None = None,
    shape: np.ndarray | None = None,
    t_capture_ns: int = 0,
    age_ns: int | None = None,
    speed_mm_s: float | None = None,
    force_n: float | None = None,
    tip_px: tuple[float, float] | None = (100.0, 100.0),
    now_ns: int | None = None,
) -> Telemetry:
    """A frame; with ``age_ns`` a RELAY section (offset 0) makes it that old at ``now_ns``."""
    relay = None
    if age_ns is not None:
        now = time.monotonic_ns() if now_ns is None else now_ns
        t_capture_ns = now - age_ns
        relay = Relay(t_received_ns=now, t_relayed_ns=now, offset_ns=0, offset_error_ns=100_000)
    return Telemetry(
        frame_id=frame_id,
        t_capture_ns=t_capture_ns,
        t_processed_ns=t_capture_ns,
        t_sent_ns=t_capture_ns,
        tip_px=tip_px,
        speed_px_s=0.0,
        moving=True,
        speed_mm_s=speed_mm_s,
        force_n=force_n,
        tip_mm=tip,
        shape=None if shape is None else quantise_shape(shape),
        relay=relay,
    )


async def await_for(pred: Callable[[], Any], seconds: float, what: str) -> Any:
    """:func:`wait_for` (``tests.conftest.wait_until``) for a coroutine: polls without blocking the loop."""
    deadline = time.monotonic() + scaled(seconds)
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {scaled(seconds):.1f} s waiting for {what}")
        await asyncio.sleep(0.005)


class Viewer:
    """A viser client on a real WebSocket (what a browser would be, minus rendering): decodes every window."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.messages: list[dict[str, Any]] = []
        self._ws: Any = None
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> Viewer:
        import websockets

        from app.scene.wire import SUBPROTOCOL, camera_message

        self._ws = await websockets.connect(
            f"ws://127.0.0.1:{self.port}", subprotocols=[SUBPROTOCOL], max_size=None, compression=None
        )
        await self._ws.send(camera_message())
        self._task = asyncio.create_task(self._read())
        return self

    async def _read(self) -> None:
        import websockets

        from app.scene.wire import decode_window

        try:
            async for data in self._ws:
                self.messages.extend(decode_window(data))
        except websockets.ConnectionClosed:
            pass

    async def __aexit__(self, *exc: object) -> None:
        await self._ws.close()
        if self._task is not None:
            await self._task

    def of(self, type_: str, name: str | None = None) -> list[dict[str, Any]]:
        return [m for m in self.messages if m["type"] == type_ and (name is None or m.get("name") == name)]
