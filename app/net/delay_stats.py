"""Where every millisecond goes: per-hop, per-stage and end-to-end delays from timestamped messages. Pure.

Inputs are what travels anyway (docs/delay.md):

- a telemetry or image frame as relayed by the operation site: surgery-clock stage times (capture,
  tracking done, 3D done or JPEG encoded, sent), the operation site's relay times and the clock offset
  ``t_operation = t_surgery + offset`` (RELAY section), the manipulator's last applied command (MANIP);
- the browser's ``drawn`` report: when it received and drew the frame (browser clock) and its offset
  ``t_operation = t_browser + offset``;
- commands as the operation site forwards them: ``t_client_ns`` (browser clock) and ``t_relayed_ns``.

Everything is mapped onto the operation site's timeline, and each result carries the sum of the clock
error bounds used. Metric names (all ms):

===================== ==========================================================================
``track``              capture -> 2D tracking done (surgery site)
``reconstruct``        tracking done -> 3D done (surgery site; frames with a STAGES section)
``encode``             capture -> JPEG encoded (image mode)
``send``               last processing stage -> handed to the socket (surgery site)
``net_so``             sent -> received at the operation site (network hop, clock-offset corrected)
``relay``              received -> relayed to the browsers (operation site)
``net_ob``             relayed -> received by the browser (network hop, browser offset corrected)
``draw``               received -> drawn on the next animation frame (browser)
``feedback``           capture -> drawn: the end-to-end visual feedback delay
``command``            key/handle press (browser) -> applied by the manipulator (surgery site)
``loop``               command sent -> first frame that shows it drawn (browser clock only: no offset)
``age``                capture -> shown, for **every** frame the surgery site captured (see below)
===================== ==========================================================================

Age at display (:func:`ages_at_display`): the newest-wins slots (surgery site, operation site) and the page
(one draw for the frames received since the last) skip frames by design, so a figure over the frames drawn
counts only the survivors: under a stall exactly the late frames are replaced and vanish from it. What the
trainee sees of a captured frame ``i`` is the first draw of any frame ``k >= i``: until then the screen shows
something older. So every captured frame gets ``age = t_drawn(first k >= i) - t_capture(i)``; a frame that was
never drawn counts as shown when the next one was. Hand-written: no library computes this.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from app.net.rolling import RateMeter, RfcJitter, RollingWindow, percentile
from app.protocol.image_frame import ImageFrame
from app.protocol.telemetry import Relay, Telemetry, on_operation_clock

__all__ = [
    "FRAME_METRICS",
    "METRICS",
    "MODES",
    "AgeReport",
    "DelayRow",
    "DelayTracker",
    "FrameAge",
    "ages_at_display",
    "capture_window_ids",
    "image_inputs",
    "rows_to_csv",
    "stage_delays_ms",
    "telemetry_inputs",
    "telemetry_stage_delays_ms",
]

MODES = ("coordinates", "images")
FRAME_METRICS = ("track", "reconstruct", "encode", "send", "net_so", "relay", "net_ob", "draw", "feedback")
METRICS = (*FRAME_METRICS, "command", "loop", "age")
SITE_METRICS = ("track", "reconstruct", "encode", "send", "net_so", "relay")
CSV_COLUMNS = ("kind", "trainee", "mode", "id", "t_ns", "bytes", *METRICS, "clock_error_ms")


@dataclass(frozen=True, slots=True)
class DelayRow:
    """One line of the delay log: a drawn frame or a command, ``t_ns`` on the operation timeline."""

    kind: str  # "frame" | "command"
    trainee: str
    mode: str
    id: int
    t_ns: int
    nbytes: int
    values: dict[str, float]
    clock_error_ms: float


@dataclass(slots=True)
class _Pending:
    mode: str
    frame_id: int
    nbytes: int
    t_capture_op: int
    values: dict[str, float]
    t_relayed_op: int | None
    error_ns: int
    last_command_seq: int | None


@dataclass(slots=True)
class _Command:
    seq: int
    t_client_b: int
    t_client_op: int
    error_ns: int
    applied: bool = False


def _ms(ns: int) -> float:
    return ns / 1e6


@dataclass(slots=True)
class _Stats:
    windows: dict[str, RollingWindow]
    rates: dict[str, RateMeter]
    jitter: dict[str, RfcJitter] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    series: deque[tuple[float, ...]] = field(default_factory=lambda: deque(maxlen=5000))
    command_series: deque[tuple[float, float, float]] = field(default_factory=lambda: deque(maxlen=5000))
    offset_ns: int = 0
    offset_error_ns: int = 0
    commands: dict[int, _Command] = field(default_factory=dict)
    last_seen: int = 0
    shown_upto: dict[str, int] = field(default_factory=dict)  # mode -> highest frame id this trainee was shown


class DelayTracker:
    """Accumulates frames, drawn reports and commands; answers summaries, plot series and the log.

    Call from one thread/loop. All ``now_ns`` are operation-site monotonic times.
    """

    def __init__(
        self,
        window_ns: int = 10_000_000_000,
        *,
        t0_ns: int = 0,
        max_pending: int = 1024,
        max_log_rows: int = 100_000,
    ) -> None:
        self.window_ns = window_ns
        self.t0_ns = t0_ns
        self._max_pending = max_pending
        self._pending: dict[tuple[str, int], _Pending] = {}
        self.site = self._new_stats()
        self.trainees: dict[str, _Stats] = {}
        self.log: deque[DelayRow] = deque(maxlen=max_log_rows)
        self._ids: dict[str, tuple[int, int, int]] = {}  # mode -> (first id, last id, received) of this run
        self._lost_before: dict[str, int] = {}  # mode -> frames lost in the runs before this one
        # mode -> frame id -> capture time (operation timeline) of the frames relayed lately: the ages at display
        # of the frames a trainee's draw hides (replaced newest-wins, or skipped by the page)
        self._captures: dict[str, dict[int, int]] = {}

    def _new_stats(self) -> _Stats:
        return _Stats(
            windows={m: RollingWindow(self.window_ns) for m in METRICS},
            rates={m: RateMeter(self.window_ns) for m in MODES},
        )

    def _trainee(self, trainee: str) -> _Stats:
        st = self.trainees.get(trainee)
        if st is None:
            st = self.trainees[trainee] = self._new_stats()
        return st

    # -- inputs -------------------------------------------------------------------------------------------

    def on_frame(
        self,
        *,
        mode: str,
        frame_id: int,
        nbytes: int,
        t_capture_ns: int,
        t_sent_ns: int,
        t_received_ns: int,
        t_relayed_ns: int | None,
        offset_ns: int,
        offset_error_ns: int = 0,
        t_processed_ns: int | None = None,
        t_3d_ns: int | None = None,
        t_encoded_ns: int | None = None,
        last_command_seq: int | None = None,
        t_command_applied_ns: int | None = None,
        now_ns: int,
    ) -> dict[str, float]:
        """A frame relayed by the operation site. Surgery times (capture, processed, 3D, encoded, sent,
        command applied) are on the surgery clock, ``t_received_ns``/``t_relayed_ns`` on the operation clock,
        ``offset_ns`` maps the first onto the second. Returns the site-side delays (ms). A frame relayed before
        the operation site had an offset (``offset_error_ns`` -1) is counted (``unsynced_frames``), not measured.
        """
        t_capture_op = on_operation_clock(t_capture_ns, offset_ns, offset_error_ns)
        if t_capture_op is None:
            self.site.counts["unsynced_frames"] = self.site.counts.get("unsynced_frames", 0) + 1
            return {}
        v = stage_delays_ms(
            t_capture_ns, t_sent_ns, t_processed_ns, t_3d_ns, t_encoded_ns, t_received_ns, t_relayed_ns, offset_ns
        )
        st = self.site
        for k, x in v.items():
            st.windows[k].add(now_ns, x)
        st.rates.setdefault(mode, RateMeter(self.window_ns)).add(now_ns, nbytes)
        st.jitter.setdefault(mode, RfcJitter()).add(t_sent_ns, t_received_ns)
        first, lastid, n = self._ids.get(mode, (frame_id, frame_id, 0))
        self._ids[mode] = (min(first, frame_id), max(lastid, frame_id), n + 1)
        st.offset_ns, st.offset_error_ns = offset_ns, offset_error_ns
        if last_command_seq is not None and t_command_applied_ns is not None:
            self._commands_applied(last_command_seq, t_command_applied_ns + offset_ns, offset_error_ns, now_ns)
        caps = self._captures.setdefault(mode, {})
        caps[frame_id] = t_capture_op
        if len(caps) > self._max_pending:
            caps.pop(next(iter(caps)))
        key = (mode, frame_id)
        self._pending[key] = _Pending(
            mode,
            frame_id,
            nbytes,
            t_capture_op,
            v,
            t_relayed_ns,
            offset_error_ns,
            last_command_seq,
        )
        if len(self._pending) > self._max_pending:
            self._pending.pop(next(iter(self._pending)))
        return v

    def on_drawn(
        self,
        trainee: str,
        *,
        frame_id: int,
        t_received_ns: int,
        t_drawn_ns: int,
        offset_ns: int,
        offset_error_ns: int = 0,
        mode: str | None = None,
        now_ns: int,
    ) -> DelayRow | None:
        """The browser of ``trainee`` drew ``frame_id`` (browser clock, ``t_op = t_browser + offset``).

        ``mode`` tells telemetry from image frames; when None, a pending coordinates frame is preferred.
        ``offset_error_ns`` < 0 means the browser has no offset yet: counted (``unsynced_drawn``), not measured.
        Returns the full row, or None when the frame is unknown (too old, or never relayed here)."""
        if offset_error_ns < 0:  # the browser has no clock offset yet: its times are on its own clock only
            st = self._trainee(trainee)
            st.counts["unsynced_drawn"] = st.counts.get("unsynced_drawn", 0) + 1
            return None
        modes = (mode,) if mode is not None else MODES
        p = None
        for m in modes:
            p = self._pending.pop((m, frame_id), None)
            if p is not None:
                break
        st = self._trainee(trainee)
        st.offset_ns, st.offset_error_ns = offset_ns, offset_error_ns
        if p is None:
            st.counts["unknown_drawn"] = st.counts.get("unknown_drawn", 0) + 1
            return None
        v = dict(p.values)
        t_recv_op = t_received_ns + offset_ns
        t_drawn_op = t_drawn_ns + offset_ns
        if p.t_relayed_op is not None:
            v["net_ob"] = _ms(t_recv_op - p.t_relayed_op)
        v["draw"] = _ms(t_drawn_ns - t_received_ns)
        v["feedback"] = _ms(t_drawn_op - p.t_capture_op)
        for k, x in v.items():
            st.windows[k].add(now_ns, x)
        st.rates.setdefault(p.mode, RateMeter(self.window_ns)).add(now_ns, p.nbytes)
        st.jitter.setdefault(p.mode, RfcJitter()).add(p.t_capture_op, t_drawn_op)
        st.counts[f"drawn_{p.mode}"] = st.counts.get(f"drawn_{p.mode}", 0) + 1
        self._ages(st, p.mode, p.frame_id, t_drawn_op, now_ns)
        st.series.append(
            ((now_ns - self.t0_ns) / 1e9, MODES.index(p.mode), *(v.get(m, float("nan")) for m in FRAME_METRICS))
        )
        v["age"] = v["feedback"]  # the drawn frame's own age (the log holds drawn frames; the window holds all)
        err_ms = _ms(p.error_ns + offset_error_ns)
        row = DelayRow("frame", trainee, p.mode, p.frame_id, t_drawn_op, p.nbytes, v, err_ms)
        self.log.append(row)
        if p.last_command_seq is not None:
            self._loop_seen(st, trainee, p.last_command_seq, t_drawn_ns, now_ns)
        return row

    def _ages(self, st: _Stats, mode: str, frame_id: int, t_drawn_op: int, now_ns: int) -> None:
        """Age at display (``age``) of the frames this draw shows the trainee: the frame drawn and every frame
        since the last one shown to them that a newest-wins slot or the page skipped. The first draw counts only
        its own frame (the frames before it are the start-up)."""
        last = st.shown_upto.get(mode)
        if last is not None and last >= frame_id:
            return  # a stale frame drawn again shows nothing new
        first = frame_id if last is None or frame_id - last > self._max_pending else last + 1
        caps = self._captures.get(mode, {})
        seen = {i: caps[i] for i in range(first - 1, frame_id + 1) if i in caps}
        rep = ages_at_display(seen, [(frame_id, t_drawn_op)], first_id=first, last_id=frame_id)
        for a in rep.ages:
            st.windows["age"].add(now_ns, a.age_ms)
        replaced = sum(not a.drawn for a in rep.ages)
        if replaced:
            st.counts[f"replaced_{mode}"] = st.counts.get(f"replaced_{mode}", 0) + replaced
        st.shown_upto[mode] = frame_id

    def on_command(
        self,
        trainee: str,
        *,
        seq: int,
        t_client_ns: int,
        now_ns: int,
        offset_ns: int | None = None,
        offset_error_ns: int | None = None,
    ) -> None:
        """A command from ``trainee``'s browser (``t_client_ns`` browser clock) reached the operation site.
        The browser's offset defaults to the one of its last drawn report."""
        st = self._trainee(trainee)
        off = st.offset_ns if offset_ns is None else offset_ns
        err = st.offset_error_ns if offset_error_ns is None else offset_error_ns
        st.commands[seq] = _Command(seq, t_client_ns, t_client_ns + off, err)
        while len(st.commands) > 256:
            st.commands.pop(next(iter(st.commands)))

    def _commands_applied(self, seq: int, t_applied_op: int, error_ns: int, now_ns: int) -> None:
        for name, st in self.trainees.items():
            c = st.commands.get(seq)
            if c is None or c.applied:
                continue
            c.applied = True
            d = _ms(t_applied_op - c.t_client_op)
            st.windows["command"].add(now_ns, d)
            st.command_series.append(((now_ns - self.t0_ns) / 1e9, d, float("nan")))
            self.log.append(
                DelayRow("command", name, "", seq, t_applied_op, 0, {"command": d}, _ms(error_ns + c.error_ns))
            )

    def _loop_seen(self, st: _Stats, trainee: str, seq: int, t_drawn_b: int, now_ns: int) -> None:
        done = [c for c in st.commands.values() if c.seq <= seq]
        for c in done:
            del st.commands[c.seq]
            d = _ms(t_drawn_b - c.t_client_b)
            st.windows["loop"].add(now_ns, d)
            st.command_series.append(((now_ns - self.t0_ns) / 1e9, float("nan"), d))
            self.log.append(DelayRow("command", trainee, "", c.seq, t_drawn_b + st.offset_ns, 0, {"loop": d}, 0.0))

    # -- outputs ------------------------------------------------------------------------------------------

    def new_run(self) -> None:
        """The surgery site switched feedback modes: a stream that pauses (coordinates while images only) skips
        frame ids by design, so loss counting starts afresh per mode; the losses counted so far are kept."""
        for mode in self._ids:
            self._lost_before[mode] = self.frames_lost(mode)
        self._ids.clear()

    def captures(self, mode: str) -> dict[int, int]:
        """Frame id -> capture time (operation timeline) of the latest frames of ``mode`` relayed here (up to
        ``max_pending``): with the drawn rows of :attr:`log`, the input of :func:`ages_at_display`."""
        return dict(self._captures.get(mode, {}))

    def frames_lost(self, mode: str) -> int:
        """Frame ids never seen at the operation site between the first and the last seen (per mode, per run
        of a feedback mode: see :meth:`new_run`)."""
        first, last, n = self._ids.get(mode, (0, -1, 0))
        return self._lost_before.get(mode, 0) + max(0, last - first + 1 - n)

    def _stats_dict(self, st: _Stats, now_ns: int, names: Iterable[str]) -> dict[str, Any]:
        out: dict[str, Any] = {"metrics": {m: st.windows[m].summary(now_ns).to_dict() for m in names}}
        rates = {}
        for mode, meter in st.rates.items():
            fps, bps = meter.rates(now_ns)
            rates[mode] = {
                "frames_s": round(fps, 2),
                "bytes_s": round(bps, 1),
                "bytes_per_frame": round(meter.total_bytes / meter.total_events, 1) if meter.total_events else None,
                "frames_total": meter.total_events,
            }
        out["rates"] = rates
        out["jitter_ms"] = {m: round(j.jitter_ms, 4) for m, j in st.jitter.items()}
        out["counts"] = dict(st.counts)
        out["offset_ns"] = st.offset_ns
        out["offset_error_ms"] = round(_ms(st.offset_error_ns), 4)
        return out

    def snapshot(self, now_ns: int) -> dict[str, Any]:
        """JSON-ready summaries (median, p99 ... over the window) for the site and each trainee."""
        site = self._stats_dict(self.site, now_ns, SITE_METRICS)
        site["frames_lost"] = {m: self.frames_lost(m) for m in {*self._lost_before, *self._ids}}
        return {
            "t_s": round((now_ns - self.t0_ns) / 1e9, 3),
            "window_s": self.window_ns / 1e9,
            "metrics": list(METRICS),
            "site": site,
            "trainees": {name: self._stats_dict(st, now_ns, METRICS) for name, st in self.trainees.items()},
        }

    def series(self, now_ns: int, bin_ns: int = 500_000_000) -> dict[str, Any]:
        """Plot data over the window, per trainee: one row per drawn frame (``t`` s, mode index, each frame
        metric ms; NaN -> None), commands (``t``, command, loop) and rates binned (frames/s, bytes/s per mode)."""
        t_cut = (now_ns - self.window_ns - self.t0_ns) / 1e9

        def cols(rows: Iterable[tuple[float, ...]], names: tuple[str, ...]) -> dict[str, list[float | None]]:
            kept = [r for r in rows if r[0] >= t_cut]
            return {
                n: [None if x != x else round(x, 4) for x in (r[i] for r in kept)]  # NaN -> None
                for i, n in enumerate(names)
            }

        out: dict[str, Any] = {}
        for name, st in self.trainees.items():
            rates = {}
            for mode in MODES:
                meter = st.rates[mode]
                t, fps, bps = meter.binned(now_ns, bin_ns, self.t0_ns)
                rates[mode] = {"t": t, "frames_s": fps, "bytes_s": bps}
            out[name] = {
                "frames": cols(st.series, ("t", "mode", *FRAME_METRICS)),
                "commands": cols(st.command_series, ("t", "command", "loop")),
                "rates": rates,
            }
        return out


