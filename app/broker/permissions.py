"""The nats-server configuration ``telecath broker`` generates (pure: data in, JSON text out).

One account (``TELECATH``, JetStream enabled) with one user per role, each with its own random password and
allow-lists of what it may publish and subscribe to (everything else is denied by the server):

- ``surgery``: publishes telemetry, images, events and refusals of every rig, writes the rigs' last values
  (hello, chart, status), reads the lease; subscribes to commands and clock pings; answers requests.
- ``operation``: subscribes to telemetry, images, events and refusals; publishes commands and clock pings;
  reads the last values and reads/writes the lease bucket (take, renew, hand off).
- ``viewer`` (a viewer-only relay): subscribes to telemetry, images and events, reads the last values and the
  lease, may ping the surgery site's clock (a read: the pong changes nothing); publishes no command and
  writes no key.
- ``admin``: creates the KV buckets at start (``telecath broker`` itself; never handed to a site).

The JetStream API subjects are those nats-py uses for ``key_value()``, ``get`` and compare-and-set
``create``/``update`` (``$KV.<bucket>.<key>`` publishes with an expected-revision header, acked to an inbox).
The nats-server config parser accepts JSON, so the file is written with ``json.dumps`` (no quoting bugs).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from app.broker.subjects import LAST_BUCKET, LEASE_BUCKET, PREFIX

__all__ = ["ACCOUNT", "ROLES", "BrokerUser", "role_permissions", "server_config"]

ACCOUNT = "TELECATH"
ROLES = ("surgery", "operation", "viewer")


@dataclass(frozen=True, slots=True)
class BrokerUser:
    role: str  # surgery | operation | viewer | admin
    user: str
    password: str


def _kv_read(bucket: str) -> list[str]:
    stream = f"KV_{bucket}"
    return [
        "$JS.API.INFO",
        f"$JS.API.STREAM.INFO.{stream}",
        f"$JS.API.DIRECT.GET.{stream}",
        f"$JS.API.DIRECT.GET.{stream}.>",
        f"$JS.API.STREAM.MSG.GET.{stream}",
    ]


def _kv_write(bucket: str) -> list[str]:
    return [f"$KV.{bucket}.>"]


def role_permissions(role: str) -> dict[str, Any]:
    """The ``permissions`` block of a role's user (allow-lists; the server denies the rest)."""
    rig = f"{PREFIX}.*"
    inbox = "_INBOX.>"  # replies: KV acks, clock pongs
    if role == "surgery":
        pub = [f"{rig}.telemetry", f"{rig}.images", f"{rig}.events", f"{rig}.errors.*"]
        pub += _kv_read(LAST_BUCKET) + _kv_write(LAST_BUCKET) + _kv_read(LEASE_BUCKET)
        sub = [f"{rig}.control", f"{rig}.clock", inbox]
        return {"publish": {"allow": pub}, "subscribe": {"allow": sub}, "allow_responses": True}
    if role == "operation":
        pub = [f"{rig}.control", f"{rig}.clock"]
        pub += _kv_read(LAST_BUCKET) + _kv_read(LEASE_BUCKET) + _kv_write(LEASE_BUCKET)
        sub = [f"{rig}.telemetry", f"{rig}.images", f"{rig}.events", f"{rig}.errors.*", inbox]
        return {"publish": {"allow": pub}, "subscribe": {"allow": sub}}
    if role == "viewer":
        pub = [f"{rig}.clock", *_kv_read(LAST_BUCKET), *_kv_read(LEASE_BUCKET)]
        sub = [f"{rig}.telemetry", f"{rig}.images", f"{rig}.events", inbox]
        return {"publish": {"allow": pub}, "subscribe": {"allow": sub}}
    if role == "admin":
        return {"publish": {"allow": [">"]}, "subscribe": {"allow": [">"]}}
    raise ValueError(f"unknown broker role {role!r}; one of {', '.join((*ROLES, 'admin'))}")


def server_config(
    *,
    host: str,
    port: int,
    store_dir: str,
    users: list[BrokerUser],
    tls_cert: str | None = None,
    tls_key: str | None = None,
    http_port: int | None = None,
) -> str:
    """The nats-server configuration (JSON) for these users, JetStream in ``store_dir``, TLS when given."""
    conf: dict[str, Any] = {
        "server_name": "telecath",
        "host": host,
        "port": port,
        "jetstream": {"store_dir": store_dir, "max_memory_store": 64 << 20, "max_file_store": 1 << 30},
        "accounts": {
            ACCOUNT: {
                "jetstream": "enabled",
                "users": [
                    {"user": u.user, "password": u.password, "permissions": role_permissions(u.role)} for u in users
                ],
            }
        },
        # A client that cannot take its messages within this long is a slow consumer and is cut off (the
        # newest-wins rule at the broker's edge: nobody waits for it). Sites reconnect by themselves.
        "write_deadline": "2s",
    }
    if http_port is not None:
        conf["http_port"] = http_port  # monitoring (/varz, /connz): loopback only, for the bench
    if tls_cert or tls_key:
        if not (tls_cert and tls_key):
            raise ValueError("TLS needs both --tls-cert and --tls-key")
        conf["tls"] = {"cert_file": tls_cert, "key_file": tls_key}
    return json.dumps(conf, indent=2)
