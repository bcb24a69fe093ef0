"""A stand-in operation site for the dashboard when no surgery site runs: tests, docs screenshots, and
``telecath dashboard-demo``-style previews. It is a :class:`SiteContext` that replays synthetic timestamped
frames, drawn reports and commands at a given rate with fixed stage durations (plus a little noise), so the
dashboard shows known numbers. Not used by the real sites.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import time
from collections.abc import Callable

from pydantic import BaseModel

from app.ports import TelemetrySubscriber
from app.protocol.messages import CommandMsg, DrawnMsg, StopMsg
from app.protocol.telemetry import Manip, Relay, Stages, Telemetry, encode_telemetry

__all__ = ["FakeSite"]

MS = 1_000_000


class FakeSite:
    """Feeds subscribers ``fps`` frames per second for trainees ``trainees`` (a SiteContext)."""

    def __init__(
        self,
        fps: float = 30.0,
        trainees: tuple[str, ...] = ("trainee-1",),
        net_ms: float = 30.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        seed: int = 0,
    ) -> None:
        self.fps = fps
        self.trainees = trainees
        self.net_ms = net_ms
        self.clock_ns = clock_ns
        self._subs: list[TelemetrySubscriber] = []
        self._task: asyncio.Task[None] | None = None
        self._rng = random.Random(seed)
        self.frames = 0

    def subscribe(self, subscriber: TelemetrySubscriber) -> None:
        self._subs.append(subscriber)

    def unsubscribe(self, subscriber: TelemetrySubscriber) -> None:
        with contextlib.suppress(ValueError):
            self._subs.remove(subscriber)

    async def send_command(self, msg: CommandMsg | StopMsg, *, origin: str) -> None:
        return None

    def latest_hello(self) -> BaseModel | None:
        return None

    def latest_chart(self) -> BaseModel | None:
        return None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    def step(self, i: int, now: int) -> None:
        """Emit frame ``i`` as if captured ``net_ms + 20`` ms before ``now`` (operation clock = all clocks)."""
        r = self._rng
        cap = now - round((self.net_ms + 20 + r.uniform(0, 3)) * MS)
        proc, d3, sent = cap + 4 * MS, cap + 6 * MS, cap + 7 * MS
        recv = sent + round((self.net_ms + r.uniform(0, 2)) * MS)
        t = Telemetry(
            frame_id=i,
            t_capture_ns=cap,
            t_processed_ns=proc,
            t_sent_ns=sent,
            tip_px=(320.0, 240.0),
            speed_px_s=0.0,
            moving=False,
            stages=Stages(d3),
            manip=Manip(0.0, 0.0, i, cap - 5 * MS),
            relay=Relay(recv, recv + MS // 2, 0, 100_000),
        )
        raw = encode_telemetry(t)
        for sub in tuple(self._subs):
            handler = getattr(sub, "on_browser_message", None)
            for name in self.trainees:
                if handler is not None:
                    handler(CommandMsg(seq=i, insert_mm_s=1.0, rotate_deg_s=0.0, t_client_ns=cap - 40 * MS), name)
            sub.on_telemetry(t, raw)
            for name in self.trainees:
                b_recv = recv + MS + round(r.uniform(0, 1) * MS)
                drawn = DrawnMsg(frame_id=i, t_received_ns=b_recv, t_drawn_ns=b_recv + 8 * MS, offset_error_ns=50_000)
                if handler is not None:
                    handler(drawn, name)
                else:
                    sub.on_message(drawn)
        self.frames += 1

    async def _run(self) -> None:
        i = 0
        period = 1.0 / self.fps
        while True:
            self.step(i, self.clock_ns())
            i += 1
            await asyncio.sleep(period)