def rows_to_csv(rows: Iterable[DelayRow]) -> str:
    """The delay log as CSV text with a header (``CSV_COLUMNS``); empty cells where a metric is missing."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow(
            [r.kind, r.trainee, r.mode, r.id, r.t_ns, r.nbytes]
            + [("" if m not in r.values else f"{r.values[m]:.4f}") for m in METRICS]
            + [f"{r.clock_error_ms:.4f}"]
        )
    return buf.getvalue()


def stage_delays_ms(
    t_capture_ns: int,
    t_sent_ns: int,
    t_processed_ns: int | None = None,
    t_3d_ns: int | None = None,
    t_encoded_ns: int | None = None,
    t_received_ns: int | None = None,
    t_relayed_ns: int | None = None,
    offset_ns: int = 0,
) -> dict[str, float]:
    """The site-side stages of one frame (ms), named as in the module docstring: ``track``, ``reconstruct``,
    ``encode``, ``send`` from the surgery-site times; ``net_so`` (needs ``t_received_ns`` and a synchronised
    ``offset_ns``) and ``relay`` from the operation site's. A stage whose times are absent is left out."""
    v: dict[str, float] = {}
    last = t_capture_ns
    if t_processed_ns is not None:
        v["track"] = _ms(t_processed_ns - t_capture_ns)
        last = t_processed_ns
    if t_3d_ns is not None and t_processed_ns is not None:
        v["reconstruct"] = _ms(t_3d_ns - t_processed_ns)
        last = t_3d_ns
    if t_encoded_ns is not None:
        v["encode"] = _ms(t_encoded_ns - t_capture_ns)
        last = max(last, t_encoded_ns)
    v["send"] = _ms(t_sent_ns - last)
    if t_received_ns is not None:
        v["net_so"] = _ms(t_received_ns - (t_sent_ns + offset_ns))
        if t_relayed_ns is not None:
            v["relay"] = _ms(t_relayed_ns - t_received_ns)
    return v


