"""Issue 17: the tracker assumes no catheter colour, says why when it finds nothing, and a shaking camera is
neither motion nor a moving tip."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from app.vision.acquire import AcquireFailure, AcquireSettings, Acquisition, find_catheter
from app.vision.motion import MotionEstimator, MotionSettings, TipFix, TipSettings, locate_tip
from app.vision.postfilter import GradientSummary
from app.vision.preprocess import Preprocessed, PreprocessSettings, Roi, Window
from app.vision.stabilize import StabilizeSettings, anchor_patches, view_shift
from app.vision.tracker import PaperTracker, TrackerSettings

from .synth import BAR, CURVE, background, render

BG = background()
# a phantom with structure in every direction (the plain one has only horizontal walls, against which a sideways
# shift cannot be measured): the lumen's own texture, +-8 %
_TEX = cv2.GaussianBlur(np.random.default_rng(11).normal(0, 1, (480, 640)).astype(np.float32), (0, 0), 4.0)
TEXTURED = (BG * (1 + 0.08 * _TEX / _TEX.std())).astype(np.float32)
FPS = 30.0
SETTINGS = TrackerSettings(tip=TipSettings(tip_offset_px=1.4))  # the synthetic tube's round cap (test_tracker)
ROI = Roi(0, 0, 640, 480)


def _t(i: int) -> int:
    return round(i * 1e9 / FPS)


def _shifted(img: np.ndarray, d: tuple[float, float]) -> np.ndarray:
    m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
    return np.asarray(cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT), dtype=np.uint8)  # fmt: skip


def _track(contrast: float, noise: float, lengths: list[float], seed: int = 0, width: float = 4.0) -> list:
    rng = np.random.default_rng(seed)
    tracker = PaperTracker(SETTINGS)
    out = []
    for i, length in enumerate(lengths):
        img, truth = render(CURVE, length, bg=BG, rng=rng, contrast=contrast, noise=noise, width=width)
        out.append((tracker.track(img, _t(i)), truth))
    return out


def test_mid_grey_catheter_at_30_percent_contrast_with_noise_5_is_tracked() -> None:
    # the failing case: a catheter only 30 % darker than the lumen, sensor noise sigma 5
    lengths = [300 + 1.5 * i for i in range(40)] + [360.0] * 25
    res = _track(0.30, 5.0, lengths)
    assert all(o.tip_px is not None for o, _ in res)
    err = np.array([np.hypot(o.tip_px[0] - t[0], o.tip_px[1] - t[1]) for o, t in res])
    assert np.median(err) < 0.8 and err.max() < 3.0
    moving = [o.moving for o, _ in res]
    assert sum(moving[3:40]) >= 34 and sum(moving[45:]) <= 2  # noise sigma 5 on a faint tube: ~90 % still right


@settings(max_examples=12, deadline=None)
@given(
    contrast=st.floats(0.2, 0.9),
    noise=st.floats(0.0, 5.0),
    width=st.floats(2.5, 6.0),
    seed=st.integers(0, 2**16),
)
def test_any_contrast_from_black_to_20_percent_is_found_and_held(
    contrast: float, noise: float, width: float, seed: int
) -> None:
    res = _track(contrast, noise, [330.0 + 1.0 * i for i in range(8)], seed=seed, width=width)
    for o, t in res:
        assert o.tip_px is not None
        assert np.hypot(o.tip_px[0] - t[0], o.tip_px[1] - t[1]) < 3.0


def test_the_threshold_follows_the_catheters_contrast() -> None:
    dark = PaperTracker(SETTINGS)
    grey = PaperTracker(SETTINGS)
    for i in range(5):
        dark.track(render(CURVE, 330.0 + i, bg=BG, contrast=0.8)[0], _t(i))
        grey.track(render(CURVE, 330.0 + i, bg=BG, contrast=0.3)[0], _t(i))
    assert dark.contrast is not None and grey.contrast is not None
    assert dark.contrast > 2 * grey.contrast
    assert dark.threshold > grey.threshold >= PreprocessSettings().min_threshold


def test_a_fixed_threshold_remains_an_expert_override() -> None:
    over = TrackerSettings(tip=SETTINGS.tip, preprocess=PreprocessSettings(threshold=33))
    tracker = PaperTracker(over)
    tracker.track(render(CURVE, 330.0, bg=BG, contrast=0.8)[0], 0)
    assert tracker.threshold == 33


def test_nothing_found_says_the_contrast_seen_and_what_to_try() -> None:
    blank, _ = render(CURVE, 0.0, bg=BG, noise=2.0)
    found = find_catheter(blank, ROI, AcquireSettings())
    assert isinstance(found, AcquireFailure)
    tracker = PaperTracker(SETTINGS)
    obs = tracker.track(blank, 0)
    assert obs.tip_px is None and tracker.diagnosis is not None
    msg = tracker.diagnosis
    assert "no catheter found" in msg and "grey levels below its local background" in msg and "noise" in msg
    assert "--roi" in msg and "--first-tip" in msg and "threshold" in msg
    # a catheter appears: found, and the diagnosis clears
    img, _ = render(CURVE, 330.0, bg=BG, contrast=0.3)
    assert tracker.track(img, _t(1)).tip_px is not None and tracker.diagnosis is None


@settings(max_examples=25, deadline=None)
@given(dx=st.floats(-2.0, 2.0), dy=st.floats(-2.0, 2.0), seed=st.integers(0, 2**16))
@example(dx=2.0, dy=-2.0, seed=32)
@example(dx=1.0, dy=-2.0, seed=2)
def test_view_shift_measures_a_whole_view_move(dx: float, dy: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    img, tip = render(CURVE, 340.0, bg=TEXTURED, rng=rng, noise=0.0)
    noise = rng.normal(0, 2.0, (2, *img.shape))
    before = np.clip(img + noise[0], 0, 255).astype(np.uint8)
    after = np.clip(_shifted(img, (dx, dy)) + noise[1], 0, 255).astype(np.uint8)
    win = Window.around(tip[0] + dx, tip[1] + dy, 24, ROI)
    got = view_shift(after, before, win, ROI, StabilizeSettings())
    # A shake of +-1 px at up to 5 Hz moves the view by at most 2 pi 5 / 30 = 1.05 px between frames at 30 fps:
    # there the shift is measured to 0.15 px. Larger jumps (to 2 px per axis) are measured to 0.3 px (hypothesis
    # found 0.22 px at (2, -2)). An axis may be left at 0 only when its move is within noise of 0.
    tol = 0.15 if max(abs(dx), abs(dy)) <= 1.2 else 0.3
    assert abs(got[0] - dx) < tol or (got[0] == 0.0 and abs(dx) < 0.3)
    assert abs(got[1] - dy) < tol or (got[1] == 0.0 and abs(dy) < 0.3)


def test_a_still_view_is_not_moved() -> None:
    rng = np.random.default_rng(3)
    a, tip = render(CURVE, 340.0, bg=BG, rng=rng)
    b, _ = render(CURVE, 340.0, bg=BG, rng=rng)
    assert view_shift(b, a, Window.around(tip[0], tip[1], 24, ROI), ROI, StabilizeSettings()) == (0.0, 0.0)


def _shaken(lengths: list[float], amp: float, seed: int, stabilize: bool) -> tuple[list, list[bool]]:
    rng = np.random.default_rng(seed)
    s = TrackerSettings(tip=SETTINGS.tip, stabilize=StabilizeSettings(enabled=stabilize))
    tracker = PaperTracker(s)
    out = []
    for i, length in enumerate(lengths):
        t = i / FPS
        d = (amp * np.sin(2 * np.pi * 3.5 * t + 0.3), amp * np.sin(2 * np.pi * 4.4 * t + 1.4))
        clean, truth = render(CURVE, length, bg=TEXTURED, rng=rng, noise=0.0)
        img = np.clip(_shifted(clean, d) + rng.normal(0, 2.0, clean.shape), 0, 255).astype(np.uint8)
        out.append((tracker.track(img, _t(i)), (truth[0] + d[0], truth[1] + d[1])))
    truth_moving = [i < 30 for i in range(len(lengths))]
    return out, truth_moving


def test_camera_shake_of_1_px_is_neither_motion_nor_a_moving_tip() -> None:
    lengths = [300 + 1.5 * i for i in range(30)] + [345.0] * 60
    res, moving = _shaken(lengths, 1.0, seed=5, stabilize=True)
    flags = [o.moving for o, _ in res]
    right = sum(f == m for f, m in zip(flags[2:], moving[2:], strict=True)) / len(flags[2:])
    assert right >= 0.95, right
    assert sum(flags[36:]) <= 2  # standing still in a shaking view: (almost) no motion
    err = np.array([np.hypot(o.tip_px[0] - t[0], o.tip_px[1] - t[1]) for o, t in res])
    assert np.median(err) < 0.6  # the tip is reported where the (shaken) image shows it
    # without the compensation the same shake raises the flag while the catheter stands still
    res0, _ = _shaken(lengths, 1.0, seed=5, stabilize=False)
    assert sum(o.moving for o, _ in res0[36:]) > 10


def _vertical_vessel(shift_y: float, rng: np.random.Generator) -> np.ndarray:
    """A straight vertical vessel (edges in x only) in the middle, a corner-rich textured patch far away."""
    img = np.full((480, 640), 200.0, np.float32)
    img[:, 300:302] -= 40.0  # vessel walls: vertical only
    img[:, 338:340] -= 40.0
    tex = cv2.GaussianBlur(np.random.default_rng(7).normal(0, 1, (80, 80)).astype(np.float32), (0, 0), 2.0)
    img[40:120, 40:120] += 30.0 * tex / tex.std()  # structure in both directions, far from the vessel
    moved = _shifted(np.clip(img, 0, 255).astype(np.uint8), (0.0, shift_y)).astype(np.float32)
    return np.clip(moved + rng.normal(0, 1.0, img.shape), 0, 255).astype(np.uint8)


def test_a_shift_along_a_straight_vessel_is_measured_on_anchor_patches_elsewhere() -> None:
    # around the tip the view has edges in one direction only: the shift along the vessel can come only from
    # structure elsewhere in the view (the anchor patches)
    rng = np.random.default_rng(5)
    before, after = _vertical_vessel(0.0, rng), _vertical_vessel(0.6, rng)
    win = Window.around(320, 300, 24, ROI)
    st = StabilizeSettings()
    anchors = anchor_patches(before, ROI, st)
    assert anchors and any(x0 < 130 and y0 < 130 for x0, y0 in anchors)  # the textured corner is chosen
    dx, dy = view_shift(after, before, win, ROI, st, anchors=anchors)
    assert abs(dy - 0.6) < 0.1 and abs(dx) < 0.1
    # without the anchors the same pair gives no shift along the vessel
    assert view_shift(after, before, win, ROI, replace(st, anchors=0), anchors=[])[1] == 0.0


def test_the_threshold_stays_above_walls_nearly_as_dark_as_a_faint_catheter() -> None:
    p = PreprocessSettings()
    plain = p.adaptive_threshold(32.0, 0.8)
    walled = p.adaptive_threshold(32.0, 0.8, clutter=24.0)
    assert plain == 16 and 24 < walled < 32  # above the walls, below the catheter
    assert p.adaptive_threshold(32.0, 0.8, clutter=40.0) == plain  # darker clutter (a bubble) is not followed
    assert p.adaptive_threshold(140.0, 0.8, clutter=24.0) == 70  # a dark catheter: the walls are far below
    assert replace(p, threshold=33).adaptive_threshold(32.0, 0.8, clutter=24.0) == 33  # the override wins


def _tube_onto_wall(tube: float, wall: float, threshold: float = 26.0) -> Preprocessed:
    """A darkness window (frame px 100-150, 200-250): a 4-px tube coming up from below, its end at (125, 225),
    and a 2.5-px wall line 2 px to its right running on from just behind the end to the top — how the faint
    catheter enters a branch on the simulator (bench/tracking.py, faint 20 %, front camera ~(290-325, 140-170))."""

    def line(p0: tuple[float, float], p1: tuple[float, float], width: float, level: float) -> np.ndarray:
        big = np.zeros((51 * 4, 51 * 4), np.uint8)
        q0, q1 = ((round((x + 0.5) * 4 - 0.5), round((y + 0.5) * 4 - 0.5)) for x, y in (p0, p1))
        cv2.line(big, q0, q1, 255, round(width * 4))
        return cv2.resize(big, (51, 51), interpolation=cv2.INTER_AREA).astype(np.float32) / 255 * level

    dark = np.maximum(line((25, 60), (25, 25), 4.0, tube), line((27, -10), (27, 27), 2.5, wall))
    dark8 = np.clip(cv2.GaussianBlur(dark, (3, 3), 0) + 0.5, 0, 255).astype(np.uint8)
    return Preprocessed(dark=dark8, binary=(dark8 > threshold).view(np.uint8), window=Window(100, 200, 151, 251))


def test_the_wall_aware_end_fit_stops_where_a_faint_tube_runs_onto_a_wall() -> None:
    # a faint catheter (30 grey levels) whose tip has run onto a wall of 24 (their ratio on the simulator at 20 %
    # contrast): summed across the tube the darkness falls from the tube's ~100 only to the wall's ~65, above
    # half the tube's level, so the half-level end runs on along the wall
    pre = _tube_onto_wall(30.0, 24.0)
    tip = TipSettings(tip_offset_px=1.4)  # the synthetic tube's round cap (test_tracker)
    plain = locate_tip(pre, (125.0, 230.0), (0.0, -1.0), tip)
    aware = locate_tip(pre, (125.0, 230.0), (0.0, -1.0), tip, walls=True)
    assert plain is not None and aware is not None
    assert 225.0 - plain.tip[1] > 3.0  # 3.6 px along the wall
    assert np.hypot(aware.tip[0] - 125.0, aware.tip[1] - 225.0) < 1.0  # 0.4 px short, 0.6 px towards the wall
    # a free tip (no wall ahead) is fitted the same either way: the level ahead of it is the lumen's, ~0
    free = _tube_onto_wall(30.0, 0.0)
    a = locate_tip(free, (125.0, 230.0), (0.0, -1.0), tip)
    b = locate_tip(free, (125.0, 230.0), (0.0, -1.0), tip, walls=True)
    assert a is not None and b is not None and np.hypot(a.tip[0] - b.tip[0], a.tip[1] - b.tip[1]) < 0.05
    # the tracker asks for it only when the walls are nearly as dark as the catheter
    tracker = PaperTracker(SETTINGS)
    tracker._contrast, tracker._clutter = 40.0, 22.0  # walls at 55 %: not yet ...
    assert not tracker._walls()
    tracker._contrast = 32.0
    assert tracker._walls()
    tracker._contrast = 40.0  # ... but once on, on until under 50 % (wall_ratio_off)
    assert tracker._walls()
    tracker._contrast = 140.0  # the default look: walls at 17-22 % of the catheter
    assert not tracker._walls()


def test_a_still_faint_tip_beside_a_wall_at_the_wall_fits_switching_ratio_is_not_flagged_as_moving() -> None:
    # walls at ~60 % of the catheter's darkness (TrackerSettings.wall_ratio): switching between the plain and the
    # wall-aware end fit from frame to frame moved a still tip by ~0.5 px, read as motion in 5 of 15 still frames
    # a wall 2 px beside the tube's centre line, from x = 330 on
    err, moving = _faint_bar_beside_a_wall(slice(242, 244), 330, 36.0, [200 + 3 * i for i in range(70)] + [410.0] * 20)
    assert np.percentile(err, 95) < 2.0
    assert sum(moving[3:70]) >= 65 and sum(moving[75:]) <= 1


def _faint_bar_beside_a_wall(rows: slice, x0: int, depth: float, lengths: list[float]) -> tuple[np.ndarray, list[bool]]:
    """A 20 % catheter (the bar) at ``lengths`` on a plain 200-grey lumen with a wall ``depth`` grey levels dark
    on ``rows`` from ``x0`` on (and another far off): every frame's tip error and motion flag; every tip found."""
    bg = np.full((480, 640), 200.0, np.float32)
    bg[rows, x0:] -= depth
    bg[150:152, :] -= depth
    rng = np.random.default_rng(0)
    tracker = PaperTracker(SETTINGS)
    res = []
    for i, length in enumerate(lengths):
        img, truth = render(BAR, length, bg=bg, rng=rng, contrast=0.2, noise=2.0)
        res.append((tracker.track(img, _t(i)), truth))
    assert all(o.tip_px is not None for o, _ in res)
    err = np.array([np.hypot(o.tip_px[0] - t[0], o.tip_px[1] - t[1]) for o, t in res])
    return err, [o.moving for o, _ in res]


