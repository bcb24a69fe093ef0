"""The 3D view through the operation site's own origin (/3d/): refused without a session's ticket, served with
one, its WebSocket relayed to viser both ways; viser itself listens on 127.0.0.1 only. Real uvicorn servers, a
real viser, real sockets (app/operation_site/scene_proxy.py, scene_gate.py)."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import msgspec
import numpy as np
import pytest
import viser
import zstandard
from viser import _messages
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from app.operation_site.assemble import build_operation_app
from app.operation_site.settings import OperationSettings
from app.sessions.scene_gate import LIVE, SceneAccessDenied, SceneGate
from app.viewer.scene import SceneServer, SceneSettings

SUBPROTOCOL = f"viser-v{viser.__version__}"


# ------------------------------------------------------------------------------------------ the gate (pure)
def test_tickets_are_single_use_short_lived_and_scoped() -> None:
    now = [0.0]
    gate = SceneGate(clock_s=lambda: now[0], ticket_ttl_s=60, grant_ttl_s=3600)
    t = gate.issue_ticket(LIVE, "s1")
    grant = gate.redeem(t, LIVE)
    assert gate.admits(grant, LIVE) and not gate.admits(grant, "replay:abc") and not gate.admits(None, LIVE)
    with pytest.raises(SceneAccessDenied, match="already used"):
        gate.redeem(t, LIVE)
    late = gate.issue_ticket(LIVE, "s1")
    now[0] = 61.0
    with pytest.raises(SceneAccessDenied, match="expired"):
        gate.redeem(late, LIVE)
    other = gate.issue_ticket("replay:abc", "s1")
    with pytest.raises(SceneAccessDenied, match="another view"):
        gate.redeem(other, LIVE)
    with pytest.raises(SceneAccessDenied):  # and it died with the wrong try
        gate.redeem(other, "replay:abc")
    now[0] = 61.0 + 3601.0
    assert not gate.admits(grant, LIVE)  # grants expire too
    with pytest.raises(ValueError, match="scope"):
        gate.issue_ticket("replay:../x", "s1")
    r = gate.redeem(gate.issue_ticket("replay:abc", "s1"), "replay:abc")
    gate.revoke_scope("replay:abc")
    assert not gate.admits(r, "replay:abc")


def test_revoking_a_sessions_links_forgets_their_3d_tickets_and_grants() -> None:
    gate = SceneGate()
    trainee = gate.redeem(gate.issue_ticket(LIVE, "s1/trainee"), LIVE)
    observer = gate.redeem(gate.issue_ticket(LIVE, "s1/observer"), LIVE)
    other = gate.redeem(gate.issue_ticket(LIVE, "s2/trainee"), LIVE)
    replay = gate.redeem(gate.issue_ticket("replay:r1", "s1"), "replay:r1")
    pending = gate.issue_ticket(LIVE, "s1/trainee")
    assert gate.revoke_session("s1", {"trainee"}) == 2  # the grant and the unused ticket
    assert not gate.admits(trainee, LIVE) and gate.admits(observer, LIVE) and gate.admits(other, LIVE)
    with pytest.raises(SceneAccessDenied):
        gate.redeem(pending, LIVE)
    assert gate.admits(replay, "replay:r1")  # a role's revoke leaves the session's replays
    gate.revoke_session("s1")  # the session ended: everything of it
    assert not gate.admits(observer, LIVE) and not gate.admits(replay, "replay:r1") and gate.admits(other, LIVE)


# ------------------------------------------------------------------------------------------ real servers
@pytest.fixture
def scene_site(surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any]) -> Iterator[Any]:
    sc = SceneServer(SceneSettings(mesh_voxel_mm=2.0))
    o = operation(surgery(), components=(sc,))
    wait(lambda: sc.server is not None, 30, "the 3D view to start")
    yield o, sc


def _grant(base: str, token: str) -> tuple[str, httpx.Response]:
    with httpx.Client(base_url=base, timeout=10) as api:
        r = api.post("/api/3d/ticket", headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 200, r.text
        url = r.json()["url"]
        assert url.startswith("/3d/?ticket=")
        redeemed = api.get(url)  # not followed: the 303 carries the cookie
    return redeemed.cookies["telecath_3d"], redeemed


def _viser_messages(raw: bytes) -> list[dict[str, Any]]:
    """One window of viser's wire format: 8-byte sizes, zstd-compressed msgpack, then raw buffers."""
    size, packed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + packed], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])


