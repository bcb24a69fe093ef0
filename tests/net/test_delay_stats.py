"""The delay tracker recovers known per-stage and end-to-end delays across three offset clocks, and its
stage timestamps are monotone and complete; the rolling statistics and CSV are right."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.net.delay_stats import FRAME_METRICS, DelayTracker, rows_to_csv, telemetry_inputs
from app.net.rolling import RateMeter, RfcJitter, RollingWindow, percentile
from app.netlab.dashboard import DelayMonitor
from app.protocol.messages import EventMsg
from app.protocol.telemetry import Manip, Relay, Stages, Telemetry, decode_telemetry, encode_telemetry

MS = 1_000_000
S_NS = 1_000_000_000
SURGERY = 5_000 * MS  # surgery clock = operation clock - 5 s
BROWSER = -3_000 * MS  # browser clock = operation clock + 3 s


def _run(n: int = 50) -> DelayTracker:
    """Frames every 33 ms with fixed true stage durations; times created on the operation timeline and
    converted to each site's own clock, as the real system would stamp them."""
    tr = DelayTracker(window_ns=60_000 * MS, t0_ns=0)
    for i in range(n):
        cap = 1_000 * MS + i * 33 * MS  # operation timeline
        proc, d3, sent = cap + 4 * MS, cap + 6 * MS, cap + 7 * MS
        recv, relayed = sent + 30 * MS, sent + 31 * MS
        b_recv, drawn = relayed + 2 * MS, relayed + 10 * MS
        s = -SURGERY
        t = Telemetry(
            frame_id=i,
            t_capture_ns=cap + s,
            t_processed_ns=proc + s,
            t_sent_ns=sent + s,
            tip_px=(1.0, 2.0),
            speed_px_s=0.0,
            moving=False,
            stages=Stages(d3 + s),
            manip=Manip(0.0, 0.0, i, cap - 20 * MS + s),
            relay=Relay(recv, relayed, SURGERY, 200_000),
        )
        t = decode_telemetry(encode_telemetry(t))  # through the wire format
        # the browser pressed command i at cap - 50 ms (its own clock); applied 30 ms later at cap - 20 ms
        tr.on_command("ann", seq=i, t_client_ns=cap - 50 * MS - BROWSER, now_ns=cap, offset_ns=BROWSER)
        tr.on_frame(**telemetry_inputs(t), nbytes=100, now_ns=relayed)
        row = tr.on_drawn(
            "ann",
            frame_id=i,
            t_received_ns=b_recv - BROWSER,
            t_drawn_ns=drawn - BROWSER,
            offset_ns=BROWSER,
            offset_error_ns=300_000,
            now_ns=drawn,
        )
        assert row is not None
    return tr


def test_recovers_every_stage_across_offset_clocks() -> None:
    tr = _run()
    m = tr.snapshot(now_ns=3_000 * MS)["trainees"]["ann"]["metrics"]
    expected = {
        "track": 4,
        "reconstruct": 2,
        "send": 1,
        "net_so": 30,
        "relay": 1,
        "net_ob": 2,
        "draw": 8,
        "feedback": 48,
        "command": 30,
        "loop": 50 + 48,
    }
    for name, ms in expected.items():
        assert m[name]["median"] == pytest.approx(ms, abs=1e-3), name
        assert m[name]["p99"] == pytest.approx(ms, abs=1e-3), name
    assert [r for r in tr.log if r.kind == "frame"][-1].clock_error_ms == pytest.approx(0.5)


def test_stage_timestamps_monotone_and_complete() -> None:
    tr = _run()
    frames = [r for r in tr.log if r.kind == "frame"]
    assert len(frames) == 50
    for r in frames:
        assert set(r.values) >= {"track", "reconstruct", "send", "net_so", "relay", "net_ob", "draw", "feedback"}
        assert all(v >= 0 for v in r.values.values())  # each stage starts where the previous ended
        parts = sum(r.values[k] for k in ("track", "reconstruct", "send", "net_so", "relay", "net_ob", "draw"))
        assert parts == pytest.approx(r.values["feedback"])  # complete: the hops add up to the whole


