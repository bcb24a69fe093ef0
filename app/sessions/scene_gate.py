"""Who may open a 3D view through the operation site's origin (``/3d/``): tickets and grants, no I/O.

The 3D views (the live scene and each 3D replay) are viser servers on 127.0.0.1 that
:mod:`app.operation_site.scene_proxy` puts behind the operation site's own port. A browser gets in like this:

1. the page, holding an invitation of a session, asks ``POST /api/3d/ticket`` (or ``.../replay3d`` for a
   replay) and receives a **ticket**: random, single-use, valid for :attr:`SceneGate.ticket_ttl_s` (60 s),
   bound to one *scope* (``"live"`` or ``"replay:<id>"``);
2. opening ``/3d/...?ticket=T`` redeems it for a **grant**: another random secret, set as an HttpOnly,
   SameSite=Strict cookie on that view's path only, valid for :attr:`SceneGate.grant_ttl_s`;
3. the page and viser's WebSocket are admitted only with a grant of their scope.

Tickets never leave the operation site's origin and are dead after first use or a minute, so a ticket in a
URL (history, a screenshot) is worthless; the grant itself never appears in a URL. The clock is injected.
"""

from __future__ import annotations

import re
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["LIVE", "SceneAccessDenied", "SceneGate", "replay_scope"]

LIVE = "live"
_SCOPE = re.compile(r"^(live|replay:[A-Za-z0-9_-]{1,64})$")


class SceneAccessDenied(PermissionError):
    """A ticket or grant that is unknown, used, expired or for another view."""


def replay_scope(replay_id: str) -> str:
    return f"replay:{replay_id}"


@dataclass(frozen=True, slots=True)
class _Entry:
    scope: str
    expires_s: float
    who: str  # session id (or "key" for the instructor key): for the log, never a secret


class SceneGate:
    """Issues tickets, redeems them for grants and checks grants. Thread-safe enough for one event loop
    plus FastAPI's thread pool: every mutation is a single dict operation."""

    def __init__(
        self,
        clock_s: Callable[[], float] = time.monotonic,
        ticket_ttl_s: float = 60.0,
        grant_ttl_s: float = 12 * 3600.0,
        max_entries: int = 10_000,
    ) -> None:
        self._clock = clock_s
        self.ticket_ttl_s = ticket_ttl_s
        self.grant_ttl_s = grant_ttl_s
        self._max = max_entries
        self._tickets: dict[str, _Entry] = {}
        self._grants: dict[str, _Entry] = {}

    def issue_ticket(self, scope: str, who: str) -> str:
        """A new single-use ticket for ``scope``. Raises ValueError for a malformed scope."""
        if not _SCOPE.match(scope):
            raise ValueError(f"not a 3D view scope: {scope!r}")
        self._prune()
        ticket = secrets.token_urlsafe(24)
        self._tickets[ticket] = _Entry(scope, self._clock() + self.ticket_ttl_s, who)
        return ticket

    def redeem(self, ticket: str, scope: str) -> str:
        """Exchange a ticket of ``scope`` for a grant (the ticket dies either way, even for a wrong scope).
        Raises :class:`SceneAccessDenied` with the reason."""
        entry = self._tickets.pop(ticket, None)
        if entry is None:
            raise SceneAccessDenied("unknown or already used 3D ticket: open the 3D view from your session page")
        if entry.expires_s < self._clock():
            raise SceneAccessDenied("3D ticket expired (they last a minute): open the 3D view again")
        if entry.scope != scope:
            raise SceneAccessDenied("this 3D ticket is for another view")
        grant = secrets.token_urlsafe(32)
        self._grants[grant] = _Entry(scope, self._clock() + self.grant_ttl_s, entry.who)
        return grant

    def admits(self, grant: str | None, scope: str) -> bool:
        """True when ``grant`` is a live grant of ``scope``."""
        if not grant:
            return False
        entry = self._grants.get(grant)
        if entry is None:
            return False
        if entry.expires_s < self._clock():
            self._grants.pop(grant, None)
            return False
        return entry.scope == scope

    def revoke_scope(self, scope: str) -> None:
        """Forget every ticket and grant of ``scope`` (a replay that stopped)."""
        for table in (self._tickets, self._grants):
            for k in [k for k, e in table.items() if e.scope == scope]:
                table.pop(k, None)

    def revoke_session(self, session_id: str, roles: set[str] | None = None) -> int:
        """Forget the tickets and grants a session's invitations got (of ``roles`` only, or all of them and its
        replays' when None): a revoked link or an ended session must not keep its 3D view. Returns how many
        went; open 3D sockets of a forgotten grant are closed by the proxy's next check (:meth:`admits`)."""

        def hit(who: str) -> bool:
            sid, _, role = who.partition("/")
            return sid == session_id and (roles is None or role in roles)

        n = 0
        for table in (self._tickets, self._grants):
            for k in [k for k, e in table.items() if hit(e.who)]:
                table.pop(k, None)
                n += 1
        return n

    def _prune(self) -> None:
        now = self._clock()
        for table in (self._tickets, self._grants):
            for k in [k for k, e in table.items() if e.expires_s < now]:
                table.pop(k, None)
            while len(table) >= self._max:  # bounded: the oldest go first (dicts keep insertion order)
                table.pop(next(iter(table)))
