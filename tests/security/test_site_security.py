"""Security of the live sites (issue 15, items 8, 9 and 11) on real uvicorn servers with real sockets."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.protocol.messages import JoinMsg, PingMsg, dump_message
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


# ---- item 8: open information, API docs, DNS rebinding, Origin -------------------------------------------------


def test_operation_site_needs_a_credential_for_all_but_the_page_and_healthz(
    surgery: Any, operation: Any, tmo: Callable[[float], float]
) -> None:
    o = operation(surgery(), instructor_key=KEY)
    _, links = o.site.sessions.create("other", time.monotonic_ns())
    other_trainee = links["trainee"].split("#join=", 1)[1]
    with httpx.Client(base_url=o.base_url, timeout=tmo(5)) as api:
        assert api.get("/").status_code == 200 and api.get("/app.js").status_code == 200
        assert api.get("/healthz").status_code == 200
        for path in ("/docs", "/redoc", "/openapi.json"):
            assert api.get(path).status_code == 404, path
        for path in ("/api/status", "/api/views"):
            assert api.get(path).status_code == 401, path
            assert api.get(path, headers=_bearer("x" * 43)).status_code == 403, path
        assert api.get("/api/status", headers=_bearer(o.tokens["trainee"])).status_code == 403
        for secret in (o.tokens["instructor"], KEY):
            status = api.get("/api/status", headers=_bearer(secret))
            assert status.status_code == 200 and "recording" in status.json()
        for secret in (o.tokens["observer"], other_trainee, KEY):
            assert api.get("/api/views", headers=_bearer(secret)).json()["dashboard"] == "/dashboard"


def test_surgery_site_needs_the_link_token_for_all_but_healthz(
    surgery: Any, link_token: str, wait: Any, tmo: Callable[[float], float]
) -> None:
    s = surgery()
    wait(lambda: s.site.frames > 0, 5, "a first frame")
    with httpx.Client(base_url=s.base_url, timeout=tmo(5)) as api:
        assert api.get("/healthz").status_code == 200
        for path in ("/docs", "/redoc", "/openapi.json"):
            assert api.get(path).status_code == 404, path
        for path in ("/api/truth", "/api/status"):
            assert api.get(path).status_code == 401, path
            assert api.get(path, headers=_bearer("wrong-token-0123456789")).status_code == 401, path
            assert api.get(path, headers=_bearer(link_token)).status_code == 200, path


def test_api_docs_only_when_asked(surgery: Any, operation: Any, tmo: Callable[[float], float]) -> None:
    s = surgery(api_docs=True)
    o = operation(s, api_docs=True)
    for site in (s, o):
        assert httpx.get(site.base_url + "/openapi.json", timeout=tmo(5)).status_code == 200


def test_dns_rebinding_a_foreign_host_is_refused(surgery: Any, operation: Any, tmo: Callable[[float], float]) -> None:
    """A rebinding page sends Host (and Origin) of its own name: the HTTP API and /ws answer 400."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    o = operation(surgery(), instructor_key=KEY)
    evil = f"evil.example:{o.port}"
    with httpx.Client(base_url=o.base_url, timeout=tmo(5)) as api:
        refused = api.get("/", headers={"Host": evil})
        assert refused.status_code == 400 and "'evil.example'" in refused.text  # says what was wrong
        assert "--allowed-hosts" in refused.text and "TELECATH_ALLOWED_HOSTS" in refused.text  # and what to do
        assert api.get("/api/status", headers={"Host": evil, **_bearer(KEY)}).status_code == 400
        assert api.get("/api/status", headers={"Host": f"localhost:{o.port}", **_bearer(KEY)}).status_code == 200
    # The browser resolved evil.example to 127.0.0.1: the socket goes there, the handshake names evil.example.
    sock = socket.create_connection(("127.0.0.1", o.port), timeout=tmo(5))
    with pytest.raises(InvalidStatus) as refused:
        connect(f"ws://{evil}/ws", sock=sock, origin=f"http://{evil}", open_timeout=tmo(5))  # type: ignore[arg-type]
    sock.close()
    assert refused.value.response.status_code == 400


