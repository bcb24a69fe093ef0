"""What a site needs to join a rig through the broker: ``--broker URL --rig NAME`` and its credentials.

Built once by the site's CLI (:func:`config_from_args`); nothing below it reads flags or the environment.
"""

from __future__ import annotations

import argparse
import socket
from dataclasses import dataclass
from pathlib import Path

from app.broker.credentials import BrokerCredentials
from app.broker.subjects import RigSubjects, check_name
from app.errors import ConfigError

__all__ = ["DEFAULT_LEASE_TTL_MS", "BrokerConfig", "add_broker_arguments", "config_from_args"]

DEFAULT_LEASE_TTL_MS = 1500


@dataclass(frozen=True, slots=True)
class BrokerConfig:
    """``url`` of the broker, ``rig`` to join, ``credentials`` (None: a broker without users, tests only),
    ``site`` this operation site's name on the broker (one NATS token), ``take_lease`` whether it takes the rig
    when nobody holds it (viewer-only relays never do), the lease's ``lease_ttl_ms``."""

    url: str
    rig: str
    credentials: BrokerCredentials | None = None
    site: str = ""
    take_lease: bool = True
    lease_ttl_ms: int = DEFAULT_LEASE_TTL_MS

    def __post_init__(self) -> None:
        RigSubjects(self.rig)  # checks the name
        if self.site:
            check_name(self.site, "--site-name")
        if not (self.url.startswith("nats://") or self.url.startswith("tls://")):
            raise ConfigError(f"--broker must be nats://HOST:PORT or tls://HOST:PORT, got {self.url!r}")
        if not 300 <= self.lease_ttl_ms <= 60_000:
            raise ConfigError(f"--lease-ttl-ms must be in [300, 60000], got {self.lease_ttl_ms}")

    @property
    def subjects(self) -> RigSubjects:
        return RigSubjects(self.rig)

    @property
    def role(self) -> str:
        return self.credentials.role if self.credentials is not None else "operation"


def add_broker_arguments(p: argparse.ArgumentParser, operation: bool) -> None:
    """``--broker``, ``--rig``, ``--broker-credentials`` (both sites); ``--site-name``, ``--lease-ttl-ms`` and
    ``--no-take-lease`` (operation sites)."""
    g = p.add_argument_group("broker mode (NATS; docs/scaling.md)")
    g.add_argument(
        "--broker",
        default=None,
        help="join the rig through this NATS broker (nats://HOST:PORT or "
        "tls://HOST:PORT) instead of the direct link; needs --rig (default: the direct link)",
    )
    g.add_argument(
        "--rig", default=None, help="the rig's name on the broker (letters, digits, '-', '_'; default: none)"
    )
    g.add_argument(
        "--broker-credentials",
        default=None,
        help="the credentials file `telecath broker` wrote for "
        "this site's role (credentials/surgery.json, operation.json or viewer.json; default: none)",
    )
    if operation:
        g.add_argument("--site-name", default=None, help="this operation site's name on the broker (default HOST-PORT)")
        g.add_argument(
            "--lease-ttl-ms",
            type=int,
            default=DEFAULT_LEASE_TTL_MS,
            help=f"the control lease lapses when not renewed for this long (default {DEFAULT_LEASE_TTL_MS})",
        )
        g.add_argument(
            "--no-take-lease",
            action="store_true",
            help="never take the rig by itself (only when handed over); viewer credentials imply it",
        )


def config_from_args(args: argparse.Namespace, default_site: str = "") -> BrokerConfig | None:
    """The broker config the flags ask for, or None (the direct link)."""
    url = getattr(args, "broker", None)
    rig = getattr(args, "rig", None)
    if not url:
        if rig:
            raise ConfigError("--rig needs --broker nats://HOST:PORT")
        return None
    if not rig:
        raise ConfigError("--broker needs --rig NAME (the rig to join)")
    path = getattr(args, "broker_credentials", None)
    creds = BrokerCredentials.read(Path(path)) if path else None
    site = getattr(args, "site_name", None) or _sanitize(default_site or socket.gethostname())
    take = not getattr(args, "no_take_lease", False) and (creds is None or creds.role == "operation")
    return BrokerConfig(url, rig, creds, site, take, getattr(args, "lease_ttl_ms", DEFAULT_LEASE_TTL_MS))


def _sanitize(name: str) -> str:
    out = "".join(c if c.isalnum() or c in "-_" else "-" for c in name)[:64]
    return out or "site"