def telemetry_stage_delays_ms(t: Telemetry) -> dict[str, float]:
    """:func:`stage_delays_ms` of a relayed telemetry frame; without a synchronised RELAY (offset error -1 or no
    RELAY section) only the surgery-site stages, plus ``relay`` when relayed."""
    r = t.relay
    synced = r is not None and r.offset_error_ns >= 0
    v = stage_delays_ms(
        t.t_capture_ns,
        t.t_sent_ns,
        t.t_processed_ns,
        t.stages.t_3d_done_ns if t.stages is not None else None,
        None,
        r.t_received_ns if r is not None and synced else None,
        r.t_relayed_ns if r is not None and synced else None,
        r.offset_ns if r is not None else 0,
    )
    if r is not None and not synced:
        v["relay"] = _ms(r.t_relayed_ns - r.t_received_ns)
    return v


def _relay_inputs(r: Relay | None, t_sent_ns: int) -> dict[str, Any]:
    """The sent / received / relayed times and the clock offset of a frame (as sent, when not relayed)."""
    return {
        "t_sent_ns": t_sent_ns,
        "t_received_ns": r.t_received_ns if r is not None else t_sent_ns,
        "t_relayed_ns": r.t_relayed_ns if r is not None else None,
        "offset_ns": r.offset_ns if r is not None else 0,
        "offset_error_ns": r.offset_error_ns if r is not None else 0,
    }


