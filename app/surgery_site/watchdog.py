"""The command watchdog (pure): if no command arrives for ``timeout_ms`` while the catheter is moving, stop.

A moving catheter whose operator link has gone quiet is the dangerous case of tele-operation (the paper's
time-delay discussion, section I): the master may be frozen while the slave keeps its last speed. The watchdog
fires once per quiet spell and re-arms on the next command; what firing means (hold, not disarm) is
:class:`~app.surgery_site.safety.SafetySupervisor`'s rule. Time is passed in.
"""

from __future__ import annotations

__all__ = ["Watchdog"]


class Watchdog:
    """Call :meth:`feed` on every command and :meth:`check` often (every few tens of ms)."""

    def __init__(self, timeout_ms: int) -> None:
        if timeout_ms <= 0:
            raise ValueError(f"timeout_ms must be > 0, got {timeout_ms}")
        self.timeout_ns = int(timeout_ms * 1_000_000)
        self._last_ns: int | None = None
        self._fired = False
        self.fired_count = 0

    @property
    def last_ns(self) -> int | None:
        """When the last command was fed (``None``: never)."""
        return self._last_ns

    def feed(self, now_ns: int) -> None:
        """A command (or stop) arrived at ``now_ns``."""
        self._last_ns = now_ns
        self._fired = False

    def check(self, now_ns: int, moving: bool) -> str | None:
        """Return the reason to stop now, or ``None``. Fires at most once until the next :meth:`feed`."""
        if not moving or self._fired:
            return None
        quiet_ns = now_ns - self._last_ns if self._last_ns is not None else None
        if quiet_ns is not None and quiet_ns < self.timeout_ns:
            return None
        self._fired = True
        self.fired_count += 1
        if quiet_ns is None:
            return "watchdog: moving but no command was ever received"
        return f"watchdog: no command for {quiet_ns / 1e6:.0f} ms while moving (limit {self.timeout_ns / 1e6:.0f} ms)"
