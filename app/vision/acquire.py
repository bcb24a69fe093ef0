"""Automatic (re-)acquisition of the catheter tip from the whole region of interest.

Used on the first frame (no manual tip click needed) and when the widened search of
:func:`app.vision.time_gradient.search_window` has grown to the whole ROI. The paper starts from "the previous
valid catheter tip"; it does not say where the first one comes from, so this follows common practice for
guide-wire tracking: the catheter is the largest *thin, elongated* dark structure (blobs such as bubbles and
glints are compact and rejected), and its tip is its free end — the end geodesically farthest (along the tube)
from where it enters the view (the pixels touching the ROI border). Without such an entry, the end farther
from the ROI border wins.

Runs at half resolution (a few ms on 640x480) and returns a coarse tip plus the body-to-tip axis; the tracker
refines it with the ordinary sub-pixel stage.

No catheter colour is assumed. With ``threshold=None`` (the default) the darkness image (how much darker than
its local mean each pixel is) is thresholded at a falling ladder of levels, from the dark-tube level down to
``noise_sigmas`` times the darkness noise implied by the sensor noise measured in this very image
(:func:`sensor_noise`, blind to smooth shading and texture), and the first level at which a
thin, elongated component appears wins: a black catheter is found at the first rung as before, a grey one
(~20 % contrast) a few rungs lower, and the faint vessel walls, which are less contrasted than the catheter,
come in only below it. Each rung is a hysteresis threshold (as in Canny's edge linking): a component is taken
at ``grow_fraction`` of the rung, and it counts only by its pixels darker than the rung itself, so the strongest
tube wins, not the longest. A faint catheter's ridge barely clears the rung it first shows at and breaks into
pieces there, while at the next rung down the vessel walls, nearly as dark, come in long: "the largest
component at the first rung with one" took a wall ~260 px away on seed 502 of ``bench/tracking.py``'s faint
row (``tests/vision/test_appearance.py::test_a_faint_catheter_broken_by_noise_wins_over_longer_fainter_walls``).
The result carries the catheter's contrast and the image's noise, from which the tracker sets its own threshold;
:func:`find_catheter` says, when nothing is found, what the strongest dark structure's contrast was and what to
try.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError
from app.vision.preprocess import Roi, crop_grey

__all__ = ["AcquireFailure", "AcquireSettings", "Acquisition", "acquire", "find_catheter"]

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class AcquireSettings:
    """``scale``: downsampling of the ROI (2 = half resolution). ``background_ksize``/``threshold``: the
    adaptive threshold at that scale. ``min_length_px``: shortest catheter (full-resolution px) worth taking.
    ``max_half_width_px``: widest tube half-width (full-res px); fatter blobs are not a catheter.
    ``min_elongation``: area / (pi * half-width^2) at least this. ``threshold``: ``None`` = the adaptive
    ladder ``ladder`` (grey levels at half resolution, highest first; rungs under ``noise_sigmas`` x the
    measured noise or ``min_threshold`` are skipped, and on a re-acquisition those under ``expect_fraction`` of the
    contrast the catheter had while tracked); a number is an expert override (one fixed level).
    ``grow_fraction``: each rung's components are taken at this fraction of it and ranked by their pixels above the
    rung (hysteresis; 0.75 is about the ladder's own step, so a component grows down to the next rung)."""

    scale: int = 2
    background_ksize: int = 15
    threshold: int | None = None
    ladder: tuple[int, ...] = (45, 34, 26, 20, 15, 11, 8)
    noise_sigmas: float = 4.0
    min_threshold: int = 6
    expect_fraction: float = 0.3
    grow_fraction: float = 0.75
    min_length_px: float = 12.0
    max_half_width_px: float = 8.0
    min_elongation: float = 4.0

    def __post_init__(self) -> None:
        if self.scale < 1 or self.background_ksize % 2 == 0 or self.background_ksize < 3:
            raise TrackingError("AcquireSettings: scale >= 1 and an odd background_ksize >= 3")
        if not 0.0 < self.grow_fraction <= 1.0:
            raise TrackingError(f"AcquireSettings.grow_fraction must be in (0, 1], got {self.grow_fraction}")


@dataclass(frozen=True, slots=True)
class Acquisition:
    """A coarse tip (frame px), the unit body-to-tip axis, the catheter length found (px), and the other end
    (the insertion side, frame px) when the catheter lies wholly inside the ROI."""

    tip: tuple[float, float]
    axis: tuple[float, float]
    length_px: float
    entry: tuple[float, float] | None = None
    contrast: float = 0.0  # grey levels the catheter is darker than its local background (its p90, half res)
    noise_sigma: float = 0.0  # the sensor noise sigma, grey levels (:func:`sensor_noise`)
    threshold: int = 0  # the level it was found at


@dataclass(frozen=True, slots=True)
class AcquireFailure:
    """Why no catheter was found: the strongest dark structure's contrast, the noise, the levels tried."""

    strongest_contrast: float
    noise_sigma: float
    thresholds: tuple[int, ...]
    outside: bool = False  # a catheter was found, but it crosses the ROI border twice: its tip is outside

    @property
    def message(self) -> str:
        if self.outside:
            return (
                f"the catheter (contrast {self.strongest_contrast:.0f} grey levels, noise sigma "
                f"{self.noise_sigma:.1f}) crosses the ROI border more than once: its tip is outside the ROI or "
                f"hidden. Try a larger --roi"
            )
        return (
            f"no catheter found in the ROI: no thin, elongated structure darker than its surroundings at any of "
            f"the levels tried ({', '.join(map(str, self.thresholds)) or 'none above the noise'} grey levels); the "
            f"darkest structure is {self.strongest_contrast:.0f} grey levels below its local background and the "
            f"image noise is sigma {self.noise_sigma:.1f}. Try: a --roi around the phantom only, --first-tip at the "
            f"catheter's tip, more light or a darker/contrasting catheter, or (expert) a fixed --threshold below "
            f"the catheter's contrast"
        )


_N8 = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


_Px = tuple[int, int]


def _geodesic(mask: npt.NDArray[np.bool_], seeds: list[_Px]) -> tuple[dict[_Px, int], dict[_Px, _Px | None]]:
    """Breadth-first geodesic distance (8-connected steps) inside ``mask`` from ``seeds``; with parents."""
    h, w = mask.shape
    dist: dict[tuple[int, int], int] = {}
    parent: dict[tuple[int, int], tuple[int, int] | None] = {}
    q: deque[tuple[int, int]] = deque()
    for p in seeds:
        dist[p] = 0
        parent[p] = None
        q.append(p)
    while q:
        y, x = q.popleft()
        d = dist[(y, x)] + 1
        for dy, dx in _N8:
            ny, nx = y + dy, x + dx
            if 0 <= ny < h and 0 <= nx < w and mask[ny, nx] and (ny, nx) not in dist:
                dist[(ny, nx)] = d
                parent[(ny, nx)] = (y, x)
                q.append((ny, nx))
    return dist, parent


def acquire(
    image: Image,
    roi: Roi,
    settings: AcquireSettings,
    roi_mask: Image | None = None,
    entry_hint: tuple[float, float] | None = None,
) -> Acquisition | None:
    """Find the catheter and its free end in ``roi`` of ``image``; ``None`` when there is no catheter.

    ``entry_hint`` (frame px): where the insertion end was seen before (the tracker remembers it from the first
    acquisition); when the catheter does not cross the ROI border, the end farther from it is the tip."""
    found = find_catheter(image, roi, settings, roi_mask, entry_hint)
    return found if isinstance(found, Acquisition) else None


_LAPLACE2 = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
# noise of the darkness images per unit sensor noise: the 3x3 Gaussian blur keeps 0.41 of it (full resolution);
# the 2x2 area average halves it first (half resolution)
DARKNESS_NOISE_FULL = 0.41
DARKNESS_NOISE_HALF = 0.41 / 2


def sensor_noise(grey: Image) -> float:
    """The sensor noise sigma (grey levels) of ``grey``, by Immerkaer's method (a second-difference mask that
    cancels smooth shading and texture; J. Immerkaer, Fast noise variance estimation, CVIU 64(2), 1996). The
    strong edges of the catheter and walls add a little; a robust median of the response keeps that small."""
    if grey.shape[0] < 3 or grey.shape[1] < 3:
        return 0.0
    r = np.abs(cv2.filter2D(grey.astype(np.float32), -1, _LAPLACE2, borderType=cv2.BORDER_REPLICATE))[1:-1, 1:-1]
    # mean |response| = sigma * 6 * sqrt(2 / pi) for Gaussian noise; the median = sigma * 6 * 0.6745
    return float(np.median(r[:: max(1, r.shape[0] // 120), :: max(1, r.shape[1] // 160)])) / (6.0 * 0.6745)


def _best_tube(
    darkness: Image, level: float, grow: float, settings: AcquireSettings, k: int
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.int32]] | None:
    """The strongest thin, elongated component of ``darkness > grow`` (its mask) or None: the one with the most
    pixels above ``level``, of which it needs at least a minimal catheter's length (hysteresis thresholding; the
    ranking by seed count is why this is not ``skimage.filters.apply_hysteresis_threshold``, which gives only the
    mask). With ``grow == level`` the largest component at ``level``."""
    binary = (darkness > grow).view(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    if n <= 1:
        return None
    seeds = np.bincount(labels[darkness > level], minlength=n)
    dt = cv2.distanceTransform(binary, cv2.DIST_L2, 3)
    best: tuple[int, float, int] | None = None
    min_area = settings.min_length_px / k
    max_hw = settings.max_half_width_px / k
    for lab in np.flatnonzero(seeds[1:] >= min_area) + 1:
        area = float(stats[lab, cv2.CC_STAT_AREA])
        hw = float(dt[labels == lab].max())
        if hw > max_hw + 0.5 or area < settings.min_elongation * np.pi * max(hw, 1.0) ** 2:
            continue
        key = (int(seeds[lab]), area, int(lab))
        if best is None or key[:2] > best[:2]:
            best = key
    if best is None:
        return None
    lab_img = np.asarray(labels, np.int32)
    return lab_img == best[2], lab_img


def find_catheter(
    image: Image,
    roi: Roi,
    settings: AcquireSettings,
    roi_mask: Image | None = None,
    entry_hint: tuple[float, float] | None = None,
    expect_contrast: float | None = None,
) -> Acquisition | AcquireFailure:
    """:func:`acquire`, but on failure an :class:`AcquireFailure` that says what was seen and what to try.

    ``expect_contrast``: the catheter's contrast measured while it was tracked (full resolution); a
    re-acquisition then skips the rungs far below it, where fainter structures (vessel walls) would come in."""
    grey = crop_grey(image, roi.x, roi.y, roi.x + roi.w, roi.y + roi.h)
    if roi_mask is not None:
        m = roi_mask[roi.y : roi.y + roi.h, roi.x : roi.x + roi.w]
        grey = np.where(m > 0, grey, 255).astype(np.uint8)
    k = settings.scale
    small = cv2.resize(grey, (max(1, roi.w // k), max(1, roi.h // k)), interpolation=cv2.INTER_AREA) if k > 1 else grey
    small = cv2.GaussianBlur(small, (3, 3), 0)
    b = settings.background_ksize
    bg = cv2.blur(small, (b, b), borderType=cv2.BORDER_REPLICATE)
    sigma = sensor_noise(grey)
    darkness: Image = np.asarray(cv2.subtract(bg, small), np.uint8)
    if settings.threshold is not None:
        levels: tuple[int, ...] = (settings.threshold,)
        floor = float(settings.threshold)  # an expert's fixed level: no hysteresis below it
    else:
        floor = max(float(settings.min_threshold), settings.noise_sigmas * DARKNESS_NOISE_HALF * sigma)
        if expect_contrast is not None:
            floor = max(floor, settings.expect_fraction * expect_contrast)
        levels = tuple(t for t in settings.ladder if t >= floor) or (int(np.ceil(floor)),)
    found = None
    level = levels[0]
    for level in levels:
        grow = max(floor, settings.grow_fraction * level)
        found = _best_tube(darkness, level, grow, settings, k)
        if found is not None:
            break
    if found is None:
        strongest = float(np.percentile(darkness, 99.9)) if darkness.size else 0.0
        return AcquireFailure(strongest_contrast=strongest, noise_sigma=sigma, thresholds=levels)
    comp = found[0]
    contrast = float(np.percentile(darkness[comp], 90))
    ys, xs = np.nonzero(comp)
    sh, sw = comp.shape
    edge = (ys <= 0) | (xs <= 0) | (ys >= sh - 1) | (xs >= sw - 1)
    if edge.any():
        # where the catheter crosses the ROI border: one crossing is its entry; two or more mean the tip is
        # outside the ROI (or hidden), so there is no free end to report
        rim = np.zeros(comp.shape, np.uint8)
        rim[ys[edge], xs[edge]] = 1
        if cv2.connectedComponents(rim, connectivity=8)[0] - 1 > 1:
            return AcquireFailure(contrast, sigma, (int(level),), outside=True)
        seeds = [(int(y), int(x)) for y, x in zip(ys[edge], xs[edge], strict=True)]
        dist, parent = _geodesic(comp, seeds)
        end = max(dist, key=dist.__getitem__)
    else:
        dist0, _ = _geodesic(comp, [(int(ys[0]), int(xs[0]))])
        a = max(dist0, key=dist0.__getitem__)
        dist_a, _ = _geodesic(comp, [a])
        c = max(dist_a, key=dist_a.__getitem__)

        def border_dist(p: tuple[int, int]) -> int:
            return int(min(p[0], p[1], sh - 1 - p[0], sw - 1 - p[1]))

        if entry_hint is not None:
            hx, hy = (entry_hint[0] - roi.x) / k, (entry_hint[1] - roi.y) / k

            def hint_d2(p: tuple[int, int]) -> float:
                return (p[1] - hx) ** 2 + (p[0] - hy) ** 2

            end, start = (a, c) if hint_d2(a) >= hint_d2(c) else (c, a)
        else:
            end, start = (a, c) if border_dist(a) >= border_dist(c) else (c, a)
        dist, parent = _geodesic(comp, [start])
    # walk back along the parents for the axis
    back = end
    steps = max(2, round(settings.min_length_px / k))
    for _ in range(steps):
        p = parent.get(back)
        if p is None:
            break
        back = p
    vy, vx = float(end[0] - back[0]), float(end[1] - back[1])
    norm = float(np.hypot(vx, vy))
    axis = (vx / norm, vy / norm) if norm > 0 else (1.0, 0.0)
    tip = (roi.x + (end[1] + 0.5) * k - 0.5, roi.y + (end[0] + 0.5) * k - 0.5)
    entry = None
    if not edge.any():
        entry = (roi.x + (start[1] + 0.5) * k - 0.5, roi.y + (start[0] + 0.5) * k - 0.5)
    return Acquisition(
        tip=tip,
        axis=axis,
        length_px=float(dist[end]) * k,
        entry=entry,
        contrast=contrast,
        noise_sigma=sigma,
        threshold=int(level),
    )
