"""Ports: what components and sites plug into, so that each is written without touching the others.

The operation site's extension points (what the 3D scene, the OpenIGTLink bridge, the recorder and the delay
dashboard plug into) and the session recorder the session rules write to (:class:`SessionRecorder`, implemented by
:class:`app.recording.recorder.Recorder` on SQLite). The surgery site's ports (frame sources, trackers,
manipulators) are in :mod:`app.interfaces`.

The operation site owns one :class:`SiteContext` and calls each component's ``start``/``stop`` with it.
Telemetry reaches subscribers on the operation site's asyncio loop, once per frame, newest first: a
subscriber must return at once (copy what it needs into its own latest-value slot and let its own task or
thread do the work), so a slow component can never delay the browsers or the others.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

from pydantic import BaseModel

from app.protocol.messages import CommandMsg, StopMsg
from app.protocol.telemetry import Telemetry

__all__ = ["Component", "SessionRecorder", "SiteContext", "TelemetrySubscriber"]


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


class SessionRecorder(Protocol):
    """Where :class:`app.sessions.service.SessionService` writes what happened in its sessions (the SQLite
    :class:`app.recording.recorder.Recorder`). Calls come from the operation site's loop and must not block long."""

    @property
    def path(self) -> Path:
        """The recording's file (the sessions routes open it read-only for replays and exports)."""
        ...

    def start_session(self, session_id: str, name: str, created_ns: int) -> None: ...

    def invitation(self, session_id: str, role: str, digest: bytes, expires_unix_ns: int) -> None: ...

    def revoke_invitation(self, session_id: str, role: str) -> None: ...

    def live_invitations(self, now_unix_ns: int) -> list[tuple[str, str, int, bool, str, bytes, int]]:
        """``(session_id, name, created_ns, ended, role, digest, expires_unix_ns)`` of unexpired invitations."""
        ...

    def end_session(self, session_id: str, ended_ns: int) -> None: ...

    def telemetry(
        self,
        session_id: str,
        t_ns: int,
        frame_id: int,
        tip: tuple[float, float] | None,
        speed_px_s: float,
        moving: bool,
        raw: bytes,
        force_n: float | None = None,
        depth_mm: float | None = None,
        rotation_deg: float | None = None,
        delay_ms: float | None = None,
    ) -> None: ...

    def command(
        self,
        session_id: str,
        t_ns: int,
        participant: str,
        kind: str,
        insert_mm_s: float | None,
        rotate_deg_s: float | None,
        seq: int | None,
        accepted: bool,
        reason: str = "",
    ) -> None: ...

    def event(self, session_id: str, t_ns: int, kind: str, detail: dict[str, object] | str) -> None: ...
