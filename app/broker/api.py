"""The operation site's broker routes (instructors only): who holds the rig, and the hand-off.

``GET /api/broker`` the lease as this site sees it; ``POST /api/broker/offer`` ``{"to": SITE}`` offers the rig
(this site must hold it); ``POST /api/broker/accept`` takes a rig offered to this site (the surgery site stops
and disarms the manipulator first; the new holder arms it again); ``POST /api/broker/release`` gives it up.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Header, HTTPException
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from app.sessions.roles import Role

__all__ = ["broker_router"]


class OfferBody(BaseModel):
    to: str


def broker_router(site: Any, bearer_role: Callable[[Any, str | None], Role]) -> APIRouter:
    """The instructor's hand-off routes; ``bearer_role`` is the operation site's own check of an
    ``Authorization`` header (passed in, so this module needs nothing from the site's server)."""

    router = APIRouter()

    def instructor(authorization: str | None) -> None:
        if bearer_role(site, authorization) is not Role.INSTRUCTOR:
            raise HTTPException(403, "the rig's hand-off is for instructors")

    @router.get("/api/broker")
    async def status(authorization: Annotated[str | None, Header()] = None) -> JSONResponse:
        instructor(authorization)
        return JSONResponse(site.link.lease_status())

    @router.post("/api/broker/offer")
    async def offer(body: OfferBody, authorization: Annotated[str | None, Header()] = None) -> JSONResponse:
        instructor(authorization)
        try:
            await site.link.offer(body.to)
        except ValueError as exc:
            raise HTTPException(409, str(exc)) from exc
        return JSONResponse(site.link.lease_status())

    @router.post("/api/broker/accept")
    async def accept(authorization: Annotated[str | None, Header()] = None) -> JSONResponse:
        instructor(authorization)
        if not await site.link.accept():
            raise HTTPException(409, "the rig was not offered to this site (or another site took it first)")
        return JSONResponse(site.link.lease_status())

    @router.post("/api/broker/release")
    async def release(authorization: Annotated[str | None, Header()] = None) -> JSONResponse:
        instructor(authorization)
        try:
            await site.link.release()
        except ValueError as exc:
            raise HTTPException(409, str(exc)) from exc
        return JSONResponse(site.link.lease_status())

    return router