def telemetry_inputs(t: Telemetry) -> dict[str, Any]:
    """Keyword arguments of :meth:`DelayTracker.on_frame` for a relayed telemetry frame (needs its RELAY)."""
    return {
        "mode": "coordinates",
        "frame_id": t.frame_id,
        "t_capture_ns": t.t_capture_ns,
        "t_processed_ns": t.t_processed_ns,
        "t_3d_ns": t.stages.t_3d_done_ns if t.stages is not None else None,
        **_relay_inputs(t.relay, t.t_sent_ns),
        "last_command_seq": t.manip.last_command_seq if t.manip is not None else None,
        "t_command_applied_ns": t.manip.t_last_command_applied_ns if t.manip is not None else None,
    }


def image_inputs(f: ImageFrame) -> dict[str, Any]:
    """Keyword arguments of :meth:`DelayTracker.on_frame` for a relayed image frame."""
    return {
        "mode": "images",
        "frame_id": f.frame_id,
        "t_capture_ns": f.t_capture_ns,
        "t_encoded_ns": f.t_encoded_ns,
        **_relay_inputs(f.relay, f.t_sent_ns),
    }


# -- age at display: every captured frame, replaced or not ------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FrameAge:
    """One captured frame: when it (or a newer frame, which hides it) was first shown, and by which frame's draw
    (``shown_by``; None: nothing showed it before the ``censor_at_ns`` of :func:`ages_at_display`, whose time
    is then ``t_shown_ns``: its age is at least that). ``estimated``: the capture time was not observed (the
    frame never reached the observer) and is interpolated between its observed neighbours."""

    frame_id: int
    t_capture_ns: int
    t_shown_ns: int
    shown_by: int | None
    estimated: bool

    @property
    def drawn(self) -> bool:
        """The frame itself was drawn (else it was replaced newest-wins, lost on the way, or never shown)."""
        return self.shown_by == self.frame_id

    @property
    def age_ms(self) -> float:
        return _ms(self.t_shown_ns - self.t_capture_ns)


