"""A site's broker credentials file (JSON, written 0600 by ``telecath broker``) and connecting with it.

``{"url": "nats://HOST:PORT", "role": "operation", "user": "...", "password": "...", "ca": null}``: one file per
role, so a viewer-only relay is handed the viewer's file and nothing more. ``ca`` names the CA bundle that
checks a ``tls://`` broker's certificate (None: the system's).
"""

from __future__ import annotations

import json
import os
import ssl
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from app.errors import ConfigError

__all__ = ["BrokerCredentials", "connect_options"]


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