def test_public_url_and_allowed_hosts_are_answered(surgery: Any, operation: Any, tmo: Callable[[float], float]) -> None:
    o = operation(surgery(), public_url="https://telecath.example", allowed_hosts=("lab-pc.local",))
    for host in ("telecath.example", "lab-pc.local:8800", "127.0.0.1", "[::1]:8800", "LOCALHOST"):
        assert httpx.get(o.base_url + "/healthz", headers={"Host": host}, timeout=tmo(5)).status_code == 200, host
    assert httpx.get(o.base_url + "/healthz", headers={"Host": "other.example"}, timeout=tmo(5)).status_code == 400


@pytest.mark.parametrize(
    ("origin", "accepted"),
    [
        ("http://127.0.0.1:{port}", True),
        ("HTTP://127.0.0.1:{port}", True),
        ("evil://127.0.0.1:{port}", False),  # scheme is compared: it used to pass
        ("https://127.0.0.1:{port}", False),  # the site is served over http
        ("http://127.0.0.1:1", False),  # another port
        ("http://127.0.0.1", False),
        ("null", False),
    ],
)
def test_origin_is_compared_by_scheme_host_and_port(
    sites: Any, origin: str, accepted: bool, tmo: Callable[[float], float]
) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    o = sites.operation
    join_msg = dump_message(JoinMsg(token=o.tokens["observer"], name="obs"))
    with connect(o.ws_url + "/ws", origin=origin.format(port=o.port), open_timeout=tmo(5)) as c:  # type: ignore[arg-type]
        if accepted:
            c.send(join_msg)
            assert recv_type(c, "welcome", tmo(5))["role"] == "observer"
        else:
            with pytest.raises(ConnectionClosed) as closed:
                c.send(join_msg)
                while True:
                    c.recv(timeout=tmo(5))
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008


# ---- item 9: invitations expire, can be revoked, sessions end, links survive a restart --------------------------