@dataclass(frozen=True, slots=True)
class AgeReport:
    """:func:`ages_at_display`'s answer. ``not_shown``: frames of the range that nothing showed (left out, or
    with ``censor_at_ns`` counted as shown then); ``unbracketed``: frames never observed with no observed
    capture on one side, so no capture time can be interpolated (left out)."""

    ages: tuple[FrameAge, ...]
    not_shown: int
    unbracketed: int

    def ages_ms(self) -> list[float]:
        return [a.age_ms for a in self.ages]

    def summary(self, extra_ms: Mapping[int, float] | None = None) -> dict[str, Any]:
        """``n``, ``median``, ``p99``, ``max`` (ms, rounded to µs) over every frame counted, with the counts:
        ``drawn`` (frames drawn themselves), ``replaced`` (never drawn: shown by a newer frame's draw),
        ``estimated`` (capture time interpolated), ``not_shown``, ``unbracketed``. ``extra_ms``: added to each
        frame's age by the id of the frame that showed it (e.g. the clock-error bound of that draw)."""
        extra = extra_ms or {}
        vals = sorted(
            a.age_ms + (extra.get(a.shown_by, 0.0) if a.shown_by is not None else max(extra.values(), default=0.0))
            for a in self.ages
        )

        def r(x: float) -> float:
            return round(x, 3) if math.isfinite(x) else math.nan

        drawn = sum(a.drawn for a in self.ages)
        shown = sum(a.shown_by is not None for a in self.ages)
        return {
            "n": len(vals),
            "median": r(percentile(vals, 50)),
            "p99": r(percentile(vals, 99)),
            "max": r(vals[-1]) if vals else math.nan,
            "drawn": drawn,
            "replaced": shown - drawn,
            "estimated": sum(a.estimated for a in self.ages),
            "not_shown": self.not_shown,
            "unbracketed": self.unbracketed,
        }


