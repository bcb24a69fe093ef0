"""Sessions, invitations and the control token (pure: time and randomness are passed in or injectable).

An instructor creates a session and gets one invitation token per role. Tokens are 256-bit random
(``secrets.token_urlsafe(32)``); the registry keeps only their SHA-256 and compares in constant time, so a
leaked database or log line does not leak a working token. Invitation links carry the token in the URL
*fragment* (``/#join=...``), which browsers never send to the server, so it never reaches an access log.

Invitations expire (``ttl_s`` after they were issued, on the *wall* clock so that an expiry survives a
restart; default :data:`DEFAULT_INVITATION_TTL_S`), can be revoked one role at a time, and a session can be
ended: nobody joins an ended session, but its invitations still open its recording until they expire. The
operation site keeps the digests and expiries in its SQLite file (:meth:`restore` reads them back), so links
work across a restart.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from app.errors import ConfigError
from app.protocol.messages import check_plain_text
from app.sessions.roles import Action, PermissionDenied, Role, check

__all__ = [
    "DEFAULT_INVITATION_TTL_S",
    "LISTED_OBSERVERS",
    "ControlChange",
    "Invitation",
    "Participant",
    "Session",
    "SessionRegistry",
    "Unauthorized",
    "token_digest",
]

DEFAULT_INVITATION_TTL_S = 24 * 3600.0  # a day: a class, a re-run the next morning

LISTED_OBSERVERS = 20  # observers named in a session's state; the rest are only counted


class Unauthorized(PermissionDenied):
    """The token is unknown, or belongs to another session."""

    code = "unauthorized"


def token_digest(token: str) -> bytes:
    return hashlib.sha256(token.encode("utf-8")).digest()


_digest = token_digest


@dataclass(frozen=True, slots=True)
class Invitation:
    """What is kept of one role's invitation: the SHA-256 of its token and when it expires (UNIX ns)."""

    digest: bytes
    expires_unix_ns: int


@dataclass(frozen=True, slots=True)
class Participant:
    participant_id: str
    session_id: str
    name: str
    role: Role
    joined_ns: int
    connected: bool = True


@dataclass(frozen=True, slots=True)
class ControlChange:
    """A hand-off, as recorded and shown to everyone."""

    session_id: str
    t_ns: int
    by: str  # participant id of who did it
    holder: str | None  # new holder's participant id, None when revoked
    action: Action


@dataclass(slots=True)
class Session:
    session_id: str
    name: str
    created_ns: int
    token_digests: dict[Role, bytes]
    participants: dict[str, Participant] = field(default_factory=dict)
    controller: str | None = None
    expires_unix_ns: dict[Role, int] = field(default_factory=dict)  # per role; absent = never (tests' sessions)
    ended: bool = False

    def invitations(self) -> dict[Role, Invitation]:
        return {r: Invitation(d, self.expires_unix_ns.get(r, 2**63 - 1)) for r, d in self.token_digests.items()}

    def public(self) -> dict[str, object]:
        """What every participant may see: who is here and who has control (no tokens). Instructors and
        trainees are always listed; observers up to :data:`LISTED_OBSERVERS` (``observers`` counts them all),
        so the message stays small however many watch."""
        listed = [p for p in self.participants.values() if p.role is not Role.OBSERVER]
        observers = [p for p in self.participants.values() if p.role is Role.OBSERVER]
        listed += observers[:LISTED_OBSERVERS]
        return {
            "session_id": self.session_id,
            "name": self.name,
            "controller": self.controller,
            "participants": [
                {"id": p.participant_id, "name": p.name, "role": p.role.value, "connected": p.connected} for p in listed
            ],
            "observers": len(observers),
        }


