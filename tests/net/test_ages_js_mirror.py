"""The page's age at display (app/static/ages.js, the delay readout) and the benchmark's and dashboard's
(app/net/delay_stats.py) cannot drift: 400 seeded random streams through both (one node run) agree exactly.
Likewise the page's clock filter (ages.js ``clockFilter``) and app/net/clock.py's ClockSync without drift."""

from __future__ import annotations

import json
import math
import random
import shutil
import subprocess
from pathlib import Path
from typing import Any

from app.net.clock import ClockSync
from app.net.delay_stats import ages_at_display

ROOT = Path(__file__).resolve().parents[2]
AGES_JS = ROOT / "app" / "static" / "ages.js"
NODE = shutil.which("node") or "/usr/bin/node"
RUN = (
    "const A = require(process.argv[1]); const cases = JSON.parse(require('fs').readFileSync(0, 'utf8'));"
    "process.stdout.write(JSON.stringify(cases.map((c) => A.agesAtDisplay(c[0], c[1], c[2], c[3], c[4]))));"
)


def _cases(n: int, seed: int) -> list[tuple[dict[int, int], list[tuple[int, int]], Any, Any, Any]]:
    """Captures increasing with the id (as the surgery site stamps them), some ids never observed; draws of any
    ids at any times (repeats, stale and unknown ids too); ranges and censoring present or absent. Times (and
    the interpolation's products) stay below 2**53 so that JS numbers hold them exactly."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        ids = sorted(rng.sample(range(41), rng.randint(1, 30)))
        times = sorted(rng.randint(0, 10**13) for _ in ids)
        draws = [(rng.randint(0, 45), rng.randint(0, 10**13)) for _ in range(rng.randint(0, 20))]
        maybe = [rng.choice([None, v]) for v in (rng.randint(0, 40), rng.randint(0, 45), rng.randint(0, 10**13))]
        out.append((dict(zip(ids, times, strict=True)), draws, *maybe))
    return out


def test_js_and_python_agree() -> None:
    cases = _cases(400, seed=21)
    payload = [[sorted(c.items()), d, lo, hi, cen] for c, d, lo, hi, cen in cases]
    done = subprocess.run(
        [NODE, "-e", RUN, str(AGES_JS)], input=json.dumps(payload), capture_output=True, text=True, check=True
    )
    js = json.loads(done.stdout)
    assert len(js) == len(cases)
    replaced = 0
    for (caps, draws, lo, hi, cen), got in zip(cases, js, strict=True):
        rep = ages_at_display(caps, draws, first_id=lo, last_id=hi, censor_at_ns=cen)
        want = [[a.frame_id, a.t_capture_ns, a.t_shown_ns, a.shown_by, a.estimated] for a in rep.ages]
        assert got == {"ages": want, "notShown": rep.not_shown, "unbracketed": rep.unbracketed}, (caps, draws, lo, hi)
        replaced += sum(a.shown_by is not None and not a.drawn for a in rep.ages)
    assert replaced > 100  # the cases exercise frames shown by a newer frame's draw


CLOCK_RUN = (
    "const A = require(process.argv[1]); const streams = JSON.parse(require('fs').readFileSync(0, 'utf8'));"
    "process.stdout.write(JSON.stringify(streams.map((s) => { const f = A.clockFilter(16);"
    " return s.map((x) => f.add(x[0], x[1], x[2], x[3])); })));"
)


def test_page_clock_filter_is_clock_sync_without_drift() -> None:
    """The page's clock filter (docs/protocol.md, "The page's clock") and ClockSync(window=16) with its drift
    tracking and drift allowance off, on the same 60 seeded streams of 40 ping/pong exchanges (queueing delays
    in both directions, the remote's turnaround, a few impossible exchanges): the same exchanges are refused and
    after every other one both use the same sample (offset within the JS half nanosecond, same round trip)."""
    rng = random.Random(7)
    streams = []
    for _ in range(60):
        offset = rng.randint(-(10**12), 10**12)
        t, out = 10**12, []
        for _ in range(40):
            t += rng.randint(10**6, 10**9)
            up, back, turn = rng.randint(10**4, 5 * 10**7), rng.randint(10**4, 5 * 10**7), rng.randint(0, 10**6)
            t0 = t
            t1 = t0 + up + offset
            t2 = t1 + turn
            t3 = t2 - offset + back
            if rng.random() < 0.05:
                t3 = t0 - 1  # impossible: the pong came back before the ping left
            out.append((t0, t1, t2, t3))
        streams.append(out)
    done = subprocess.run(
        [NODE, "-e", CLOCK_RUN, str(AGES_JS)], input=json.dumps(streams), capture_output=True, text=True, check=True
    )
    js = json.loads(done.stdout)
    refused = 0
    for stream, got in zip(streams, js, strict=True):
        cs = ClockSync(window=16, drift_min_span_ns=10**30, assumed_drift_ppm=0.0)
        for (t0, t1, t2, t3), g in zip(stream, got, strict=True):
            sample = cs.add_sample(t0, t1, t2, t3)
            if sample is None:
                assert g is None
                refused += 1
                continue
            assert g is not None
            assert math.floor(g["offset"]) == cs.offset_ns and g["delay"] == cs.delay_ns
            assert math.floor(g["delay"] / 2) == cs.error_ns
    assert refused > 20
