"""Roles, actions and the permission matrix (docs/security.md, "Roles").

Every inbound action is checked on the server with :func:`check`; the page hiding a button is a courtesy,
not the defence. Control is a token of its own: exactly one participant of a session holds it at a time.
"""

from __future__ import annotations

from enum import StrEnum

from app.errors import SafetyError

__all__ = ["MATRIX", "Action", "PermissionDenied", "Role", "check", "is_allowed"]


class Role(StrEnum):
    INSTRUCTOR = "instructor"
    TRAINEE = "trainee"
    OBSERVER = "observer"


class Action(StrEnum):
    VIEW = "view"  # receive telemetry, chart, scene, events
    COMMAND = "command"  # move the manipulator (insert / rotate)
    STOP = "stop"  # stop the manipulator now
    EMERGENCY_STOP = "emergency_stop"  # stop and disarm: needs an explicit re-arm
    ARM = "arm"  # re-arm after a stop / link drop
    GRANT_CONTROL = "grant_control"
    REVOKE_CONTROL = "revoke_control"
    TAKE_CONTROL = "take_control"
    SET_LINK = "set_link"  # change network impairment presets
    SET_FEEDBACK = "set_feedback"  # coordinates / images
    EXPORT = "export"  # export the recording
    REPLAY = "replay"  # watch a recording


class PermissionDenied(SafetyError):
    """The participant's role (or lack of control) does not allow the action."""

    code = "forbidden"


# (role, needs control) -> allowed actions. "control" rows apply only to the participant holding control.
MATRIX: dict[Role, frozenset[Action]] = {
    Role.INSTRUCTOR: frozenset(Action),
    Role.TRAINEE: frozenset({Action.VIEW, Action.REPLAY}),
    Role.OBSERVER: frozenset({Action.VIEW, Action.REPLAY}),
}
# What holding control adds (instructors already have everything; observers can never hold control). Whoever
# may move may also stop and emergency-stop: the one at the handle sees the danger first.
WITH_CONTROL: frozenset[Action] = frozenset({Action.COMMAND, Action.STOP, Action.EMERGENCY_STOP, Action.ARM})
# Moving needs control even for the instructor: one mover at a time.
NEEDS_CONTROL: frozenset[Action] = frozenset({Action.COMMAND})


def is_allowed(role: Role, action: Action, has_control: bool) -> bool:
    """The permission matrix as a predicate (see :data:`MATRIX`)."""
    if action in NEEDS_CONTROL and not has_control:
        return False
    if action in MATRIX[role]:
        return True
    return has_control and role is not Role.OBSERVER and action in WITH_CONTROL


def check(role: Role, action: Action, has_control: bool) -> None:
    """Raise :class:`PermissionDenied` with a reason a person can act on, or return."""
    if is_allowed(role, action, has_control):
        return
    if role is Role.OBSERVER and action in WITH_CONTROL:
        raise PermissionDenied("observers cannot move the catheter; ask the instructor for a trainee link")
    if action in NEEDS_CONTROL and not has_control:
        raise PermissionDenied(f"{action.value} needs control, which you do not hold; ask the instructor for it")
    raise PermissionDenied(f"{role.value}s may not {action.value.replace('_', ' ')}; only instructors may")
