"""Where a drive loses its travel (bench/drive.py): each moving command's times at every hop, and each hold
attributed to the hop that held its commands back. Pure (the times are passed in); used by bench/drive.py.

A command's hops (all on one machine, so one monotonic clock, except the page's own stamp, whose *intervals*
are compared): the page sends it (``t_client_ns``, the browser's clock), the operation site receives it
(``op_ns``), the surgery site takes it off its socket (``arrived_ns``) and applies it (``handled_ns``, the
loop's lateness behind the socket) or drops it as late (``late``). A hold is a span with no fresh command at
the surgery site; it is attributed to the first hop along the path whose largest gap within that span exceeds
the watchdog window: ``page`` (the page's sender), ``to operation site`` (the page's socket and the operation
site's receive loop), ``late dropped`` (commands did arrive but older than the window, so the link or the
operation site's forwarding held them back), ``to surgery site`` (the link and the surgery site's receive loop)
or ``surgery loop`` (taken off the socket on time, applied late).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

__all__ = ["HopTimes", "attribute_holds", "gap_stats"]


@dataclass(frozen=True, slots=True)
class HopTimes:
    """One moving command (seq on the site link)."""

    seq: int
    t_client_ns: int
    op_ns: int
    arrived_ns: int | None = None  # None: never reached the surgery site (replaced in the outbox, lost)
    handled_ns: int | None = None
    late: bool = False


def _gaps_ms(times: list[int]) -> list[float]:
    return [(b - a) / 1e6 for a, b in itertools.pairwise(times)]


def gap_stats(times: list[int], window_ms: float) -> dict[str, Any]:
    """p50 / p99 / max of the intervals between consecutive times (ms) and how many exceed ``window_ms``."""
    g = sorted(_gaps_ms(sorted(times)))
    if not g:
        return {"n": 0, "p50": None, "p99": None, "max": None, "over_window": 0}
    return {
        "n": len(g),
        "p50": round(g[len(g) // 2], 1),
        "p99": round(g[min(len(g) - 1, int(len(g) * 0.99))], 1),
        "max": round(g[-1], 1),
        "over_window": sum(x > window_ms for x in g),
    }


def _max_gap_ms(times: list[int]) -> float:
    return max(_gaps_ms(times), default=0.0)


def attribute_holds(
    cmds: list[HopTimes], holds: list[tuple[int, int | None]], window_ms: float
) -> tuple[dict[str, int], list[dict[str, Any]]]:
    """For each hold (its start, and the resume, ``None`` if it did not end): the fresh commands applied just
    before and just after it, and the hop whose gap over those commands exceeds the window first.
    Returns the count per hop and one record per hold."""
    fresh = sorted((c for c in cmds if c.handled_ns is not None and not c.late), key=lambda c: c.handled_ns or 0)
    by_seq = sorted(cmds, key=lambda c: c.seq)
    counts: dict[str, int] = {}
    out: list[dict[str, Any]] = []
    for start, end in holds:
        before = [c for c in fresh if (c.handled_ns or 0) <= start]
        after = [c for c in fresh if (c.handled_ns or 0) > start]
        if not before:
            continue
        a = before[-1]
        b = after[0] if after else None
        span = [c for c in by_seq if a.seq <= c.seq and (b is None or c.seq <= b.seq)]
        page = _max_gap_ms([c.t_client_ns for c in span])
        to_op = _max_gap_ms([c.op_ns for c in span])
        arrived = [c.arrived_ns for c in span if c.arrived_ns is not None]
        to_site = _max_gap_ms(arrived)
        late = sum(c.late for c in span)
        if page > window_ms:
            hop = "page"
        elif to_op > window_ms:
            hop = "to operation site"
        elif late:
            hop = "late dropped"
        elif to_site > window_ms:
            hop = "to surgery site"
        else:
            hop = "surgery loop"
        counts[hop] = counts.get(hop, 0) + 1
        out.append(
            {
                "hop": hop,
                "held_ms": round((end - start) / 1e6, 1) if end is not None else None,
                "stall_ms": round(((b.handled_ns or 0) - (a.handled_ns or 0)) / 1e6, 1) if b else None,
                "page_gap_ms": round(page, 1),
                "to_operation_site_gap_ms": round(to_op, 1),
                "to_surgery_site_gap_ms": round(to_site, 1),
                "late_dropped": late,
            }
        )
    return counts, out