class SessionRegistry:
    """All sessions of one operation site. Not thread-safe: call it from the site's event loop."""

    def __init__(
        self,
        token_factory: Callable[[], str] | None = None,
        *,
        ttl_s: float = DEFAULT_INVITATION_TTL_S,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._new_token = token_factory or (lambda: secrets.token_urlsafe(32))
        self._sessions: dict[str, Session] = {}
        self.ttl_s = ttl_s
        self.wall_ns = wall_ns

    # -- sessions -------------------------------------------------------------------------------------------
    def create(self, name: str, now_ns: int, session_id: str | None = None) -> tuple[Session, dict[Role, str]]:
        """Create a session; returns it and the invitation token of each role (shown once, never stored)."""
        if not name or len(name) > 100:
            raise ConfigError("a session needs a name of 1 to 100 characters")
        try:
            check_plain_text(name)
        except ValueError as exc:
            raise ConfigError(f"session name: {exc}") from exc
        sid = session_id or secrets.token_hex(4)
        if sid in self._sessions:
            raise ConfigError(f"session {sid!r} exists already")
        tokens = {role: self._new_token() for role in Role}
        expires = self.wall_ns() + round(self.ttl_s * 1e9)
        self._sessions[sid] = Session(
            sid, name, now_ns, {r: _digest(t) for r, t in tokens.items()}, expires_unix_ns=dict.fromkeys(Role, expires)
        )
        return self._sessions[sid], tokens

    def restore(
        self, session_id: str, name: str, created_ns: int, invitations: dict[Role, Invitation], ended: bool
    ) -> Session:
        """Put back a session kept in the database (after a restart): its invitations still work until they
        expire; nobody is connected and nobody holds control."""
        s = Session(
            session_id,
            name,
            created_ns,
            {r: i.digest for r, i in invitations.items()},
            expires_unix_ns={r: i.expires_unix_ns for r, i in invitations.items()},
            ended=ended,
        )
        self._sessions[session_id] = s
        return s

    def sessions(self) -> list[Session]:
        """The live sessions (not ended)."""
        return [s for s in self._sessions.values() if not s.ended]

    def reissue(self, session_id: str, role: Role) -> str:
        """A new invitation for ``role`` (the old one stops working); returns its token."""
        s = self.get(session_id)
        if s.ended:
            raise Unauthorized(f"session {session_id!r} has ended; create a new one")
        token = self._new_token()
        s.token_digests[role] = _digest(token)
        s.expires_unix_ns[role] = self.wall_ns() + round(self.ttl_s * 1e9)
        return token

    def revoke_invitations(self, session_id: str, roles: Iterable[Role]) -> list[Participant]:
        """Make the invitations of ``roles`` stop working; returns who is connected with them (to disconnect)."""
        s = self.get(session_id)
        roles = set(roles)
        for r in roles:
            s.token_digests.pop(r, None)
            s.expires_unix_ns.pop(r, None)
        return [p for p in s.participants.values() if p.connected and p.role in roles]

    def end(self, session_id: str) -> list[Participant]:
        """End a session: nobody may join it any more (its invitations still open the recording until they
        expire). Returns who is connected (to disconnect)."""
        s = self.get(session_id)
        s.ended = True
        return [p for p in s.participants.values() if p.connected]

    def get(self, session_id: str) -> Session:
        try:
            return self._sessions[session_id]
        except KeyError:
            raise Unauthorized(f"no session {session_id!r}") from None

    def authenticate(self, token: str, *, live: bool = False) -> tuple[Session, Role]:
        """Find the session and role an invitation token belongs to, or raise :class:`Unauthorized`. ``live``:
        for what acts on the running site (the dashboard, the link, the views), where an ended session's
        invitation no longer counts; its recording stays open to it (``live=False``) until it expires."""
        d = _digest(token)
        for s in self._sessions.values():
            for role, digest in s.token_digests.items():
                if hmac.compare_digest(d, digest):
                    if self.wall_ns() >= s.expires_unix_ns.get(role, 2**63 - 1):
                        raise Unauthorized("this invitation has expired; ask the instructor for a new link")
                    if live and s.ended:
                        raise Unauthorized(
                            f"session {s.session_id!r} has ended: its links open only its recording (/replay.html)"
                        )
                    return s, role
        raise Unauthorized("unknown or expired invitation token (or revoked); ask the instructor for a new link")

    # -- participants ---------------------------------------------------------------------------------------
    def join(self, token: str, name: str, now_ns: int) -> Participant:
        session, role = self.authenticate(token)
        if session.ended:
            raise Unauthorized(f"session {session.session_id!r} has ended; its recording can still be replayed")
        pid = secrets.token_hex(6)
        p = Participant(pid, session.session_id, (name or role.value)[:40], role, now_ns)
        session.participants[pid] = p
        return p

    def leave(self, participant: Participant, now_ns: int) -> ControlChange | None:
        """Forget a participant who left (the recording keeps their join and leave; live state only holds who
        is here). If they held control, control falls back to nobody (motion stops)."""
        s = self.get(participant.session_id)
        s.participants.pop(participant.participant_id, None)
        if s.controller == participant.participant_id:
            s.controller = None
            return ControlChange(s.session_id, now_ns, participant.participant_id, None, Action.REVOKE_CONTROL)
        return None

    def has_control(self, participant: Participant) -> bool:
        return self.get(participant.session_id).controller == participant.participant_id

    def check(self, participant: Participant, action: Action) -> None:
        """Raise :class:`PermissionDenied` unless ``participant`` may do ``action`` now."""
        check(participant.role, action, self.has_control(participant))

    # -- control hand-off -----------------------------------------------------------------------------------
    def grant(self, by: Participant, to_id: str, now_ns: int) -> ControlChange:
        self.check(by, Action.GRANT_CONTROL)
        s = self.get(by.session_id)
        target = s.participants.get(to_id)
        if target is None or not target.connected:
            raise PermissionDenied(f"participant {to_id!r} is not connected to this session")
        if target.role is Role.OBSERVER:
            raise PermissionDenied("observers cannot hold control; invite them as trainees")
        s.controller = to_id
        return ControlChange(s.session_id, now_ns, by.participant_id, to_id, Action.GRANT_CONTROL)

    def take(self, by: Participant, now_ns: int) -> ControlChange:
        self.check(by, Action.TAKE_CONTROL)
        s = self.get(by.session_id)
        s.controller = by.participant_id
        return ControlChange(s.session_id, now_ns, by.participant_id, by.participant_id, Action.TAKE_CONTROL)

    def revoke(self, by: Participant, now_ns: int) -> ControlChange:
        self.check(by, Action.REVOKE_CONTROL)
        s = self.get(by.session_id)
        s.controller = None
        return ControlChange(s.session_id, now_ns, by.participant_id, None, Action.REVOKE_CONTROL)
