"""Fakes for the OpenIGTLink tests: a SiteContext that records commands, telemetry builders, a raw client."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
from pydantic import BaseModel

from app.errors import SafetyError
from app.igtl.header import HEADER_SIZE, RawMessage, split_body, unpack_header
from app.igtl.messages import IgtlMessage, decode
from app.ports import TelemetrySubscriber
from app.protocol.messages import CommandMsg, StopMsg
from app.protocol.telemetry import Relay, Telemetry, encode_telemetry, quantise_shape
from tests.timeouts import scaled as timeout  # load-aware: see tests/timeouts.py


class FakeSite:
    """A SiteContext: subscribers get frames pushed by the test; commands are recorded (thread-safe wait)."""

    def __init__(self, hello: BaseModel | None = None) -> None:
        self.subscribers: list[TelemetrySubscriber] = []
        self.commands: list[tuple[CommandMsg | StopMsg, str]] = []
        self.refuse: str | None = None
        self._hello = hello
        self._changed: asyncio.Event | None = None

    def subscribe(self, subscriber: TelemetrySubscriber) -> None:
        self.subscribers.append(subscriber)

    def unsubscribe(self, subscriber: TelemetrySubscriber) -> None:
        self.subscribers.remove(subscriber)

    async def send_command(self, msg: CommandMsg | StopMsg, *, origin: str) -> None:
        if self.refuse:
            raise SafetyError(self.refuse)
        self.commands.append((msg, origin))
        if self._changed is not None:
            self._changed.set()

    def latest_hello(self) -> BaseModel | None:
        return self._hello

    def latest_chart(self) -> BaseModel | None:
        return None

    def push(self, frame: Telemetry) -> None:
        raw = encode_telemetry(frame)
        for s in list(self.subscribers):
            s.on_telemetry(frame, raw)

    def message(self, msg: BaseModel) -> None:
        for s in list(self.subscribers):
            s.on_message(msg)

    async def wait_commands(self, n: int, seconds: float = 5.0) -> list[tuple[CommandMsg | StopMsg, str]]:
        """Wait until at least ``n`` commands were recorded (send_command runs on this loop)."""
        if self._changed is None:
            self._changed = asyncio.Event()

        async def until() -> None:
            assert self._changed is not None
            while len(self.commands) < n:
                self._changed.clear()
                await self._changed.wait()

        try:
            await asyncio.wait_for(until(), timeout(seconds))
        except TimeoutError:
            raise TimeoutError(f"{len(self.commands)} of {n} commands after {seconds} s") from None
        return list(self.commands)


def shape_points(n: int = 90, start: tuple[float, float, float] = (10.0, -20.0, 300.0)) -> np.ndarray:
    """A smooth catheter-like polyline (N, 3) in mm, insertion first."""
    s = np.linspace(0.0, 1.0, n)
    return np.stack([start[0] + 60 * s, start[1] + 15 * np.sin(3 * s), start[2] + 40 * s**2], axis=1)


def telemetry(
    frame_id: int = 1,
    *,
    tip_mm: tuple[float, float, float] | None = None,
    shape: np.ndarray | None = None,
    t_capture_ns: int = 1_000_000_000,
    offset_ns: int | None = None,
) -> Telemetry:
    relay = None
    if offset_ns is not None:
        relay = Relay(t_capture_ns + offset_ns + 5, t_capture_ns + offset_ns + 6, offset_ns, 100)
    return Telemetry(
        frame_id=frame_id,
        t_capture_ns=t_capture_ns,
        t_processed_ns=t_capture_ns + 1,
        t_sent_ns=t_capture_ns + 2,
        tip_px=(320.0, 240.0),
        speed_px_s=0.0,
        moving=False,
        tip_mm=tip_mm,
        shape=quantise_shape(shape) if shape is not None else None,
        relay=relay,
    )


class RawClient:
    """An asyncio TCP client that frames OpenIGTLink messages with telecath's decoder."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def connect(cls, port: int, **kw: Any) -> RawClient:
        r, w = await asyncio.open_connection("127.0.0.1", port, **kw)
        return cls(r, w)

    async def recv(self, seconds: float = 5.0) -> tuple[RawMessage, IgtlMessage]:
        async def one() -> tuple[RawMessage, IgtlMessage]:
            head = await self.reader.readexactly(HEADER_SIZE)
            h = unpack_header(head)
            raw = split_body(h, await self.reader.readexactly(h.body_size))
            return raw, decode(raw)

        return await asyncio.wait_for(one(), timeout(seconds))

    async def recv_until(self, device: str, seconds: float = 5.0) -> tuple[RawMessage, IgtlMessage]:
        while True:
            raw, msg = await self.recv(seconds)
            if raw.header.device_name == device:
                return raw, msg

    async def send(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def close(self) -> None:
        self.writer.close()
