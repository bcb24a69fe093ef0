"""Security of the live sites (issue 15, items 8, 9 and 11) on real uvicorn servers with real sockets."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.protocol.messages import PingMsg, dump_message
from tests.wsutil import command, join, recv_json, recv_type

KEY = "instructor-key-for-tests-0123"


def _bearer(secret: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {secret}"}


def test_the_full_export_is_for_instructors_only(
    surgery: Any, operation: Any, tmp_path: Path, wait: Any, tmo: Callable[[float], float]
) -> None:
    """docs/sessions.md: everyone may replay; the export (every command, accepted or not) is for instructors."""
    o = operation(surgery(), instructor_key=KEY, db_path=tmp_path / "rec.sqlite")
    wait(lambda: o.site.link.up, 10, "the link")
    inst, _ = join(o.ws_url, o.tokens["instructor"], "inst", tmo(5))
    with inst:
        inst.send(command(1, 0.0))
        wait(lambda: o.site.commands_forwarded >= 1, 5, "the command")
    sid = o.site.sessions.registry.sessions()[0].session_id
    url = f"{o.base_url}/api/recordings/{sid}"
    for role in ("trainee", "observer"):
        doc = httpx.get(url, headers=_bearer(o.tokens[role]), timeout=tmo(5)).json()
        assert "commands" not in doc and doc["telemetry"] is not None and "metrics" in doc and "events" in doc
    for secret in (o.tokens["instructor"], KEY):
        doc = httpx.get(url, headers=_bearer(secret), timeout=tmo(5)).json()
        assert [c["seq"] for c in doc["commands"]] == [1]


def test_surgery_site_errors_go_to_the_rig_holders_session_and_instructors(
    surgery: Any, operation: Any, wait: Any, tmo: Callable[[float], float]
) -> None:
    """A command refused by the (disarmed) surgery site: its error reaches session A (which holds the rig) and
    the instructors of every session; B's trainee never sees it."""
    s = surgery(start_armed=False)
    o = operation(s)
    wait(lambda: o.site.link.up, 10, "the link")
    _, links = o.site.sessions.create("session B", time.monotonic_ns())
    b_tokens = {role: link.split("#join=", 1)[1] for role, link in links.items()}
    a_inst, _ = join(o.ws_url, o.tokens["instructor"], "a-inst", tmo(5))  # holds the rig
    a_obs, _ = join(o.ws_url, o.tokens["observer"], "a-obs", tmo(5))
    b_inst, _ = join(o.ws_url, b_tokens["instructor"], "b-inst", tmo(5))
    b_tr, _ = join(o.ws_url, b_tokens["trainee"], "b-tr", tmo(5))
    try:
        a_inst.send(command(1, 1.0))
        for c in (a_inst, a_obs, b_inst):
            err = recv_type(c, "error", tmo(5))
            assert err["code"] == "not_armed", err
        # Everything offered to B's trainee before this point arrives before the pong: no error among it.
        b_tr.send(dump_message(PingMsg(id=7, t0_ns=0)))
        seen: list[dict[str, Any]] = []
        recv_json(b_tr, lambda m: seen.append(m) or m["type"] == "pong", tmo(5))  # type: ignore[func-returns-value]
        assert [m for m in seen if m["type"] == "error"] == []
    finally:
        for c in (a_inst, a_obs, b_inst, b_tr):
            c.close()


@pytest.mark.parametrize("v", ["true", "1.0", '"1"'])
def test_a_boolean_version_is_refused_on_the_live_socket(sites: Any, v: str, tmo: Callable[[float], float]) -> None:
    c, _ = join(sites.operation.ws_url, sites.operation.tokens["observer"], "obs", tmo(5))
    with c:
        c.send(f'{{"type": "ping", "v": {v}, "id": 1, "t0_ns": 0}}')
        err = recv_type(c, "error", tmo(5))
        assert err["code"] == "bad_version"
        c.send(json.dumps({"type": "ping", "v": 1, "id": 2, "t0_ns": 0}))
        assert recv_type(c, "pong", tmo(5))["id"] == 2  # the socket stays open
