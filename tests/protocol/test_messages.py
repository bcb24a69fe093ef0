"""JSON messages: property round-trips of every type, and rejection of each kind of malformed input."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import BaseModel

from app.errors import ProtocolError
from app.protocol import messages as m

i64 = st.integers(-(2**63), 2**63 - 1)
u32 = st.integers(0, 2**32 - 1)
speed = st.floats(-1e4, 1e4, allow_nan=False)
text = st.text(max_size=30)
# Names, reasons and sources are one line of text: no control characters (issue 15, item 7).
line = st.text(alphabet=st.characters(blacklist_categories=("Cc", "Cs", "Zl", "Zp")))
jsonish = st.dictionaries(st.text(max_size=8), st.none() | st.booleans() | st.integers(-1000, 1000) | text, max_size=4)

MESSAGES: dict[type[BaseModel], st.SearchStrategy[BaseModel]] = {
    m.CommandMsg: st.builds(
        m.CommandMsg, seq=u32, insert_mm_s=speed, rotate_deg_s=speed, t_client_ns=i64,
        t_relayed_ns=st.none() | i64, source=line.filter(lambda x: len(x) <= 32), deadman=st.booleans(),
    ),
    m.StopMsg: st.builds(m.StopMsg, seq=u32, reason=line.filter(lambda x: len(x) <= 200), t_client_ns=i64),
    m.PingMsg: st.builds(m.PingMsg, id=u32, t0_ns=i64),
    m.PongMsg: st.builds(m.PongMsg, id=u32, t0_ns=i64, t1_ns=i64, t2_ns=i64),
    m.HelloMsg: st.builds(
        m.HelloMsg, site=st.sampled_from(["surgery", "operation"]),
        image_size=st.tuples(st.integers(1, 8192), st.integers(1, 8192)), fps=st.floats(1, 240),
        cameras=st.lists(st.sampled_from(["front", "left", "right"]), max_size=3).map(tuple),
        limits=st.dictionaries(st.text(max_size=10), st.floats(-1e6, 1e6), max_size=3),
        camera_models=st.dictionaries(st.sampled_from(["front", "left"]), jsonish, max_size=2), phantom=text,
    ),
    m.ChartMsg: st.builds(m.ChartMsg, width=st.integers(1, 8192), height=st.integers(1, 8192), png_b64=text),
    m.StatusMsg: st.builds(
        m.StatusMsg, t_ns=i64, state=st.builds(
            m.SurgeryStatus, depth_mm=st.floats(-1e6, 1e6), force_n=st.none() | st.floats(0, 100),
            armed=st.booleans(), disarm_reason=text, frames=st.integers(0, 2**40), holding=st.booleans(),
            last_command_age_ms=st.none() | st.floats(0, 1e6), capture_error=st.none() | text,
        ),
    ),
    m.EventMsg: st.builds(m.EventMsg, kind=st.text(max_size=64), detail=st.text(max_size=500), t_ns=i64),
    m.ErrorMsg: st.builds(m.ErrorMsg, code=text, detail=text, count=st.integers(0, 10**9)),
    m.LinkMsg: st.builds(m.LinkMsg, state=st.sampled_from(["connecting", "up", "down"]), detail=text, surgery=text),
    m.DrawnMsg: st.builds(
        m.DrawnMsg, frame_id=u32, t_received_ns=i64, t_drawn_ns=i64, offset_ns=i64, offset_error_ns=i64
    ),
    m.FeedbackModeMsg: st.builds(m.FeedbackModeMsg, mode=st.sampled_from(["coordinates", "images", "both"])),
    m.JoinMsg: st.builds(m.JoinMsg, token=st.text(min_size=16, max_size=64), name=line.filter(lambda x: len(x) <= 40)),
    m.WelcomeMsg: st.builds(
        m.WelcomeMsg, participant_id=text, role=st.sampled_from(["instructor", "trainee", "observer"]), session=jsonish
    ),
    m.ControlMsg: st.builds(
        m.ControlMsg, action=st.sampled_from(["grant", "revoke", "take", "arm", "emergency_stop"]),
        target=st.none() | line.filter(lambda x: len(x) <= 64),
    ),
    m.SessionStateMsg: st.builds(m.SessionStateMsg, state=jsonish),
}  # fmt: skip


def test_every_message_type_has_a_strategy() -> None:
    """A new message type must be added here (and to protocol.js and docs/protocol.md)."""
    union = m.Message.__origin__.__args__  # type: ignore[attr-defined]
    assert set(union) == set(MESSAGES)
    assert {t.model_fields["type"].default for t in union} == set(m._TYPES)


@pytest.mark.parametrize("kind", list(MESSAGES), ids=lambda k: k.__name__)
@given(data=st.data())
def test_round_trip(kind: type[BaseModel], data: st.DataObject) -> None:
    msg = data.draw(MESSAGES[kind])
    text = m.dump_message(msg)
    assert m.parse_message(text) == msg
    assert m.parse_message(text.encode()) == msg


CMD = {"type": "command", "v": 1, "seq": 1, "insert_mm_s": 1.0, "rotate_deg_s": 0.0, "t_client_ns": 0}


@pytest.mark.parametrize(
    ("raw", "code"),
    [
        ('{"type": "command", "v": 1, "seq": 1', "bad_json"),  # truncated
        ("[1, 2]", "bad_json"),
        (b"\xff\xfe", "bad_json"),  # not UTF-8
        ('{"v": 1}', "unknown_type"),
        ('{"type": "teleport", "v": 1}', "unknown_type"),
        (json.dumps({**CMD, "v": 2}), "bad_version"),
        (json.dumps({**CMD, "v": True}), "bad_version"),  # True == 1 in Python; a boolean is no version
        (json.dumps({**CMD, "v": 1.0}), "bad_version"),
        (json.dumps({**CMD, "seq": "1"}), "invalid"),  # wrong type (strict: no coercion)
        (json.dumps({**CMD, "insert_mm_s": "fast"}), "invalid"),
        (json.dumps({**CMD, "seq": -1}), "invalid"),  # out of range
        (json.dumps({**CMD, "insert_mm_s": 1e5}), "invalid"),
        (json.dumps({**CMD, "t_client_ns": 2**63}), "invalid"),
        (json.dumps({**CMD, "extra": 1}), "invalid"),  # unknown field
        (json.dumps({k: v for k, v in CMD.items() if k != "seq"}), "invalid"),  # missing field
        ('{"type": "command", "v": 1, "seq": 1, "insert_mm_s": NaN, "rotate_deg_s": 0, "t_client_ns": 0}', "invalid"),
        ('{"type": "ping", "v": 1, "id": 1, "t0_ns": 0, "pad": "' + "x" * (1 << 20) + '"}', "too_large"),
    ],
)
def test_malformed_messages_are_refused_with_a_code(raw: str | bytes, code: str) -> None:
    with pytest.raises(ProtocolError) as info:
        m.parse_message(raw)
    assert info.value.code == code
    assert str(info.value)


def test_allowed_restricts_types() -> None:
    hello = m.dump_message(m.HelloMsg(site="surgery", image_size=(1, 1), fps=1.0))
    with pytest.raises(ProtocolError) as info:
        m.parse_message(hello, allowed=(m.CommandMsg, m.PingMsg))
    assert info.value.code == "not_allowed" and "command, ping" in str(info.value)


def test_error_text_names_the_field() -> None:
    with pytest.raises(ProtocolError, match="rotate_deg_s"):
        m.parse_message(json.dumps({**CMD, "rotate_deg_s": None}))


def test_protocol_doc_covers_every_message_and_its_example_frame() -> None:
    """docs/protocol.md is what third parties write clients from: it must name every type and its examples parse."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    for kind in m._TYPES:
        assert f"**{kind}**" in doc, f"docs/protocol.md does not document {kind!r}"
    examples = [line.strip() for line in doc.splitlines() if line.startswith('    {"v":1')]
    assert {json.loads(e)["type"] for e in examples} == set(m._TYPES) - {"feedback_mode"}
    for e in examples:
        m.parse_message(e)