def test_only_motion_pixels_near_the_tip_raise_the_flag() -> None:
    est = MotionEstimator(MotionSettings())
    far = GradientSummary(mask=np.ones((2, 2), np.uint8), area=4, advance=40.0, retreat=0.0, tip_area=0)
    near = replace(far, tip_area=3)
    fix = TipFix(tip=(100.0, 100.0), axis=(1.0, 0.0), level=100.0, end=(100.0, 100.0))
    assert not est.update(0, fix, far).moving  # noise elsewhere on the tube
    assert est.update(33_333_333, fix, near).moving
    plain = GradientSummary(mask=np.ones((2, 2), np.uint8), area=4, advance=40.0, retreat=0.0)
    assert est.update(66_666_667, fix, plain).moving  # not measured: the whole window counts (the paper's rule)


def test_the_threshold_never_sinks_under_the_walls_when_the_faint_catheters_contrast_drifts_down() -> None:
    # measured on tuning seed 102 (faint 20 %): lying along a wall in a branch the catheter's measured contrast
    # drifted from 32 to 26 grey levels, the cap at 85 % of it put the threshold at 22, under the walls' 24.6,
    # the walls were segmented with the tube and the tracker locked on to something else 283 px away
    p = PreprocessSettings()
    assert p.adaptive_threshold(32.0, 0.6, clutter=24.6) >= 25.6  # the walls' darkness + clutter_floor
    assert replace(p, clutter_floor=0.0, max_fraction=0.85).adaptive_threshold(26.4, 0.6, clutter=24.6) == 22
    # ... but not above 80 % of the catheter's contrast: paused at a wall junction (tuning seed 103, faint 20 %)
    # the walls measured 26.6 against the catheter's 27.8, a threshold at 28 lost the tube (frames 614-650); the
    # wall-aware end fit (test_the_wall_aware_end_fit_stops_where_a_faint_tube_runs_onto_a_wall) keeps the walls
    # that then come in from running the tip off along them
    assert p.adaptive_threshold(27.8, 0.6, clutter=26.6) == 22
    assert p.adaptive_threshold(26.4, 0.6, clutter=24.6) == 21
    assert p.adaptive_threshold(140.0, 0.8, clutter=24.0) == 70  # a dark catheter: unchanged


