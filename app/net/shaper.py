"""The pure core of the impairment link: when may each chunk of bytes leave? (no I/O, time passed in)

A chunk of ``n`` bytes that arrives at ``now_ns`` is:

1. serialised at the direction's bandwidth behind the chunks before it (a token bucket of depth one
   segment, i.e. a busy link: ``tx_end = max(now, link_free) + n * 8 / bandwidth``);
2. delayed by ``delay ± U(jitter)`` (never negative);
3. held back so that it never leaves before an earlier chunk (TCP keeps order: jitter shows as
   bunching, not reordering);
4. stalled by ``stall_ms`` with the chance that any of its 1460-byte segments is lost,
   ``1 - (1 - loss)^segments``; since order is kept, every later chunk waits behind the hole, as behind a
   TCP retransmission.

The adapter (:mod:`app.netlab.impairment`) reads the clock, asks :meth:`Shaper.schedule`, and writes the chunk
at the returned time.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from app.net.link_settings import MSS_BYTES, DirectionSettings

__all__ = ["Shaper", "ShaperStats"]


@dataclass(frozen=True, slots=True)
class ShaperStats:
    """Counters since the shaper was made (bytes and chunks scheduled, stalls injected)."""

    bytes: int
    chunks: int
    stalls: int
    added_delay_ns_last: int


class Shaper:
    """Schedules chunks of one direction. Not thread-safe; one per direction of a link."""

    def __init__(self, settings: DirectionSettings, rng: random.Random | None = None) -> None:
        self._settings = settings
        self._rng = rng if rng is not None else random.Random()
        self._link_free_ns: int | None = None
        self._last_release_ns: int | None = None
        self._bytes = 0
        self._chunks = 0
        self._stalls = 0
        self._added_last = 0

    @property
    def settings(self) -> DirectionSettings:
        return self._settings

    @settings.setter
    def settings(self, value: DirectionSettings) -> None:
        """Change the settings live; bytes already scheduled keep their times, order is still kept."""
        self._settings = value

    def schedule(self, nbytes: int, now_ns: int) -> int:
        """The time (same clock as ``now_ns``) at which a chunk of ``nbytes`` arriving now may leave."""
        s = self._settings
        tx_start = now_ns if self._link_free_ns is None else max(now_ns, self._link_free_ns)
        tx_end = tx_start + round(s.serialisation_ms(nbytes) * 1e6)
        self._link_free_ns = tx_end
        delay_ms = s.delay_ms
        if s.jitter_ms > 0:
            delay_ms = max(0.0, delay_ms + self._rng.uniform(-s.jitter_ms, s.jitter_ms))
        release = tx_end + round(delay_ms * 1e6)
        if s.loss_pct > 0:
            segments = max(1, math.ceil(nbytes / MSS_BYTES))
            p_any = 1.0 - (1.0 - s.loss_pct / 100.0) ** segments
            if self._rng.random() < p_any:
                release += round(s.stall_ms * 1e6)
                self._stalls += 1
        if self._last_release_ns is not None and release < self._last_release_ns:
            release = self._last_release_ns
        self._last_release_ns = release
        self._bytes += nbytes
        self._chunks += 1
        self._added_last = release - now_ns
        return release

    def stats(self) -> ShaperStats:
        return ShaperStats(self._bytes, self._chunks, self._stalls, self._added_last)
