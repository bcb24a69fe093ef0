"""Prometheus exposition of the delay tracker's snapshot and the link, through ``prometheus-client``.

Exposed at ``/metrics`` by :mod:`app.netlab.dashboard`. Delays are summaries in milliseconds with the window's
0.5 and 0.99 quantiles (``telecath_delay_ms{scope, trainee, stage, quantile}``), rates and counters per
feedback mode, jitter, clock-offset error bounds and the impairment link's counters.

The library writes the text format (escaping, NaN/Inf, HELP/TYPE lines); what is telecath's own is the
mapping of a snapshot to metric families, :class:`TelecathCollector` - a custom collector because the values
already live in the delay tracker's rolling windows (a snapshot per scrape), not in client-side metric objects.
Pure: no I/O; register the collector in your own ``CollectorRegistry`` to combine it with other metrics.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4, generate_latest
from prometheus_client.metrics_core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

__all__ = ["CONTENT_TYPE", "TelecathCollector", "render_metrics"]

CONTENT_TYPE = CONTENT_TYPE_PLAIN_0_0_4  # "text/plain; version=0.0.4; charset=utf-8"

Snapshot = tuple[dict[str, Any], dict[str, Any] | None]


class _Families:
    """Metric families by name, created on first use so that empty groups are not declared."""

    def __init__(self) -> None:
        self.by_name: dict[str, Any] = {}  # a Metric, or a Gauge/CounterMetricFamily (add_metric)

    def get(self, cls: Callable[..., Metric], name: str, help_text: str, labels: list[str]) -> Any:
        fam = self.by_name.get(name)
        if fam is None:
            fam = self.by_name[name] = cls(name, help_text, labels=labels)
        return fam


def _v(x: float | int | None) -> float:
    return float("nan") if x is None else float(x)


def _scope(fams: _Families, scope: str, trainee: str, data: dict[str, Any]) -> None:
    base = [scope, trainee]
    delay = fams.by_name.get("telecath_delay_ms")
    if delay is None:
        delay = fams.by_name["telecath_delay_ms"] = Metric(
            "telecath_delay_ms", "Delay of each stage over the rolling window, milliseconds.", "summary"
        )
    for stage, s in data.get("metrics", {}).items():
        if not s.get("count"):
            continue
        lab = {"scope": scope, "trainee": trainee, "stage": stage}
        delay.add_sample("telecath_delay_ms", {**lab, "quantile": "0.5"}, _v(s["median"]))
        delay.add_sample("telecath_delay_ms", {**lab, "quantile": "0.99"}, _v(s["p99"]))
        delay.add_sample("telecath_delay_ms_sum", lab, (s["mean"] or 0.0) * s["count"])
        delay.add_sample("telecath_delay_ms_count", lab, float(s["count"]))
    labels = ["scope", "trainee", "mode"]
    for mode, r in data.get("rates", {}).items():
        fams.get(GaugeMetricFamily, "telecath_frames_per_second", "Frames per second over the last 2 s.", labels)
        fams.by_name["telecath_frames_per_second"].add_metric([*base, mode], _v(r["frames_s"]))
        fams.get(GaugeMetricFamily, "telecath_bytes_per_second", "Feedback bytes per second over the last 2 s.", labels)
        fams.by_name["telecath_bytes_per_second"].add_metric([*base, mode], _v(r["bytes_s"]))
        fams.get(CounterMetricFamily, "telecath_frames", "Frames seen since start.", labels)
        fams.by_name["telecath_frames"].add_metric([*base, mode], _v(r["frames_total"]))
    for mode, j in data.get("jitter_ms", {}).items():
        fams.get(GaugeMetricFamily, "telecath_jitter_ms", "RFC 3550 interarrival jitter, milliseconds.", labels)
        fams.by_name["telecath_jitter_ms"].add_metric([*base, mode], _v(j))
    fams.get(
        GaugeMetricFamily,
        "telecath_clock_offset_error_ms",
        "Error bound of the clock offset in use, ms.",
        ["scope", "trainee"],
    ).add_metric(base, _v(data.get("offset_error_ms")))


def _families(snapshot: dict[str, Any], link: dict[str, Any] | None) -> list[Metric]:
    fams = _Families()
    _scope(fams, "site", "", snapshot.get("site", {}))
    for mode, n in snapshot.get("site", {}).get("frames_lost", {}).items():
        fams.get(
            CounterMetricFamily, "telecath_frames_lost", "Frame ids never seen at the operation site.", ["mode"]
        ).add_metric([mode], _v(n))
    for name, data in snapshot.get("trainees", {}).items():
        _scope(fams, "trainee", name, data)
    if link is not None:
        for direction in ("up", "down"):
            d = link.get(direction, {})
            s = link.get("settings", {}).get(direction, {})
            lab = ["direction"]
            fams.get(
                CounterMetricFamily, "telecath_link_bytes", "Bytes forwarded by the impairment link.", lab
            ).add_metric([direction], _v(d.get("bytes_out", 0)))
            fams.get(CounterMetricFamily, "telecath_link_stalls", "Stalls (modelled losses) injected.", lab).add_metric(
                [direction], _v(d.get("stalls", 0))
            )
            fams.get(
                GaugeMetricFamily, "telecath_link_delay_ms", "Configured one-way delay of the link, ms.", lab
            ).add_metric([direction], _v(s.get("delay_ms")))
    return list(fams.by_name.values())


class TelecathCollector(Collector):
    """A ``prometheus_client`` collector: each scrape maps one ``source()`` result - a
    :meth:`DelayTracker.snapshot` and an :meth:`ImpairmentProxy.stats` (or ``None``) - to metric families."""

    def __init__(self, source: Callable[[], Snapshot]) -> None:
        self._source = source

    def collect(self) -> Iterator[Metric]:
        snapshot, link = self._source()
        yield from _families(snapshot, link)


def render_metrics(snapshot: dict[str, Any], link: dict[str, Any] | None = None) -> str:
    """The text exposition (format 0.0.4) of a :meth:`DelayTracker.snapshot` and an
    :meth:`ImpairmentProxy.stats`."""
    return generate_latest(TelecathCollector(lambda: (snapshot, link))).decode("utf-8")
