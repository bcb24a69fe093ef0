"""Extension points of the operation site: what the 3D scene, the OpenIGTLink bridge, the recorder and the
delay dashboard plug into, so that each is written without touching the others.

The surgery site's ports (frame sources, trackers, manipulators, worlds) are in :mod:`app.interfaces`; the
session recorder's is :class:`app.sessions.service.SessionRecorder`.

The operation site owns one :class:`SiteContext` and calls each component's ``start``/``stop`` with it.
Telemetry reaches subscribers on the operation site's asyncio loop, once per frame, newest first: a
subscriber must return at once (copy what it needs into its own latest-value slot and let its own task or
thread do the work), so a slow component can never delay the browsers or the others.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from pydantic import BaseModel

from app.protocol.messages import CommandMsg, StopMsg
from app.protocol.telemetry import Telemetry

__all__ = ["Component", "SiteContext", "TelemetrySubscriber"]


@runtime_checkable
class TelemetrySubscriber(Protocol):
    def on_telemetry(self, frame: Telemetry, raw: bytes) -> None:
        """A frame arrived from the surgery site (``raw`` is its wire form, relay section included).
        Called on the operation site's loop; must not block or await."""
        ...

    def on_message(self, msg: BaseModel) -> None:
        """A JSON message from or about the surgery site: hello, chart, status, event, link."""
        ...


@runtime_checkable
class SiteContext(Protocol):
    """What a component may use of the operation site."""

    def subscribe(self, subscriber: TelemetrySubscriber) -> None: ...

    def unsubscribe(self, subscriber: TelemetrySubscriber) -> None: ...

    async def send_command(self, msg: CommandMsg | StopMsg, *, origin: str) -> None:
        """Forward a command to the surgery site as if from a master handle named ``origin``.
        The same checks apply as to browser commands (roles, limits). Raises ``SafetyError`` if refused."""
        ...

    def latest_hello(self) -> BaseModel | None:
        """The surgery site's last HelloMsg (image size, fps, cameras, limits), None before the link is up."""
        ...

    def latest_chart(self) -> BaseModel | None: ...


@runtime_checkable
class Component(Protocol):
    """A part of the operation site with its own lifetime (viser scene, OpenIGTLink server, recorder)."""

    name: str

    async def start(self, ctx: SiteContext) -> None: ...

    async def stop(self) -> None: ...