def test_a_faint_20_percent_catheter_beside_a_wall_is_tracked() -> None:
    # a catheter only 20 % darker than the lumen, advancing 3 px beside a wall of ~2/3 its darkness, then still
    err, moving = _faint_bar_beside_a_wall(slice(244, 246), 200, 30.0, [150 + 3 * i for i in range(80)] + [390.0] * 20)
    assert np.percentile(err, 95) < 3.0 and err.max() < 3.0
    assert sum(moving[3:80]) >= 70 and sum(moving[85:]) <= 2


def test_a_tube_running_out_of_the_window_is_held_at_the_prediction_for_two_frames_then_lost() -> None:
    """While tracking, a tube that suddenly runs far out of the search window (a wall as dark as a faint catheter,
    here drawn as the bar continuing 200 px) is ambiguous: the tip is reported at its prediction for
    ``hold_frames`` frames, then lost; without the hold the first such frame is lost."""

    def run(hold: int) -> list:
        rng = np.random.default_rng(3)
        tracker = PaperTracker(replace(SETTINGS, hold_frames=hold))
        lengths = [300.0 + 0.2 * i for i in range(20)]
        lengths += [lengths[-1] + 200.0] * 3 + [lengths[-1] + 0.2 * k for k in range(1, 8)]
        return [tracker.track(render(BAR, n, bg=BG, rng=rng)[0], _t(i)).tip_px for i, n in enumerate(lengths)]

    held, plain = run(2), run(0)
    assert all(p is not None for p in held[:20]) and all(p is not None for p in plain[:20])
    last = held[19]
    assert held[20] is not None and held[21] is not None and held[22] is None  # two held, the third lost
    assert abs(held[20][0] - last[0]) < 1.0 and abs(held[21][0] - last[0]) < 1.0  # at the prediction, not 200 px on
    assert plain[20] is None
    assert held[-1] is not None and abs(held[-1][0] - last[0]) < 3.0  # found again where the tube really ends