def _refused(o: Any, token: str, tmo: Callable[[float], float]) -> str:
    """Join with ``token`` and expect the refusal: returns its detail."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(o.ws_url + "/ws", open_timeout=tmo(5)) as c:
        c.send(dump_message(JoinMsg(token=token, name="x")))
        err = recv_type(c, "error", tmo(5))
        assert err["code"] == "unauthorized"
        with pytest.raises(ConnectionClosed):
            while True:
                c.recv(timeout=tmo(5))
    return str(err["detail"])


def _closed_with(c: Any, tmo: Callable[[float], float]) -> tuple[int, str]:
    from websockets.exceptions import ConnectionClosed

    with pytest.raises(ConnectionClosed) as closed:
        while True:
            c.recv(timeout=tmo(5))
    assert closed.value.rcvd is not None
    return closed.value.rcvd.code, closed.value.rcvd.reason


def test_invitations_survive_a_restart_until_they_expire(
    surgery: Any, serve: Any, link_token: str, tmp_path: Path, tmo: Callable[[float], float]
) -> None:
    from app.operation_site.server import create_app
    from app.operation_site.settings import OperationSettings

    wall = [1_800_000_000 * 10**9]
    s = surgery()
    settings = OperationSettings(
        link_token=link_token,
        surgery_url=s.ws_url,
        port=0,
        instructor_key=KEY,
        db_path=tmp_path / "rec.sqlite",
        invitation_ttl_s=3600,
    )
    first = serve(create_app(settings, wall_ns=lambda: wall[0]))
    body = httpx.post(first.base_url + "/api/sessions", json={"name": "A"}, headers=_bearer(KEY), timeout=tmo(5))
    sid, links = body.json()["session_id"], body.json()["links"]
    assert set(body.json()["expires"]) == {"instructor", "trainee", "observer"}
    tok = {role: link.split("#join=", 1)[1] for role, link in links.items()}
    c, _ = join(first.ws_url, tok["trainee"], "t", tmo(5))
    c.close()
    r = httpx.post(
        f"{first.base_url}/api/sessions/{sid}/revoke", json={"roles": ["observer"]}, headers=_bearer(KEY), timeout=5
    )
    assert r.json()["revoked"] == ["observer"]
    first.stop()  # the operation site restarts

    wall[0] += 1800 * 10**9
    again = serve(create_app(settings, wall_ns=lambda: wall[0]))
    c, welcome = join(again.ws_url, tok["trainee"], "t", tmo(5))  # the old link still works
    c.close()
    assert welcome["role"] == "trainee" and welcome["session"]["session_id"] == sid
    assert httpx.get(f"{again.base_url}/api/recordings/{sid}", headers=_bearer(tok["trainee"]), timeout=5).is_success
    assert "unknown" in _refused(again, tok["observer"], tmo)  # revoked before the restart: stays revoked
    wall[0] += 1800 * 10**9  # an hour after it was issued
    assert "expired" in _refused(again, tok["trainee"], tmo)
    assert (
        httpx.get(f"{again.base_url}/api/recordings/{sid}", headers=_bearer(tok["trainee"]), timeout=5).status_code
        == 403
    )


def test_revoke_reissue_and_end_a_live_session(
    sites: Any, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmo: Callable[[float], float]
) -> None:
    from app.cli import main

    o = sites.operation
    sid = o.site.sessions.registry.sessions()[0].session_id
    api = f"{o.base_url}/api/sessions/{sid}"
    inst, _ = join(o.ws_url, o.tokens["instructor"], "inst", tmo(5))  # holds control
    tr, _ = join(o.ws_url, o.tokens["trainee"], "tr", tmo(5))
    obs, _ = join(o.ws_url, o.tokens["observer"], "obs", tmo(5))
    try:
        # Only the session's instructors may: a trainee's invitation is refused.
        r = httpx.post(api + "/revoke", json={}, headers=_bearer(o.tokens["trainee"]), timeout=5)
        assert r.status_code == 403 and r.json()["detail"].startswith("a trainee invitation does not give access to")
        # As the page does it: the instructor's own invitation as bearer.
        r = httpx.post(api + "/revoke", json={"roles": ["trainee"]}, headers=_bearer(o.tokens["instructor"]), timeout=5)
        assert r.json() == {"session_id": sid, "revoked": ["trainee"], "disconnected": 1}
        assert _closed_with(tr, tmo) == (1008, "your invitation was revoked by the instructor")
        assert "unknown" in _refused(o, o.tokens["trainee"], tmo)
        new = httpx.post(
            api + "/invitations", json={"role": "trainee"}, headers=_bearer(o.tokens["instructor"]), timeout=5
        ).json()
        c, welcome = join(o.ws_url, new["link"].split("#join=", 1)[1], "tr2", tmo(5))
        c.close()
        assert welcome["role"] == "trainee"
        # The CLI with the instructor's invitation as --key (the demo prints no key).
        assert (
            main(
                ["sessions", "invite", sid, "--site", o.base_url, "--role", "observer", "--key", o.tokens["instructor"]]
            )
            == 0
        )
        out = capsys.readouterr().out
        assert f"http://127.0.0.1:{o.port}/#join=" in out
        observer = out.rsplit("#join=", 1)[1].strip()
        # The CLI ends it: everyone is disconnected, control drops (the rig is stopped), nobody may join again.
        monkeypatch.setenv("TELECATH_INSTRUCTOR_KEY", o.site.instructor_key)
        assert main(["sessions", "end", sid, "--site", o.base_url]) == 0
        assert "ended; 2 disconnected" in capsys.readouterr().out
        for c in (inst, obs):
            assert _closed_with(c, tmo) == (1008, "the instructor ended the session")
        assert o.site.sessions.rig_holder() is None
        assert "unknown" in _refused(o, o.tokens["observer"], tmo)  # re-issued above
        assert "ended" in _refused(o, observer, tmo)
        assert main(["sessions", "revoke", sid, "--site", o.base_url, "--role", "observer"]) == 0
        assert "revoked observer" in capsys.readouterr().out
        assert main(["sessions", "invite", sid, "--site", o.base_url, "--role", "trainee"]) == 2  # 409: ended
    finally:
        for c in (inst, tr, obs):
            c.close()


def test_an_ended_sessions_links_open_only_its_recording(
    surgery: Any, serve: Any, link_token: str, tmp_path: Path, wait: Any, tmo: Callable[[float], float]
) -> None:
    """After ``end`` its instructor invitation no longer reaches the live site (dashboard, link impairment, views,
    status); it still opens the session's recording until it expires."""
    import argparse

    from app.operation_site.assemble import build_operation_app
    from app.operation_site.settings import OperationSettings

    s = surgery()
    settings = OperationSettings(
        link_token=link_token, surgery_url=s.ws_url, port=0, instructor_key=KEY, db_path=tmp_path / "rec.sqlite"
    )
    args = argparse.Namespace(impair="transparent", no_3d=True, scene_port=0, wiimote="none", igtl_port=None)
    o = serve(build_operation_app(settings, args))
    wait(lambda: o.site.link.up, 10, "the link")
    with httpx.Client(base_url=o.base_url, timeout=tmo(5)) as api:
        body = api.post("/api/sessions", json={"name": "A"}, headers=_bearer(KEY)).json()
        sid, inst = body["session_id"], body["links"]["instructor"].split("#join=", 1)[1]
        live = [("GET", "/api/views"), ("GET", "/api/status"), ("GET", "/api/delays"), ("GET", "/api/link")]
        for method, path in live:
            assert api.request(method, path, headers=_bearer(inst)).status_code == 200, path
        assert api.post(f"/api/sessions/{sid}/end", headers=_bearer(inst)).json()["ended"] is True
        for method, path in [*live, ("POST", "/api/link"), ("POST", "/api/feedback_mode")]:
            r = api.request(method, path, headers=_bearer(inst), json={"preset": "poor-link"})
            assert r.status_code == 403 and "has ended" in r.json()["detail"], (path, r.text)
        assert api.get(f"/api/recordings/{sid}", headers=_bearer(inst)).is_success
        assert api.get(f"/api/recordings/{sid}/export.csv", headers=_bearer(inst)).is_success
        assert api.get("/api/link", headers=_bearer(KEY)).json()["settings"]["description"] == "no impairment"


