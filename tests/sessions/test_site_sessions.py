"""Sessions on a real operation site: joining, origin checks, role checks on live commands, the API, the CLI."""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from app.cli import main
from app.protocol.messages import CommandMsg, ControlMsg, JoinMsg, PingMsg, dump_message
from tests.wsutil import join, recv_json

KEY = "instructor-key-for-tests-0123"


def _join(o: Any, role: str) -> ClientConnection:
    return join(o.ws_url, o.tokens[role], role, 5)[0]


@pytest.fixture
def site(surgery: Any, operation: Any, wait: Any, tmp_path: Path) -> Any:
    s = surgery()
    o = operation(s, instructor_key=KEY, db_path=tmp_path / "rec.sqlite")
    wait(lambda: o.site.link.up, 10, "the link")
    return o


@pytest.mark.parametrize(
    "first",
    [
        None,  # nothing at all: refused when join_timeout runs out
        dump_message(PingMsg(id=1, t0_ns=0)),
        dump_message(JoinMsg(token="x" * 43)),
        "{not json",
        b"\x00\x01 a binary frame instead of join",
    ],
)
def test_join_is_required(
    surgery: Any, operation: Any, first: str | bytes | None, tmo: Callable[[float], float]
) -> None:
    o = operation(surgery(), join_timeout_s=0.3)
    with connect(o.ws_url + "/ws", compression=None, open_timeout=tmo(5)) as c:
        if first is not None:
            c.send(first)
        err = json.loads(c.recv(timeout=tmo(5)))
        assert err["type"] == "error" and err["code"] == "unauthorized" and err["detail"]
        if isinstance(first, bytes):
            assert "JSON join message" in err["detail"], err
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                assert not isinstance(c.recv(timeout=tmo(5)), bytes), "telemetry before joining"
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008


def test_foreign_origin_refused(site: Any, tmo: Callable[[float], float]) -> None:
    with connect(site.ws_url + "/ws", origin="http://evil.example", open_timeout=5) as c:  # type: ignore[arg-type]
        with pytest.raises(ConnectionClosed) as closed:
            c.recv(timeout=tmo(5))
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
        assert "origin" in closed.value.rcvd.reason
    # The site's own origin is fine.
    with connect(site.ws_url + "/ws", origin=site.base_url, open_timeout=5) as c:  # type: ignore[arg-type]
        c.send(dump_message(JoinMsg(token=site.tokens["observer"])))
        recv_json(c, lambda m: m["type"] == "welcome", tmo(5))


def test_live_role_checks(site: Any, tmo: Callable[[float], float], wait: Any) -> None:
    inst = _join(site, "instructor")
    obs = _join(site, "observer")
    tr = _join(site, "trainee")
    try:
        for c, code in ((obs, "forbidden"), (tr, "forbidden")):
            c.send(dump_message(CommandMsg(seq=1, insert_mm_s=5.0, rotate_deg_s=0.0, t_client_ns=0)))
            err = recv_json(c, lambda m: m["type"] == "error", tmo(5))
            assert err["code"] == code
        obs.send(dump_message(ControlMsg(action="take")))
        assert recv_json(obs, lambda m: m["type"] == "error", tmo(5))["code"] == "forbidden"
        # The instructor (holding control) drives; a replayed seq is refused; the link survives.
        inst.send(dump_message(CommandMsg(seq=5, insert_mm_s=5.0, rotate_deg_s=0.0, t_client_ns=0)))
        inst.send(dump_message(CommandMsg(seq=5, insert_mm_s=5.0, rotate_deg_s=0.0, t_client_ns=0)))
        assert recv_json(inst, lambda m: m["type"] == "error", tmo(5))["code"] == "replayed"
        inst.send(dump_message(CommandMsg(seq=6, insert_mm_s=500.0, rotate_deg_s=0.0, t_client_ns=0)))
        assert "beyond the limit" in recv_json(inst, lambda m: m["type"] == "error", tmo(5))["detail"]
        inst.send(dump_message(CommandMsg(seq=7, insert_mm_s=0.0, rotate_deg_s=0.0, t_client_ns=0)))
        # Hand-off is announced to everyone.
        tr_id = next(
            p["id"]
            for p in site.site.sessions.registry.sessions()[0].public()["participants"]
            if p["name"] == "trainee"
        )
        inst.send(dump_message(ControlMsg(action="grant", target=tr_id)))
        state = recv_json(obs, lambda m: m["type"] == "session" and m["state"]["controller"] == tr_id, tmo(5))
        assert state["state"]["controller"] == tr_id
    finally:
        for c in (inst, obs, tr):
            c.close()