def _ws(o: Any, grant: str | None, origin: str | None = None) -> ClientConnection:
    headers = {"Cookie": f"telecath_3d={grant}"} if grant else {}
    if origin:
        headers["Origin"] = origin
    return connect(
        f"{o.ws_url}/3d", subprotocols=[SUBPROTOCOL], additional_headers=headers, compression=None, open_timeout=10
    )


def test_3d_view_refused_without_an_invitation(scene_site: Any) -> None:
    o, sc = scene_site
    with httpx.Client(base_url=o.base_url, timeout=10) as api:
        assert api.get("/3d/").status_code == 401  # no grant cookie
        assert api.get("/3d/", headers={"Cookie": "telecath_3d=forged"}).status_code == 401
        assert api.post("/api/3d/ticket").status_code == 401
        assert api.post("/api/3d/ticket", headers={"Authorization": "Bearer nope"}).status_code == 403
        r = api.get("/3d/?ticket=made-up")
        assert r.status_code == 403 and "ticket" in r.text and "telecath_3d" not in r.cookies
        r = api.get("/3d?ticket=made-up")  # the bare path keeps its query on the way to /3d/
        assert r.status_code == 307 and r.headers["location"] == "/3d/?ticket=made-up"
    for grant in (None, "forged"):
        with pytest.raises(InvalidStatus) as err:
            _ws(o, grant)
        assert err.value.response.status_code == 403
    # viser itself is on loopback only: nothing else of this machine reaches it.
    assert sc.settings.host == "127.0.0.1"


def test_3d_view_served_with_a_ticket_and_websocket_relayed_both_ways(scene_site: Any, wait: Any) -> None:
    o, sc = scene_site
    grant, redeemed = _grant(o.base_url, o.tokens["trainee"])
    assert redeemed.status_code == 303 and redeemed.headers["location"] == "/3d/"  # the ticket leaves the URL
    cookie = redeemed.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "path=/3d" in cookie
    with httpx.Client(base_url=o.base_url, timeout=10) as api:
        page = api.get("/3d/", headers={"Cookie": f"telecath_3d={grant}"})
        direct = httpx.get(f"http://127.0.0.1:{sc.port}/", timeout=10)
        assert page.status_code == 200 and page.content == direct.content  # viser's own client page
        assert "frame-ancestors 'self'" in page.headers["content-security-policy"]
        with pytest.raises(SceneAccessDenied):  # the ticket was used up by the redirect
            o.site.scene_gate.redeem(redeemed.request.url.params["ticket"], LIVE)
        assert api.get("/3d/?websocket=ws://elsewhere:1", headers={"Cookie": f"telecath_3d={grant}"}).status_code == 303
    assert o.site.views()["scene"] == "/3d/"

    with _ws(o, grant) as c:
        assert c.subprotocol == SUBPROTOCOL
        # viser -> browser: the scene's nodes arrive as viser's own messages.
        names: set[str] = set()
        deadline = time.monotonic() + 20
        while "/catheter/tip" not in names and time.monotonic() < deadline:
            m = c.recv(timeout=10)
            assert isinstance(m, bytes)
            names |= {str(msg.get("name")) for msg in _viser_messages(m)}
        assert "/catheter/tip" in names, f"no scene node came through the relay: {sorted(names)[:20]}"
        # browser -> viser: a camera message reaches viser's client handle.
        cam = _messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(1.0, 2.0, 3.0),
            fov=1.0,
            near=0.01,
            far=1000.0,
            image_height=480,
            image_width=640,
            look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, -1.0, 0.0),
        )
        c.send(msgspec.msgpack.encode(cam.as_serializable_dict()))

        def camera_arrived() -> bool:
            for client in sc.server.get_clients().values():
                if client.camera._state.update_timestamp != 0.0:
                    return bool(np.allclose(client.camera.position, (1.0, 2.0, 3.0)))
            return False

        wait(camera_arrived, 10, "the camera message at viser")
    wait(lambda: not sc.server.get_clients(), 10, "viser to see the relayed socket close")


def test_viser_refusal_is_relayed_with_its_close_code(scene_site: Any) -> None:
    """A client of another viser version: viser closes with 1002 and its reason, and the relay passes both on
    (the browser's socket then closes too, instead of hanging)."""
    from websockets.exceptions import ConnectionClosedError

    o, _ = scene_site
    grant, _ = _grant(o.base_url, o.tokens["trainee"])
    with connect(
        f"{o.ws_url}/3d",
        subprotocols=["viser-v0.0.1"],
        additional_headers={"Cookie": f"telecath_3d={grant}"},
        open_timeout=10,
    ) as c:
        assert c.subprotocol == "viser-v0.0.1"
        with pytest.raises(ConnectionClosedError) as closed:
            while True:
                c.recv(timeout=10)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1002
    assert "mismatch" in closed.value.rcvd.reason.lower()