def test_frame_loss_jitter_and_unknown_drawn() -> None:
    tr = DelayTracker(t0_ns=0)
    for i in (0, 1, 2, 5, 6):  # 3 and 4 lost
        tr.on_frame(
            mode="coordinates",
            frame_id=i,
            nbytes=44,
            t_capture_ns=i * 33 * MS,
            t_sent_ns=i * 33 * MS,
            t_received_ns=i * 33 * MS + (10 if i % 2 else 12) * MS,
            t_relayed_ns=None,
            offset_ns=0,
            now_ns=i * 33 * MS,
        )
    assert tr.frames_lost("coordinates") == 2
    assert tr.snapshot(200 * MS)["site"]["jitter_ms"]["coordinates"] > 0
    assert tr.on_drawn("bob", frame_id=99, t_received_ns=0, t_drawn_ns=0, offset_ns=0, now_ns=0) is None
    assert tr.snapshot(200 * MS)["trainees"]["bob"]["counts"]["unknown_drawn"] == 1


def _frames(tr: DelayTracker, mode: str, ids: Iterable[int]) -> None:
    for i in ids:
        t = i * 33 * MS
        tr.on_frame(mode=mode, frame_id=i, nbytes=44, t_capture_ns=t, t_sent_ns=t, t_received_ns=t + 10 * MS,
                    t_relayed_ns=None, offset_ns=0, now_ns=t)  # fmt: skip


def test_a_mode_switch_is_not_frame_loss_but_real_losses_are_kept() -> None:
    tr = DelayTracker(t0_ns=0)
    _frames(tr, "coordinates", [0, 1, 2, 4])  # 3 lost
    tr.new_run()  # the surgery site switched to images: no telemetry is sent meanwhile
    _frames(tr, "images", range(5, 100))
    tr.new_run()  # and back
    _frames(tr, "coordinates", [100, 101, 103])  # 102 lost
    assert tr.frames_lost("coordinates") == 2  # not the 95 frames sent as images only
    assert tr.frames_lost("images") == 0
    assert tr.snapshot(4_000 * MS)["site"]["frames_lost"] == {"coordinates": 2, "images": 0}


def test_a_drawn_report_without_a_clock_offset_is_counted_not_measured() -> None:
    tr = DelayTracker(t0_ns=0)
    _frames(tr, "coordinates", [0, 1])
    # offset_error_ns -1: the browser has no offset, its times are on its own clock (epoch ns, not ours)
    assert tr.on_drawn("ann", frame_id=0, t_received_ns=1_700_000_000 * S_NS, t_drawn_ns=1_700_000_000 * S_NS,
                       offset_ns=0, offset_error_ns=-1, now_ns=0) is None  # fmt: skip
    snap = tr.snapshot(100 * MS)["trainees"]["ann"]
    assert snap["counts"]["unsynced_drawn"] == 1
    assert snap["metrics"]["feedback"]["count"] == 0 and not [r for r in tr.log if r.kind == "frame"]
    # a frame the operation site relayed before its own clock sync (RELAY offset_error_ns -1): not measured either
    assert tr.on_frame(mode="coordinates", frame_id=2, nbytes=44, t_capture_ns=0, t_sent_ns=0, t_received_ns=10 * MS,
                       t_relayed_ns=None, offset_ns=0, offset_error_ns=-1, now_ns=0) == {}  # fmt: skip
    assert tr.snapshot(100 * MS)["site"]["counts"]["unsynced_frames"] == 1
    row = tr.on_drawn("ann", frame_id=1, t_received_ns=43 * MS, t_drawn_ns=44 * MS, offset_ns=0,
                      offset_error_ns=100_000, now_ns=50 * MS)  # fmt: skip
    assert row is not None and row.values["feedback"] == pytest.approx(44 - 33)  # frame 1 captured at 33 ms


def test_monitor_starts_a_new_loss_run_on_the_surgery_sites_mode_event() -> None:
    monitor = DelayMonitor(clock_ns=lambda: 0)
    _frames(monitor.tracker, "coordinates", [0, 1, 2])
    monitor.on_message(EventMsg(kind="feedback_mode", detail="images", t_ns=0))
    assert monitor.mode == "images"
    _frames(monitor.tracker, "coordinates", [50, 51])
    assert monitor.tracker.frames_lost("coordinates") == 0
    monitor.on_message(EventMsg(kind="feedback_mode", detail="not-a-mode", t_ns=0))  # ignored, kept
    assert monitor.mode == "images"


