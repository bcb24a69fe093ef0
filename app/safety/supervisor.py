"""Safety rules of the slave manipulator (pure; time passed in). docs/security.md, "Safety".

- **Dead-man**: a command moves the catheter only while its ``deadman`` flag says the operator's input is
  held (a key down, the Wiimote's B button); otherwise it is applied as zero speed.
- **Hold** (:class:`~app.safety.watchdog.Watchdog`): no *fresh* command for the watchdog window while
  a motion is commanded and the link is open -> decelerate to standstill and *hold*: stay armed, resume with
  the next fresh dead-man command. A hold longer than ``hold_limit_ms`` disarms.
- **Freshness** (:class:`Lateness`): a command is late when its age on arrival (by the synced clocks: the
  operation site stamps when it forwarded it on this site's clock) exceeds the link's usual age (the least of
  the last 10 s) by more than the window, e.g. one of a burst after a stall; or when it is older than the hold
  limit at all. A late moving command is dropped, never replayed; a late zero (released dead-man) is applied,
  as a stop always is. Late commands do not feed the watchdog, so they neither end a hold nor keep the
  catheter moving.
- **Link drop**: the control link closing -> stop and disarm. Motion resumes only after an explicit
  ``arm`` (from the instructor, or the controller), never by itself on reconnection.
- **Force limit**: load-cell force at or above the limit stops insertion; retraction and rotation stay
  allowed so the operator can back off. It does not disarm.
- **Emergency stop**: stop and disarm at once, from the instructor.

Every stop returns a :class:`SafetyEvent` with its reason; the site logs it and shows it to everyone. docs/security.md
("Hold or disarm") says why resuming after a hold is safe.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from app.errors import SafetyError
from app.safety.watchdog import Watchdog

__all__ = ["DEFAULT_HOLD_LIMIT_MS", "Lateness", "NotArmed", "SafetyEvent", "SafetySupervisor"]

#: A hold (no fresh command while the link is open) longer than this disarms: 3 s is well past any stall a
#: working TCP link recovers from (the poor-link preset's are 200 ms), short enough that a link that has
#: really gone quiet ends in an explicit re-arm.
DEFAULT_HOLD_LIMIT_MS = 3000
_MINUTE_NS = 60_000_000_000
#: How far back the link's usual command age is taken from (the least age seen in this span).
USUAL_AGE_SPAN_NS = 10_000_000_000


class Lateness:
    """How late a command is: its age on arrival minus the link's usual age, the least age of the commands
    of the last :data:`USUAL_AGE_SPAN_NS` (a sliding minimum; pure, time passed in).

    Relative, not absolute: a link whose commands always take 80 ms (a long route) is not late, only the ones
    held back beyond that (a stall's backlog). A constant error of the clock offset cancels out too. A first
    command after a quiet spell has no history and counts as on time; the absolute cap (the hold limit) still
    applies to it."""

    def __init__(self, span_ns: int = USUAL_AGE_SPAN_NS) -> None:
        self.span_ns = span_ns
        self._ages: deque[tuple[int, int]] = deque()  # (arrival, age), ages increasing: a monotonic queue

    def late_by(self, age_ns: int, now_ns: int) -> int:
        """Record a command of age ``age_ns`` arriving at ``now_ns``; return how late it is (>= 0)."""
        while self._ages and self._ages[0][0] < now_ns - self.span_ns:
            self._ages.popleft()
        while self._ages and self._ages[-1][1] >= age_ns:
            self._ages.pop()
        self._ages.append((now_ns, age_ns))
        return age_ns - self._ages[0][1]

    @property
    def usual_ns(self) -> int | None:
        """The least age in the span (None: no command yet)."""
        return self._ages[0][1] if self._ages else None


class NotArmed(SafetyError):
    """A moving command arrived while the manipulator is disarmed."""

    code = "not_armed"


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    kind: str  # "stop", "hold", "resume", "hold_timeout", "arm", "force_limit", "emergency_stop"
    reason: str
    t_ns: int
    disarmed: bool


class SafetySupervisor:
    """``max_late_ms``: commands later than this (:class:`Lateness`) are late (default: the watchdog window).
    ``hold_limit_ms``: a hold that lasts longer disarms; a command older than it is late whatever the link."""

    def __init__(
        self,
        watchdog: Watchdog,
        force_limit_n: float,
        start_armed: bool = False,
        hold_limit_ms: int = DEFAULT_HOLD_LIMIT_MS,
        max_late_ms: int | None = None,
    ) -> None:
        self.watchdog = watchdog
        self.force_limit_n = force_limit_n
        self.armed = start_armed
        self.disarm_reason = "" if start_armed else "not armed since the surgery site started; press Arm"
        self.force_limited = False
        self.hold_limit_ns = int(hold_limit_ms * 1_000_000)
        self.max_late_ns = int(max_late_ms * 1_000_000) if max_late_ms is not None else watchdog.timeout_ns
        self.lateness = Lateness()
        self.last_late_by_ns: int | None = None
        self.holding = False
        self.hold_since_ns = 0  # the last fresh command before the hold: the stall is measured from it
        self.holds = 0
        self.late_dropped = 0  # late moving commands dropped (not replayed)
        self._hold_starts: deque[int] = deque()

    def arm(self, now_ns: int, by: str) -> SafetyEvent:
        self.armed, self.disarm_reason, self.holding = True, "", False
        self.watchdog.feed(now_ns)
        return SafetyEvent("arm", f"armed by {by}", now_ns, disarmed=False)

    def _disarm(self, kind: str, reason: str, now_ns: int) -> SafetyEvent:
        self.armed, self.disarm_reason, self.holding = False, reason, False
        return SafetyEvent(kind, reason, now_ns, disarmed=True)

    def is_late(self, age_ns: int | None, now_ns: int) -> bool:
        """Whether a command that was ``age_ns`` old on arrival at ``now_ns`` (``None``: unknown, the operation
        site's clock is not synced yet) is too late to act on. Records its age (:class:`Lateness`)."""
        if age_ns is None:
            self.last_late_by_ns = None
            return False
        self.last_late_by_ns = self.lateness.late_by(age_ns, now_ns)
        return self.last_late_by_ns > self.max_late_ns or age_ns > self.hold_limit_ns

    def hold_ms(self, now_ns: int) -> float:
        """How long the current hold has lasted since the last fresh command (0 when not holding)."""
        return (now_ns - self.hold_since_ns) / 1e6 if self.holding else 0.0

    def holds_per_minute(self, now_ns: int) -> int:
        """Holds that began in the last 60 s."""
        while self._hold_starts and self._hold_starts[0] < now_ns - _MINUTE_NS:
            self._hold_starts.popleft()
        return len(self._hold_starts)

    def emergency_stop(self, now_ns: int, by: str) -> SafetyEvent:
        return self._disarm("emergency_stop", f"emergency stop by {by}", now_ns)

    def link_down(self, now_ns: int, detail: str = "") -> SafetyEvent:
        return self._disarm("stop", f"control link lost{': ' + detail if detail else ''}; re-arm to move", now_ns)

    def filter_command(
        self, insert_mm_s: float, rotate_deg_s: float, deadman: bool, force_n: float | None, now_ns: int
    ) -> tuple[float, float, SafetyEvent | None]:
        """Speeds to apply for a fresh command, or raise :class:`NotArmed`. Feeds the watchdog; ends a hold
        (a ``resume`` event: the first fresh command after it, whether it moves or releases)."""
        event = None
        if self.holding:
            self.holding = False
            stalled = (now_ns - self.hold_since_ns) / 1e6
            verb = "resumed" if deadman and (insert_mm_s != 0.0 or rotate_deg_s != 0.0) else "hold ended"
            event = SafetyEvent("resume", f"{verb} after the link stalled {stalled:.0f} ms", now_ns, disarmed=False)
        self.watchdog.feed(now_ns)
        if not deadman:
            return 0.0, 0.0, event
        if not self.armed and (insert_mm_s != 0.0 or rotate_deg_s != 0.0):
            raise NotArmed(f"manipulator disarmed ({self.disarm_reason}); the instructor must re-arm it")
        if force_n is not None and force_n >= self.force_limit_n and insert_mm_s > 0:
            if not self.force_limited:
                event = SafetyEvent(
                    "force_limit",
                    f"force {force_n:.2f} N at the limit {self.force_limit_n:.2f} N: insertion stopped, retract",
                    now_ns,
                    disarmed=False,
                )
            self.force_limited = True
            insert_mm_s = 0.0
        elif force_n is None or force_n < 0.8 * self.force_limit_n:
            self.force_limited = False
        return insert_mm_s, rotate_deg_s, event

    def tick(
        self, now_ns: int, moving: bool, inserting: bool, force_n: float | None, speed_mm_s: float = 0.0
    ) -> SafetyEvent | None:
        """Check the watchdog, the hold limit and the force limit; an event with ``kind`` ``hold`` or
        ``hold_timeout`` means: stop the manipulator now (``hold`` stays armed, ``hold_timeout`` disarms).
        ``speed_mm_s`` (the insertion speed) sets the watchdog's window (:meth:`Watchdog.window_ns`)."""
        if self.holding and now_ns - self.hold_since_ns > self.hold_limit_ns:
            stalled = (now_ns - self.hold_since_ns) / 1e6
            return self._disarm(
                "hold_timeout",
                f"holding for {stalled:.0f} ms, longer than the hold limit of {self.hold_limit_ns / 1e6:.0f} ms: "
                "disarmed; re-arm to move",
                now_ns,
            )
        reason = self.watchdog.check(now_ns, moving, speed_mm_s)
        if reason is not None:
            if not self.armed:  # cannot happen (a disarmed site commands no motion); stop all the same
                return self._disarm("stop", reason + "; re-arm to move", now_ns)
            last = self.watchdog.last_ns
            self.holding, self.hold_since_ns = True, last if last is not None else now_ns
            self.holds += 1
            self._hold_starts.append(now_ns)
            stalled = (now_ns - self.hold_since_ns) / 1e6
            return SafetyEvent(
                "hold",
                f"holding: link stalled {stalled:.0f} ms (no fresh command within the "
                f"{self.watchdog.window_ns(speed_mm_s) / 1e6:.0f} ms watchdog window); stopping, still "
                "armed: the next fresh command resumes",
                now_ns,
                disarmed=False,
            )
        if inserting and force_n is not None and force_n >= self.force_limit_n and not self.force_limited:
            self.force_limited = True
            return SafetyEvent(
                "force_limit",
                f"force {force_n:.2f} N at the limit {self.force_limit_n:.2f} N: insertion stopped, retract",
                now_ns,
                disarmed=False,
            )
        return None