def test_a_faint_catheter_stopping_against_a_wall_in_line_with_it_is_not_taken_to_the_walls_end() -> None:
    """Seed 503 of the faint row: a still tip against a wall as dark as the catheter, the tube's end fit ran on up
    the wall and the tracker followed it. Here the bar advances 2 px a frame and stops touching a 100 px wall in
    line with it: the fix runs on along the wall, but nothing changed there (``TrackerSettings.verify_px``)."""
    bg = np.full((480, 640), 200.0, np.float32)
    bg[238:243, 321:420] -= 36.0  # the wall, 5 px wide, in line with the bar (its tip stops at x = 320)
    bg[150:152, :] -= 36.0

    def run(verify_px: float) -> tuple[np.ndarray, int]:
        rng = np.random.default_rng(0)
        tracker = PaperTracker(replace(SETTINGS, verify_px=verify_px))
        err = []
        for i, length in enumerate([250.0 + 2 * i for i in range(40)] + [330.0] * 20):
            img, truth = render(BAR, length, bg=bg, rng=rng, contrast=0.2, noise=2.0)
            o = tracker.track(img, _t(i))
            err.append(np.nan if o.tip_px is None else np.hypot(o.tip_px[0] - truth[0], o.tip_px[1] - truth[1]))
        return np.array(err), tracker.unconfirmed

    err, unconfirmed = run(TrackerSettings().verify_px)
    assert not np.isnan(err).any() and err[:39].max() < 1.0
    assert err[39:].max() < 2.0  # at the wall: held where the change ends
    assert unconfirmed >= 10
    plain, _ = run(0.0)
    assert np.nanmin(plain[45:]) > 50.0  # without the check the tip is taken ~100 px up the wall