def test_series_and_csv() -> None:
    tr = _run(20)
    s = tr.series(now_ns=2_000 * MS)["ann"]
    assert len(s["frames"]["t"]) == 20 and set(FRAME_METRICS) <= set(s["frames"])
    assert s["frames"]["encode"] == [None] * 20  # not an image frame
    assert len(s["commands"]["t"]) >= 20
    rows = list(csv.DictReader(io.StringIO(rows_to_csv(tr.log))))
    frames = [r for r in rows if r["kind"] == "frame"]
    assert len(frames) == 20 and float(frames[0]["feedback"]) == pytest.approx(48.0)
    assert frames[0]["encode"] == ""


@settings(deadline=None)  # a loaded 2-core CI must not turn slowness into failures
@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=200))
def test_percentile_bounds(values: list[float]) -> None:
    v = sorted(values)
    assert v[0] <= percentile(v, 50) <= percentile(v, 99) <= v[-1]


def test_window_forgets_old_samples_and_rates() -> None:
    w = RollingWindow(window_ns=1_000)
    for t in range(0, 3_000, 100):
        w.add(t, float(t))
    s = w.summary(3_000)
    assert s.count == 10 and s.minimum == 2_000
    assert math.isnan(RollingWindow(10).summary(0).median)
    r = RateMeter(window_ns=10 * 1_000_000_000)
    for i in range(60):  # 30 fps, 1000 B each, for 2 s
        r.add(i * 33_333_333, 1000)
    fps, bps = r.rates(2_000_000_000)
    assert fps == pytest.approx(30, abs=1) and bps == pytest.approx(30_000, rel=0.05)
    t, f, _ = r.binned(2_000_000_000, 500_000_000, 0)
    assert len(t) == 4 and f[1] == pytest.approx(30, abs=2.1)
    j = RfcJitter()
    for i in range(100):
        j.add(i * 10, i * 10 + (5 if i % 2 else 0))
    assert 4 < j.jitter_ms * 1e6 <= 5


def test_unread_windows_stay_within_their_time_span() -> None:
    """Issue 21: with no dashboard reading them, the 10 s windows and rate meters used to keep every sample up to
    ``max_samples`` (20 000: 11 minutes at 30 Hz), the operation site's memory climb in bench/load.py's soak. Fed
    100 s of frames, commands and drawn reports at 30 Hz and never read, each holds at most one window of them."""
    tr = DelayTracker(window_ns=10 * S_NS, t0_ns=0, max_log_rows=500)
    n, per_window = 3_000, 10 * 30 + 1  # 100 s at 30 Hz; samples 33.3 ms apart within 10 s
    for i in range(n):
        t = i * S_NS // 30
        tr.on_command("ann", seq=i, t_client_ns=t, now_ns=t, offset_ns=0, offset_error_ns=0)
        tr.on_frame(mode="coordinates", frame_id=i, nbytes=44, t_capture_ns=t, t_sent_ns=t, t_received_ns=t + 10 * MS,
                    t_relayed_ns=t + 11 * MS, offset_ns=0, last_command_seq=i, t_command_applied_ns=t,
                    now_ns=t + 11 * MS)  # fmt: skip
        tr.on_drawn("ann", frame_id=i, t_received_ns=t + 12 * MS, t_drawn_ns=t + 20 * MS, offset_ns=0,
                    now_ns=t + 20 * MS)  # fmt: skip
    for stats in (tr.site, tr.trainees["ann"]):
        held = {m: len(w) for m, w in stats.windows.items()}
        assert 0 < max(held.values()) <= per_window, held
        assert all(len(r) <= per_window for r in stats.rates.values())
        assert len(stats.commands) <= 256
    assert len(tr.log) == 500  # the delay log keeps its newest max_log_rows rows
    assert len(tr._pending) <= 1024
