"""Stage 5 of the paper's tracker (II.A, Fig. 3): motion detection.

"The motion-detection algorithm extracts the linear speed vector of the catheter (along the catheter axis) as
well as the tip position. It also generates a true/false flag called motion flag which is true when any motion is
detected."

- :func:`locate_tip` finds the tip in a pre-processed window. Time gradients vanish when the catheter stands
  still, so the position comes from *appearance* (the catheter is a dark tube): the thresholded component nearest
  the previous tip, its free end along the catheter axis, then a sub-pixel fit — the darkness summed across the
  tube along the axis falls to half of the tube's level at the end of the tube, interpolated linearly; the lateral
  position is the darkness centroid across the axis just behind the end. ``tip_offset_px`` moves that end to
  where the tip apex is (half-darkness falls a little behind the apex of a round cap), measured on the simulator.
- :class:`MotionEstimator` turns the fixes into the velocity (least squares over the last frames, with their
  capture times), its signed component along the axis (positive = advancing), and the motion flag from the
  post-filtered gradient area near the tip and the speed, and a slow-motion test on a longer history: a steady
  drift whose frame-to-frame change stays under the noise (a slow pull-back, or any slow move in a shaking or
  faint view, where the gradient near the tip thins out) but whose longer least-squares slope stands out of the
  fit's own residuals, and whose last few fixes still go that way (so a stop ends the flag within a few frames,
  not after the long window).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError
from app.vision import fastpath
from app.vision.postfilter import GradientSummary
from app.vision.preprocess import Preprocessed

__all__ = ["MotionEstimate", "MotionEstimator", "MotionSettings", "TipFix", "TipSettings", "locate_tip"]


@dataclass(frozen=True, slots=True)
class TipSettings:
    """Tip-localisation parameters.

    ``min_area_px``/``min_length_px``: smallest thresholded component (pixels / bounding-box diagonal) that can
    be the catheter; compact blobs such as bubbles are shorter. ``gate_px``: how far from the
    predicted tip the nearest catheter pixel may be. ``axis_px``: length of tube behind the tip used for the
    axis (PCA). ``profile_back_px``/``profile_fwd_px``: extent of the sub-pixel profile behind/ahead of the
    coarse end. ``half_width_px``: half-width of the band summed across the tube. ``tip_offset_px``: distance
    from the half-darkness end of the tube back to the reported tip; negative = forward. The simulator's round
    cap ends at the true apex and its half-darkness point lies 0.4 px behind it (measured: a constant bias,
    std 0.02 px, on straight insertions and pull-backs), hence -0.4.
    ``profile_floor``: darkness subtracted before the sub-pixel fit, so faint vessel walls beside the tube do
    not add to its profile. ``border_px``: a coarse end this close to the window edge (axis pointing out)
    may continue outside it: the tracker widens the window, or, at the ROI edge, reports the tip lost.
    ``ahead_from_px``/``ahead_max_fraction``: the wall-aware end fit (``locate_tip(..., walls=True)``, which the
    tracker asks for when the walls are nearly as dark as the catheter): the tube's end is where the profile
    falls half-way from the tube's level to the lowest profile level from ``ahead_from_px`` past the coarse end
    on (the lumen, ~0, in front of a free tip; the wall the tip has run onto, otherwise), that lower level
    taken as at most ``ahead_max_fraction`` of the tube's (a wall crossing right in front of the tip).
    """

    min_area_px: int = 6
    min_length_px: float = 8.0
    gate_px: float = 12.0
    axis_px: float = 10.0
    profile_back_px: float = 9.0
    profile_fwd_px: float = 5.0
    half_width_px: int = 4
    tip_offset_px: float = -0.4
    border_px: float = 1.5
    profile_floor: float = 0.0
    ahead_from_px: float = 1.0
    ahead_max_fraction: float = 0.75

    def __post_init__(self) -> None:
        if self.min_area_px < 1 or self.gate_px <= 0 or self.axis_px < 2 or self.half_width_px < 1:
            raise TrackingError("TipSettings: min_area_px >= 1, gate_px > 0, axis_px >= 2, half_width_px >= 1")
        if self.profile_back_px < 3 or self.profile_fwd_px < 1:
            raise TrackingError("TipSettings: profile_back_px >= 3 and profile_fwd_px >= 1")


@dataclass(frozen=True, slots=True)
class TipFix:
    """A tip found in one frame: position (frame px, sub-pixel), unit axis pointing from body to tip,
    the tube's darkness level (grey levels summed across it) and the coarse (whole-pixel) end, frame px."""

    tip: tuple[float, float]
    axis: tuple[float, float]
    level: float
    end: tuple[float, float]
    peak: float = 0.0  # the tube's contrast: darkness across its middle, median along the tube behind the end


