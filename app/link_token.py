"""The link token both sites share (docs/security.md): one check, used by the surgery site's and the operation
site's settings, so neither site's adapter imports the other's. Pure."""

from __future__ import annotations

from app.errors import ConfigError

__all__ = ["MIN_TOKEN_LENGTH", "check_token"]

MIN_TOKEN_LENGTH = 8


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
