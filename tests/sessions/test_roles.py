"""The role matrix: each role x each action, with and without control, allowed or refused with a reason."""

from __future__ import annotations

import pytest

from app.sessions.roles import Action, PermissionDenied, Role, check, is_allowed

EXPECTED = {
    # role: (allowed without control, extra allowed with control)
    Role.INSTRUCTOR: (set(Action) - {Action.COMMAND}, {Action.COMMAND}),
    # Whoever may move may also stop and emergency-stop (issue 15, item 2).
    Role.TRAINEE: ({Action.VIEW, Action.REPLAY}, {Action.COMMAND, Action.STOP, Action.EMERGENCY_STOP, Action.ARM}),
    Role.OBSERVER: ({Action.VIEW, Action.REPLAY}, set()),
}


@pytest.mark.parametrize("role", list(Role))
@pytest.mark.parametrize("action", list(Action))
@pytest.mark.parametrize("has_control", [False, True])
def test_matrix(role: Role, action: Action, has_control: bool) -> None:
    base, extra = EXPECTED[role]
    expected = action in base or (has_control and action in extra)
    assert is_allowed(role, action, has_control) is expected
    if expected:
        check(role, action, has_control)
    else:
        with pytest.raises(PermissionDenied) as err:
            check(role, action, has_control)
        assert str(err.value)  # a reason a person can read


def test_refusal_reasons_say_what_to_do() -> None:
    with pytest.raises(PermissionDenied, match="ask the instructor"):
        check(Role.TRAINEE, Action.COMMAND, False)
    with pytest.raises(PermissionDenied, match="observers cannot move"):
        check(Role.OBSERVER, Action.COMMAND, True)
    with pytest.raises(PermissionDenied, match="trainees may not grant control"):
        check(Role.TRAINEE, Action.GRANT_CONTROL, True)


@pytest.mark.parametrize("role", list(Role))
def test_whoever_may_move_may_stop_and_emergency_stop(role: Role) -> None:
    """Issue 15, item 2: a trainee holding control was refused ``emergency_stop`` ("only instructors may")."""
    for has_control in (False, True):
        if is_allowed(role, Action.COMMAND, has_control):
            assert is_allowed(role, Action.STOP, has_control)
            assert is_allowed(role, Action.EMERGENCY_STOP, has_control)
    # An instructor may always stop, holding control or not.
    assert is_allowed(Role.INSTRUCTOR, Action.STOP, False) and is_allowed(Role.INSTRUCTOR, Action.EMERGENCY_STOP, False)


def test_each_refusal_has_its_code_and_whole_reason() -> None:
    cases = [
        (Role.OBSERVER, Action.STOP, True, "observers cannot move the catheter; ask the instructor for a trainee link"),
        (
            Role.OBSERVER,
            Action.COMMAND,
            False,
            "observers cannot move the catheter; ask the instructor for a trainee link",
        ),
        (
            Role.TRAINEE,
            Action.COMMAND,
            False,
            "command needs control, which you do not hold; ask the instructor for it",
        ),
        (
            Role.INSTRUCTOR,
            Action.COMMAND,
            False,
            "command needs control, which you do not hold; ask the instructor for it",
        ),
        (Role.TRAINEE, Action.SET_LINK, True, "trainees may not set link; only instructors may"),
        (Role.TRAINEE, Action.EMERGENCY_STOP, False, "trainees may not emergency stop; only instructors may"),
        (Role.OBSERVER, Action.EXPORT, False, "observers may not export; only instructors may"),
    ]
    for role, action, has_control, reason in cases:
        with pytest.raises(PermissionDenied) as err:
            check(role, action, has_control)
        assert str(err.value) == reason and err.value.code == "forbidden", (role, action, has_control)
    assert not is_allowed(Role.OBSERVER, Action.STOP, True)  # an observer never holds control's rights
