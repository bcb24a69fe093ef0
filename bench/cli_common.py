"""Command-line pieces the benches share (bench/drive.py, bench/stop.py, bench/load.py): ``--nice``.

On a shared machine ``--nice -10`` runs the bench and every process it starts (the sites, Chromium) ahead of
the other jobs, to measure the software rather than its neighbours. A process's nice value alone does not do
that where Linux groups processes by session (``/proc/sys/kernel/sched_autogroup_enabled`` = 1, as here):
the scheduler first shares the CPUs equally between the *autogroups*, one per session, and nice only ranks the
processes inside one; a bench at nice -10 still got the same share as every other job's session (bench/drive.py
found it: ``--nice -10`` made no difference at load 30). So :func:`apply_nice` also puts the bench into a
session of its own (``setsid``, so only its processes share the group) and gives that autogroup the nice value
(``/proc/self/autogroup``, sched(7)). Children inherit both, except those that start a session of their own:
Chromium does (its processes came out at nice 0 in an autogroup of their own), so the benches that drive it call
:func:`nice_descendant_autogroups` once it runs. Needs root for negative values. In its own session the bench is
no longer in the process group of the shell that started it: stop it by its pid.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_nice_argument", "apply_nice", "nice_descendant_autogroups"]

AUTOGROUP = Path("/proc/self/autogroup")
_REEXEC = "TELECATH_BENCH_OWN_SESSION"


def add_nice_argument(ap: argparse.ArgumentParser, what: str = "the bench and every process it starts") -> None:
    """``--nice N`` (default 0: as started)."""
    ap.add_argument(
        "--nice",
        type=int,
        default=0,
        help=f"run {what} at this nice value (e.g. -10, needs root), in an autogroup of its own at that nice "
        "value too (bench/cli_common.py): on a shared machine it measures the software rather than its neighbours",
    )
    ap.add_argument(
        "--nice-process-only",
        action="store_true",
        help="apply --nice to the processes only, not to their autogroups, as the benches did before 2026-12-17 "
        "(the baseline docs/delay.md compares with)",
    )


def _autogroup_enabled() -> bool:
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return False


def _own_session() -> bool:
    """Make this process a session leader (its own autogroup). A process-group leader cannot call setsid:
    then it re-executes itself under ``setsid --wait`` (which forks), once."""
    try:
        os.setsid()
        return True
    except PermissionError:
        pass
    if os.getsid(0) == os.getpid():
        return True  # already leads its session
    if os.environ.get(_REEXEC) == "1" or shutil.which("setsid") is None:
        return False
    os.environ[_REEXEC] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvp("setsid", ["setsid", "--wait", sys.executable, *sys.argv])


def apply_nice(nice: int, process_only: bool = False) -> dict[str, Any]:
    """Apply ``--nice`` to this process (inherited by everything it starts afterwards) and report what was
    applied, for the results file: ``nice``, ``autogroup`` (its nice value, or why it was not set). Call it
    before anything else happens: it may re-execute the bench in a session of its own."""
    out: dict[str, Any] = {"nice": nice, "autogroup": None}
    if not nice:
        return out
    if process_only:
        os.nice(nice)
        out["autogroup"] = "not set (--nice-process-only): " + AUTOGROUP.read_text().strip()
        return out
    if not _autogroup_enabled():
        os.nice(nice)
        out["autogroup"] = "autogroups are off: the process nice value applies machine-wide"
        return out
    own = _own_session()
    os.nice(nice)
    try:
        AUTOGROUP.write_text(f"{nice}\n")
        out["autogroup"] = AUTOGROUP.read_text().strip() + ("" if own else " (shared with the calling session)")
    except OSError as exc:
        out["autogroup"] = f"not set ({exc}); the nice value ranks only this session's processes"
    return out


def _parents() -> dict[int, int]:
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, ValueError, IndexError):
                stat = (d / "stat").read_text()
                out[int(d.name)] = int(stat[stat.rindex(")") + 2 :].split()[1])
    return out


def nice_descendant_autogroups(nice: int) -> list[str]:
    """Give every autogroup of this process's descendants (e.g. Chromium's, which starts its own session) the
    nice value ``nice``; returns the autogroups set (none when ``nice`` is 0 or autogroups are off)."""
    if not nice or not _autogroup_enabled():
        return []
    parents = _parents()
    mine = {os.getpid()}
    grew = True
    while grew:
        more = {p for p, pp in parents.items() if pp in mine and p not in mine}
        mine |= more
        grew = bool(more)
    own = AUTOGROUP.read_text().split()[0]
    done: dict[str, str] = {}
    for pid in sorted(mine - {os.getpid()}):
        path = Path(f"/proc/{pid}/autogroup")
        with contextlib.suppress(OSError, IndexError):
            group = path.read_text().split()[0]
            if group != own and group not in done:
                path.write_text(f"{nice}\n")
                done[group] = path.read_text().strip()
    return sorted(done.values())
