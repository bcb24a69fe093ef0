"""docs/protocol.md cannot drift from the code (as tests/protocol/test_js_mirror.py does for the JS mirror): every
message type and field the document lists exists in the models with the documented default, every example
parses, the session objects, the role matrix, the rate limit and the binary section tags are those of the code;
and, on real sites, the order of messages after a join and the renumbered MANIP sequence are as documented."""

from __future__ import annotations

import json
import re
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from app.interfaces import ManipulatorLimits
from app.protocol import messages as m
from app.protocol import telemetry
from app.safety.guards import CommandRateLimit
from app.sessions.registry import SessionRegistry
from app.sessions.roles import Action, Role, is_allowed
from app.sessions.service import SessionService

DOC = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text(encoding="utf-8")
MODELS: dict[str, type[BaseModel]] = {
    cls.model_fields["type"].default: cls for cls in typing.get_args(typing.get_args(m.Message)[0])
}


def _section(title: str) -> str:
    """The text of the section whose heading line contains ``title`` (up to the next heading of that level)."""
    match = re.search(rf"^(#+) [^\n]*{re.escape(title)}[^\n]*\n", DOC, re.M)
    assert match, f"docs/protocol.md has no section {title!r}"
    level = len(match.group(1))
    rest = DOC[match.end() :]
    end = re.search(rf"^#{{1,{level}}} ", rest, re.M)
    return rest[: end.start()] if end else rest


