"""Optional TLS: the surgery site over wss:// with the operation site checking its certificate, and the
operation site itself over https/wss for browsers (docs/security.md, "TLS")."""

from __future__ import annotations

import ssl
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import trustme
from websockets.sync.client import connect

from app.errors import ConfigError
from app.operation_site.server import create_app as create_operation_app
from app.operation_site.settings import OperationSettings
from app.protocol.messages import JoinMsg, dump_message
from app.protocol.telemetry import decode_telemetry
from app.serving import make_config
from app.surgery_site.server import create_app as create_surgery_app
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld
from app.surgery_site.world import make_tracker


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("pki")
    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1", "localhost")
    paths = {"ca": d / "ca.pem", "cert": d / "cert.pem", "key": d / "key.pem"}
    ca.cert_pem.write_to_path(paths["ca"])
    cert.cert_chain_pems[0].write_to_path(paths["cert"])
    cert.private_key_pem.write_to_path(paths["key"])
    return paths


def test_both_sites_over_tls(
    serve: Callable[..., Any], link_token: str, pki: dict[str, Path], wait: Callable[..., Any], tmo: Any
) -> None:
    tls = {"tls_cert": str(pki["cert"]), "tls_key": str(pki["key"])}
    s_settings = SurgerySettings(link_token=link_token, port=0, source="simple")
    world = SimpleWorld(limits=s_settings.limits, fps=s_settings.fps, now_ns=time.monotonic_ns())
    s = serve(create_surgery_app(s_settings, world, make_tracker(s_settings, world)), **tls)
    url = f"wss://127.0.0.1:{s.port}"

    # Without the CA the operation site refuses the surgery site's certificate and keeps retrying.
    untrusting = serve(create_operation_app(OperationSettings(link_token=link_token, surgery_url=url, port=0)))
    wait(lambda: "CERTIFICATE" in untrusting.site.link.state.detail.upper(), 10, "a certificate refusal")
    assert not untrusting.site.link.up

    o_settings = OperationSettings(link_token=link_token, surgery_url=url, port=0, surgery_ca=pki["ca"])
    o = serve(create_operation_app(o_settings), **tls)
    wait(lambda: o.site.link.up, 10, "the wss:// link")
    _, links = o.site.sessions.create("tls", time.monotonic_ns())
    ctx = ssl.create_default_context(cafile=str(pki["ca"]))
    with connect(f"wss://127.0.0.1:{o.port}/ws", ssl=ctx, open_timeout=5) as b:
        b.send(dump_message(JoinMsg(token=links["observer"].split("#join=")[1])))
        deadline = time.monotonic() + tmo(10)
        while time.monotonic() < deadline:
            m = b.recv(timeout=tmo(5))
            if isinstance(m, bytes):
                assert decode_telemetry(m).relay is not None
                break
        else:
            pytest.fail("no telemetry over wss://")


def test_tls_needs_both_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="both"):
        make_config(object(), "127.0.0.1", 0, tls_cert="x.pem")
    with pytest.raises(ConfigError, match="does not exist"):
        make_config(object(), "127.0.0.1", 0, tls_cert=str(tmp_path / "a"), tls_key=str(tmp_path / "b"))
