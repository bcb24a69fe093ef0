"""The broker over TLS: ``telecath broker --tls-cert/--tls-key`` puts them in the nats-server config; a site with
``tls://`` and the CA in its credentials file joins the rig; a client that does not trust that CA is refused."""

from __future__ import annotations

import asyncio
import ssl
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import nats
import pytest
import trustme

from app.broker.config import BrokerConfig
from app.broker.credentials import BrokerCredentials
from app.broker.server import BrokerServer
from app.operation_site.server import create_app as create_operation_app
from app.operation_site.settings import OperationSettings
from app.surgery_site.server import create_app as create_surgery_app
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld
from app.surgery_site.world import make_tracker
from tests.broker.conftest import RIG
from tests.conftest import wait_until
from tests.timeouts import scaled


@pytest.fixture
def tls_broker(tmp_path: Path) -> Iterator[tuple[BrokerServer, Path, Path]]:
    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1", "localhost")
    cert_pem, key_pem, ca_pem = tmp_path / "cert.pem", tmp_path / "key.pem", tmp_path / "ca.pem"
    cert.private_key_and_cert_chain_pem.write_to_path(str(cert_pem))
    cert.private_key_pem.write_to_path(str(key_pem))
    ca.cert_pem.write_to_path(str(ca_pem))
    b = BrokerServer(tmp_path / "broker", port=0, tls_cert=str(cert_pem), tls_key=str(key_pem), ca=str(ca_pem))
    b.start(timeout_s=scaled(20))
    try:
        yield b, cert_pem, key_pem
    finally:
        b.stop()


def test_sites_join_a_rig_through_a_tls_broker(
    tls_broker: tuple[BrokerServer, Path, Path], serve: Any, link_token: str
) -> None:
    b, cert_pem, key_pem = tls_broker
    assert b.url.startswith("tls://")
    conf = (b.data_dir / "nats.conf").read_text()
    assert str(cert_pem) in conf and str(key_pem) in conf

    def cfg(role: str, site: str = "") -> BrokerConfig:
        return BrokerConfig(b.url, RIG, BrokerCredentials.read(b.credentials(role)), site=site)

    settings = SurgerySettings(link_token=link_token, port=0, start_armed=True)
    world = SimpleWorld(limits=settings.limits, fps=settings.fps, now_ns=time.monotonic_ns())
    s = serve(create_surgery_app(settings, world, make_tracker(settings, world), broker=cfg("surgery")))
    o = serve(create_operation_app(OperationSettings(link_token=link_token, port=0), broker=cfg("operation", "milan")))
    wait_until(lambda: o.site.link.up and o.site.link.holds(), 20, "the link over TLS")
    wait_until(lambda: o.site.frames_relayed > 5, 10, "frames over TLS")
    assert s.site.broker.connected

    async def untrusting_client() -> str:
        cr = BrokerCredentials.read(b.credentials("viewer"))
        try:
            nc = await nats.connect(
                b.url,
                user=cr.user,
                password=cr.password,
                tls=ssl.create_default_context(),  # the system's CAs: ours is not among them
                allow_reconnect=False,
                connect_timeout=2,
                max_reconnect_attempts=0,
            )
        except Exception as exc:
            return type(exc).__name__ + str(exc)
        await nc.close()
        return ""

    refused = asyncio.run(untrusting_client())
    assert refused, "a client that does not trust the broker's CA connected"