def _table(text: str, header: str = "|") -> list[list[str]]:
    """The rows (cells stripped) of the first markdown table in ``text`` whose header line starts with
    ``header``; header and rule excluded."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(header))
    block = []
    for ln in lines[start + 2 :]:
        if not ln.startswith("|"):
            break
        block.append([c.strip() for c in ln.strip().strip("|").split("|")])
    return block


def _ticked(cell: str) -> list[str]:
    return re.findall(r"`([^`]+)`", cell)


def _plain(value: Any) -> Any:
    """A model default as JSON would carry it (tuples are lists)."""
    return json.loads(json.dumps(value, default=list))


GLANCE = {row[0].strip("`"): _ticked(row[2]) for row in _table(_section("Every message at a glance"))}


def test_the_table_lists_every_message_type_of_the_code() -> None:
    assert list(GLANCE) == list(m._TYPES)
    assert set(MODELS) == set(m._TYPES)


@pytest.mark.parametrize("kind", m._TYPES)
def test_every_documented_field_and_default_is_the_model_s(kind: str) -> None:
    model = MODELS[kind]
    fields = {n: f for n, f in model.model_fields.items() if n not in ("v", "type")}
    documented: dict[str, Any] = {}
    for item in GLANCE[kind]:
        name, _, default = item.partition("=")
        documented[name] = json.loads(default) if default else ...
    assert list(documented) == list(fields), f"{kind}: the document lists {list(documented)}, the model {list(fields)}"
    for name, field in fields.items():
        if field.is_required():
            assert documented[name] is ..., f"{kind}.{name} is required in the code, optional in the document"
        else:
            want = _plain(field.get_default(call_default_factory=True))
            assert documented[name] == want, f"{kind}.{name}: documented default {documented[name]!r}, code {want!r}"


EXAMPLES = [ln.strip() for ln in _section("5. JSON messages").splitlines() if ln.startswith('    {"v":1')]


def test_every_message_type_has_an_example_that_parses() -> None:
    seen = {m.parse_message(text).type for text in EXAMPLES}
    assert seen >= set(m._TYPES) - {"feedback_mode"}, f"no example for {set(m._TYPES) - seen}"


def _keys(title: str) -> list[str]:
    return [row[0].strip("`") for row in _table(_section("5. JSON messages").split(title, 1)[1])]


def _real_session_messages() -> tuple[dict[str, Any], dict[str, Any]]:
    """``welcome.session`` and ``session.state`` as the code builds them for an instructor and a trainee."""
    service = SessionService(SessionRegistry(), ManipulatorLimits(), "http://127.0.0.1:8800")
    _, links = service.create("Tuesday class", 0)
    tokens = {role: url.split("#join=", 1)[1] for role, url in links.items()}
    service.join(m.JoinMsg(token=tokens["instructor"]), 1)
    _, out = service.join(m.JoinMsg(token=tokens["trainee"], name="Dr. J"), 2)
    welcome = next(o.msg for o in out if isinstance(o.msg, m.WelcomeMsg))
    state = next(o.msg for o in out if isinstance(o.msg, m.SessionStateMsg))
    return welcome.session, state.state


def test_session_objects_are_documented_key_for_key() -> None:
    session, state = _real_session_messages()
    documented_session = _keys("The `welcome.session` object:")
    assert documented_session == list(session)
    assert _keys("The `session.state` object:") == [k for k in state if k not in session]
    rows = _table(_section("5. JSON messages").split("The `welcome.session` object:", 1)[1])
    participants = next(r for r in rows if r[0] == "`participants`")
    assert _ticked(participants[1]) == list(session["participants"][0])
    # the documented example has exactly the real shape
    example = next(json.loads(t) for t in EXAMPLES if '"type":"session"' in t)
    assert list(example["state"]) == list(state)
    assert [p["name"] for p in session["participants"]] == ["instructor", "Dr. J"]  # name default = the role


ACTIONS = {
    "`command`": Action.COMMAND,
    "`stop`": Action.STOP,
    "`control` `arm`": Action.ARM,
    "`control` `emergency_stop`": Action.EMERGENCY_STOP,
    "`control` `grant`": Action.GRANT_CONTROL,
    "`control` `revoke`": Action.REVOKE_CONTROL,
    "`control` `take`": Action.TAKE_CONTROL,
    "`feedback_mode`": Action.SET_FEEDBACK,
}


def test_role_matrix_is_the_code_s() -> None:
    rows = _table(_section("The role matrix"))
    assert [r[0] for r in rows] == list(ACTIONS)
    for row in rows:
        action = ACTIONS[row[0]]
        for role, cell in zip((Role.INSTRUCTOR, Role.TRAINEE, Role.OBSERVER), row[1:], strict=True):
            without, with_control = is_allowed(role, action, False), is_allowed(role, action, True)
            want = "yes" if without else ("with control" if with_control and role is not Role.OBSERVER else "no")
            assert cell == want, f"{row[0]} for {role.value}: document says {cell!r}, code {want!r}"


def test_rate_limit_figures_are_the_code_s() -> None:
    limit = CommandRateLimit()
    text = _section("The role matrix")
    assert f"**{limit.rate_hz:.0f} commands/s** sustained with a burst\nof {limit.burst:.0f}" in text


def test_binary_section_tags_are_the_code_s() -> None:
    rows = _table(_section("3.2 Sections"), "| tag | name |")
    documented = {row[1]: int(row[0], 16) for row in rows}
    code = {name.removeprefix("TAG_"): value for name, value in vars(telemetry).items() if name.startswith("TAG_")}
    assert documented == code


# ---- on real sites -------------------------------------------------------------------------------------------
def test_order_after_join_and_renumbered_manip_seq(sites: Any, tmo: Callable[[float], float]) -> None:
    """As section 2 says: link, hello, chart, welcome, session, then frames; MANIP's last_command_seq is the
    operation site's own numbering, not the client's seq."""
    from tests.wsutil import open_joined, recv_frame, recv_json

    o = sites.operation
    with open_joined(o.ws_url, o.tokens["instructor"], "") as c:
        order: list[str] = []
        while len(order) < 5:
            data = c.recv(timeout=tmo(5))
            assert isinstance(data, str), f"a binary frame before the session state (got {order})"
            msg = json.loads(data)
            if msg["type"] == "hello":
                assert msg["site"] == "surgery"  # relayed unchanged, as section 5 says
            if msg["type"] not in ("pong", "status", "event"):
                order.append(msg["type"])
        assert order == ["link", "hello", "chart", "welcome", "session"]
        c.send(m.dump_message(m.ControlMsg(action="arm")))
        recv_json(c, lambda msg: msg["type"] == "session" and msg["state"]["armed"], tmo(5))
        c.send(m.dump_message(m.CommandMsg(seq=1000, insert_mm_s=0.0, rotate_deg_s=0.0, t_client_ns=0)))
        frame = recv_frame(c, tmo(5))
        while frame.manip is None or frame.manip.last_command_seq == 0:
            frame = recv_frame(c, tmo(5))
        assert frame.manip is not None and 0 < frame.manip.last_command_seq < 1000, frame.manip