@pytest.mark.parametrize(
    "raw",
    [
        {"type": "join", "v": 1, "token": "t" * 20, "name": "eve\nWARNING safety emergency_stop"},
        {**CMD, "source": "pad\x00"},
        {"type": "control", "v": 1, "action": "grant", "target": "p1\nforged"},
    ],
)
def test_control_characters_in_names_and_reasons_are_refused(raw: dict[str, object]) -> None:
    """Log injection (issue 15, item 7): a name or reason with a newline could forge a log line; it is refused
    as invalid, naming the character."""
    with pytest.raises(ProtocolError) as info:
        m.parse_message(json.dumps(raw))
    assert info.value.code == "invalid"
    assert "control character U+" in str(info.value)


@pytest.mark.parametrize(
    ("reason", "kept"),
    [
        ("ok\r\nsafety emergency_stop: forged (disarmed)", "ok\\r\\nsafety emergency_stop: forged (disarmed)"),
        ("esc \x1b[2J clears a terminal", "esc \\x1b[2J clears a terminal"),
        ("line\u2028separator", "line\\u2028separator"),
        ("x" * 500, "x" * 200),
        ("\n" * 150, "\\n" * 100),
    ],
)
def test_a_stop_is_never_refused_for_its_reason(reason: str, kept: str) -> None:
    """Stopping always wins: a stop whose reason holds control characters or is too long is applied, with its
    reason on one line (control characters escaped) and cut to 200 characters, not refused (issue 15, item 7)."""
    msg = m.parse_message(json.dumps({"type": "stop", "v": 1, "seq": 0, "reason": reason}))
    assert isinstance(msg, m.StopMsg) and msg.reason == kept


@pytest.mark.parametrize(
    "raw",
    [
        "[" * 20000 + "]" * 20000,  # the review's repro: a RecursionError in json.loads before the depth bound
        "{" * 20000,
        '{"type":"ping","v":1,"id":1,"t0_ns":0,"x":' + "[" * 5000 + "]" * 5000 + "}",
        ('{"a":' * 3000 + "1" + "}" * 3000).encode(),
        '{"type":"status","v":1,"t_ns":0,"state":'
        + '{"a":' * (m.MAX_NESTING_DEPTH)
        + "1"
        + "}" * m.MAX_NESTING_DEPTH
        + "}",
    ],
)
def test_deep_nesting_is_an_invalid_error(raw: str | bytes) -> None:
    with pytest.raises(ProtocolError) as err:
        m.parse_message(raw)
    assert err.value.code == "invalid" and "nested" in str(err.value)


def test_nesting_within_the_bound_and_brackets_in_strings_parse() -> None:
    inner = '{"a":' * (m.MAX_NESTING_DEPTH - 3) + "1" + "}" * (m.MAX_NESTING_DEPTH - 3)
    hello = '{"type":"hello","v":1,"site":"surgery","image_size":[1,1],"fps":1.0,"camera_models":{"front":'
    assert isinstance(m.parse_message(hello + inner + "}}"), m.HelloMsg)
    text = '{"type":"stop","v":1,"seq":1,"reason":"' + "[{" * 90 + '\\"[["}'
    assert m.parse_message(text).reason.startswith("[{")  # type: ignore[union-attr]
