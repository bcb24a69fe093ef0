"""The whole tracker on hand-made sequences: moving, still, noise only, leaving and re-entering the ROI."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import TrackingError
from app.interfaces import Tracker
from app.vision.motion import TipSettings
from app.vision.preprocess import Roi
from app.vision.tracker import PaperTracker, TrackerSettings

from .synth import BAR, CURVE, background, render

BG = background()
FPS = 30.0
# the synthetic tube is round-capped, 4 px wide: its half-darkness end is 1.4 px beyond the centreline end
SETTINGS = TrackerSettings(tip=TipSettings(tip_offset_px=1.4))


def _t(i: int) -> int:
    return round(i * 1e9 / FPS)


def _run(tracker: PaperTracker, path: np.ndarray, lengths: list[float], seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for i, length in enumerate(lengths):
        img, truth = render(path, length, bg=BG, rng=rng)
        out.append((tracker.track(img, _t(i)), truth))
    return out


def test_is_a_tracker() -> None:
    assert isinstance(PaperTracker(), Tracker)


def test_moving_then_still_curve_is_followed_and_flag_drops() -> None:
    # 45 px/s (about 20 mm/s) into the bend, then a pause, then a pull-back
    lengths = [300 + 1.5 * i for i in range(60)] + [390.0] * 30 + [390 - 1.0 * i for i in range(1, 31)]
    res = _run(PaperTracker(SETTINGS), CURVE, lengths)
    err = np.array([np.hypot(o.tip_px[0] - t[0], o.tip_px[1] - t[1]) for o, t in res])
    assert np.median(err) < 0.6 and err.max() < 2.0
    moving = [o.moving for o, _ in res]
    assert all(moving[2:59]) and not any(moving[64:90]) and all(moving[92:])
    still = [o.tip_px for o, _ in res[62:90]]
    spread = np.ptp(np.array(still), axis=0)
    assert spread.max() < 0.3  # a still tip holds its position
    adv = np.median([o.speed_px_s for o, _ in res[10:58]])
    back = np.median([o.speed_px_s for o, _ in res[95:]])
    assert adv == pytest.approx(45.0, rel=0.1) and back == pytest.approx(-30.0, rel=0.1)


def test_still_bar_from_the_first_frame() -> None:
    res = _run(PaperTracker(SETTINGS), BAR, [250.0] * 20)
    for o, t in res:
        assert o.tip_px is not None and abs(o.tip_px[0] - t[0]) < 0.5 and not o.moving
        assert o.speed_px_s == pytest.approx(0.0, abs=3.0)


def test_noise_only_is_lost_every_frame() -> None:
    res = _run(PaperTracker(SETTINGS), BAR, [0.0] * 10, seed=3)
    assert all(o.tip_px is None for o, _ in res)
    assert [o.lost_frames for o, _ in res] == list(range(1, 11))


def test_tip_leaving_and_reentering_the_roi() -> None:
    roi = Roi(0, 100, 400, 280)  # the bar's tip reaches x = 390 at length 400
    lengths = [300 + 4 * i for i in range(40)] + [460 - 4 * i for i in range(40)]
    tr = PaperTracker(SETTINGS, roi=roi)
    res = _run(tr, BAR, lengths)
    for (o, t), _length in zip(res, lengths, strict=True):
        inside = t[0] < roi.x + roi.w - 4
        outside = t[0] > roi.x + roi.w + 2
        if inside and o.tip_px is not None:
            assert abs(o.tip_px[0] - t[0]) < 1.0
        if outside:
            assert o.tip_px is None  # the tip is beyond the ROI: lost, not stuck on the ROI edge
    found_back = [o.tip_px is not None for (o, t) in res[60:]]
    assert all(found_back[5:])  # re-acquired once it is back inside


def test_first_tip_guess_is_used() -> None:
    img, truth = render(CURVE, 420.0, bg=BG, rng=np.random.default_rng(0))
    tr = PaperTracker(SETTINGS, first_tip=(truth[0] - 3, truth[1] - 3))
    o = tr.track(img, 0)
    assert o.tip_px is not None and np.hypot(o.tip_px[0] - truth[0], o.tip_px[1] - truth[1]) < 1.5


def test_wrong_size_mid_stream_and_reset() -> None:
    tr = PaperTracker()
    img, _ = render(BAR, 200.0, bg=BG)
    tr.track(img, 0)
    with pytest.raises(TrackingError, match="frame 1 has shape"):
        tr.track(img[120:360, :320], 33_000_000)
    tr.reset()
    assert tr.track(img[120:360, :320], 0).tip_px is not None


def test_live_queue_keeps_the_newest_and_says_it_fell_behind() -> None:
    tr = PaperTracker(SETTINGS)
    frames = [render(BAR, 200.0 + 3 * i, bg=BG)[0] for i in range(4)]
    for i, f in enumerate(frames):
        tr.push(f, _t(i))
    obs = tr.process(now_ns=_t(3) + 5_000_000)
    assert obs is not None and obs.tip_px is not None and abs(obs.tip_px[0] - 199.0) < 1.0  # the newest frame
    assert tr.queue.dropped == 3 and tr.queue.behind
    assert tr.process(now_ns=_t(4)) is None