_PROFILE_STEP = 0.5


def _unit(vx: float, vy: float) -> tuple[float, float] | None:
    n = float(np.hypot(vx, vy))
    return None if n < 1e-9 else (vx / n, vy / n)


def locate_tip(
    pre: Preprocessed,
    predicted: tuple[float, float],
    axis: tuple[float, float] | None,
    settings: TipSettings,
    gate_px: float | None = None,
    walls: bool = False,
) -> TipFix | None:
    """Find the catheter's free end in ``pre`` near ``predicted`` (frame px); ``axis`` is the previous unit
    body-to-tip direction (``None`` = unknown: taken from the component's principal direction, pointing away
    from its centroid). ``gate_px`` overrides ``settings.gate_px`` (the tracker widens it while the tip is
    lost). ``walls``: the vessel walls are nearly as dark as the catheter (a faint one): the end fit is
    wall-aware (:class:`TipSettings` ``ahead_*``). Returns ``None`` when no catheter is near enough.

    Why ``walls``: at 20 % contrast the catheter is ~30 grey levels darker than the lumen, the walls (2-3 px
    lines) ~23-25. Where the tip runs onto a wall the darkness summed across the tube falls from ~100 to the
    wall's ~65-70, above half the tube's level, so the half-level end ran ~4-5 px along the wall (tuning seeds
    100-103, bench/tracking.py's "faint 20 %" row, entering a branch at image ~(290-325, 140-170))."""
    win = pre.window
    n, labels, stats, _ = cv2.connectedComponentsWithStats(pre.binary, connectivity=8)
    if n <= 1:
        return None
    px, py = predicted[0] - win.x0, predicted[1] - win.y0
    gate = settings.gate_px if gate_px is None else gate_px
    if fastpath.active():
        a0, a1 = axis or (0.0, 0.0)
        status, ex, ey, a0, a1 = fastpath.tube_end(
            np.ascontiguousarray(pre.binary), labels, stats, settings.min_area_px,
            float(settings.min_length_px**2), float(px), float(py), float(gate**2),
            float(a0), float(a1), axis is not None, float(settings.axis_px**2),
        )  # fmt: skip
        if status <= 0:
            return None
        ax: tuple[float, float] = (a0, a1)
    else:
        found = _tube_end_numpy(
            pre.binary, np.asarray(labels, np.int32), np.asarray(stats, np.int32), settings, px, py, gate, axis
        )
        if found is None:
            return None
        ex, ey, ax = found
    fix = _subpixel_end(pre.dark, ex, ey, ax, settings, walls)
    if fix is None:
        return None
    tx, ty, level, peak = fix
    return TipFix(tip=(tx + win.x0, ty + win.y0), axis=ax, level=level, end=(ex + win.x0, ey + win.y0), peak=peak)


