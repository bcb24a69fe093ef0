"""The 3D views through the operation site's own origin: ``/3d/`` (live) and ``/3d/replay/<id>/`` (replays).

viser runs its own server (own thread, own loop, no ASGI app to mount) on 127.0.0.1; remote browsers never
reach that port. This thin adapter puts it behind the operation site's port, so one origin, one login (a
session's invitation) and, with ``--tls-cert``, one certificate cover the chart and the 3D view:

- ``POST /api/3d/ticket`` (``Authorization: Bearer <invitation or instructor key>``) → ``{"url":
  "/3d/?ticket=..."}``: a single-use ticket of a minute (:mod:`app.sessions.scene_gate`);
- ``GET /3d/?ticket=T`` redeems it: an HttpOnly, SameSite=Strict grant cookie on the view's path, then a
  303 to the clean ``/3d/`` (no secret stays in the address bar);
- ``GET /3d/...`` with the grant: viser's client page, fetched from viser with **httpx** (bytes passed as
  they are, gzip included), with ``frame-ancestors 'self'`` so only this origin may frame it;
- ``WS /3d`` with the grant and an allowed ``Origin``: viser's client connects to the page URL without the
  trailing "/" (subprotocol ``viser-v<version>``); the socket is relayed to viser's with the **websockets**
  client, both ways, message for message, the subprotocol passed through. viser itself sees a local client.

Without a valid grant the page answers 401/403 with a short explanation and the socket's handshake is
refused (403). The same for each replay, on its own path and cookie. Hand-written: only the routing and the
relay loop; HTTP and WebSocket protocol work is httpx's, websockets' and Starlette's.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import html
import logging
from collections.abc import AsyncIterator, Callable
from typing import Any

import httpx
from fastapi import APIRouter, Header, HTTPException, Request, WebSocket
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from app.sessions.registry import SessionRegistry, Unauthorized
from app.sessions.scene_gate import LIVE, SceneAccessDenied, SceneGate, replay_scope

__all__ = ["cookie_name", "scene_router"]

log = logging.getLogger(__name__)

CLOSE_POLICY = 1008
CLOSE_TRY_AGAIN = 1013
_FRAME_HEADERS = {
    "Content-Security-Policy": "frame-ancestors 'self'",  # the chart page may frame it; other sites may not
    "X-Frame-Options": "SAMEORIGIN",
    "Referrer-Policy": "no-referrer",
}
_PASS_HEADERS = ("content-type", "content-encoding")
# Close codes a peer may not send itself (RFC 6455 7.4.1): relay them as "internal error".
_RESERVED_CLOSE = (1005, 1006, 1015)

Resolve = Callable[[str], "int | None"]


def cookie_name(scope: str) -> str:
    return "telecath_3d" if scope == LIVE else f"telecath_3d_{scope.split(':', 1)[1]}"


def cookie_path(scope: str) -> str:
    return "/3d" if scope == LIVE else f"/3d/replay/{scope.split(':', 1)[1]}"


def _page(status: int, title: str, detail: str) -> HTMLResponse:
    body = (
        "<!doctype html><meta charset=utf-8><title>telecath 3D</title>"
        "<body style='font:15px system-ui;background:#0e141b;color:#dce6ee;padding:2rem'>"
        f"<h1 style='font-size:1.1rem'>{html.escape(title)}</h1><p>{html.escape(detail)}</p>"
    )
    return HTMLResponse(body, status_code=status, headers=_FRAME_HEADERS)


def scene_router(
    gate: SceneGate,
    resolve: Resolve,
    registry: SessionRegistry,
    instructor_key: str,
    origin_ok: Callable[[WebSocket], bool],
) -> APIRouter:
    """The routes above. ``resolve(scope)`` is the viser port of a view (None: not running);
    ``origin_ok(ws)`` the site's Origin check of browser sockets."""
    clients: list[httpx.AsyncClient] = []

    @contextlib.asynccontextmanager
    async def lifespan(_app: Any) -> AsyncIterator[None]:
        try:
            yield
        finally:
            for c in clients:
                await c.aclose()
            clients.clear()

    router = APIRouter(lifespan=lifespan)

    def http() -> httpx.AsyncClient:
        if not clients:  # made on first use, on the serving loop (httpx clients belong to one loop)
            clients.append(httpx.AsyncClient(timeout=httpx.Timeout(10.0), trust_env=False))
        return clients[0]

    @router.post("/api/3d/ticket")
    def ticket(authorization: str | None = Header(default=None)) -> dict[str, Any]:
        if not authorization or not authorization.startswith("Bearer "):
            raise HTTPException(401, "send 'Authorization: Bearer <invitation token or instructor key>'")
        secret = authorization[7:].strip()
        if hmac.compare_digest(secret.encode(), instructor_key.encode()):
            who = "instructor key"
        else:
            try:
                session, role = registry.authenticate(secret)
            except Unauthorized as exc:
                raise HTTPException(403, str(exc)) from exc
            who = f"{session.session_id}/{role.value}"
        return {"url": f"/3d/?ticket={gate.issue_ticket(LIVE, who)}", "expires_in_s": gate.ticket_ttl_s}

    async def page(request: Request, scope: str, path: str) -> Response:
        ticket = request.query_params.get("ticket")
        if ticket is not None:
            try:
                grant = gate.redeem(ticket, scope)
            except SceneAccessDenied as exc:
                return _page(403, "3D view: ticket refused", str(exc))
            resp = RedirectResponse(request.url.path, status_code=303, headers=_FRAME_HEADERS)
            resp.set_cookie(
                cookie_name(scope),
                grant,
                max_age=int(gate.grant_ttl_s),
                path=cookie_path(scope),
                httponly=True,
                samesite="strict",
                secure=request.url.scheme == "https",
            )
            return resp
        if not gate.admits(request.cookies.get(cookie_name(scope)), scope):
            return _page(401, "3D view: not admitted", "Open the 3D view from your session page (invitation link).")
        if request.url.query:  # e.g. viser's ?websocket= override: never let a link point the client elsewhere
            return RedirectResponse(request.url.path, status_code=303, headers=_FRAME_HEADERS)
        port = resolve(scope)
        if port is None:
            return _page(503, "3D view not running", "This view has stopped (or the site runs with --no-3d).")
        headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
        try:
            async with http().stream("GET", f"http://127.0.0.1:{port}/{path}", headers=headers) as up:
                body = b"".join([chunk async for chunk in up.aiter_raw()])  # as sent: gzip stays gzip
                out = {k: v for k, v in up.headers.items() if k.lower() in _PASS_HEADERS}
                return Response(body, status_code=up.status_code, headers={**out, **_FRAME_HEADERS})
        except httpx.HTTPError as exc:
            log.warning("3D view %s: viser on port %d did not answer: %s", scope, port, exc)
            return _page(502, "3D view unreachable", "The 3D view did not answer; try again in a moment.")

    async def socket(ws: WebSocket, scope: str) -> None:
        if not origin_ok(ws):
            log.warning("3D view %s: refused a socket from origin %r", scope, ws.headers.get("origin"))
            await ws.close(code=CLOSE_POLICY)
            return
        if not gate.admits(ws.cookies.get(cookie_name(scope)), scope):
            await ws.close(code=CLOSE_POLICY)  # before accept: the handshake is refused (HTTP 403)
            return
        port = resolve(scope)
        if port is None:
            await ws.close(code=CLOSE_TRY_AGAIN)
            return
        offered = list(ws.scope.get("subprotocols") or [])
        try:
            upstream = await connect(
                f"ws://127.0.0.1:{port}/",
                subprotocols=offered or None,
                compression=None,
                max_size=None,
                open_timeout=10,
            )
        except (OSError, InvalidHandshake, TimeoutError) as exc:
            log.warning("3D view %s: cannot reach viser on port %d: %s", scope, port, exc)
            await ws.close(code=CLOSE_TRY_AGAIN)
            return
        grant = ws.cookies.get(cookie_name(scope))
        async with upstream:
            await ws.accept(subprotocol=upstream.subprotocol)
            await _relay(ws, upstream, lambda: gate.admits(grant, scope))

    @router.get("/3d")
    async def live_bare(request: Request) -> RedirectResponse:
        query = f"?{request.url.query}" if request.url.query else ""
        return RedirectResponse(f"/3d/{query}", status_code=307)

    @router.get("/3d/replay/{replay_id}/{path:path}")
    async def replay_page(request: Request, replay_id: str, path: str) -> Response:
        return await page(request, replay_scope(replay_id), path)

    @router.websocket("/3d/replay/{replay_id}")
    async def replay_socket(ws: WebSocket, replay_id: str) -> None:
        await socket(ws, replay_scope(replay_id))

    @router.get("/3d/{path:path}")
    async def live_page(request: Request, path: str) -> Response:
        return await page(request, LIVE, path)

    @router.websocket("/3d")
    async def live_socket(ws: WebSocket) -> None:
        await socket(ws, LIVE)

    return router


