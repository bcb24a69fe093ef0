"""The /metrics collector: a snapshot maps to families that Prometheus's own parser reads back."""

from __future__ import annotations

import math

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from app.net.metrics import TelecathCollector, render_metrics

SNAPSHOT = {
    "site": {
        "metrics": {
            "feedback": {"count": 3, "median": 1.5, "p99": 2.0, "mean": 1.6},
            "command": {"count": 0, "median": None, "p99": None, "mean": None},  # empty: not exposed
        },
        "rates": {"coordinates": {"frames_s": 60.0, "bytes_s": 1000.0, "frames_total": 7}},
        "jitter_ms": {"coordinates": 0.3},
        "offset_error_ms": None,
        "frames_lost": {"coordinates": 2},
    },
    "trainees": {'a"b\\c\nd': {"metrics": {"feedback": {"count": 1, "median": 3.0, "p99": 4.0, "mean": 3.0}}}},
}
LINK = {"up": {"bytes_out": 5, "stalls": 1}, "down": {}, "settings": {"down": {"delay_ms": 5.0}}}


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for f in text_string_to_metric_families(text)
        for s in f.samples
    }


def test_snapshot_round_trips_through_the_prometheus_parser() -> None:
    got = _samples(render_metrics(SNAPSHOT, LINK))
    site = (("scope", "site"), ("stage", "feedback"), ("trainee", ""))
    assert got[("telecath_delay_ms", (("quantile", "0.99"), *site))] == 2.0
    assert got[("telecath_delay_ms_count", site)] == 3
    assert math.isclose(got[("telecath_delay_ms_sum", site)], 4.8)
    assert not any(k[0] == "telecath_delay_ms" and ("stage", "command") in k[1] for k in got)
    assert got[("telecath_frames_total", (("mode", "coordinates"), ("scope", "site"), ("trainee", "")))] == 7
    assert got[("telecath_frames_lost_total", (("mode", "coordinates"),))] == 2
    assert math.isnan(got[("telecath_clock_offset_error_ms", (("scope", "site"), ("trainee", "")))])
    assert got[("telecath_link_stalls_total", (("direction", "up"),))] == 1
    assert math.isnan(got[("telecath_link_delay_ms", (("direction", "up"),))])
    # a hostile trainee name is escaped by the library and comes back intact
    hostile = (("quantile", "0.5"), ("scope", "trainee"), ("stage", "feedback"), ("trainee", 'a"b\\c\nd'))
    assert got[("telecath_delay_ms", hostile)] == 3.0


def test_collector_registers_beside_other_metrics_and_reads_fresh_each_scrape() -> None:
    calls = []

    def source():  # type: ignore[no-untyped-def]
        calls.append(1)
        return SNAPSHOT, None

    reg = CollectorRegistry(auto_describe=False)
    reg.register(TelecathCollector(source))
    first = generate_latest(reg).decode()
    generate_latest(reg)
    assert len(calls) == 2
    assert "telecath_link_bytes_total" not in first  # no impairment link, no link families
    assert "# TYPE telecath_delay_ms summary" in first


def test_empty_snapshot_still_exposes_the_clock_bound() -> None:
    got = _samples(render_metrics({}))
    assert list(got) == [("telecath_clock_offset_error_ms", (("scope", "site"), ("trainee", "")))]