def test_a_reissued_link_names_the_port_the_site_listens_on(sites: Any, tmo: Callable[[float], float]) -> None:
    """Started with port 0 (as the demo does) and no --public-url, links must carry the bound port, not ':0'."""
    o = sites.operation
    sid = o.site.sessions.registry.sessions()[0].session_id
    with httpx.Client(base_url=o.base_url, timeout=tmo(5)) as api:
        new = api.post(
            f"/api/sessions/{sid}/invitations", json={"role": "observer"}, headers=_bearer(o.tokens["instructor"])
        )
        created = api.post("/api/sessions", json={"name": "B"}, headers=_bearer(o.site.instructor_key))
    links = [new.json()["link"], *created.json()["links"].values()]
    for link in links:
        assert link.startswith(f"http://127.0.0.1:{o.port}/#join="), link
    c, welcome = join(o.ws_url, links[0].split("#join=", 1)[1], "obs", tmo(5))
    c.close()
    assert welcome["role"] == "observer"


def test_the_recording_holds_no_token_or_key(
    tmp_path: Path, surgery: Any, operation: Any, tmo: Callable[[float], float]
) -> None:
    """A leaked recording file gives no working link: only SHA-256 digests of the invitations are kept."""
    db = tmp_path / "rec.sqlite"
    o = operation(surgery(), instructor_key=KEY, db_path=db)
    body = httpx.post(o.base_url + "/api/sessions", json={"name": "A"}, headers=_bearer(KEY), timeout=tmo(5)).json()
    tokens = [link.split("#join=", 1)[1] for link in body["links"].values()]
    new = httpx.post(
        f"{o.base_url}/api/sessions/{body['session_id']}/invitations",
        json={"role": "trainee"},
        headers=_bearer(KEY),
        timeout=tmo(5),
    ).json()
    tokens.append(new["link"].split("#join=", 1)[1])
    c, _ = join(o.ws_url, tokens[-1], "t", tmo(5))
    c.close()
    o.stop()
    raw = b"".join(p.read_bytes() for p in tmp_path.iterdir() if p.name.startswith("rec.sqlite"))
    for secret in [*tokens, *o.tokens.values(), KEY]:
        assert secret.encode() not in raw
    import hashlib

    assert hashlib.sha256(tokens[0].encode()).digest() in raw  # what is kept instead
