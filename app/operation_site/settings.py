"""Settings of the operation site: one frozen object built once in the CLI from flags and the environment.

Every variable is documented in ``docs/configuration.md``. Nothing below the CLI reads the environment.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from app.errors import ConfigError
from app.link_token import check_token

__all__ = ["DEFAULT_OPERATION_PORT", "STATIC_DIR", "OperationSettings"]

DEFAULT_OPERATION_PORT = 8800
STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


@dataclass(frozen=True, slots=True)
class OperationSettings:
    """``surgery_url`` is the surgery site's base WebSocket URL (``ws://HOST:PORT``); the link opens
    ``/ws/telemetry`` and ``/ws/control`` under it. Back-off doubles from ``backoff_initial_s`` up to
    ``backoff_max_s`` while the surgery site is unreachable."""

    link_token: str
    surgery_url: str = "ws://127.0.0.1:8700"
    host: str = "127.0.0.1"
    port: int = DEFAULT_OPERATION_PORT
    static_dir: Path = STATIC_DIR
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0
    ping_interval_s: float = 0.5
    open_timeout_s: float = 5.0
    # Training sessions (docs/sessions.md). The instructor key creates sessions; empty = a random one made at
    # start (printed by the CLI). ``db_path`` records every session (SQLite, WAL); None = no recording.
    instructor_key: str = ""
    db_path: Path | None = None
    public_url: str = ""  # base of invitation links; default http://HOST:PORT
    allowed_origins: tuple[str, ...] = ()  # browser origins besides the site's own (e.g. a reverse proxy)
    join_timeout_s: float = 10.0
    # Joins allowed per invitation and per client address: join_burst at once, then join_rate_per_s.
    join_rate_per_s: float = 1.0
    join_burst: int = 30
    surgery_ca: Path | None = None  # CA bundle to check a wss:// surgery site's certificate (default: system)
    # Host names the site answers to (DNS rebinding defence) besides loopback, the bind address and the hosts of
    # public_url and allowed_origins; "*" turns the check off. (TELECATH_ALLOWED_HOSTS)
    allowed_hosts: tuple[str, ...] = ()
    invitation_ttl_s: float = 24 * 3600.0  # invitations expire this long after they are issued (docs/sessions.md)
    api_docs: bool = False  # serve FastAPI's /docs and /openapi.json (--api-docs); off: they map the attack surface
    # Rows the dashboard's delay log keeps (its CSV export; app/net/delay_stats.py), the oldest dropped when full:
    # ~420 B a row, one per command and per drawn frame (30 Hz each), so 100 000 rows are ~42 MB after ~1 hour.
    # (TELECATH_DELAY_LOG_ROWS)
    delay_log_rows: int = 100_000

    def __post_init__(self) -> None:
        check_token(self.link_token)
        parts = urlsplit(self.surgery_url)
        if parts.scheme not in ("ws", "wss") or not parts.hostname:
            raise ConfigError(f"--surgery must be ws://HOST:PORT or wss://HOST:PORT, got {self.surgery_url!r}")
        if not (0 <= self.port <= 65535):
            raise ConfigError(f"--port must be in [0, 65535], got {self.port}")
        if self.instructor_key and len(self.instructor_key) < 16:
            raise ConfigError("TELECATH_INSTRUCTOR_KEY must be at least 16 characters (or unset for a random one)")
        for name in ("backoff_initial_s", "backoff_max_s", "ping_interval_s", "open_timeout_s", "join_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 60):
                raise ConfigError(f"{name} must be in (0, 60] s, got {v}")
        if not (math.isfinite(self.invitation_ttl_s) and 60 <= self.invitation_ttl_s <= 366 * 24 * 3600):
            raise ConfigError(f"invitations must live 1 minute to 366 days, got {self.invitation_ttl_s:g} s")
        if not (math.isfinite(self.join_rate_per_s) and self.join_rate_per_s > 0 and self.join_burst >= 1):
            raise ConfigError(
                f"join limits must be > 0 (TELECATH_JOIN_RATE {self.join_rate_per_s}, TELECATH_JOIN_BURST "
                f"{self.join_burst})"
            )
        if not 100 <= self.delay_log_rows <= 10_000_000:
            raise ConfigError(f"TELECATH_DELAY_LOG_ROWS must be in [100, 10000000], got {self.delay_log_rows}")
        if not self.static_dir.is_dir():
            raise ConfigError(f"static folder {self.static_dir} does not exist; reinstall telecath")

    @property
    def trusted_hosts(self) -> tuple[str, ...]:
        """The Host header values (without port) the site accepts: Starlette's TrustedHostMiddleware."""
        names = ["127.0.0.1", "localhost", "::1", *self.allowed_hosts]
        if self.host not in ("", "0.0.0.0", "::"):
            names.append(self.host)
        for url in (self.public_url, *self.allowed_origins):
            name = urlsplit(url).hostname if url else None
            if name:
                names.append(name)
        # An IPv6 address arrives in brackets (Host: [::1]:8800).
        return tuple(sorted({f"[{n.strip('[]')}]" if ":" in n else n.lower() for n in names}))

    @property
    def telemetry_url(self) -> str:
        return self.surgery_url.rstrip("/") + "/ws/telemetry"

    @property
    def control_url(self) -> str:
        return self.surgery_url.rstrip("/") + "/ws/control"

    @classmethod
    def from_env(cls, env: Mapping[str, str], **overrides: object) -> OperationSettings:
        """Build from ``TELECATH_*`` variables, then CLI overrides (``None`` values ignored)."""
        values: dict[str, object] = {"link_token": env.get("TELECATH_LINK_TOKEN", "")}
        if env.get("TELECATH_SURGERY_URL"):
            values["surgery_url"] = env["TELECATH_SURGERY_URL"]
        if env.get("TELECATH_INSTRUCTOR_KEY"):
            values["instructor_key"] = env["TELECATH_INSTRUCTOR_KEY"]
        if env.get("TELECATH_DB"):
            values["db_path"] = Path(env["TELECATH_DB"])
        if env.get("TELECATH_PUBLIC_URL"):
            values["public_url"] = env["TELECATH_PUBLIC_URL"]
        if env.get("TELECATH_SURGERY_CA"):
            values["surgery_ca"] = Path(env["TELECATH_SURGERY_CA"])
        if env.get("TELECATH_ALLOWED_ORIGINS"):
            values["allowed_origins"] = tuple(
                o.strip() for o in env["TELECATH_ALLOWED_ORIGINS"].split(",") if o.strip()
            )
        if env.get("TELECATH_INVITATION_TTL_H"):
            try:
                values["invitation_ttl_s"] = float(env["TELECATH_INVITATION_TTL_H"]) * 3600
            except ValueError as exc:
                raise ConfigError(
                    f"TELECATH_INVITATION_TTL_H={env['TELECATH_INVITATION_TTL_H']!r} is not a number of hours"
                ) from exc
        if env.get("TELECATH_ALLOWED_HOSTS"):
            values["allowed_hosts"] = tuple(h.strip() for h in env["TELECATH_ALLOWED_HOSTS"].split(",") if h.strip())
        for var, field_name, kind in (
            ("TELECATH_JOIN_RATE", "join_rate_per_s", float),
            ("TELECATH_JOIN_BURST", "join_burst", int),
            ("TELECATH_DELAY_LOG_ROWS", "delay_log_rows", int),
        ):
            if env.get(var):
                try:
                    values[field_name] = kind(env[var])
                except ValueError as exc:
                    raise ConfigError(f"{var}={env[var]!r} is not a number") from exc
        if env.get("TELECATH_OPERATION_HOST"):
            values["host"] = env["TELECATH_OPERATION_HOST"]
        if env.get("TELECATH_OPERATION_PORT"):
            try:
                values["port"] = int(env["TELECATH_OPERATION_PORT"])
            except ValueError as exc:
                raise ConfigError(f"TELECATH_OPERATION_PORT={env['TELECATH_OPERATION_PORT']!r} is not a port") from exc
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)  # type: ignore[arg-type]
