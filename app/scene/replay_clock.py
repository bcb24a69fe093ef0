"""The timeline of a 3D replay: where in the recording we are, from wall time, speed, pauses and seeks.

Pure (no clock reads, no I/O): every call takes ``now_ns``, the caller's monotonic wall clock. Positions are
ns from the first recorded frame (``0 .. duration_ns``). Playing moves the position by ``speed`` ns per wall ns;
it stops at the end (the clock then reports ``ended``) and a later :meth:`ReplayClock.play` starts again from
the beginning, as the chart replay's play button does (``app/static/replay.js``).
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence

from app.errors import ConfigError

__all__ = ["SPEEDS", "ReplayClock", "frames_due"]

SPEEDS: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)  # issue 9: "0.25x-4x"


class ReplayClock:
    """Position in a recording of ``duration_ns``; starts paused at 0 at speed 1."""

    def __init__(self, duration_ns: int, speed: float = 1.0) -> None:
        if duration_ns < 0:
            raise ConfigError(f"a replay's duration must be >= 0 ns, got {duration_ns}")
        self.duration_ns = int(duration_ns)
        self.speed = self._check_speed(speed)
        self.playing = False
        self._anchor_pos = 0  # position at _anchor_wall
        self._anchor_wall = 0

    @staticmethod
    def _check_speed(speed: float) -> float:
        if float(speed) not in SPEEDS:
            raise ConfigError(f"replay speed must be one of {', '.join(f'{s:g}x' for s in SPEEDS)}, got {speed!r}")
        return float(speed)

    def position(self, now_ns: int) -> int:
        """Position at wall time ``now_ns`` (clamped to the recording)."""
        if not self.playing:
            return self._anchor_pos
        pos = self._anchor_pos + int((now_ns - self._anchor_wall) * self.speed)
        return max(0, min(self.duration_ns, pos))

    def ended(self, now_ns: int) -> bool:
        return self.position(now_ns) >= self.duration_ns

    def _rebase(self, now_ns: int, pos: int) -> None:
        self._anchor_pos = max(0, min(self.duration_ns, int(pos)))
        self._anchor_wall = int(now_ns)

    def play(self, now_ns: int) -> None:
        """Play from here (from the beginning when at the end)."""
        pos = self.position(now_ns)
        self._rebase(now_ns, 0 if pos >= self.duration_ns else pos)
        self.playing = True

    def pause(self, now_ns: int) -> None:
        self._rebase(now_ns, self.position(now_ns))
        self.playing = False

    def seek(self, pos_ns: int, now_ns: int) -> None:
        """Jump to ``pos_ns`` (clamped); keeps playing or paused."""
        self._rebase(now_ns, pos_ns)

    def set_speed(self, speed: float, now_ns: int) -> None:
        """Change speed without a jump: the position so far is kept. Raises ConfigError for other speeds."""
        speed = self._check_speed(speed)
        self._rebase(now_ns, self.position(now_ns))
        self.speed = speed

    def settle(self, now_ns: int) -> None:
        """Pause at the end once reached (call from the player loop), so ``playing`` tells the truth."""
        if self.playing and self.ended(now_ns):
            self.pause(now_ns)

    def wall_ns_until(self, pos_ns: int, now_ns: int) -> int | None:
        """Wall ns from ``now_ns`` until the position reaches ``pos_ns`` (0 if passed), None when paused."""
        here = self.position(now_ns)
        if pos_ns <= here:
            return 0
        if not self.playing:
            return None
        return int((pos_ns - here) / self.speed) + 1


def frames_due(times_ns: Sequence[int], pos_ns: int) -> int:
    """How many frames (at positions ``times_ns``, ascending) are at or before ``pos_ns``."""
    return bisect.bisect_right(times_ns, pos_ns)
