"""The session service: join, role checks on every command, replay refusal, hand-off stops, recording."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.errors import SafetyError
from app.interfaces import ManipulatorLimits
from app.protocol.messages import CommandMsg, ControlMsg, JoinMsg, StatusMsg, StopMsg
from app.recording.recorder import Recorder, iter_telemetry, list_sessions, open_recording
from app.safety.guards import ReplayRefused
from app.sessions.registry import SessionRegistry, Unauthorized
from app.sessions.roles import PermissionDenied
from app.sessions.service import SessionService


def token(link: str) -> str:
    return link.split("#join=", 1)[1]


@pytest.fixture
def svc(tmp_path: Path) -> Iterator[SessionService]:
    rec = Recorder(tmp_path / "r.sqlite")
    yield SessionService(SessionRegistry(), ManipulatorLimits(), "http://127.0.0.1:8800/", recorder=rec)
    rec.close()


def cmd(seq: int, insert: float = 5.0) -> CommandMsg:
    return CommandMsg(seq=seq, insert_mm_s=insert, rotate_deg_s=0.0, t_client_ns=0)


def test_links_carry_the_token_in_the_fragment(svc: SessionService) -> None:
    _, links = svc.create("A", 0)
    assert set(links) == {"instructor", "trainee", "observer"}
    for link in links.values():
        assert link.startswith("http://127.0.0.1:8800/#join=") and "?" not in link


def test_full_flow(svc: SessionService) -> None:
    s, links = svc.create("A", 0)
    inst, out = svc.join(JoinMsg(token=token(links["instructor"]), name="Dr I"), 1)
    assert out[0].msg.type == "welcome" and out[0].participant_id == inst.participant_id
    tr, _ = svc.join(JoinMsg(token=token(links["trainee"]), name="T"), 2)
    obs, _ = svc.join(JoinMsg(token=token(links["observer"]), name="O"), 3)

    assert s.controller == inst.participant_id  # the first instructor holds control
    for p in (tr, obs):
        with pytest.raises(PermissionDenied):
            svc.command(p, cmd(1), 10)
    out, to_surgery = svc.control(inst, ControlMsg(action="grant", target=tr.participant_id), 11)
    assert isinstance(to_surgery[0], StopMsg)  # a hand-off starts from standstill
    assert out[0].msg.state["controller"] == tr.participant_id
    assert svc.command(tr, cmd(2), 12).seq == 2
    with pytest.raises(ReplayRefused):
        svc.command(tr, cmd(2), 13)
    with pytest.raises(SafetyError, match="beyond the limit"):
        svc.command(tr, cmd(3, insert=1e3), 14)
    with pytest.raises(PermissionDenied):
        svc.command(obs, cmd(4), 15)
    # Whoever moves may emergency-stop (issue 15, item 2); the surgery site is told who did.
    _, fwd = svc.control(tr, ControlMsg(action="emergency_stop"), 16)
    assert [m.action for m in fwd] == ["emergency_stop"] and "T (trainee" in str(fwd[0].by)  # type: ignore[attr-defined]
    with pytest.raises(PermissionDenied):
        svc.control(obs, ControlMsg(action="emergency_stop"), 16)
    _, fwd = svc.control(inst, ControlMsg(action="emergency_stop"), 17)
    assert [m.action for m in fwd] == ["emergency_stop"] and "Dr I (instructor" in str(fwd[0].by)  # type: ignore[attr-defined]
    # The controller leaving stops the manipulator and frees control.
    out, stop = svc.leave(tr, 18)
    assert stop is not None and s.controller is None


def test_one_mover_across_sessions(svc: SessionService) -> None:
    _, la = svc.create("A", 0)
    _, lb = svc.create("B", 0)
    svc.join(JoinMsg(token=token(la["instructor"])), 1)  # takes the free rig
    ib, _ = svc.join(JoinMsg(token=token(lb["instructor"])), 1)
    with pytest.raises(PermissionDenied, match="another session"):
        svc.control(ib, ControlMsg(action="take"), 3)


def _commands(svc: SessionService, session_id: str) -> list[tuple[str, int, int, str]]:
    assert svc.recorder is not None
    db = open_recording(svc.recorder.path)
    rows = db.execute(
        "SELECT kind, seq, accepted, reason FROM commands WHERE session_id = ? ORDER BY id", (session_id,)
    ).fetchall()
    db.close()
    return [tuple(r) for r in rows]


def test_a_stop_is_never_refused_for_rate_or_seq(svc: SessionService) -> None:
    """Issue 15, item 1: 100 commands and a stop in one burst recorded the stop ``accepted=0`` ("more than 120
    commands/s"), and a stop with seq 0 was refused as ``replayed``. Stops pass whatever their seq and rate."""
    s, links = svc.create("A", 0)
    inst, _ = svc.join(JoinMsg(token=token(links["instructor"]), name="Dr I"), 1)
    refused = 0
    for seq in range(1, 101):  # one burst: all at the same instant
        try:
            svc.command(inst, cmd(seq), 1_000)
        except SafetyError as exc:
            assert exc.code == "rate_limited"
            refused += 1
    assert refused > 0  # the limiter did act on the commands
    for stop in (StopMsg(seq=101), StopMsg(seq=0), StopMsg(seq=5), StopMsg(seq=101)):  # late, zero, replayed
        assert svc.command(inst, stop, 1_000) == stop
    rows = _commands(svc, s.session_id)
    stops = [r for r in rows if r[0] == "stop"]
    assert len(stops) == 4 and all(r[2] == 1 for r in stops), stops
    # Stops use up neither rate tokens nor sequence numbers: the next command is judged as if they never were.
    assert svc.command(inst, cmd(101), 2_000_000_000).seq == 101


def test_a_local_masters_stop_is_applied_and_recorded_accepted(svc: SessionService) -> None:
    """Issue 15, item 1, for the masters attached to the operation site (Wiimote handle, OpenIGTLink tool): a stop
    passes whatever its seq and rate, with or without a control holder, and is recorded accepted in the holder's
    session."""
    s, links = svc.create("A", 0)
    assert svc.local_master("wiimote", StopMsg(seq=0, reason="handle stop"), 1).seq == 0  # nobody holds control
    svc.join(JoinMsg(token=token(links["instructor"]), name="Dr I"), 2)  # holds control
    for seq in range(1, 201):  # a burst beyond the rate limit
        with contextlib.suppress(SafetyError):
            svc.local_master("igtl", cmd(seq), 3)
    for stop in (StopMsg(seq=0, reason="handle stop"), StopMsg(seq=7, reason="handle stop")):
        assert svc.local_master("igtl", stop, 3) == stop
    stops = [r for r in _commands(svc, s.session_id) if r[0] == "stop"]
    assert [r[2] for r in stops] == [1, 1], stops


def test_who_may_stop(svc: SessionService) -> None:
    """Any instructor (of any session) and whoever holds control may stop; a trainee without control and an
    observer may not (they are told why, and the refusal is recorded)."""
    sa, la = svc.create("A", 0)
    _, lb = svc.create("B", 0)
    ia, _ = svc.join(JoinMsg(token=token(la["instructor"]), name="Dr A"), 1)
    tr, _ = svc.join(JoinMsg(token=token(la["trainee"]), name="T"), 2)
    obs, _ = svc.join(JoinMsg(token=token(la["observer"]), name="O"), 3)
    ib, _ = svc.join(JoinMsg(token=token(lb["instructor"]), name="Dr B"), 4)
    for p in (tr, obs):
        with pytest.raises(PermissionDenied):
            svc.command(p, StopMsg(seq=0), 5)
    svc.control(ia, ControlMsg(action="grant", target=tr.participant_id), 6)
    for p in (tr, ia, ib):
        assert svc.command(p, StopMsg(seq=0), 7).seq == 0
    _, fwd = svc.control(ib, ControlMsg(action="emergency_stop"), 8)  # an instructor of any session
    assert [m.action for m in fwd] == ["emergency_stop"]  # type: ignore[attr-defined]
    accepted = [r[2] for r in _commands(svc, sa.session_id) if r[0] == "stop"]
    assert accepted == [0, 0, 1, 1]


def test_arm_only_from_the_session_that_holds_the_rig(svc: SessionService) -> None:
    """Issue 15, item 3: A's trainee holds control, A's instructor presses emergency stop, B's instructor sends
    ``arm``: it was accepted, and A's trainee's next command moved the catheter. Now refused; A may re-arm,
    and the surgery site is told who armed it."""
    _, la = svc.create("A", 0)
    _, lb = svc.create("B", 0)
    ia, _ = svc.join(JoinMsg(token=token(la["instructor"]), name="Dr A"), 1)
    tr, _ = svc.join(JoinMsg(token=token(la["trainee"]), name="T"), 2)
    ib, _ = svc.join(JoinMsg(token=token(lb["instructor"]), name="Dr B"), 3)
    svc.control(ia, ControlMsg(action="grant", target=tr.participant_id), 4)
    svc.control(ia, ControlMsg(action="emergency_stop"), 5)
    with pytest.raises(PermissionDenied, match="another session"):
        svc.control(ib, ControlMsg(action="arm"), 6)
    _, fwd = svc.control(ia, ControlMsg(action="arm"), 7)
    assert [m.action for m in fwd] == ["arm"] and "Dr A (instructor" in str(fwd[0].by)  # type: ignore[attr-defined]
    _, fwd = svc.control(tr, ControlMsg(action="arm", by="someone else"), 8)  # the holder may arm; `by` is ours
    assert "T (trainee" in str(fwd[0].by)  # type: ignore[attr-defined]
    svc.control(ia, ControlMsg(action="revoke"), 9)
    with pytest.raises(PermissionDenied, match="take control first"):  # nobody holds the rig: take it first
        svc.control(ia, ControlMsg(action="arm"), 10)


def test_bad_token(svc: SessionService) -> None:
    svc.create("A", 0)
    with pytest.raises(Unauthorized):
        svc.join(JoinMsg(token="x" * 43), 1)


def test_status_updates_arming(svc: SessionService) -> None:
    _s, links = svc.create("A", 0)
    svc.join(JoinMsg(token=token(links["observer"])), 1)
    out = svc.surgery_status(StatusMsg(t_ns=5, state={"armed": False, "disarm_reason": "watchdog"}))
    assert out and out[0].msg.state["armed"] is False and out[0].msg.state["disarm_reason"] == "watchdog"
    assert svc.surgery_status(StatusMsg(t_ns=6, state={"armed": False})) == []


def test_recording(svc: SessionService, tmp_path: Path) -> None:
    from app.protocol.telemetry import Telemetry

    s, links = svc.create("A", 0)
    svc.join(JoinMsg(token=token(links["observer"])), 1)
    for i in range(3):
        f = Telemetry(
            frame_id=i, t_capture_ns=i, t_processed_ns=i, t_sent_ns=i, tip_px=(1.0, 2.0), speed_px_s=0.0, moving=False
        )
        svc.record_telemetry(f, b"raw", 100 + i, 1.5)
    assert svc.recorder is not None
    db = open_recording(svc.recorder.path)
    assert len(list(iter_telemetry(db, s.session_id))) == 3
    assert list_sessions(db)[0].events >= 1
    db.close()