def test_a_faint_catheter_broken_by_noise_wins_over_longer_fainter_walls() -> None:
    """Seed 502 of the faint row: at the first rung of the acquisition's ladder the faint catheter's ridge broke
    into pieces, and at the next rung down the vessel walls, nearly as dark, came in long: the largest component
    there was a wall ~260 px away. Each rung is a hysteresis threshold now, and the tube with the most pixels above
    the rung wins (``AcquireSettings.grow_fraction``). Here: a 3 px catheter 28 grey levels dark inside a U of
    2 px walls 30 grey levels dark (fainter than it at the ladder's half resolution)."""
    path = np.array([[300.0, 420.0], [300.0, 340.0]])
    bg = np.full((480, 640), 200.0, np.float32)
    bg[100:380, 200:202] -= 30.0
    bg[100:380, 400:402] -= 30.0
    bg[100:102, 200:402] -= 30.0
    frames = [
        render(path, 80.0, bg=bg, rng=np.random.default_rng(seed), contrast=0.14, noise=1.5, width=3.0)
        for seed in range(6)
    ]

    def hits(grow: float) -> int:
        found = [(find_catheter(img, ROI, AcquireSettings(grow_fraction=grow)), tip) for img, tip in frames]
        return sum(isinstance(f, Acquisition) and np.hypot(f.tip[0] - t[0], f.tip[1] - t[1]) < 6.0 for f, t in found)

    assert hits(AcquireSettings().grow_fraction) == 6  # hysteresis: the catheter every time
    assert hits(1.0) <= 2  # the rule before, the largest component at the first rung: a wall
