"""Settings of the surgery site: one frozen object built once in the CLI from flags and the environment.

Every variable is documented in ``docs/configuration.md``. Nothing below the CLI reads the environment.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from app.errors import ConfigError
from app.interfaces import ManipulatorLimits

__all__ = ["DEFAULT_SURGERY_PORT", "MIN_TOKEN_LENGTH", "SOURCES", "SurgerySettings", "check_token"]

DEFAULT_SURGERY_PORT = 8700
MIN_TOKEN_LENGTH = 8
SOURCES = ("simple", "sim")


def check_token(token: str, where: str = "TELECATH_LINK_TOKEN") -> str:
    """Return ``token`` if it is usable as a link token, else raise :class:`ConfigError` saying what to do."""
    if not token:
        raise ConfigError(
            f"{where} is not set: both sites need the same link token, e.g. "
            f"export {where}=$(python -c 'import secrets; print(secrets.token_urlsafe(24))')"
        )
    if len(token) < MIN_TOKEN_LENGTH or any(c.isspace() for c in token):
        raise ConfigError(f"{where} must be at least {MIN_TOKEN_LENGTH} characters without spaces")
    return token


@dataclass(frozen=True, slots=True)
class SurgerySettings:
    """Everything the surgery site is configured with.

    ``watchdog_ms``: if no command arrives for this long while the catheter is moving, the manipulator stops.
    ``use_stereo``: run the shape reconstructor on "left"/"right" images when the source has them.
    """

    link_token: str
    host: str = "127.0.0.1"
    port: int = DEFAULT_SURGERY_PORT
    source: str = "simple"
    fps: float = 30.0
    watchdog_ms: int = 500
    status_hz: float = 2.0
    use_stereo: bool = True
    phantom: str = ""
    limits: ManipulatorLimits = field(default_factory=ManipulatorLimits)

    def __post_init__(self) -> None:
        check_token(self.link_token)
        if self.source not in SOURCES:
            raise ConfigError(f"--source {self.source!r} is unknown; choose one of {', '.join(SOURCES)}")
        if not (0 <= self.port <= 65535):
            raise ConfigError(f"--port must be in [0, 65535], got {self.port}")
        if not (math.isfinite(self.fps) and 1 <= self.fps <= 240):
            raise ConfigError(f"--fps must be in [1, 240], got {self.fps}")
        if not (20 <= self.watchdog_ms <= 60_000):
            raise ConfigError(f"--watchdog-ms must be in [20, 60000], got {self.watchdog_ms}")
        if not (0.1 <= self.status_hz <= 50):
            raise ConfigError(f"status rate must be in [0.1, 50] Hz, got {self.status_hz}")

    @classmethod
    def from_env(cls, env: Mapping[str, str], **overrides: object) -> SurgerySettings:
        """Build from environment variables (``TELECATH_*``, see docs/configuration.md), then CLI overrides
        (``None`` values are ignored, so argparse defaults of ``None`` fall back to the environment)."""
        values: dict[str, object] = {"link_token": env.get("TELECATH_LINK_TOKEN", "")}
        conv = {
            "TELECATH_SURGERY_HOST": ("host", str),
            "TELECATH_SURGERY_PORT": ("port", int),
            "TELECATH_SOURCE": ("source", str),
            "TELECATH_FPS": ("fps", float),
            "TELECATH_WATCHDOG_MS": ("watchdog_ms", int),
            "TELECATH_PHANTOM": ("phantom", str),
        }
        for var, (name, typ) in conv.items():
            if env.get(var):
                try:
                    values[name] = typ(env[var])
                except ValueError as exc:
                    raise ConfigError(f"{var}={env[var]!r} is not a valid {typ.__name__}") from exc
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)  # type: ignore[arg-type]
