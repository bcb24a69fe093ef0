"""Prometheus text exposition (format 0.0.4) of the delay tracker's snapshot and the link. Pure.

Exposed at ``/metrics`` by :mod:`app.net.dashboard`. Delays are summaries in milliseconds with the window's
0.5 and 0.99 quantiles (``telecath_delay_ms{scope, trainee, stage, quantile}``), rates and counters per
feedback mode, jitter, clock-offset error bounds and the impairment link's counters.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["CONTENT_TYPE", "render_metrics"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(labels: dict[str, str]) -> str:
    if not labels:
        return ""
    return "{" + ",".join(f'{k}="{_escape(str(v))}"' for k, v in labels.items()) + "}"


def _num(v: float | int | None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "NaN"
    if isinstance(v, float) and math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return repr(float(v)) if isinstance(v, float) else str(v)


class _Out:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self._declared: set[str] = set()

    def declare(self, name: str, kind: str, help_text: str) -> None:
        if name not in self._declared:
            self._declared.add(name)
            self.lines.append(f"# HELP {name} {help_text}")
            self.lines.append(f"# TYPE {name} {kind}")

    def sample(self, name: str, labels: dict[str, str], value: float | int | None) -> None:
        self.lines.append(f"{name}{_labels(labels)} {_num(value)}")


def _scope(out: _Out, scope: str, trainee: str, data: dict[str, Any]) -> None:
    base = {"scope": scope, "trainee": trainee}
    out.declare("telecath_delay_ms", "summary", "Delay of each stage over the rolling window, milliseconds.")
    for stage, s in data.get("metrics", {}).items():
        if not s.get("count"):
            continue
        lab = {**base, "stage": stage}
        out.sample("telecath_delay_ms", {**lab, "quantile": "0.5"}, s["median"])
        out.sample("telecath_delay_ms", {**lab, "quantile": "0.99"}, s["p99"])
        out.sample("telecath_delay_ms_sum", lab, (s["mean"] or 0.0) * s["count"])
        out.sample("telecath_delay_ms_count", lab, s["count"])
    for mode, r in data.get("rates", {}).items():
        lab = {**base, "mode": mode}
        out.declare("telecath_frames_per_second", "gauge", "Frames per second over the last 2 s.")
        out.sample("telecath_frames_per_second", lab, r["frames_s"])
        out.declare("telecath_bytes_per_second", "gauge", "Feedback bytes per second over the last 2 s.")
        out.sample("telecath_bytes_per_second", lab, r["bytes_s"])
        out.declare("telecath_frames_total", "counter", "Frames seen since start.")
        out.sample("telecath_frames_total", lab, r["frames_total"])
    for mode, j in data.get("jitter_ms", {}).items():
        out.declare("telecath_jitter_ms", "gauge", "RFC 3550 interarrival jitter, milliseconds.")
        out.sample("telecath_jitter_ms", {**base, "mode": mode}, j)
    out.declare("telecath_clock_offset_error_ms", "gauge", "Error bound of the clock offset in use, ms.")
    out.sample("telecath_clock_offset_error_ms", base, data.get("offset_error_ms"))


def render_metrics(snapshot: dict[str, Any], link: dict[str, Any] | None = None) -> str:
    """The text exposition of a :meth:`DelayTracker.snapshot` and an :meth:`ImpairmentProxy.stats`."""
    out = _Out()
    _scope(out, "site", "", snapshot.get("site", {}))
    for mode, n in snapshot.get("site", {}).get("frames_lost", {}).items():
        out.declare("telecath_frames_lost_total", "counter", "Frame ids never seen at the operation site.")
        out.sample("telecath_frames_lost_total", {"mode": mode}, n)
    for name, data in snapshot.get("trainees", {}).items():
        _scope(out, "trainee", name, data)
    if link is not None:
        for direction in ("up", "down"):
            d = link.get(direction, {})
            lab = {"direction": direction}
            out.declare("telecath_link_bytes_total", "counter", "Bytes forwarded by the impairment link.")
            out.sample("telecath_link_bytes_total", lab, d.get("bytes_out", 0))
            out.declare("telecath_link_stalls_total", "counter", "Stalls (modelled losses) injected.")
            out.sample("telecath_link_stalls_total", lab, d.get("stalls", 0))
            s = link.get("settings", {}).get(direction, {})
            out.declare("telecath_link_delay_ms", "gauge", "Configured one-way delay of the link, ms.")
            out.sample("telecath_link_delay_ms", lab, s.get("delay_ms"))
    return "\n".join(out.lines) + "\n"
