"""The operation site's session logic in one place (pure: time passed in; no sockets).

The ``/ws`` handler calls :meth:`SessionService.join` with the first message, then routes every message of
that participant through :meth:`command` or :meth:`control`; what comes back says what to send to whom and
what to forward to the surgery site. Checks happen here, on the server, for every message.

One rig, one mover: control is exclusive across *all* sessions of the site, since they share the manipulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from pydantic import BaseModel

from app.errors import SafetyError
from app.interfaces import ManipulatorLimits
from app.protocol.messages import (
    ChartMsg,
    CommandMsg,
    ControlMsg,
    EventMsg,
    HelloMsg,
    JoinMsg,
    SessionStateMsg,
    StatusMsg,
    StopMsg,
    WelcomeMsg,
)
from app.protocol.telemetry import Telemetry
from app.safety.guards import CommandRateLimit, SequenceGuard
from app.sessions.registry import ControlChange, Invitation, Participant, Session, SessionRegistry
from app.sessions.roles import Action, PermissionDenied, Role
from app.sessions.targets import branch_targets_px

__all__ = ["Outbound", "SessionRecorder", "SessionService"]


@dataclass(frozen=True, slots=True)
class Outbound:
    """A message for the browsers of ``session_id`` (all of them when ``participant_id`` is None)."""

    session_id: str
    msg: BaseModel
    participant_id: str | None = None


@dataclass(slots=True)
class _Guards:
    seq: SequenceGuard = field(default_factory=SequenceGuard)
    rate: CommandRateLimit = field(default_factory=CommandRateLimit)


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


class SessionService:
    def __init__(
        self,
        registry: SessionRegistry,
        limits: ManipulatorLimits,
        base_url: str,
        recorder: SessionRecorder | None = None,
    ) -> None:
        self.registry = registry
        self.limits = limits
        self.base_url = base_url.rstrip("/")
        self.recorder = recorder
        self._guards: dict[str, _Guards] = {}
        self.armed = True
        self.disarm_reason = ""
        self.chart: ChartMsg | None = None  # recorded into each session so its replay has the same chart
        self.targets: dict[str, list[tuple[float, float]]] = {}  # branch -> chart px, for the metrics
        self.hello: HelloMsg | None = None

    # -- sessions -------------------------------------------------------------------------------------------
    def create(
        self, name: str, now_ns: int, session_id: str | None = None, *, base_url: str | None = None
    ) -> tuple[Session, dict[str, str]]:
        """A new session and its invitation links (token in the fragment: never sent to a server log)."""
        session, tokens = self.registry.create(name, now_ns, session_id)
        if self.recorder is not None:
            self.recorder.start_session(session.session_id, name, now_ns)
            self._record_invitations(session)
            if self.chart is not None:
                self._record_chart(session.session_id, now_ns, self.chart)
            self._record_hello(session.session_id, now_ns)
        return session, {role.value: self.link(tok, base_url) for role, tok in tokens.items()}

    def link(self, token: str, base_url: str | None = None) -> str:
        """The invitation link of ``token`` (the token in the fragment) on ``base_url`` (default: the site's)."""
        return f"{(base_url or self.base_url).rstrip('/')}/#join={token}"

    # -- invitations: expiry, revocation, ending (issue 15, item 9) ------------------------------------------
    def _record_invitations(self, session: Session) -> None:
        if self.recorder is None:
            return
        for role, inv in session.invitations().items():
            self.recorder.invitation(session.session_id, role.value, inv.digest, inv.expires_unix_ns)

    def restore(self) -> int:
        """Read the invitations kept in the recording back (after a restart); returns how many sessions."""
        if self.recorder is None:
            return 0
        found: dict[str, tuple[str, int, bool, dict[Role, Invitation]]] = {}
        for sid, name, created, ended, role, digest, expires in self.recorder.live_invitations(self.registry.wall_ns()):
            found.setdefault(sid, (name, created, ended, {}))[3][Role(role)] = Invitation(digest, expires)
        for sid, (name, created, ended, invitations) in found.items():
            self.registry.restore(sid, name, created, invitations, ended)
        return len(found)

    def revoke_invitations(self, session_id: str, roles: set[Role], now_ns: int) -> list[Participant]:
        """Revoke the invitations of ``roles``; returns the participants to disconnect."""
        gone = self.registry.revoke_invitations(session_id, roles)
        if self.recorder is not None:
            for r in roles:
                self.recorder.revoke_invitation(session_id, r.value)
        self._event(session_id, now_ns, "invitations_revoked", {"roles": sorted(r.value for r in roles)})
        return gone

    def reissue(self, session_id: str, role: Role, now_ns: int, *, base_url: str | None = None) -> str:
        """A new invitation link for ``role`` (the old one stops working)."""
        token = self.registry.reissue(session_id, role)
        self._record_invitations(self.registry.get(session_id))
        self._event(session_id, now_ns, "invitation_reissued", {"role": role.value})
        return self.link(token, base_url)

    def end(self, session_id: str, now_ns: int) -> list[Participant]:
        """End a session; returns the participants to disconnect (their leaving stops the rig if one of them
        held control)."""
        gone = self.registry.end(session_id)
        if self.recorder is not None:
            self.recorder.end_session(session_id, now_ns)
        self._event(session_id, now_ns, "session_ended", {})
        return gone

    def state(self, session: Session) -> SessionStateMsg:
        holder = self._controller()
        return SessionStateMsg(
            state={
                **session.public(),
                "armed": self.armed,
                "disarm_reason": self.disarm_reason,
                "rig_controller": holder.participant_id if holder else None,
            }
        )

    def _controller(self) -> Participant | None:
        for s in self.registry.sessions():
            if s.controller is not None:
                return s.participants[s.controller]
        return None

    # -- joining and leaving --------------------------------------------------------------------------------
    def join(self, msg: JoinMsg, now_ns: int) -> tuple[Participant, list[Outbound]]:
        p = self.registry.join(msg.token, msg.name, now_ns)
        self._guards[p.participant_id] = _Guards()
        s = self.registry.get(p.session_id)
        if p.role is Role.INSTRUCTOR and self._controller() is None:
            # Nobody moves the rig: the instructor holds control until handing it to a trainee.
            self._record_change(self.registry.take(p, now_ns))
        welcome = WelcomeMsg(participant_id=p.participant_id, role=p.role.value, session=s.public())
        self._event(
            p.session_id, now_ns, "join", {"participant": p.participant_id, "name": p.name, "role": p.role.value}
        )
        return p, [Outbound(s.session_id, welcome, p.participant_id), Outbound(s.session_id, self.state(s))]

    def leave(self, p: Participant, now_ns: int) -> tuple[list[Outbound], StopMsg | None]:
        """A browser left. If it held control, control drops and the manipulator is stopped."""
        change = self.registry.leave(p, now_ns)
        self._guards.pop(p.participant_id, None)
        self._event(p.session_id, now_ns, "leave", {"participant": p.participant_id})
        out = [Outbound(p.session_id, self.state(self.registry.get(p.session_id)))]
        stop = None
        if change is not None:
            self._record_change(change)
            stop = StopMsg(seq=0, reason=f"controller {p.name} disconnected", t_client_ns=now_ns)
            out.append(
                Outbound(p.session_id, EventMsg(kind="control", detail=f"{p.name} left: control released", t_ns=now_ns))
            )
        return out, stop

    # -- commands -------------------------------------------------------------------------------------------
    def command(self, p: Participant, msg: CommandMsg | StopMsg, now_ns: int) -> CommandMsg | StopMsg:
        """Check a browser's command; return what to forward, or raise a :class:`SafetyError` to answer."""
        if isinstance(msg, StopMsg):
            return self._stop(p, msg, now_ns)
        g = self._guards.setdefault(p.participant_id, _Guards())
        try:
            self.registry.check(p, Action.COMMAND)
            g.rate.take(now_ns)
            g.seq.accept(msg.seq)
            if isinstance(msg, CommandMsg):
                self._check_range(msg)
        except SafetyError as exc:
            self._record_command(p, msg, now_ns, accepted=False, reason=str(exc))
            raise
        self._record_command(p, msg, now_ns, accepted=True)
        return msg

    def _stop(self, p: Participant, msg: StopMsg, now_ns: int) -> StopMsg:
        """A stop from anyone allowed to stop (docs/sessions.md) is applied whatever its ``seq`` and whatever the
        rate: it is neither rate-limited nor sequence-checked, uses up no rate token and does not move the
        sequence guard (so it cannot block the commands after it). Only the role is checked."""
        try:
            self.registry.check(p, Action.STOP)
        except SafetyError as exc:
            self._record_command(p, msg, now_ns, accepted=False, reason=str(exc))
            raise
        self._record_command(p, msg, now_ns, accepted=True)
        return msg

    def superseded(self, p: Participant, msgs: list[CommandMsg | ControlMsg], now_ns: int) -> None:
        """Commands (and an ``arm`` before an emergency stop) that a later stop of the same browser overtook
        before they were handled (app/inbound.py): never applied; commands recorded as refused, the arm as an
        event."""
        for msg in msgs:
            if isinstance(msg, CommandMsg):
                self._record_command(p, msg, now_ns, accepted=False, reason="superseded by a stop sent after it")
            else:
                self._event(
                    p.session_id, now_ns, "control.arm.superseded", {"by": p.participant_id, "reason": "emergency stop"}
                )

    def local_master(self, origin: str, msg: CommandMsg | StopMsg, now_ns: int) -> CommandMsg | StopMsg:
        """Check a command from a master attached to the operation site itself (Wiimote handle, OpenIGTLink
        tool). It acts for the current control holder: refused while nobody holds control; the same range and
        rate limits as a browser. Stops are always allowed, and recorded accepted in the holder's session when
        someone holds control."""
        holder = self._controller()
        if isinstance(msg, StopMsg):
            if holder is not None:
                self._record_command(holder, msg, now_ns, accepted=True, reason=f"via {origin}: {msg.reason}")
            return msg
        if holder is None:
            raise PermissionDenied(f"nobody holds control, so the {origin} handle may not move the catheter")
        self._guards.setdefault(f"local:{origin}", _Guards()).rate.take(now_ns)
        self._check_range(msg)
        self._record_command(holder, msg, now_ns, accepted=True, reason=f"via {origin}")
        return msg

    def _check_range(self, msg: CommandMsg) -> None:
        if abs(msg.insert_mm_s) > self.limits.max_insert_mm_s:
            raise SafetyError(
                f"insert {msg.insert_mm_s:g} mm/s is beyond the limit ±{self.limits.max_insert_mm_s:g} mm/s"
            )
        if abs(msg.rotate_deg_s) > self.limits.max_rotate_deg_s:
            raise SafetyError(
                f"rotate {msg.rotate_deg_s:g} deg/s is beyond the limit ±{self.limits.max_rotate_deg_s:g} deg/s"
            )

    def _record_command(
        self, p: Participant, msg: CommandMsg | StopMsg, now_ns: int, accepted: bool, reason: str = ""
    ) -> None:
        if self.recorder is None:
            return
        if isinstance(msg, CommandMsg):
            self.recorder.command(
                p.session_id,
                now_ns,
                p.participant_id,
                "command",
                msg.insert_mm_s,
                msg.rotate_deg_s,
                msg.seq,
                accepted,
                reason,
            )
        else:
            self.recorder.command(
                p.session_id, now_ns, p.participant_id, "stop", None, None, msg.seq, accepted, reason or msg.reason
            )

    # -- control and safety actions -------------------------------------------------------------------------
    def control(self, p: Participant, msg: ControlMsg, now_ns: int) -> tuple[list[Outbound], list[BaseModel]]:
        """Apply a session/safety action. Returns (messages for browsers, messages for the surgery site)."""
        to_surgery: list[BaseModel] = []
        s = self.registry.get(p.session_id)
        if msg.action in ("grant", "take"):
            holder = self._controller()
            if holder is not None and holder.session_id != p.session_id:
                raise PermissionDenied("the manipulator is controlled from another session; wait for it to end")
            if msg.action == "grant":
                if not msg.target:
                    raise PermissionDenied("grant needs a target participant id")
                change = self.registry.grant(p, msg.target, now_ns)
            else:
                change = self.registry.take(p, now_ns)
            self._record_change(change)
            # A new mover starts from standstill: the old mover's last speeds must not carry over.
            to_surgery.append(StopMsg(seq=0, reason="control handed over", t_client_ns=now_ns))
        elif msg.action == "revoke":
            change = self.registry.revoke(p, now_ns)
            self._record_change(change)
            to_surgery.append(StopMsg(seq=0, reason="control revoked", t_client_ns=now_ns))
        elif msg.action == "arm":
            self.registry.check(p, Action.ARM)
            holder = self._controller()
            if holder is None or holder.session_id != p.session_id:
                # The rig is shared: only the session whose participant moves it may re-arm it (an instructor
                # of another session re-arming after A's emergency stop would let A's trainee move again).
                raise PermissionDenied(
                    "the manipulator is controlled from another session; only that session may arm it"
                    if holder is not None
                    else "nobody holds control; take control first, then arm"
                )
            to_surgery.append(msg.model_copy(update={"by": self._who(p)}))
        elif msg.action == "emergency_stop":
            self.registry.check(p, Action.EMERGENCY_STOP)  # any instructor, or whoever holds control
            to_surgery.append(msg.model_copy(update={"by": self._who(p)}))
        self._event(p.session_id, now_ns, f"control.{msg.action}", {"by": p.participant_id, "target": msg.target})
        return [Outbound(s.session_id, self.state(s))], to_surgery

    def _who(self, p: Participant) -> str:
        """How the surgery site's log names a participant: name, role, id and session."""
        s = self.registry.get(p.session_id)
        return f"{p.name} ({p.role.value} {p.participant_id}, session {s.session_id} {s.name!r})"[:160]

    def surgery_event(self, msg: EventMsg) -> None:
        """An event from the surgery site (stop, arm, force limit): recorded in every session. The site has
        already shown it to every browser."""
        for sess in self.registry.sessions():
            self._event(sess.session_id, msg.t_ns, f"surgery.{msg.kind}", msg.detail)

    def on_chart(self, msg: ChartMsg, now_ns: int) -> None:
        """The navigation chart arrived (once per link): keep it and record it in every session."""
        if self.chart == msg:
            return
        self.chart = msg
        for sess in self.registry.sessions():
            self._record_chart(sess.session_id, now_ns, msg)

    def on_hello(self, msg: HelloMsg, now_ns: int) -> None:
        """The surgery site said which phantom and cameras it has: project the target branches into the chart
        and record them in every session (for "time to reach a branch")."""
        if self.hello == msg:
            return
        self.hello = msg
        self.targets = branch_targets_px(msg.phantom, msg.camera_models.get("front", {}))
        for sess in self.registry.sessions():
            self._record_hello(sess.session_id, now_ns)

    def _record_hello(self, session_id: str, now_ns: int) -> None:
        """The hello (phantom, camera models: what a 3D replay needs) and the targets, into a session."""
        if self.hello is not None:
            self._event(session_id, now_ns, "hello", self.hello.model_dump(mode="json"))
        if self.targets:
            self._event(session_id, now_ns, "targets", self.targets)  # type: ignore[arg-type]

    def _record_chart(self, session_id: str, now_ns: int, msg: ChartMsg) -> None:
        self._event(session_id, now_ns, "chart", msg.model_dump(include={"width", "height", "png_b64", "camera"}))

    def surgery_status(self, msg: StatusMsg) -> list[Outbound]:
        """The surgery site's status is the authority on arming; tell the sessions when it changes."""
        armed = msg.state.armed
        if armed == self.armed:
            return []
        self.armed, self.disarm_reason = armed, msg.state.disarm_reason
        return [Outbound(s.session_id, self.state(s)) for s in self.registry.sessions()]

    # -- recording ------------------------------------------------------------------------------------------
    def record_telemetry(self, frame: Telemetry, raw: bytes, t_ns: int, delay_ms: float | None) -> None:
        """Record a frame into every session with someone connected (before it is fanned out)."""
        if self.recorder is None:
            return
        for s in self.registry.sessions():
            if any(pp.connected for pp in s.participants.values()):
                m = frame.manip
                self.recorder.telemetry(
                    s.session_id,
                    t_ns,
                    frame.frame_id,
                    frame.tip_px,
                    frame.speed_px_s,
                    frame.moving,
                    raw,
                    force_n=frame.force_n,
                    depth_mm=m.depth_mm if m else None,
                    rotation_deg=m.rotation_deg if m else None,
                    delay_ms=delay_ms,
                )

    def _record_change(self, change: ControlChange) -> None:
        self._event(
            change.session_id,
            change.t_ns,
            "control_change",
            {"by": change.by, "holder": change.holder, "action": change.action.value},
        )

    def _event(self, session_id: str, t_ns: int, kind: str, detail: dict[str, object] | str) -> None:
        if self.recorder is not None:
            self.recorder.event(session_id, t_ns, kind, detail)

    def role_of(self, p: Participant) -> Role:
        return p.role

    def rig_holder(self) -> Participant | None:
        """Who holds control of the rig (in any session), or None."""
        return self._controller()
