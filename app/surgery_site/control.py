"""The command gate: every command, stop and safety action reaching the manipulator passes here.

One :class:`CommandGate` lives as long as the surgery site (across control connections), so its
:class:`~app.safety.guards.SequenceGuard` refuses a replayed or reordered command even after the operation site
reconnects; each new control connection is told ``last_command_seq`` and continues above it. Order of checks for a
command: sequence (a replay must not even feed the watchdog), then freshness (a command whose age on arrival, by
``t_forwarded_ns``, exceeds the link's usual age by more than the window is late: dropped if it moves, applied as
zero if it does not; it feeds nothing), then the :class:`SafetySupervisor` (dead-man, armed, force limit; it feeds
the watchdog and ends a hold), then the manipulator's own limits. A moving command reaches the manipulator with
an expiry, the watchdog's window from its arrival (:meth:`CommandGate.expiry_ns`): the drive brakes by itself
when it runs out (:mod:`app.command_timeout`), so a stall of this process cannot delay the stop. Seq 0 is never a
valid command: it is reserved for the operation site's own safe stops.

Pure given the world (time passed in); the server logs and broadcasts the :class:`GateEvent` s it returns.
"""

from __future__ import annotations

from dataclasses import dataclass

from app.errors import ProtocolError, SafetyError
from app.interfaces import Manipulator, ManipulatorState
from app.protocol.messages import CommandMsg, ControlMsg, StopMsg
from app.safety.guards import ReplayRefused, SequenceGuard
from app.safety.supervisor import SafetyEvent, SafetySupervisor

__all__ = ["CommandGate", "GateEvent", "ReplayRefused"]


@dataclass(frozen=True, slots=True)
class GateEvent:
    """Something every participant must see: ``kind`` is the :class:`~app.protocol.messages.EventMsg` kind
    (``stop``, ``hold``, ``resume``, ``hold_timeout``, ``link_stop``, ``emergency_stop``, ``force_limit``,
    ``arm``)."""

    kind: str
    reason: str
    t_ns: int
    disarmed: bool = False


def _speed(state: ManipulatorState) -> float:
    """The insertion speed that sets the watchdog's window: commanded or actual, whichever is faster."""
    return max(abs(state.commanded_insert_mm_s), abs(state.insert_mm_s))


def _event(ev: SafetyEvent, kind: str | None = None) -> GateEvent:
    return GateEvent(kind or ev.kind, ev.reason, ev.t_ns, ev.disarmed)


