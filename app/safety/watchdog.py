"""The command watchdog (pure): if no command arrives for ``timeout_ms`` while the catheter is moving, stop.

A moving catheter whose operator link has gone quiet is the dangerous case of tele-operation (the paper's
time-delay discussion, section I): the master may be frozen while the slave keeps its last speed. The watchdog
fires once per quiet spell and re-arms on the next command; what firing means (hold, not disarm) is
:class:`~app.safety.supervisor.SafetySupervisor`'s rule. Time is passed in.

With a ``coast_budget_mm`` the window shrinks with the insertion speed so the distance covered on the last
command stays within the budget: the window at ``speed`` mm/s is ``min(timeout, coast_budget_mm / |speed|)``
(0.8 mm: 80 ms at 10 mm/s, 40 ms at the 20 mm/s limit, the whole 100 ms at 8 mm/s and below, so a lossy link
holds no more often at training speed). :meth:`Watchdog.deadline_ns` says when to check next, so the caller can
check at the deadline instead of at its next periodic tick (docs/security.md, "Hold or disarm").
"""

from __future__ import annotations

__all__ = ["Watchdog"]


class Watchdog:
    """Call :meth:`feed` on every command and :meth:`check` often (every 10 ms, and at :meth:`deadline_ns`)."""

    def __init__(self, timeout_ms: int, coast_budget_mm: float | None = None) -> None:
        if timeout_ms <= 0:
            raise ValueError(f"timeout_ms must be > 0, got {timeout_ms}")
        if coast_budget_mm is not None and not coast_budget_mm > 0:
            raise ValueError(f"coast_budget_mm must be > 0 (or None: a fixed window), got {coast_budget_mm}")
        self.timeout_ns = int(timeout_ms * 1_000_000)
        self.coast_budget_mm = coast_budget_mm
        self._last_ns: int | None = None
        self._fired = False
        self.fired_count = 0

    @property
    def last_ns(self) -> int | None:
        """When the last command was fed (``None``: never)."""
        return self._last_ns

    def window_ns(self, speed_mm_s: float = 0.0) -> int:
        """The quiet time allowed at ``speed_mm_s``: the timeout, shortened so ``|speed|`` x window <= the budget."""
        speed = abs(speed_mm_s)
        if self.coast_budget_mm is None or speed * self.timeout_ns <= self.coast_budget_mm * 1e9:
            return self.timeout_ns
        return int(self.coast_budget_mm / speed * 1e9)

    def deadline_ns(self, speed_mm_s: float = 0.0) -> int | None:
        """When :meth:`check` fires at this speed if nothing is fed first (``None``: never fed)."""
        return None if self._last_ns is None else self._last_ns + self.window_ns(speed_mm_s)

    def feed(self, now_ns: int) -> None:
        """A command (or stop) arrived at ``now_ns``."""
        self._last_ns = now_ns
        self._fired = False

    def check(self, now_ns: int, moving: bool, speed_mm_s: float = 0.0) -> str | None:
        """Return the reason to stop now, or ``None``. Fires at most once until the next :meth:`feed`.
        ``speed_mm_s``: the insertion speed (commanded or actual, the larger), which sets the window."""
        if not moving or self._fired:
            return None
        quiet_ns = now_ns - self._last_ns if self._last_ns is not None else None
        window = self.window_ns(speed_mm_s)
        if quiet_ns is not None and quiet_ns < window:
            return None
        self._fired = True
        self.fired_count += 1
        if quiet_ns is None:
            return "watchdog: moving but no command was ever received"
        return f"watchdog: no command for {quiet_ns / 1e6:.0f} ms while moving (limit {window / 1e6:.0f} ms)"
