"""Sessions, invitations and control hand-off."""

from __future__ import annotations

import itertools

import pytest

from app.errors import ConfigError
from app.sessions.registry import SessionRegistry, Unauthorized
from app.sessions.roles import Action, PermissionDenied, Role


@pytest.fixture
def reg() -> SessionRegistry:
    counter = itertools.count()
    return SessionRegistry(token_factory=lambda: f"tok-{next(counter):04d}-" + "x" * 32)


def test_create_gives_one_distinct_token_per_role(reg: SessionRegistry) -> None:
    s, tokens = reg.create("class A", now_ns=1)
    assert set(tokens) == set(Role)
    assert len(set(tokens.values())) == 3
    for role, token in tokens.items():
        assert reg.authenticate(token) == (s, role)
    # Only digests are kept.
    assert all(token.encode() not in d for d in s.token_digests.values() for token in tokens.values())


def test_real_tokens_are_unguessable() -> None:
    _s, tokens = SessionRegistry().create("x", 0)
    assert all(len(t) >= 43 for t in tokens.values())  # 32 random bytes, base64url


def test_unknown_token_refused(reg: SessionRegistry) -> None:
    reg.create("class A", 1)
    with pytest.raises(Unauthorized, match="unknown or expired"):
        reg.join("not-a-token", "eve", 2)


def test_invitations_expire_on_the_wall_clock() -> None:
    """Issue 15, item 9: an invitation works for ``ttl_s`` from when it was issued, then is refused."""
    wall = [10**18]
    reg = SessionRegistry(ttl_s=3600, wall_ns=lambda: wall[0])
    s, t = reg.create("A", 0)
    assert reg.authenticate(t[Role.TRAINEE]) == (s, Role.TRAINEE)
    wall[0] += 3600 * 10**9 - 1
    reg.join(t[Role.TRAINEE], "t", 1)
    wall[0] += 1
    with pytest.raises(Unauthorized, match="expired"):
        reg.join(t[Role.TRAINEE], "t", 2)
    with pytest.raises(Unauthorized, match="expired"):
        reg.authenticate(t[Role.INSTRUCTOR])


def test_revoke_reissue_and_end(reg: SessionRegistry) -> None:
    s, t = reg.create("A", 0)
    tr = reg.join(t[Role.TRAINEE], "t", 1)
    obs = reg.join(t[Role.OBSERVER], "o", 1)
    assert reg.revoke_invitations(s.session_id, [Role.TRAINEE]) == [tr]  # who to disconnect
    with pytest.raises(Unauthorized):
        reg.join(t[Role.TRAINEE], "t", 2)
    new = reg.reissue(s.session_id, Role.TRAINEE)
    assert reg.join(new, "t2", 3).role is Role.TRAINEE
    assert reg.authenticate(t[Role.OBSERVER]) == (s, Role.OBSERVER)  # other roles untouched
    connected = reg.end(s.session_id)
    assert obs in connected and reg.sessions() == []
    with pytest.raises(Unauthorized, match="ended"):
        reg.join(t[Role.OBSERVER], "o", 4)
    assert reg.authenticate(t[Role.OBSERVER]) == (s, Role.OBSERVER)  # the recording stays open to it
    with pytest.raises(Unauthorized, match="ended"):
        reg.reissue(s.session_id, Role.TRAINEE)


def test_restore_keeps_the_links_of_a_restarted_site(reg: SessionRegistry) -> None:
    s, t = reg.create("A", 0)
    again = SessionRegistry()
    again.restore(s.session_id, s.name, s.created_ns, s.invitations(), ended=False)
    assert again.join(t[Role.TRAINEE], "t", 1).session_id == s.session_id


def test_tokens_do_not_cross_sessions(reg: SessionRegistry) -> None:
    a, _ta = reg.create("A", 1)
    b, tb = reg.create("B", 1)
    p = reg.join(tb[Role.TRAINEE], "bob", 2)
    assert p.session_id == b.session_id != a.session_id


def test_bad_names_refused(reg: SessionRegistry) -> None:
    with pytest.raises(ConfigError):
        reg.create("", 0)


def test_hand_off(reg: SessionRegistry) -> None:
    s, t = reg.create("A", 0)
    inst = reg.join(t[Role.INSTRUCTOR], "dr. i", 1)
    tr1 = reg.join(t[Role.TRAINEE], "t1", 1)
    tr2 = reg.join(t[Role.TRAINEE], "t2", 1)
    obs = reg.join(t[Role.OBSERVER], "o", 1)

    with pytest.raises(PermissionDenied):
        reg.check(tr1, Action.COMMAND)
    change = reg.grant(inst, tr1.participant_id, 2)
    assert change.holder == tr1.participant_id and s.controller == tr1.participant_id
    reg.check(tr1, Action.COMMAND)
    with pytest.raises(PermissionDenied):
        reg.check(tr2, Action.COMMAND)
    # Exactly one holder: granting to another takes it from the first.
    reg.grant(inst, tr2.participant_id, 3)
    with pytest.raises(PermissionDenied):
        reg.check(tr1, Action.COMMAND)
    reg.check(tr2, Action.COMMAND)
    # Trainees cannot hand control around; observers cannot receive it.
    with pytest.raises(PermissionDenied):
        reg.grant(tr2, tr1.participant_id, 4)
    with pytest.raises(PermissionDenied, match="observers cannot hold control"):
        reg.grant(inst, obs.participant_id, 4)
    # The instructor takes it, then revokes it.
    reg.take(inst, 5)
    reg.check(inst, Action.COMMAND)
    reg.revoke(inst, 6)
    assert s.controller is None
    with pytest.raises(PermissionDenied):
        reg.check(inst, Action.COMMAND)


def test_controller_leaving_drops_control(reg: SessionRegistry) -> None:
    s, t = reg.create("A", 0)
    inst = reg.join(t[Role.INSTRUCTOR], "i", 1)
    tr = reg.join(t[Role.TRAINEE], "t", 1)
    reg.grant(inst, tr.participant_id, 2)
    change = reg.leave(tr, 3)
    assert change is not None and change.holder is None and s.controller is None
    assert [p["id"] for p in s.public()["participants"]] == [inst.participant_id]  # type: ignore[attr-defined]
    with pytest.raises(PermissionDenied, match="not connected"):
        reg.grant(inst, tr.participant_id, 4)


def test_who_left_is_pruned_and_observers_are_capped(reg: SessionRegistry) -> None:
    """Issue 15, item 4: leave only marked a participant gone, so 300 join-then-close cycles grew the list to
    627 entries sent to everyone on every change. Who left is forgotten (the recording keeps them); observers
    beyond LISTED_OBSERVERS are counted, not listed."""
    from app.sessions.registry import LISTED_OBSERVERS

    s, t = reg.create("A", 0)
    inst = reg.join(t[Role.INSTRUCTOR], "i", 1)
    for i in range(300):
        reg.leave(reg.join(t[Role.OBSERVER], f"o{i}", 2 + i), 2 + i)
    assert list(s.participants) == [inst.participant_id]
    watchers = [reg.join(t[Role.OBSERVER], f"w{i}", 400) for i in range(LISTED_OBSERVERS + 30)]
    tr = reg.join(t[Role.TRAINEE], "t", 401)
    pub = s.public()
    listed = pub["participants"]
    assert isinstance(listed, list) and len(listed) == 2 + LISTED_OBSERVERS
    assert {inst.participant_id, tr.participant_id} <= {p["id"] for p in listed}
    assert pub["observers"] == len(watchers)
