"""Safety rules of the slave manipulator (pure; time passed in). docs/security.md, "Safety".

- **Dead-man**: a command moves the catheter only while its ``deadman`` flag says the operator's input is
  held (a key down, the Wiimote's B button); otherwise it is applied as zero speed.
- **Hold** (:class:`~app.surgery_site.watchdog.Watchdog`): no *fresh* command for the watchdog window while
  a motion is commanded and the link is open -> decelerate to standstill and *hold*: stay armed, resume with
  the next fresh dead-man command. A hold longer than ``hold_limit_ms`` disarms.
- **Freshness**: a command older on arrival than ``max_age_ms`` (by the synced clocks: the operation site
  stamps when it forwarded it on this site's clock) is late, e.g. one of a burst after a stall: a late moving
  command is dropped, never replayed; a late zero (released dead-man) is applied, as a stop always is. Late
  commands do not feed the watchdog, so they neither end a hold nor keep the catheter moving.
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
from app.surgery_site.watchdog import Watchdog

__all__ = ["DEFAULT_HOLD_LIMIT_MS", "NotArmed", "SafetyEvent", "SafetySupervisor"]

#: A hold (no fresh command while the link is open) longer than this disarms: 3 s is well past any stall a
#: working TCP link recovers from (the poor-link preset's are 200 ms), short enough that a link that has
#: really gone quiet ends in an explicit re-arm.
DEFAULT_HOLD_LIMIT_MS = 3000
_MINUTE_NS = 60_000_000_000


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
    """``max_age_ms``: commands older than this on arrival are late (default: the watchdog window).
    ``hold_limit_ms``: a hold that lasts longer disarms."""

    def __init__(
        self,
        watchdog: Watchdog,
        force_limit_n: float,
        start_armed: bool = False,
        hold_limit_ms: int = DEFAULT_HOLD_LIMIT_MS,
        max_age_ms: int | None = None,
    ) -> None:
        self.watchdog = watchdog
        self.force_limit_n = force_limit_n
        self.armed = start_armed
        self.disarm_reason = "" if start_armed else "not armed since the surgery site started; press Arm"
        self.force_limited = False
        self.hold_limit_ns = int(hold_limit_ms * 1_000_000)
        self.max_age_ns = int(max_age_ms * 1_000_000) if max_age_ms is not None else watchdog.timeout_ns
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

    def is_late(self, age_ns: int | None) -> bool:
        """Whether a command that was ``age_ns`` old on arrival (``None``: unknown, the operation site's clock
        is not synced yet) is too old to act on."""
        return age_ns is not None and age_ns > self.max_age_ns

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

    def tick(self, now_ns: int, moving: bool, inserting: bool, force_n: float | None) -> SafetyEvent | None:
        """Check the watchdog, the hold limit and the force limit; an event with ``kind`` ``hold`` or
        ``hold_timeout`` means: stop the manipulator now (``hold`` stays armed, ``hold_timeout`` disarms)."""
        if self.holding and now_ns - self.hold_since_ns > self.hold_limit_ns:
            stalled = (now_ns - self.hold_since_ns) / 1e6
            return self._disarm(
                "hold_timeout",
                f"holding for {stalled:.0f} ms, longer than the hold limit of {self.hold_limit_ns / 1e6:.0f} ms: "
                "disarmed; re-arm to move",
                now_ns,
            )
        reason = self.watchdog.check(now_ns, moving)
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
                f"{self.watchdog.timeout_ns / 1e6:.0f} ms watchdog window); decelerating to a standstill, still "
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
