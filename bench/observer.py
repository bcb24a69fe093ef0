"""The browser stand-in the benches share (bench/load.py, bench/broker.py): an observer on an operation site's
``/ws`` that hands every relayed telemetry frame, with the time it arrived, to the bench's own bookkeeping.

:func:`observe` joins as observer and reads until the measuring window ends (``window[0]``..``window[1]``,
monotonic ns, set by the main process once everybody streams; a shared array, so the worker processes see it).
:func:`relay_times` reads a relayed frame's stamps without decoding it: CLOCK_MONOTONIC is shared by the
processes of one machine, so the differences of these stamps are the stages of a frame's way, no clock sync
involved.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from websockets.asyncio.client import connect

from app.protocol.messages import JoinMsg, dump_message
from app.protocol.telemetry import HEAD_SIZE, TAG_RELAY

__all__ = ["Stamps", "observe", "relay_times"]

_HEAD = struct.Struct("<BBHIqqq")  # version, kind, flags, frame id, t_capture, t_processed, t_sent (ns)
_RELAY_TAIL = struct.Struct("<BHqqqq")  # the RELAY section the operation site appends last


class Stamps(NamedTuple):
    frame_id: int
    t_capture_ns: int
    t_sent_ns: int  # the surgery site handed this copy to its socket (the broker connection in broker mode)
    t_received_ns: int  # the operation site read it
    t_relayed_ns: int  # the operation site offered it to its browsers


def relay_times(data: bytes) -> Stamps | None:
    """The stamps of a relayed telemetry frame; None for anything else (no RELAY section last)."""
    if len(data) < HEAD_SIZE + _RELAY_TAIL.size or data[1] != 1:
        return None
    tag, _, t_received, t_relayed, _, _ = _RELAY_TAIL.unpack_from(data, len(data) - _RELAY_TAIL.size)
    if tag != TAG_RELAY:
        return None
    _, _, _, fid, t_capture, _, t_sent = _HEAD.unpack_from(data, 0)
    return Stamps(fid, t_capture, t_sent, t_received, t_relayed)


async def observe(
    url: str, token: str, window: Any, on_frame: Callable[[Stamps, int], None], open_timeout: float = 60
) -> None:
    """Join ``url`` as observer; call ``on_frame(stamps, t_arrived_ns)`` for every relayed telemetry frame until
    ``window[1]`` (also before ``window[0]``: the caller keeps what falls inside)."""
    async with connect(url, compression=None, max_size=None, open_timeout=open_timeout, ping_interval=None) as ws:
        await ws.send(dump_message(JoinMsg(token=token, name="observer")))
        while True:
            try:
                async with asyncio.timeout(1.0):
                    data = await ws.recv()
            except TimeoutError:
                if time.monotonic_ns() >= window[1]:
                    return
                continue
            t = time.monotonic_ns()
            if t >= window[1]:
                return
            if isinstance(data, bytes) and (stamps := relay_times(data)) is not None:
                on_frame(stamps, t)