def test_3d_socket_refuses_a_foreign_origin(scene_site: Any) -> None:
    o, _ = scene_site
    grant, _ = _grant(o.base_url, o.tokens["observer"])
    with pytest.raises(InvalidStatus) as err:
        _ws(o, grant, origin="http://evil.example")
    assert err.value.response.status_code == 403
    with _ws(o, grant, origin=o.base_url) as c:  # the site's own origin is fine
        assert isinstance(c.recv(timeout=10), bytes)


def test_viser_binds_loopback_even_when_the_site_listens_everywhere(link_token: str) -> None:
    settings = OperationSettings(link_token=link_token, surgery_url="ws://127.0.0.1:9", host="0.0.0.0", port=0)
    args = argparse.Namespace(impair=None, no_3d=False, scene_port=0, wiimote="none", igtl_port=None)
    app = build_operation_app(settings, args)
    (scene,) = [c for c in app.state.site.components if c.name == "scene"]
    assert scene.settings.host == "127.0.0.1"


def test_one_certificate_covers_the_3d_view(
    surgery: Callable[..., Any], serve: Callable[..., Any], link_token: str, tmp_path: Any, wait: Any
) -> None:
    """With --tls-cert the chart and the 3D view share the site's one https/wss origin (viser stays plain
    on loopback behind it)."""
    import ssl

    import trustme

    from app.operation_site.server import create_app as create_operation_app

    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1")
    cert_path, key_path = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert.cert_chain_pems[0].write_to_path(cert_path)
    cert.private_key_pem.write_to_path(key_path)
    sc = SceneServer(SceneSettings(mesh_voxel_mm=2.0))
    settings = OperationSettings(link_token=link_token, surgery_url=surgery().ws_url, port=0)
    o = serve(create_operation_app(settings, (sc,)), tls_cert=str(cert_path), tls_key=str(key_path))
    wait(lambda: sc.server is not None, 30, "the 3D view to start")
    _, links = o.site.sessions.create("tls", time.monotonic_ns())
    token = links["trainee"].split("#join=", 1)[1]
    ctx = ssl.create_default_context()
    ca.configure_trust(ctx)
    base = f"https://127.0.0.1:{o.port}"
    with httpx.Client(base_url=base, verify=ctx, timeout=10) as api:
        url = api.post("/api/3d/ticket", headers={"Authorization": f"Bearer {token}"}).json()["url"]
        redeemed = api.get(url)
        assert redeemed.status_code == 303 and "secure" in redeemed.headers["set-cookie"].lower()
        grant = redeemed.cookies["telecath_3d"]
        assert api.get("/3d/", headers={"Cookie": f"telecath_3d={grant}"}).status_code == 200
    with connect(
        f"wss://127.0.0.1:{o.port}/3d",
        ssl=ctx,
        subprotocols=[SUBPROTOCOL],
        additional_headers={"Cookie": f"telecath_3d={grant}"},
        compression=None,
        open_timeout=10,
    ) as c:
        assert c.subprotocol == SUBPROTOCOL and _viser_messages(c.recv(timeout=10))


def test_a_revoked_link_loses_its_open_3d_view(scene_site: Any, wait: Any, tmo: Callable[[float], float]) -> None:
    """The instructor revokes the trainee link: the trainee's open 3D socket is closed with 1008 and the page
    refused; the observer's 3D view stays; ending the session closes that one too."""
    from websockets.exceptions import ConnectionClosed

    o, _ = scene_site
    sid = next(iter(o.site.sessions.registry.sessions())).session_id
    trainee, _ = _grant(o.base_url, o.tokens["trainee"])
    observer, _ = _grant(o.base_url, o.tokens["observer"])
    auth = {"Authorization": f"Bearer {o.tokens['instructor']}"}
    with _ws(o, trainee) as t, _ws(o, observer) as ob, httpx.Client(base_url=o.base_url, timeout=10) as api:
        t.recv(timeout=tmo(10)), ob.recv(timeout=tmo(10))  # both relayed
        r = api.post(f"/api/sessions/{sid}/revoke", json={"roles": ["trainee"]}, headers=auth)
        assert r.status_code == 200, r.text
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                t.recv(timeout=tmo(10))
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
        assert api.get("/3d/", headers={"Cookie": f"telecath_3d={trainee}"}).status_code == 401
        ob.recv(timeout=tmo(10))  # the observer's view goes on
        assert api.post(f"/api/sessions/{sid}/end", headers=auth).status_code == 200
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                ob.recv(timeout=tmo(10))
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
