"""How long a test waits: timeouts that grow with the machine's load, so a busy CI box does not fail a test.

Every wait in the suite (browser tests' ``wait_for_function``, integration tests' ``wait_until`` and socket
``recv`` timeouts, server start/stop) goes through :func:`scaled`. The factor is read at each call, so a wait
that starts while the machine is busy gets more time than one that starts while it is quiet:

    factor = TELECATH_TEST_TIMEOUT_FACTOR (default 1) x max(1, load / cores), capped at MAX_LOAD_FACTOR

where load is the 1-minute load average (``os.getloadavg()``) and cores ``os.cpu_count()``. A 2-core machine
at load 10 waits 5x longer than a quiet one. ``TELECATH_TEST_LOAD_SCALING=0`` turns the load term off (the
environment factor alone). Timeouts are upper limits on waits for conditions, never the figure a test checks:
timings belong in bench/.
"""

from __future__ import annotations

import os

__all__ = ["ENV_FACTOR", "MAX_LOAD_FACTOR", "load_factor", "scaled", "timeout_factor"]

MAX_LOAD_FACTOR = 8.0  # beyond this a machine is too busy for any wait to mean much; fail rather than hang
ENV_FACTOR = float(os.environ.get("TELECATH_TEST_TIMEOUT_FACTOR", "1"))
_LOAD_SCALING = os.environ.get("TELECATH_TEST_LOAD_SCALING", "1") not in ("0", "false", "no", "off")


def load_factor() -> float:
    """``max(1, 1-minute load average / cores)``, capped at :data:`MAX_LOAD_FACTOR` (1 where unknown)."""
    if not _LOAD_SCALING:
        return 1.0
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # not every platform has a load average
        return 1.0
    return min(MAX_LOAD_FACTOR, max(1.0, load / (os.cpu_count() or 1)))


def timeout_factor() -> float:
    """The factor every test timeout is multiplied by now: the environment's times the load's."""
    return ENV_FACTOR * load_factor()


def scaled(seconds: float) -> float:
    """``seconds`` scaled by :func:`timeout_factor` (read now, not at import)."""
    return seconds * timeout_factor()