class CommandGate:
    """Applies commands to ``world`` under the sequence guard and the safety rules (module docstring)."""

    def __init__(self, world: Manipulator, supervisor: SafetySupervisor, guard: SequenceGuard | None = None) -> None:
        self.world = world
        self.supervisor = supervisor
        self.guard = guard or SequenceGuard(last_seq=0)
        self.commands = 0
        self.refused = 0
        self.late = 0  # commands older on arrival than the window (dropped if moving, applied as zero if not)
        self.last_age_ns: int | None = None  # the last command's age on arrival (None: unknown, clock unsynced)

    @property
    def last_command_seq(self) -> int:
        """The highest command sequence number accepted so far (0: none yet)."""
        return max(self.guard.last_seq, 0)

    def command(self, msg: CommandMsg, now_ns: int) -> GateEvent | None:
        """Apply a command. Raises :class:`SafetyError` (:class:`ReplayRefused`, ``NotArmed``, beyond the
        limits) when it is refused; a refused command does not use up its sequence number. A late command
        (:meth:`SafetySupervisor.is_late`) uses it up but is not applied when it moves (``late_dropped``)."""
        before = self.guard.last_seq
        try:
            self.guard.accept(msg.seq)
            age = now_ns - msg.t_forwarded_ns if msg.t_forwarded_ns is not None else None
            self.last_age_ns = age
            if self.supervisor.is_late(age, now_ns):
                self.late += 1
                if msg.deadman and (msg.insert_mm_s != 0.0 or msg.rotate_deg_s != 0.0):
                    self.supervisor.late_dropped += 1
                else:  # a late release is still a release: zero speed, as a stop always applies
                    self.world.command(0.0, 0.0, now_ns)
                return None
            state = self.world.update(now_ns)
            ins, rot, ev = self.supervisor.filter_command(
                msg.insert_mm_s, msg.rotate_deg_s, msg.deadman, state.force_n, now_ns
            )
            self.world.command(ins, rot, now_ns, self.expiry_ns(ins, rot, state, now_ns))
        except SafetyError:
            self.refused += 1
            if self.guard.last_seq != before:
                self.guard.last_seq = before
            raise
        self.commands += 1
        return _event(ev) if ev is not None else None

    def expiry_ns(self, insert_mm_s: float, rotate_deg_s: float, state: ManipulatorState, now_ns: int) -> int | None:
        """When a fresh command applied at ``now_ns`` runs out in the drive (:mod:`app.command_timeout`): the
        watchdog's window at the faster of the new and the current speed, i.e. the moment the supervisor would
        hold if nothing fresh came; ``None`` for a zero command (nothing to run out)."""
        if insert_mm_s == 0.0 and rotate_deg_s == 0.0:
            return None
        return now_ns + self.supervisor.watchdog.window_ns(max(abs(insert_mm_s), abs(state.insert_mm_s)))

    def stop(self, msg: StopMsg, now_ns: int) -> GateEvent:
        """Stop both axes. Stops are never sequence-checked and never refused: stopping is always safe, so a
        stop must take effect even when late, repeated or numbered 0 (the operation site's own safe stops
        on hand-over and disconnection). They do not move the guard either, so they cannot block commands."""
        self.supervisor.watchdog.feed(now_ns)
        self.world.stop(msg.reason, now_ns)
        return GateEvent("stop", msg.reason, now_ns)

    def control(self, msg: ControlMsg, now_ns: int, by: str = "the operation site") -> GateEvent:
        """``arm`` or ``emergency_stop``; session actions (grant, revoke, take) belong to the operation site
        and are refused here with :class:`ProtocolError` ``not_allowed``."""
        if msg.action == "arm":
            return _event(self.supervisor.arm(now_ns, by))
        if msg.action == "emergency_stop":
            self.world.stop("emergency stop", now_ns)
            return _event(self.supervisor.emergency_stop(now_ns, by))
        raise ProtocolError(
            f"control action {msg.action!r} is handled by the operation site; the surgery site takes arm and "
            "emergency_stop",
            "not_allowed",
        )

    def link_down(self, now_ns: int, detail: str = "") -> GateEvent:
        """The control link closed: stop and disarm (motion resumes only after an explicit ``arm``)."""
        self.world.stop("control link lost", now_ns)
        return _event(self.supervisor.link_down(now_ns, detail), "link_stop")

    def next_check_ns(self, now_ns: int) -> int | None:
        """When the watchdog fires at the current speed if no fresh command comes first (``None``: no command
        yet): the server's supervisor checks at this moment rather than at its next periodic tick."""
        return self.supervisor.watchdog.deadline_ns(_speed(self.world.update(now_ns)))

    def tick(self, now_ns: int) -> tuple[ManipulatorState, GateEvent | None]:
        """Check the watchdog, the hold limit and the force limit (call every ~10 ms and at
        :meth:`next_check_ns`). The watchdog watches *commanded* motion: a catheter decelerating after a zero
        command is already stopping, and must not hold. A ``hold`` stops (at the stopping deceleration) and
        stays armed; a ``hold_timeout`` disarms."""
        state = self.world.update(now_ns)
        commanded = state.commanded_insert_mm_s != 0 or state.commanded_rotate_deg_s != 0
        inserting = state.commanded_insert_mm_s > 0
        ev = self.supervisor.tick(now_ns, commanded, inserting, state.force_n, _speed(state))
        if ev is None:
            return state, None
        if ev.kind in ("hold", "hold_timeout", "stop"):
            self.world.stop(ev.reason, now_ns)
            return self.world.update(now_ns), _event(ev)
        # The force limit stops insertion only; rotation and retraction stay so the operator can back off.
        self.world.command(0.0, state.commanded_rotate_deg_s, now_ns, state.command_expires_ns)
        return self.world.update(now_ns), _event(ev)