#: How often an open 3D socket checks that its grant still stands (a revoked link, an ended session).
ADMISSION_CHECK_S = 0.5


async def _relay(ws: WebSocket, upstream: ClientConnection, admitted: Callable[[], bool]) -> None:
    """Both directions until either side closes; the other side is then closed with the same code. When
    ``admitted()`` turns false (the grant was revoked or expired) both sides are closed, the browser's with 1008."""

    async def watch() -> None:
        while admitted():
            await asyncio.sleep(ADMISSION_CHECK_S)
        with contextlib.suppress(Exception):
            await ws.close(code=CLOSE_POLICY, reason="3D access revoked: open the 3D view from a valid invitation")
        with contextlib.suppress(Exception):
            await upstream.close()

    async def down() -> None:
        try:
            async for m in upstream:
                if isinstance(m, bytes):
                    await ws.send_bytes(m)
                else:
                    await ws.send_text(m)
        except ConnectionClosed:
            pass
        code = upstream.close_code or 1000
        with contextlib.suppress(Exception):
            await ws.close(code=1011 if code in _RESERVED_CLOSE else code, reason=(upstream.close_reason or "")[:120])

    async def up() -> None:
        try:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                data = msg.get("bytes")
                await upstream.send(data if data is not None else msg.get("text") or "")
        except (WebSocketDisconnect, ConnectionClosed, RuntimeError):
            pass
        with contextlib.suppress(Exception):
            await upstream.close()

    tasks = [asyncio.create_task(down()), asyncio.create_task(up()), asyncio.create_task(watch())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
