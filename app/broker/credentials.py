"""A site's broker credentials file (JSON, written 0600 by ``telecath broker``) and connecting with it: the
client options (:func:`connect_options`), the first connection, retried until the broker answers
(:func:`connect_retrying`), and telecath's KV buckets on it (:func:`buckets`). Both sides use them: the
operation site's :class:`~app.broker.link.BrokerLink` and the surgery site's
:class:`~app.broker.surgery_bridge.SurgeryBridge`.

``{"url": "nats://HOST:PORT", "role": "operation", "user": "...", "password": "...", "ca": null}``: one file per
role, so a viewer-only relay is handed the viewer's file and nothing more. ``ca`` names the CA bundle that
checks a ``tls://`` broker's certificate (None: the system's).
"""

from __future__ import annotations

import asyncio
import json
import os
import ssl
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import nats
from nats.errors import Error as NatsError

from app.broker.subjects import LAST_BUCKET, LEASE_BUCKET
from app.errors import ConfigError

__all__ = ["BrokerCredentials", "buckets", "connect_options", "connect_retrying"]

RETRY_FIRST_S, RETRY_MAX_S = 0.1, 2.0  # the first connection's back-off: doubled per failure up to the cap


@dataclass(frozen=True, slots=True)
class BrokerCredentials:
    url: str
    role: str
    user: str
    password: str
    ca: str | None = None

    def write(self, path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(asdict(self), f, indent=2)
        return path

    @classmethod
    def read(cls, path: Path) -> BrokerCredentials:
        """The credentials in ``path``; a ConfigError saying what is wrong (and where they come from) otherwise."""
        try:
            d = json.loads(path.read_text())
            return cls(str(d["url"]), str(d["role"]), str(d["user"]), str(d["password"]), d.get("ca"))
        except FileNotFoundError as exc:
            raise ConfigError(
                f"broker credentials {path} not found: `telecath broker` prints the folder it writes them to"
            ) from exc
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(
                f"{path} is not a telecath broker credentials file ({type(exc).__name__}: {exc})"
            ) from exc


def connect_options(creds: BrokerCredentials | None, url: str, name: str) -> dict[str, Any]:
    """Keyword arguments for ``nats.connect``: the server, the user, TLS when the URL asks for it, and
    reconnection forever (a site outlives its broker's restarts)."""
    opts: dict[str, Any] = {
        "servers": [url],
        "name": name,
        "allow_reconnect": True,
        "max_reconnect_attempts": -1,
        "reconnect_time_wait": 0.1,
        "connect_timeout": 2,
        "ping_interval": 2,
        "max_outstanding_pings": 2,
        "pending_size": 1 << 20,  # while the broker is away, at most 1 MiB waits (telemetry is not kept)
    }
    if creds is not None:
        opts["user"], opts["password"] = creds.user, creds.password
    if url.startswith("tls://"):
        ca = creds.ca if creds is not None else None
        opts["tls"] = ssl.create_default_context(cafile=ca)
    elif not url.startswith("nats://"):
        raise ConfigError(f"--broker must be nats://HOST:PORT or tls://HOST:PORT, got {url!r}")
    return opts


async def connect_retrying(opts: dict[str, Any], on_failure: Callable[[Exception, int, float], None]) -> Any:
    """``nats.connect(**opts)``, tried again until it succeeds (nats-py's own reconnection covers only a
    connection that was up once); ``on_failure(exc, attempt, retry_in_s)`` after each failed attempt."""
    delay, attempt = RETRY_FIRST_S, 0
    while True:
        attempt += 1
        try:
            return await nats.connect(**opts)
        except (NatsError, OSError, TimeoutError) as exc:
            on_failure(exc, attempt, delay)
            await asyncio.sleep(delay)
            delay = min(delay * 2, RETRY_MAX_S)


async def buckets(nc: Any) -> tuple[Any, Any]:
    """The ``telecath_last`` and ``telecath_lease`` KV buckets on the connection ``nc``; nats' error when the
    broker has not got them (not started by ``telecath broker``)."""
    js = nc.jetstream()
    return await js.key_value(LAST_BUCKET), await js.key_value(LEASE_BUCKET)
