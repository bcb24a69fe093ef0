"""Writing ``bench/results/*.json``: every benchmark's result carries a ``run`` block saying how it was run.

``run`` = ``{"date_utc", "load_average_1_5_15", "quick", "argv", "cpus", "python"}``: the date (UTC, ISO 8601,
seconds) and the load average when the result was written, whether the benchmark ran with ``--quick``, and its
command line. ``bench/readme_table.py`` prints these beside each figure of the README's "Measured" table, so a
figure measured on a busy machine or in a quick run says so.

Hand-written (a few lines of ``json``); no library does this.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

__all__ = ["run_info", "write_results"]


def run_info(*, quick: bool) -> dict[str, Any]:
    """The ``run`` block for a result written now."""
    return {
        "date_utc": _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "quick": bool(quick),
        "argv": sys.argv[1:],
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }


def write_results(path: str | os.PathLike[str], results: dict[str, Any], *, quick: bool) -> Path:
    """Write ``results`` with its ``run`` block (replacing one already there) as indented JSON; returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    data = {**results, "run": run_info(quick=quick)}
    out.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    return out
