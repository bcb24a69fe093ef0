"""Impairment settings of the link between the two sites: validated, frozen, per direction.

The operation site dials the surgery site, so through the impairment proxy the *client -> server*
direction (``up``) carries commands, pings and drawn reports, and the *server -> client* direction
(``down``) carries telemetry and image frames (the visual feedback).

Units are in the field names. :func:`link_settings_from_dict` is the one entry point for untrusted input
(CLI flags, the dashboard's POST): it raises :class:`ConfigError` naming the field and the accepted range,
and callers keep their old settings when it does.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from app.errors import ConfigError

__all__ = [
    "MAX_DELAY_MS",
    "MSS_BYTES",
    "DirectionSettings",
    "LinkSettings",
    "link_settings_from_dict",
]

MAX_DELAY_MS = 10_000.0
MAX_STALL_MS = 10_000.0
MSS_BYTES = 1460  # a TCP segment on Ethernet; loss is drawn per segment


def _check(name: str, value: object, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    if (v <= lo if lo_open else v < lo) or v > hi:
        left = "(" if lo_open else "["
        raise ConfigError(f"{name} must be in {left}{lo:g}, {hi:g}], got {value!r}")
    return v


@dataclass(frozen=True, slots=True)
class DirectionSettings:
    """One direction of the link.

    ``delay_ms`` one-way propagation delay; ``jitter_ms`` each chunk's delay is drawn uniformly in
    ``delay ± jitter`` (never below 0) and then held back so bytes never overtake earlier bytes (TCP keeps
    order); ``bandwidth_kbit_s`` serialisation rate (None = unlimited); ``loss_pct`` chance that a 1460-byte
    segment is lost, modelled as a stall of ``stall_ms`` of this and every later byte (a TCP retransmission
    timeout: the receiver cannot deliver past the hole).
    """

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    bandwidth_kbit_s: float | None = None
    loss_pct: float = 0.0
    stall_ms: float = 200.0

    def __post_init__(self) -> None:
        _check("delay_ms", self.delay_ms, 0.0, MAX_DELAY_MS)
        _check("jitter_ms", self.jitter_ms, 0.0, MAX_DELAY_MS)
        if self.bandwidth_kbit_s is not None:
            _check("bandwidth_kbit_s", self.bandwidth_kbit_s, 0.0, 100e6, lo_open=True)
        _check("loss_pct", self.loss_pct, 0.0, 100.0)
        _check("stall_ms", self.stall_ms, 0.0, MAX_STALL_MS, lo_open=True)

    @property
    def is_transparent(self) -> bool:
        """True when this direction adds nothing (bytes pass straight through)."""
        return self.delay_ms == 0 and self.jitter_ms == 0 and self.bandwidth_kbit_s is None and self.loss_pct == 0

    def serialisation_ms(self, nbytes: int) -> float:
        """Time to put ``nbytes`` on the wire at this direction's bandwidth (0 when unlimited)."""
        if self.bandwidth_kbit_s is None:
            return 0.0
        return nbytes * 8.0 / self.bandwidth_kbit_s  # kbit/s == bit/ms


@dataclass(frozen=True, slots=True)
class LinkSettings:
    """Both directions of the link and a name (a preset's, or ``"custom"``)."""

    name: str = "transparent"
    up: DirectionSettings = field(default_factory=DirectionSettings)
    down: DirectionSettings = field(default_factory=DirectionSettings)
    description: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; :func:`link_settings_from_dict` reads it back."""
        return asdict(self)

    def with_direction(self, direction: str, **changes: Any) -> LinkSettings:
        """A copy with one direction changed (``direction`` is ``"up"`` or ``"down"``); validates."""
        if direction not in ("up", "down"):
            raise ConfigError(f"direction must be 'up' or 'down', got {direction!r}")
        new = replace(getattr(self, direction), **changes)
        return replace(self, name="custom", **{direction: new})


_DIR_FIELDS = ("delay_ms", "jitter_ms", "bandwidth_kbit_s", "loss_pct", "stall_ms")


def _direction_from_dict(where: str, raw: object, base: DirectionSettings) -> DirectionSettings:
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be an object with {', '.join(_DIR_FIELDS)}, got {raw!r}")
    unknown = sorted(set(raw) - set(_DIR_FIELDS))
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)}; accepted: {', '.join(_DIR_FIELDS)}")
    values = {k: raw.get(k, getattr(base, k)) for k in _DIR_FIELDS}
    try:
        return DirectionSettings(**values)
    except ConfigError as exc:
        raise ConfigError(f"{where}.{exc}") from exc


def link_settings_from_dict(raw: object, base: LinkSettings | None = None) -> LinkSettings:
    """Validate untrusted settings. Missing fields keep ``base``'s values (default: transparent).

    Accepts ``{"name"?, "up"?: {...}, "down"?: {...}, "both"?: {...}}``; ``both`` applies to the two
    directions before ``up``/``down``. Raises :class:`ConfigError` naming the first wrong field.
    """
    base = base if base is not None else LinkSettings()
    if not isinstance(raw, dict):
        raise ConfigError(f"link settings must be a JSON object, got {type(raw).__name__}")
    unknown = sorted(set(raw) - {"name", "up", "down", "both", "description"})
    if unknown:
        raise ConfigError(f"link settings: unknown field(s) {', '.join(unknown)}; accepted: name, up, down, both")
    up, down = base.up, base.down
    if "both" in raw:
        up = _direction_from_dict("both", raw["both"], up)
        down = _direction_from_dict("both", raw["both"], down)
    if "up" in raw:
        up = _direction_from_dict("up", raw["up"], up)
    if "down" in raw:
        down = _direction_from_dict("down", raw["down"], down)
    name = raw.get("name", "custom")
    if not isinstance(name, str) or len(name) > 64:
        raise ConfigError(f"name must be a string of at most 64 characters, got {name!r}")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise ConfigError(f"description must be a string, got {desc!r}")
    return LinkSettings(name=name, up=up, down=down, description=desc[:200])
