"""Safety rules of the slave manipulator (pure; time passed in). docs/security.md, "Safety".

- **Dead-man**: a command moves the catheter only while its ``deadman`` flag says the operator's input is
  held (a key down, the Wiimote's B button); otherwise it is applied as zero speed.
- **Watchdog** (:class:`~app.surgery_site.watchdog.Watchdog`): no command for the limit while moving ->
  stop and *disarm*.
- **Link drop**: the control link closing -> stop and disarm. Motion resumes only after an explicit
  ``arm`` (from the instructor, or the controller), never by itself on reconnection.
- **Force limit**: load-cell force at or above the limit stops insertion; retraction and rotation stay
  allowed so the operator can back off. It does not disarm.
- **Emergency stop**: stop and disarm at once, from the instructor.

Every stop returns a :class:`SafetyEvent` with its reason; the site logs it and shows it to everyone.
"""

from __future__ import annotations

from dataclasses import dataclass

from app.errors import SafetyError
from app.surgery_site.watchdog import Watchdog

__all__ = ["NotArmed", "SafetyEvent", "SafetySupervisor"]


class NotArmed(SafetyError):
    """A moving command arrived while the manipulator is disarmed."""

    code = "not_armed"


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    kind: str  # "stop", "disarm", "arm", "force_limit", "emergency_stop"
    reason: str
    t_ns: int
    disarmed: bool


class SafetySupervisor:
    def __init__(self, watchdog: Watchdog, force_limit_n: float, start_armed: bool = False) -> None:
        self.watchdog = watchdog
        self.force_limit_n = force_limit_n
        self.armed = start_armed
        self.disarm_reason = "" if start_armed else "not armed since the surgery site started; press Arm"
        self.force_limited = False

    def arm(self, now_ns: int, by: str) -> SafetyEvent:
        self.armed, self.disarm_reason = True, ""
        self.watchdog.feed(now_ns)
        return SafetyEvent("arm", f"armed by {by}", now_ns, disarmed=False)

    def _disarm(self, kind: str, reason: str, now_ns: int) -> SafetyEvent:
        self.armed, self.disarm_reason = False, reason
        return SafetyEvent(kind, reason, now_ns, disarmed=True)

    def emergency_stop(self, now_ns: int, by: str) -> SafetyEvent:
        return self._disarm("emergency_stop", f"emergency stop by {by}", now_ns)

    def link_down(self, now_ns: int, detail: str = "") -> SafetyEvent:
        return self._disarm("stop", f"control link lost{': ' + detail if detail else ''}; re-arm to move", now_ns)

    def filter_command(
        self, insert_mm_s: float, rotate_deg_s: float, deadman: bool, force_n: float | None, now_ns: int
    ) -> tuple[float, float, SafetyEvent | None]:
        """Speeds to apply for a command, or raise :class:`NotArmed`. Feeds the watchdog."""
        self.watchdog.feed(now_ns)
        if not deadman:
            return 0.0, 0.0, None
        if not self.armed and (insert_mm_s != 0.0 or rotate_deg_s != 0.0):
            raise NotArmed(f"manipulator disarmed ({self.disarm_reason}); the instructor must re-arm it")
        event = None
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
        """Check the watchdog and the force limit; a returned event means: stop the manipulator now."""
        reason = self.watchdog.check(now_ns, moving)
        if reason is not None:
            return self._disarm("stop", reason + "; re-arm to move", now_ns)
        if inserting and force_n is not None and force_n >= self.force_limit_n and not self.force_limited:
            self.force_limited = True
            return SafetyEvent(
                "force_limit",
                f"force {force_n:.2f} N at the limit {self.force_limit_n:.2f} N: insertion stopped, retract",
                now_ns,
                disarmed=False,
            )
        return None
