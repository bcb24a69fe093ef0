"""A master on the operation site's ``/ws`` that the benches share (bench/stop.py, bench/load.py): a browser
stand-in that joins, arms and sends a dead-man command every 1/30 s.

One re-arm policy for both: when a command is refused as ``not_armed`` (an arm sent before the site link was
up, a stop that disarmed), the driver arms again, at most twice a second, as an operator would, unless
``rearm`` is off (a bench that re-arms explicitly, e.g. bench/load.py's link cut). ``sent`` holds every
command's send time (monotonic ns), ``errors`` the refusals by code and ``stops`` the safety events shown to
it by kind.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Any

from websockets.asyncio.client import connect

from app.protocol.messages import CommandMsg, ControlMsg, JoinMsg, dump_message

__all__ = ["REARM_EVERY_S", "Driver"]

REARM_EVERY_S = 0.5  # at most two arms a second
PERIOD_S = 1 / 30


class Driver:
    """Arms, then sends ``insert_mm_s`` / ``rotate_deg_s`` every 1/30 s until :meth:`close`; with
    ``flip_every_s`` the insertion reverses that often (back and forth)."""

    def __init__(
        self,
        url: str,
        token: str,
        insert_mm_s: float,
        rotate_deg_s: float = 0.0,
        *,
        flip_every_s: float | None = None,
        rearm: bool = True,
        name: str = "driver",
        join_timeout_s: float = 90.0,
    ) -> None:
        self.url, self.token, self.name = url, token, name
        self.insert_mm_s, self.rotate_deg_s, self.flip_every_s = insert_mm_s, rotate_deg_s, flip_every_s
        self.rearm = rearm
        self.join_timeout_s = join_timeout_s
        self.sent: list[int] = []
        self.errors: dict[str, int] = {}
        self.stops: dict[str, int] = {}  # safety events shown to this master, by kind
        self.joined = asyncio.Event()
        self.halt = asyncio.Event()
        self.arm_now = asyncio.Event()
        self.arm_now.set()  # the first arm
        self._last_arm = -float("inf")
        self.task = asyncio.create_task(self._run())

    def _on_text(self, d: dict[str, Any]) -> None:
        if d["type"] == "welcome":
            self.joined.set()
        elif d["type"] == "error":
            self.errors[d["code"]] = self.errors.get(d["code"], 0) + 1
            if d["code"] == "not_armed" and self.rearm:
                self.arm_now.set()
        elif d["type"] == "event" and d["kind"].endswith("stop"):
            self.stops[d["kind"]] = self.stops.get(d["kind"], 0) + 1

    async def _read(self, ws: Any) -> None:
        async for m in ws:
            if isinstance(m, str):
                self._on_text(json.loads(m))

    async def _run(self) -> None:
        async with connect(self.url, compression=None, max_size=None, open_timeout=30) as ws:
            reader = asyncio.create_task(self._read(ws))
            try:
                await ws.send(dump_message(JoinMsg(token=self.token, name=self.name)))
                await asyncio.wait_for(self.joined.wait(), self.join_timeout_s)
                seq, sign = 0, 1.0
                t_next = time.monotonic()
                t_flip = t_next + (self.flip_every_s or 0.0)
                while not self.halt.is_set():
                    now = time.monotonic()
                    if self.arm_now.is_set() and now >= self._last_arm + REARM_EVERY_S:
                        self.arm_now.clear()
                        self._last_arm = now
                        await ws.send(dump_message(ControlMsg(action="arm")))
                    if self.flip_every_s is not None and now > t_flip:
                        sign, t_flip = -sign, now + self.flip_every_s
                    seq += 1
                    t = time.monotonic_ns()
                    cmd = CommandMsg(
                        seq=seq, insert_mm_s=sign * self.insert_mm_s, rotate_deg_s=self.rotate_deg_s, t_client_ns=t
                    )
                    await ws.send(dump_message(cmd))
                    self.sent.append(t)
                    t_next += PERIOD_S
                    await asyncio.sleep(max(0.0, t_next - time.monotonic()))
            finally:
                reader.cancel()

    async def close(self) -> None:
        self.halt.set()
        with contextlib.suppress(BaseException):
            await asyncio.wait_for(self.task, 5)
        self.task.cancel()
        with contextlib.suppress(BaseException):
            await self.task
