"""Named link presets for the impairment proxy and the dashboard's switcher.

The figures are choices, not measurements (the paper gives none besides the route, Takamatsu -> Beijing,
III.D); they follow what public ping/throughput tables show for such routes:

- ``same-building``: a campus LAN, 0.25 ms each way, 1 Gbit/s.
- ``inter-city``: two hospitals a few hundred km apart, 5 ms each way ± 1 ms, 100 Mbit/s.
- ``china-japan``: about 60 ms round trip (30 ms each way) ± 4 ms jitter, 20 Mbit/s, 0.01 % loss.
- ``poor-link``: 2 Mbit/s, 150 ms round trip (75 ms each way) ± 5 ms, 1 % of segments lost, each loss
  stalling the stream for 200 ms (Linux's minimum TCP retransmission timeout).
- ``transparent``: adds nothing (the proxy still forwards the bytes).
"""

from __future__ import annotations

from app.errors import ConfigError
from app.net.link_settings import DirectionSettings, LinkSettings

__all__ = ["DEFAULT_PRESET", "PRESETS", "preset"]


def _sym(name: str, description: str, **kw: float | None) -> LinkSettings:
    d = DirectionSettings(**kw)  # type: ignore[arg-type]
    return LinkSettings(name=name, up=d, down=d, description=description)


PRESETS: dict[str, LinkSettings] = {
    p.name: p
    for p in (
        _sym("transparent", "no impairment"),
        _sym("same-building", "LAN: 0.25 ms each way, 1 Gbit/s", delay_ms=0.25, bandwidth_kbit_s=1_000_000),
        _sym(
            "inter-city",
            "5 ms each way ± 1 ms, 100 Mbit/s",
            delay_ms=5.0,
            jitter_ms=1.0,
            bandwidth_kbit_s=100_000,
        ),
        _sym(
            "china-japan",
            "about 60 ms round trip ± 4 ms, 20 Mbit/s, 0.01 % loss",
            delay_ms=30.0,
            jitter_ms=4.0,
            bandwidth_kbit_s=20_000,
            loss_pct=0.01,
        ),
        _sym(
            "poor-link",
            "2 Mbit/s, 150 ms round trip ± 5 ms, 1 % segments lost (200 ms stalls)",
            delay_ms=75.0,
            jitter_ms=5.0,
            bandwidth_kbit_s=2_000,
            loss_pct=1.0,
            stall_ms=200.0,
        ),
    )
}

DEFAULT_PRESET = "transparent"

_ALIASES = {
    "same building": "same-building",
    "same_building": "same-building",
    "inter city": "inter-city",
    "intercity": "inter-city",
    "china japan": "china-japan",
    "china_japan": "china-japan",
    "poor link": "poor-link",
    "poor_link": "poor-link",
    "none": "transparent",
}


def preset(name: str) -> LinkSettings:
    """The preset called ``name`` (case-insensitive; spaces or underscores for dashes). Raises ConfigError."""
    key = name.strip().lower()
    key = _ALIASES.get(key, key)
    if key not in PRESETS:
        raise ConfigError(f"unknown link preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[key]
