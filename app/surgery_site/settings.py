"""Settings of the surgery site: one frozen object built once in the CLI from flags and the environment.

Every variable is documented in ``docs/configuration.md``. Nothing below the CLI reads the environment.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from app.errors import ConfigError
from app.interfaces import ManipulatorLimits
from app.link_token import check_token
from app.safety.supervisor import DEFAULT_HOLD_LIMIT_MS

__all__ = [
    "DEFAULT_HOLD_LIMIT_MS",
    "DEFAULT_SURGERY_PORT",
    "DEFAULT_WATCHDOG_MS",
    "FEEDBACK_MODES",
    "SOURCES",
    "TRACKERS",
    "SurgerySettings",
    "check_source",
]

DEFAULT_SURGERY_PORT = 8700
#: Named sources; real cameras are ``camera:INDEX`` or ``video:PATH`` (see :func:`check_source`).
SOURCES = ("sim", "simple")
SOURCE_PREFIXES = ("camera:", "video:")
TRACKERS = ("auto", "paper", "simple")
FEEDBACK_MODES = ("coordinates", "images", "both")
# 100 ms: the page sends commands every 33 ms while a control is held, so three in a row must be lost before
# the watchdog fires; checked at its deadline (and every 10 ms), the hold comes ~100 ms after the last command
# (issue 16's target: at a standstill within 150 ms).
DEFAULT_WATCHDOG_MS = 100
# 0.8 mm: the window shrinks above 8 mm/s so no more than this is covered on the last command (80 ms at
# 10 mm/s); with the 1000 mm/s² stop (0.05 mm from 10 mm/s) coasting stays under issue 16's 1 mm at 10 mm/s.
DEFAULT_COAST_BUDGET_MM = 0.8


def check_source(source: str) -> str:
    """Return ``source`` if it names a frame source (``sim``, ``simple``, ``camera:INDEX``, ``video:PATH``)."""
    if source in SOURCES:
        return source
    if source.startswith("camera:") and source[7:].isdigit():
        return source
    if source.startswith("video:") and source[6:]:
        return source
    raise ConfigError(f"--source {source!r} is unknown; choose sim, simple, camera:INDEX (e.g. camera:0) or video:PATH")


@dataclass(frozen=True, slots=True)
class SurgerySettings:
    """Everything the surgery site is configured with.

    ``source``: ``sim`` (the simulator, default), ``simple`` (the 2D stand-in), ``camera:INDEX`` or
    ``video:PATH`` (real frames, stand-in manipulator; :mod:`app.surgery_site.world`).
    ``tracker``: ``paper`` (:class:`app.vision.tracker.PaperTracker`), ``simple`` (the dark-tip detector) or
    ``auto`` (simple for ``--source simple``, whose synthetic look it is exact for; paper otherwise).
    ``watchdog_ms``: if no fresh command arrives for this long while a motion is commanded, decelerate to a
    standstill and *hold* (stay armed; the next fresh command resumes); commands older than this on arrival
    are late and not replayed (docs/security.md, "Hold or disarm").
    ``hold_limit_ms``: a hold longer than this disarms.
    ``coast_budget_mm``: the watchdog's window shrinks to ``coast_budget_mm / |speed|`` when that is shorter,
    so the catheter covers at most this on its last command before it holds (docs/security.md).
    ``use_stereo``: render the left/right pair (sim) and reconstruct the 3D shape when the source has them.
    ``stereo_calibration``: the stereo calibration file ("" = ``calibration/sim_stereo.yaml`` for the sim).
    ``stereo_every``: reconstruct every Nth frame. Default 2 (3D at 15 Hz, 2D at 30 Hz). Measured with
    ``bench/surgery_site.py`` on this shared 2-core machine (load average ~8-9, three runs): every frame gave
    16-27 frames/s with 28-60 ms median capture -> sent, every 2nd frame 24-29 frames/s with 23-28 ms. The CPU
    time per frame on one core is ~9.6 ms with stereo on every frame (render 4.6, track 0.6, stereo 4.5;
    ~100 frames/s of capacity), so on an unloaded machine ``--stereo-every 1`` keeps 30 fps.
    ``force_limit_n``: load-cell force at which the site stops insertion (below the manipulator's own
    ``max_force_n`` hard stop, so the site's softer rule acts first).
    ``jpeg_quality``: image feedback mode's JPEG quality (1..100).
    """

    link_token: str
    host: str = "127.0.0.1"
    port: int = DEFAULT_SURGERY_PORT
    source: str = "sim"
    tracker: str = "auto"
    fps: float = 30.0
    watchdog_ms: int = DEFAULT_WATCHDOG_MS
    hold_limit_ms: int = DEFAULT_HOLD_LIMIT_MS
    coast_budget_mm: float = DEFAULT_COAST_BUDGET_MM
    status_hz: float = 2.0
    use_stereo: bool = True
    stereo_calibration: str = ""
    stereo_every: int = 2
    force_limit_n: float = 1.5
    # A fresh surgery site is disarmed: a restart is a link drop, and a master still sending a held key must
    # not move the catheter the moment the link is back (docs/security.md). Tests may start armed.
    start_armed: bool = False
    jpeg_quality: int = 90
    phantom: str = ""
    seed: int = 0
    limits: ManipulatorLimits = field(default_factory=ManipulatorLimits)
    api_docs: bool = False  # serve FastAPI's /docs and /openapi.json (--api-docs)

    def __post_init__(self) -> None:
        check_token(self.link_token)
        check_source(self.source)
        if self.tracker not in TRACKERS:
            raise ConfigError(f"--tracker {self.tracker!r} is unknown; choose one of {', '.join(TRACKERS)}")
        if not (1 <= self.stereo_every <= 100):
            raise ConfigError(f"--stereo-every must be in [1, 100] frames, got {self.stereo_every}")
        if not (math.isfinite(self.force_limit_n) and 0 < self.force_limit_n <= self.limits.max_force_n):
            raise ConfigError(
                f"--force-limit-n must be in (0, {self.limits.max_force_n:g}] N (the manipulator's hard stop), "
                f"got {self.force_limit_n}"
            )
        if not (1 <= self.jpeg_quality <= 100):
            raise ConfigError(f"--jpeg-quality must be in [1, 100], got {self.jpeg_quality}")
        if not (0 <= self.port <= 65535):
            raise ConfigError(f"--port must be in [0, 65535], got {self.port}")
        if not (math.isfinite(self.fps) and 1 <= self.fps <= 240):
            raise ConfigError(f"--fps must be in [1, 240], got {self.fps}")
        if not (20 <= self.watchdog_ms <= 60_000):
            raise ConfigError(f"--watchdog-ms must be in [20, 60000], got {self.watchdog_ms}")
        if not (self.watchdog_ms <= self.hold_limit_ms <= 600_000):
            raise ConfigError(
                f"--hold-limit-ms must be in [--watchdog-ms ({self.watchdog_ms}), 600000], got {self.hold_limit_ms}"
            )
        if not (math.isfinite(self.coast_budget_mm) and 0.05 <= self.coast_budget_mm <= 100):
            raise ConfigError(f"--coast-budget-mm must be in [0.05, 100] mm, got {self.coast_budget_mm}")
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
            "TELECATH_TRACKER": ("tracker", str),
            "TELECATH_STEREO_CALIBRATION": ("stereo_calibration", str),
            "TELECATH_FORCE_LIMIT_N": ("force_limit_n", float),
            "TELECATH_FPS": ("fps", float),
            "TELECATH_WATCHDOG_MS": ("watchdog_ms", int),
            "TELECATH_HOLD_LIMIT_MS": ("hold_limit_ms", int),
            "TELECATH_COAST_BUDGET_MM": ("coast_budget_mm", float),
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