def test_api_and_cli(site: Any, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    api = httpx.Client(base_url=site.base_url, timeout=5)
    assert api.post("/api/sessions", json={"name": "x"}).status_code == 401
    assert api.post("/api/sessions", json={"name": "x"}, headers={"Authorization": "Bearer wrong"}).status_code == 403
    r = api.post("/api/sessions", json={"name": "Class B"}, headers={"Authorization": f"Bearer {KEY}"})
    assert r.status_code == 200 and set(r.json()["links"]) == {"instructor", "trainee", "observer"}
    other = r.json()
    listed = api.get("/api/sessions", headers={"Authorization": f"Bearer {KEY}"}).json()
    assert {s["name"] for s in listed} == {"test session", "Class B"}

    sid = site.site.sessions.registry.sessions()[0].session_id
    obs = {"Authorization": f"Bearer {site.tokens['observer']}"}
    assert api.get(f"/api/recordings/{sid}", headers=obs).status_code == 200
    foreign = {"Authorization": "Bearer " + other["links"]["observer"].split("#join=")[1]}
    assert api.get(f"/api/recordings/{sid}", headers=foreign).status_code == 403
    assert api.get(f"/api/recordings/{sid}/export.csv", headers=obs).status_code == 403
    inst = {"Authorization": f"Bearer {site.tokens['instructor']}"}
    assert api.get(f"/api/recordings/{sid}/export.csv", headers=inst).text.startswith("frame_id,")
    # binary exports of the live recording: instructors only, readable by the mcap and Parquet readers
    viewer = _join(site, "observer")  # someone connected: frames are recorded, before the browser gets them
    while not isinstance(viewer.recv(timeout=5), bytes):
        pass
    viewer.close()
    assert api.get(f"/api/recordings/{sid}/export.mcap", headers=obs).status_code == 403
    assert api.get(f"/api/recordings/{sid}/export.xlsx", headers=inst).status_code == 404
    r = api.get(f"/api/recordings/{sid}/export.mcap", params={"mesh": "false"}, headers=inst, timeout=60)
    assert r.status_code == 200 and f"telecath-{sid}.mcap" in r.headers["content-disposition"]
    reader = make_reader(io.BytesIO(r.content))
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    topics = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert topics.get("/tip/2d", 0) >= 1 and topics["/tip/2d"] == topics["/delays"]
    r = api.get(f"/api/recordings/{sid}/export.parquet", headers=inst)
    assert (
        r.status_code == 200 and pq.read_table(io.BytesIO(r.content)).num_rows >= topics["/tip/2d"]
    )  # still recording
    api.close()

    monkeypatch.setenv("TELECATH_INSTRUCTOR_KEY", KEY)
    assert main(["sessions", "create", "--site", site.base_url, "--name", "from the CLI"]) == 0
    out = capsys.readouterr().out
    assert "from the CLI" in out and out.count("#join=") == 3
    monkeypatch.setenv("TELECATH_INSTRUCTOR_KEY", "wrong-key-0123456789")
    assert main(["sessions", "create", "--site", site.base_url, "--name", "nope"]) == 2
    assert "refused" in capsys.readouterr().err