def _interpolated(captures: Mapping[int, int], known: list[int], i: int) -> int | None:
    """Capture time of id ``i`` between its nearest observed neighbours (ids sorted in ``known``), or None."""

    j = bisect.bisect_left(known, i)
    if j == 0 or j == len(known):
        return None
    lo, hi = known[j - 1], known[j]
    t_lo, t_hi = captures[lo], captures[hi]
    return t_lo + (t_hi - t_lo) * (i - lo) // (hi - lo)


def ages_at_display(
    captures: Mapping[int, int],
    draws: Iterable[tuple[int, int]],
    *,
    first_id: int | None = None,
    last_id: int | None = None,
    censor_at_ns: int | None = None,
) -> AgeReport:
    """Age at display of every frame id in ``[first_id, last_id]`` (defaults: the lowest and highest id in
    ``captures``). ``captures``: frame id -> capture time (ns, on the draws' timeline) of the frames observed;
    ids in the range missing from it (dropped before the observer) get an interpolated capture time.
    ``draws``: ``(frame_id, t_drawn_ns)`` of the frames drawn, in any order; each draw shows every not yet shown
    frame with an id up to its own, a draw of an id already surpassed shows nothing new. Frames below
    ``first_id`` (start-up) are not counted even when a draw shows them. A frame nothing showed is left out
    (``not_shown``), or with ``censor_at_ns`` (when the observation ended) counted as shown then: a lower
    bound on its age, so a stream that stops showing frames cannot look fast."""
    if not captures:
        return AgeReport((), 0, 0)
    known = sorted(captures)
    lo = known[0] if first_id is None else first_id
    hi = known[-1] if last_id is None else last_id
    shown: dict[int, tuple[int, int]] = {}  # frame id -> (time shown, id of the frame drawn then)
    upto = lo - 1
    for k, t in sorted(draws, key=lambda d: (d[1], d[0])):
        if k <= upto:
            continue
        for i in range(upto + 1, min(k, hi) + 1):
            shown[i] = (t, k)
        upto = k
        if upto >= hi:
            break
    ages: list[FrameAge] = []
    not_shown = unbracketed = 0
    for i in range(lo, hi + 1):
        by = shown.get(i)
        if i in captures:
            t_cap, est = captures[i], False
        else:
            c = _interpolated(captures, known, i)
            if c is None:
                unbracketed += 1
                continue
            t_cap, est = c, True
        if by is None:
            not_shown += 1
            if censor_at_ns is not None:
                ages.append(FrameAge(i, t_cap, max(censor_at_ns, t_cap), None, est))
            continue
        ages.append(FrameAge(i, t_cap, by[0], by[1], est))
    return AgeReport(tuple(ages), not_shown, unbracketed)


def capture_window_ids(captures: Mapping[int, int], t_start_ns: int, t_end_ns: int) -> tuple[int, int] | None:
    """The lowest and highest frame id captured in ``[t_start_ns, t_end_ns]``: the one measuring window every
    client of a benchmark counts (start-up frames before it, and frames after it, are left out the same way)."""
    ids = [i for i, t in captures.items() if t_start_ns <= t <= t_end_ns]
    return (min(ids), max(ids)) if ids else None
