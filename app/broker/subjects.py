"""The NATS names of one rig: subjects, KV buckets and keys (pure; docs/scaling.md, docs/security.md).

Everything of rig ``R`` lives under ``telecath.R.``; the last values and the lease live in two JetStream KV
buckets shared by all rigs, keyed by rig. A rig name is one NATS token: letters, digits, ``-`` and ``_``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from app.errors import ConfigError

__all__ = ["LAST_BUCKET", "LEASE_BUCKET", "PREFIX", "RigSubjects", "check_name"]

PREFIX = "telecath"
LAST_BUCKET = "telecath_last"  # hello, chart, status of each rig: what a site that joins late needs at once
LEASE_BUCKET = "telecath_lease"  # the control lease of each rig (one key per rig)
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_name(name: str, what: str) -> str:
    """``name`` if it is one NATS token of 1-64 letters, digits, '-' or '_'; else a ConfigError saying so."""
    if not _NAME.match(name):
        raise ConfigError(f"{what} must be 1-64 letters, digits, '-' or '_' (one NATS subject token), got {name!r}")
    return name


@dataclass(frozen=True, slots=True)
class RigSubjects:
    """The subjects and keys of rig ``rig``."""

    rig: str

    def __post_init__(self) -> None:
        check_name(self.rig, "--rig")

    @property
    def telemetry(self) -> str:  # binary telemetry frames (kind 1), unchanged wire format
        return f"{PREFIX}.{self.rig}.telemetry"

    @property
    def images(self) -> str:  # binary image frames (kind 2)
        return f"{PREFIX}.{self.rig}.images"

    @property
    def events(self) -> str:  # JSON: events, status, hello and chart as they happen
        return f"{PREFIX}.{self.rig}.events"

    @property
    def control(self) -> str:  # JSON commands, stops, control actions; header Telecath-Lease
        return f"{PREFIX}.{self.rig}.control"

    @property
    def clock(self) -> str:  # request/reply: a ping answered by the surgery site's pong
        return f"{PREFIX}.{self.rig}.clock"

    def errors(self, site: str) -> str:  # JSON ErrorMsg: the surgery site's refusals, to the site that sent
        return f"{PREFIX}.{self.rig}.errors.{site}"

    def last_key(self, what: str) -> str:  # key in LAST_BUCKET: hello, chart, status
        return f"{self.rig}.{what}"

    @property
    def lease_key(self) -> str:  # key in LEASE_BUCKET
        return self.rig
