"""Choosing the world (frame source + manipulator) and the tracker from the settings.

``--source simple`` is :class:`~app.surgery_site.simple_world.SimpleWorld`; ``--source sim`` is the full
simulator :class:`app.sim.world.SimWorld`, imported lazily so the surgery site runs without it. Either must
implement :class:`~app.interfaces.FrameSource` and :class:`~app.interfaces.Manipulator`; optional extras the
site uses when present: ``reference_image(camera)``, ``truth()``, ``camera_models()``, ``phantom`` (name),
``mm_per_px``.
"""

from __future__ import annotations

import importlib
import time
from typing import Any

from app.errors import ConfigError
from app.interfaces import Tracker
from app.surgery_site.detector import DarkTipDetector
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld

__all__ = ["make_tracker", "make_world"]


def make_world(settings: SurgerySettings) -> Any:
    """Build the world named by ``settings.source``. Raises :class:`ConfigError` if it cannot be built."""
    if settings.source == "simple":
        return SimpleWorld(limits=settings.limits, fps=settings.fps, now_ns=time.monotonic_ns())
    if settings.source == "sim":
        try:
            mod = importlib.import_module("app.sim.world")
        except ImportError as exc:
            raise ConfigError(f"--source sim needs app.sim.world, which is not available here ({exc})") from exc
        sim_world = mod.SimWorld
        if hasattr(sim_world, "from_settings"):
            return sim_world.from_settings(settings)
        return sim_world(limits=settings.limits, fps=settings.fps)
    raise ConfigError(f"--source {settings.source!r} is unknown; choose simple or sim")


def make_tracker(settings: SurgerySettings, world: Any) -> Tracker:
    """The 2D tracker for ``world``: the simple dark-tip detector (the paper's tracker plugs in here)."""
    return DarkTipDetector(mm_per_px=getattr(world, "mm_per_px", None))