def _tube_end_numpy(
    binary: npt.NDArray[np.uint8],
    labels: npt.NDArray[np.int32],
    stats: npt.NDArray[np.int32],
    settings: TipSettings,
    px: float,
    py: float,
    gate: float,
    axis: tuple[float, float] | None,
) -> tuple[float, float, tuple[float, float]] | None:
    """The catheter's coarse end ``(ex, ey, axis)`` in window coordinates, or None (the reference code of
    :func:`app.vision.fastpath.tube_end`)."""
    ys, xs = np.nonzero(binary)
    lab = labels[ys, xs]
    # tube-like components only: big enough and long enough (a bubble or glint next to the tip is compact)
    w, h = stats[lab, cv2.CC_STAT_WIDTH], stats[lab, cv2.CC_STAT_HEIGHT]
    ok = (stats[lab, cv2.CC_STAT_AREA] >= settings.min_area_px) & (w * w + h * h >= settings.min_length_px**2)
    if not ok.any():
        return None
    ys, xs, lab = ys[ok], xs[ok], lab[ok]
    d2 = (xs - px) ** 2 + (ys - py) ** 2
    i = int(np.argmin(d2))
    if d2[i] > gate**2:
        return None
    sel = lab == lab[i]
    cx, cy = xs[sel].astype(np.float64), ys[sel].astype(np.float64)

    ax = axis
    if ax is None:
        ax = _principal_axis(cx, cy, None)
        if ax is None:
            return None
        # point away from the component's centroid, towards the end nearest the prediction
        if (px - cx.sum() / cx.size) * ax[0] + (py - cy.sum() / cy.size) * ax[1] < 0:
            ax = (-ax[0], -ax[1])
    # coarse end, then the local axis from the tube behind it, then the coarse end again along that axis
    for _ in range(2):
        j = _farthest_numpy(cx, cy, px, py, ax)
        ex, ey = cx[j], cy[j]
        near = (cx - ex) ** 2 + (cy - ey) ** 2 <= settings.axis_px**2
        new_ax = _principal_axis(cx[near], cy[near], ax)
        if new_ax is None:
            break
        ax = new_ax
    j = _farthest_numpy(cx, cy, px, py, ax)
    return float(cx[j]), float(cy[j]), ax


def _farthest_numpy(
    cx: npt.NDArray[np.float64], cy: npt.NDArray[np.float64], px: float, py: float, ax: tuple[float, float]
) -> int:
    """Index of the pixel farthest along ``ax`` from (px, py): the first within ``fastpath.TIE_PX`` of the farthest
    (equal pixels must not be told apart by rounding)."""
    s = (cx - px) * ax[0] + (cy - py) * ax[1]
    return int(np.argmax(s >= s.max() - fastpath.TIE_PX))


def _principal_axis(
    x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], like: tuple[float, float] | None
) -> tuple[float, float] | None:
    n = x.size
    if n < 3:
        return like
    dx, dy = x - x.sum() / n, y - y.sum() / n
    sxx, syy, sxy = float(dx.dot(dx)) / n, float(dy.dot(dy)) / n, float(dx.dot(dy)) / n
    if math.hypot(sxx - syy, 2 * sxy) < 0.5:  # a round blob: no direction of its own
        return like
    theta = 0.5 * math.atan2(2 * sxy, sxx - syy)
    ax = (math.cos(theta), math.sin(theta))
    if like is not None and ax[0] * like[0] + ax[1] * like[1] < 0:
        ax = (-ax[0], -ax[1])
    return ax


