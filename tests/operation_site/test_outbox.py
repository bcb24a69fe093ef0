"""The control socket's outbox: stops go first and cancel the commands still waiting (issue 15, item 1)."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st
from pydantic import BaseModel

from app.operation_site.outbox import Outbox
from app.protocol.messages import CommandMsg, ControlMsg, FeedbackModeMsg, StopMsg


def cmd(seq: int) -> CommandMsg:
    return CommandMsg(seq=seq, insert_mm_s=10.0, rotate_deg_s=0.0, t_client_ns=0)


def drain(box: Outbox) -> list[BaseModel]:
    out = []
    while (m := box.pop()) is not None:
        out.append(m)
    return out


def test_a_stop_overtakes_queued_commands_and_cancels_them() -> None:
    box = Outbox()
    for seq in range(1, 101):
        box.put(cmd(seq))
    box.put(StopMsg(seq=0, reason="operator stop"))
    sent = drain(box)
    assert [type(m) for m in sent] == [StopMsg]  # nothing older than the stop goes after it
    assert box.superseded == 100


def test_commands_coalesce_at_the_tail_but_never_jump_a_control() -> None:
    box = Outbox()
    box.put(cmd(1))
    box.put(cmd(2))
    box.put(ControlMsg(action="arm"))
    box.put(cmd(3))
    box.put(cmd(4))
    assert [getattr(m, "seq", getattr(m, "action", None)) for m in drain(box)] == [2, "arm", 4]


def test_an_emergency_stop_also_cancels_a_waiting_arm() -> None:
    box = Outbox()
    box.put(ControlMsg(action="arm"))
    box.put(cmd(1))
    box.put(FeedbackModeMsg(mode="images"))
    box.put(ControlMsg(action="emergency_stop"))
    sent = drain(box)
    assert [type(m).__name__ for m in sent] == ["ControlMsg", "FeedbackModeMsg"]
    assert sent[0].action == "emergency_stop"  # type: ignore[attr-defined]
    box.put(ControlMsg(action="arm"))  # a plain stop keeps an arm queued before it (stop, then arm)
    box.put(StopMsg(seq=0))
    assert [type(m).__name__ for m in drain(box)] == ["StopMsg", "ControlMsg"]


messages = st.lists(
    st.one_of(
        st.integers(1, 10_000).map(cmd),
        st.just(StopMsg(seq=0)),
        st.sampled_from([ControlMsg(action="arm"), ControlMsg(action="emergency_stop")]),
        st.just(FeedbackModeMsg(mode="both")),
    ),
    max_size=40,
)


@given(ops=messages, pops=st.lists(st.booleans(), max_size=40))
def test_nothing_put_before_a_stop_is_sent_after_it(ops: list[BaseModel], pops: list[bool]) -> None:
    """Interleave puts and pops at random: every command sent after a stop was put after that stop, stops keep
    their order, and no message is sent twice."""
    ops = [m.model_copy() for m in ops]  # distinct objects, so identity tells them apart
    box = Outbox()
    sent: list[tuple[int, BaseModel]] = []
    order: dict[int, int] = {}
    for i, msg in enumerate(ops):
        order[id(msg)] = i
        box.put(msg)
        if i < len(pops) and pops[i] and (m := box.pop()) is not None:
            sent.append((order[id(m)], m))
    sent += [(order[id(m)], m) for m in drain(box)]
    last_stop = -1
    for put_at, m in sent:
        if isinstance(m, StopMsg) or (isinstance(m, ControlMsg) and m.action == "emergency_stop"):
            assert put_at > last_stop
            last_stop = put_at
        elif isinstance(m, CommandMsg):
            assert put_at > last_stop, "a command queued before a stop went out after it"
    ids = [id(m) for _, m in sent]
    assert len(ids) == len(set(ids))
    assert len(box) == 0
