"""HTTP routes of training sessions, mounted by the operation site.

- ``POST /api/sessions`` (instructor key) — create a session; returns its invitation links.
- ``GET /api/sessions`` (instructor key) — sessions with who is connected and who has control.
- ``POST /api/sessions/{session_id}/revoke`` ``{"roles": [...]}`` (the key, or an instructor invitation of that
  session) — those roles' invitations stop working (default: all) and their holders are disconnected.
- ``POST /api/sessions/{session_id}/invitations`` ``{"role": ...}`` (same) — a new link for a role.
- ``POST /api/sessions/{session_id}/end`` (same) — end the session: everyone is disconnected and nobody may join;
  its invitations still open the recording until they expire. Invitations expire ``invitation_ttl_s`` after
  they were issued (``telecath operation-site --invitation-ttl-h``).
- ``GET /api/recordings/{session_id}`` (an invitation token of that session, or the instructor key) — the
  recording for the replay page: telemetry rows, events, the chart and the trainee metrics; the full export
  (every command with whether it was accepted) only for the session's instructors and the key
  (docs/sessions.md, "Roles").
- ``GET /api/recordings/{session_id}/export.csv`` (instructor token of that session, or the key); likewise
  ``export.parquet`` and ``export.mcap`` (for Foxglove, docs/foxglove.md; ``?mesh=false`` leaves the phantom
  mesh out), built in a temporary file and sent as a download.
- ``POST /api/recordings/{session_id}/replay3d`` (any invitation token of that session, or the key) — starts a
  3D replay of the recording on its own loopback viser port (:mod:`app.recording.replay`) and returns ``{"url": ...}``:
  with a ``scene_gate``, ``/3d/replay/<id>/?ticket=...`` on the operation site's own origin
  (:mod:`app.operation_site.scene_proxy`), else viser's own URL.
  At most ``replays.max_alive`` replays live at once (newest wins); they stop when idle and all stop with the
  router's lifespan, i.e. when the operation site stops (FastAPI merges an included router's lifespan into
  the app's).

Every call carries ``Authorization: Bearer <secret>``; secrets are never accepted in the query string, so they
never land in an access log.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import tempfile
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import APIRouter, Header, HTTPException, Request
from fastapi.responses import PlainTextResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from app.errors import InputFileError, PhantomError
from app.protocol.messages import PlainText
from app.recording.export import export_csv, export_json, export_mcap, export_parquet
from app.recording.recorder import open_recording
from app.sessions.registry import Participant, Unauthorized
from app.sessions.roles import Role
from app.sessions.service import SessionService

if TYPE_CHECKING:
    from app.recording.replay import ReplayRegistry
    from app.sessions.scene_gate import SceneGate

__all__ = ["make_router"]

_BINARY_EXPORTS = {"mcap": "application/octet-stream", "parquet": "application/vnd.apache.parquet"}


class CreateSession(BaseModel):
    name: PlainText = Field(min_length=1, max_length=100)  # one line: no control characters (log injection)


class RevokeInvitations(BaseModel):
    model_config = ConfigDict(extra="forbid")
    roles: list[Role] = Field(default_factory=lambda: list(Role), min_length=1, max_length=3)


class Reissue(BaseModel):
    model_config = ConfigDict(extra="forbid")
    role: Role


def _expiry(session: Any) -> dict[str, str]:
    return {
        r.value: datetime.fromtimestamp(ns / 1e9, tz=UTC).isoformat(timespec="seconds")
        for r, ns in session.expires_unix_ns.items()
    }


def _bearer(authorization: str | None) -> str:
    if not authorization or not authorization.startswith("Bearer "):
        raise HTTPException(401, "send 'Authorization: Bearer <instructor key or invitation token>'")
    return authorization[7:].strip()


def make_router(
    service: SessionService,
    instructor_key: str,
    clock_ns: Callable[[], int],
    replays: ReplayRegistry | None = None,
    scene_gate: SceneGate | None = None,
    disconnect: Callable[[Iterable[Participant], str], Awaitable[int]] | None = None,
    public_url: str | None = None,
) -> APIRouter:
    """The routes. ``replays`` keeps the 3D replays (default: a new registry, stopped with the app);
    ``disconnect(participants, reason)`` closes the sockets of revoked or ended participants. Links are on
    ``public_url``, or else on the address the request came to (its Host, which TrustedHostMiddleware checked):
    a site started on port 0 would otherwise hand out ``http://HOST:0/`` links."""
    from app.recording.replay import NoSceneData, ReplayRegistry  # viser: only for the sites that serve this

    registry = replays if replays is not None else ReplayRegistry()

    @contextlib.asynccontextmanager
    async def lifespan(_app: Any) -> AsyncIterator[None]:
        try:
            yield
        finally:
            await asyncio.to_thread(registry.stop_all)

    router = APIRouter(lifespan=lifespan)

    def is_key(secret: str) -> bool:
        return hmac.compare_digest(secret.encode(), instructor_key.encode())

    def require_key(authorization: str | None) -> None:
        if not is_key(_bearer(authorization)):
            raise HTTPException(403, "wrong instructor key (printed by the operation site at start)")

    def require_session(
        authorization: str | None, session_id: str, roles: set[Role], what: str = "that recording"
    ) -> Role:
        """The role the bearer has in the session (the key counts as an instructor), or raise 401/403."""
        secret = _bearer(authorization)
        if is_key(secret):
            return Role.INSTRUCTOR
        try:
            session, role = service.registry.authenticate(secret)
        except Unauthorized as exc:
            raise HTTPException(403, str(exc)) from exc
        if session.session_id != session_id:
            raise HTTPException(403, f"this invitation is for another session; it does not give access to {what}")
        if role not in roles:
            allowed = " or ".join(sorted(r.value for r in roles))
            raise HTTPException(403, f"a {role.value} invitation does not give access to {what} ({allowed} only)")
        return role

    def base_of(request: Request) -> str:
        return public_url or str(request.base_url)

    @router.post("/api/sessions")
    def create(
        body: CreateSession, request: Request, authorization: Annotated[str | None, Header()] = None
    ) -> dict[str, Any]:
        require_key(authorization)
        session, links = service.create(body.name, clock_ns(), base_url=base_of(request))
        return {"session_id": session.session_id, "name": session.name, "links": links, "expires": _expiry(session)}

    def _session(session_id: str) -> Any:
        try:
            return service.registry.get(session_id)
        except Unauthorized as exc:
            raise HTTPException(404, str(exc)) from exc

    async def _disconnect(gone: list[Participant], reason: str) -> int:
        return await disconnect(gone, reason) if disconnect is not None else 0

    # Async routes: they change the registry, which lives on the event loop.
    @router.post("/api/sessions/{session_id}/revoke")
    async def revoke(
        session_id: str, body: RevokeInvitations, authorization: Annotated[str | None, Header()] = None
    ) -> dict[str, Any]:
        require_session(authorization, session_id, {Role.INSTRUCTOR}, "revoking its links")
        _session(session_id)
        roles = set(body.roles)
        gone = service.revoke_invitations(session_id, roles, clock_ns())
        if scene_gate is not None:  # their 3D view too (app/sessions/scene_gate.py)
            scene_gate.revoke_session(session_id, {r.value for r in roles})
        n = await _disconnect(gone, "your invitation was revoked by the instructor")
        return {"session_id": session_id, "revoked": sorted(r.value for r in roles), "disconnected": n}

    @router.post("/api/sessions/{session_id}/invitations")
    async def reissue(
        session_id: str, body: Reissue, request: Request, authorization: Annotated[str | None, Header()] = None
    ) -> dict[str, Any]:
        require_session(authorization, session_id, {Role.INSTRUCTOR}, "new links")
        _session(session_id)
        try:
            link = service.reissue(session_id, body.role, clock_ns(), base_url=base_of(request))
        except Unauthorized as exc:
            raise HTTPException(409, str(exc)) from exc
        return {
            "session_id": session_id,
            "role": body.role.value,
            "link": link,
            "expires": _expiry(_session(session_id))[body.role.value],
        }

    @router.post("/api/sessions/{session_id}/end")
    async def end(session_id: str, authorization: Annotated[str | None, Header()] = None) -> dict[str, Any]:
        require_session(authorization, session_id, {Role.INSTRUCTOR}, "ending the session")
        _session(session_id)
        gone = service.end(session_id, clock_ns())
        if scene_gate is not None:
            scene_gate.revoke_session(session_id)
        n = await _disconnect(gone, "the instructor ended the session")
        return {"session_id": session_id, "ended": True, "disconnected": n}

    @router.get("/api/sessions")
    def sessions(authorization: Annotated[str | None, Header()] = None) -> list[dict[str, Any]]:
        require_key(authorization)
        return [service.state(s).state for s in service.registry.sessions()]

    def _db() -> Any:
        if service.recorder is None:
            raise HTTPException(404, "this operation site is not recording (start it with --db PATH)")
        try:
            return open_recording(service.recorder.path)
        except InputFileError as exc:
            raise HTTPException(404, str(exc)) from exc

    @router.get("/api/recordings/{session_id}")
    def recording(session_id: str, authorization: Annotated[str | None, Header()] = None) -> dict[str, Any]:
        role = require_session(authorization, session_id, set(Role))
        db = _db()
        try:
            doc = export_json(db, session_id)
            if role is not Role.INSTRUCTOR:  # the export (every command) is for instructors only
                del doc["commands"]
            return doc
        except InputFileError as exc:
            raise HTTPException(404, str(exc)) from exc
        finally:
            db.close()

    @router.get("/api/recordings/{session_id}/export.csv", response_class=PlainTextResponse)
    def export(session_id: str, authorization: Annotated[str | None, Header()] = None) -> str:
        require_session(authorization, session_id, {Role.INSTRUCTOR})
        db = _db()
        try:
            return export_csv(db, session_id)
        except InputFileError as exc:
            raise HTTPException(404, str(exc)) from exc
        finally:
            db.close()

    @router.get("/api/recordings/{session_id}/export.{fmt}")
    def export_file(
        session_id: str, fmt: str, mesh: bool = True, authorization: Annotated[str | None, Header()] = None
    ) -> Response:
        if fmt not in _BINARY_EXPORTS:
            raise HTTPException(404, f"no export format {fmt!r}; use csv, parquet or mcap")
        require_session(authorization, session_id, {Role.INSTRUCTOR})
        db = _db()
        try:
            with tempfile.TemporaryDirectory(prefix="telecath-export-") as d:
                out = Path(d) / f"{session_id}.{fmt}"
                if fmt == "mcap":
                    export_mcap(db, session_id, out, mesh=mesh)
                else:
                    export_parquet(db, session_id, out)
                data = out.read_bytes()
        except InputFileError as exc:
            raise HTTPException(404, str(exc)) from exc
        finally:
            db.close()
        return Response(
            data,
            media_type=_BINARY_EXPORTS[fmt],
            headers={"Content-Disposition": f'attachment; filename="telecath-{session_id}.{fmt}"'},
        )

    @router.post("/api/recordings/{session_id}/replay3d")
    def replay3d(session_id: str, authorization: Annotated[str | None, Header()] = None) -> dict[str, Any]:
        require_session(authorization, session_id, set(Role))
        if service.recorder is None:
            raise HTTPException(404, "this operation site is not recording (start it with --db PATH)")
        try:
            replay = registry.open(service.recorder.path, session_id)  # blocking ~1 s: FastAPI's thread pool
        except (NoSceneData, PhantomError) as exc:
            raise HTTPException(409, str(exc)) from exc
        except InputFileError as exc:
            raise HTTPException(404, str(exc)) from exc
        rec = replay.recording
        url = replay.url
        if scene_gate is not None:
            from app.sessions.scene_gate import replay_scope

            ticket = scene_gate.issue_ticket(replay_scope(replay.replay_id), session_id)
            url = f"/3d/replay/{replay.replay_id}/?ticket={ticket}"
        return {
            "url": url,
            "session_id": session_id,
            "frames": len(rec.frames),
            "duration_s": rec.duration_ns / 1e9,
        }

    return router