def _subpixel_end(
    dark: npt.NDArray[np.uint8],
    ex: float,
    ey: float,
    ax: tuple[float, float],
    s: TipSettings,
    walls: bool = False,
) -> tuple[float, float, float, float] | None:
    """Fit the tube end along ``ax`` through the coarse end (ex, ey) of window ``dark``: (x, y, level, peak).
    ``walls``: the half level lies between the tube's and the lowest level ahead of it (see :class:`TipSettings`)."""
    ss = np.arange(-s.profile_back_px, s.profile_fwd_px + 1e-9, _PROFILE_STEP, dtype=np.float32)
    uu = np.arange(-s.half_width_px, s.half_width_px + 1, 1.0, dtype=np.float32)
    nx, ny = -ax[1], ax[0]
    mx = (ex + ss[None, :] * ax[0] + uu[:, None] * nx).astype(np.float32)
    my = (ey + ss[None, :] * ax[1] + uu[:, None] * ny).astype(np.float32)
    samp = cv2.remap(dark, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
    if s.profile_floor > 0:
        samp = np.maximum(samp - np.float32(s.profile_floor), np.float32(0))
    profile = samp.sum(axis=0)
    back = ss <= -2.0
    pb = profile[back]
    level = float(np.partition(pb, pb.size // 2)[pb.size // 2])  # median of the tube behind the end
    if level <= 0:
        return None
    cross = samp[:, back].max(axis=0)  # the darkest across the tube, per step behind the end
    peak = float(np.partition(cross, cross.size // 2)[cross.size // 2]) + float(s.profile_floor)
    half = 0.5 * level
    if walls:
        ahead = profile[ss >= s.ahead_from_px]
        if ahead.size:
            half = 0.5 * (level + min(max(float(ahead.min()), 0.0), s.ahead_max_fraction * level))
    # last index (going forward from the body) where the profile is still above half
    start = int(np.argmax(ss >= -2.0))
    k = start
    while k + 1 < ss.size and profile[k + 1] >= half:
        k += 1
    if k + 1 < ss.size:
        p0, p1 = float(profile[k]), float(profile[k + 1])
        frac = (p0 - half) / (p0 - p1) if p0 != p1 else 0.0
        s_end = float(ss[k]) + frac * _PROFILE_STEP
    else:
        s_end = float(ss[-1])
    # lateral centroid just behind the end
    cols = (ss >= s_end - 4.0) & (ss <= s_end - 1.0)
    if cols.any():
        wgt = samp[:, cols].sum(axis=1)
        tot = float(wgt.sum())
        u_c = float((wgt * uu).sum() / tot) if tot > 0 else 0.0
    else:
        u_c = 0.0
    s_tip = s_end - s.tip_offset_px
    return ex + s_tip * ax[0] + u_c * nx, ey + s_tip * ax[1] + u_c * ny, level, peak


@dataclass(frozen=True, slots=True)
class MotionSettings:
    """Speed and motion-flag parameters.

    ``fit_frames``: fixes used for the least-squares velocity. ``min_area_px``: post-filtered gradient pixels
    for the motion flag. ``min_speed_px_s``: a fitted speed along the axis above this also raises the flag
    (slow motion whose frame-to-frame change is under the noise). ``mm_per_px``: image scale at the phantom,
    when a calibration gives it (fills ``speed_mm_s``). ``near_tip_px``: only motion pixels this close to the
    tip count for the flag (the tracker measures :attr:`GradientSummary.tip_area`): a moving tip changes the image
    at its end (measured on the tuning seeds: 99.8 % of the frames whose flag the gradient raised rightly have a
    motion pixel within 8 px of the tip, the nearest one at 0.5-2.3 px), while the noise that passes the
    threshold is anywhere on the tube in the window (half of the wrong flags under sensor noise sigma 6 had no
    pixel within 8 px). 0 = the whole window counts (the paper's rule).

    The slow-motion test (``slow_frames`` = 0 turns it off): over the last ``slow_frames`` fixes the
    least-squares speed must exceed ``slow_sigmas`` standard errors of itself (from the fit's own residuals, so a
    noisier, shaking or fainter view raises the bar by itself) and ``slow_min_px_s``, and the slope of the last
    ``slow_tail_frames`` fixes along that direction must be at least ``slow_tail_fraction`` of it (a tip that
    stopped is not flagged for the rest of the long window). Why: a 4.4 mm/s pull-back is 6.6 px/s on the
    simulator's front camera, right at ``min_speed_px_s``, and under a 1 px shake or a 20 % contrast the gradient
    near the tip shows it in only 1-29 % of those frames (bench/tracking.py's matrix, docs/tracking.md). Values
    set a priori (a 3-sigma test over ~0.27 s): on the tuning seeds' default look every combination tried scored
    within one frame of the others and of no test at all.
    """

    fit_frames: int = 3
    min_area_px: int = 2
    min_speed_px_s: float = 6.0
    mm_per_px: float | None = None
    near_tip_px: float = 6.0
    slow_frames: int = 8
    slow_sigmas: float = 3.0
    slow_min_px_s: float = 3.0
    slow_tail_frames: int = 3
    slow_tail_fraction: float = 0.3

    def __post_init__(self) -> None:
        if self.fit_frames < 2:
            raise TrackingError(f"MotionSettings.fit_frames must be >= 2, got {self.fit_frames}")
        if self.slow_frames and not 3 <= self.slow_tail_frames < self.slow_frames:
            raise TrackingError(
                f"MotionSettings.slow_tail_frames must be in 3..slow_frames-1 ({self.slow_frames - 1}), "
                f"got {self.slow_tail_frames} (slow_frames=0 turns the slow-motion test off)"
            )
        if self.mm_per_px is not None and not self.mm_per_px > 0:
            raise TrackingError(f"MotionSettings.mm_per_px must be > 0, got {self.mm_per_px}")


@dataclass(frozen=True, slots=True)
class MotionEstimate:
    velocity_px_s: tuple[float, float]
    speed_px_s: float
    speed_mm_s: float | None
    moving: bool


class MotionEstimator:
    """Velocity, axial speed and motion flag from successive tip fixes (one :meth:`update` per frame)."""

    def __init__(self, settings: MotionSettings) -> None:
        self.settings = settings
        self._hist: deque[tuple[int, float, float]] = deque(maxlen=max(settings.fit_frames, settings.slow_frames))

    def reset(self) -> None:
        self._hist.clear()

    def update(self, t_ns: int, fix: TipFix, gradient: GradientSummary | None) -> MotionEstimate:
        self._hist.append((t_ns, fix.tip[0], fix.tip[1]))
        s = self.settings
        hist = list(self._hist)
        vx, vy, _ = _slope(hist[-s.fit_frames :])
        speed = vx * fix.axis[0] + vy * fix.axis[1]
        # any motion: the gradient near the tip, or a fitted velocity (either direction: a rotating angled tip
        # moves sideways) too slow for the frame-to-frame gradient to pass the noise, or a slow steady drift
        fast = math.hypot(vx, vy) >= s.min_speed_px_s
        area = 0 if gradient is None else gradient.area if gradient.tip_area is None else gradient.tip_area
        moving = area >= s.min_area_px or fast or self._slow_drift(hist)
        mm = speed * s.mm_per_px if s.mm_per_px is not None else None
        return MotionEstimate(velocity_px_s=(vx, vy), speed_px_s=speed, speed_mm_s=mm, moving=bool(moving))

    def _slow_drift(self, hist: list[tuple[int, float, float]]) -> bool:
        """The slow-motion test of :class:`MotionSettings` on the last ``slow_frames`` fixes."""
        s = self.settings
        if s.slow_frames < 3 or len(hist) < s.slow_frames:
            return False
        vx, vy, se = _slope(hist[-s.slow_frames :])
        v = math.hypot(vx, vy)
        if not (v >= s.slow_min_px_s and v > s.slow_sigmas * se):
            return False
        tx, ty, _ = _slope(hist[-s.slow_tail_frames :])
        return (tx * vx + ty * vy) / v > s.slow_tail_fraction * v


def _slope(hist: list[tuple[int, float, float]]) -> tuple[float, float, float]:
    """Least-squares velocity (px/s) of x(t), y(t) over ``hist`` (t in ns) and the standard error of its
    components from the fit's residuals (both axes pooled; inf with fewer than 3 fixes). A handful of points:
    plain Python is fastest."""
    n = len(hist)
    if n < 2:
        return 0.0, 0.0, math.inf
    t_last = hist[-1][0]
    ts = [(h[0] - t_last) * 1e-9 for h in hist]
    tm = sum(ts) / n
    xm = sum(h[1] for h in hist) / n
    ym = sum(h[2] for h in hist) / n
    den = sum((t - tm) ** 2 for t in ts)
    if den <= 0:
        return 0.0, 0.0, math.inf
    vx = sum((t - tm) * (h[1] - xm) for t, h in zip(ts, hist, strict=True)) / den
    vy = sum((t - tm) * (h[2] - ym) for t, h in zip(ts, hist, strict=True)) / den
    if n < 3:
        return vx, vy, math.inf
    res = sum(
        (h[1] - xm - vx * (t - tm)) ** 2 + (h[2] - ym - vy * (t - tm)) ** 2 for t, h in zip(ts, hist, strict=True)
    )
    return vx, vy, math.sqrt(res / (2 * (n - 2)) / den)
