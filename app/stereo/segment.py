"""Separate the catheter from the vessel model and trace its 2D centerline (paper II.B, "feature regions").

The paper first separates the catheter from the other objects (the blood-vessel model), then takes its contour
with Canny plus a dilation. Here the catheter is a dark tube on a bright phantom, so:

1. :func:`catheter_mask`: at half size, the brightest colour channel (``max(B, G, R)``: a red or translucent
   vessel stays bright in its own colour, the dark tube is dark in all three); no catheter grey level is assumed:
   the *darkness* (how much darker than its local mean each pixel is, so uneven light and a bright or dim
   phantom do not matter) is thresholded down a ladder of levels until a thin, elongated component appears; its
   contrast is measured and the mask is re-cut at ``contrast_fraction`` of it (hysteresis: only what touches
   that component, across gaps of ``bridge_px``), so a black and a 20 %-grey catheter give the same mask.
   ``dark_max`` (an absolute brightness) remains as an expert override; :func:`mask_diagnosis` says what was
   seen when nothing is found;
2. :func:`catheter_contour`: Canny on the mask's neighbourhood plus one dilation — the paper's feature region
   (the block-matching method only keeps disparities inside it);
3. :func:`trace_centerline`: skeleton of the mask, its longest path, each point moved (at full size) to the
   midpoint of the tube's two half-contrast edges across it (sub-pixel), ends extended to the tube's
   sub-pixel end, ordered from the insertion end (nearest the image border) to the tip.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy import sparse
from scipy.ndimage import map_coordinates
from scipy.sparse.csgraph import dijkstra
from skimage.morphology import skeletonize

from app.errors import ConfigError, TrackingError

__all__ = [
    "Blob",
    "Centerline2D",
    "SegmentParams",
    "brightness",
    "catheter_contour",
    "catheter_mask",
    "mask_diagnosis",
    "trace_centerline",
]

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class SegmentParams:
    """Segmentation settings. ``dark_max``: ``None`` (default) = adaptive (see the module docstring); a number =
    expert override, the tube's pixels are at most this bright (0-255, brightest channel; the old fixed 90
    suited only the simulator's near-black tube). ``min_area_px``: smaller blobs are not a catheter;
    ``step_px``: spacing of centerline samples. ``background_ksize``: box (half-size px) of the local mean.
    ``ladder``: darkness levels tried, highest first; ``noise_sigmas``: levels under this many darkness-noise
    sigmas are not tried; ``contrast_fraction``: the final cut, as a fraction of the catheter's measured
    contrast; ``max_growth``: a grown mask larger than this many times the tightest growth has leaked and is
    cut tighter; so is one larger than ``max_leak`` times the tightest growth (70 % of the contrast, no bridging) whose
    added pixels' upper quartile is under ``leak_darkness`` of the contrast (a wall the catheter touches), and
    so is one that adds a piece (beyond ``bridge_px`` of the tightest growth) more than ``max_leak`` times that
    growth whose 90th percentile darkness is under ``wall_darkness`` of the contrast (a fainter structure: a
    vessel's outline); smaller bridged pieces under ``leak_darkness`` are dropped from the mask.
    ``gap_fraction``: a traced path crossing lumen this much lighter than the tube is split there, the
    longest piece kept."""

    dark_max: int | None = None
    min_area_px: int = 30
    step_px: float = 2.0
    profile_halfwidth_px: int = 6
    background_ksize: int = 21
    ladder: tuple[int, ...] = (60, 45, 34, 26, 20, 15, 11, 8)
    noise_sigmas: float = 4.0
    contrast_fraction: float = 0.35
    min_elongation: float = 3.0
    bridge_px: int = 2
    max_growth: float = 15.0
    max_leak: float = 3.0
    leak_darkness: float = 0.55
    wall_darkness: float = 0.75
    gap_fraction: float = 0.35

    def __post_init__(self) -> None:
        if self.dark_max is not None and not 1 <= self.dark_max <= 254:
            raise ConfigError(
                f"SegmentParams.dark_max must be a brightness in 1..254 or None (adaptive), got {self.dark_max}"
            )
        if not 0.0 < self.contrast_fraction < 1.0:
            raise ConfigError(f"SegmentParams.contrast_fraction must be in (0, 1), got {self.contrast_fraction}")


@dataclass(frozen=True, slots=True, eq=False)
class Centerline2D:
    """An ordered sub-pixel 2D centerline: ``points_px`` (N, 2), insertion end first, tip last.

    ``tangent`` (N, 2) are unit tangents, ``halfwidth_px`` the tube's measured half width (median).
    """

    points_px: F64
    tangent: F64
    halfwidth_px: float


def brightness(image: U8) -> U8:
    """The brightest channel of a BGR image (a grey image is returned as is)."""
    if image.ndim == 2:
        return image
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise TrackingError(f"expected an (H, W) grey or (H, W, 3) BGR image, got shape {image.shape}")
    return np.asarray(cv2.max(cv2.max(image[:, :, 0], image[:, :, 1]), image[:, :, 2]), np.uint8)


@dataclass(frozen=True, slots=True, eq=False)
class Blob:
    """The catheter's mask at half resolution, cropped to its bounding box: ``mask`` (h, w) 0/255 whose
    top-left pixel is ``(x0, y0)`` of the half-size image; ``shape`` (H, W) is the full image's size.
    :meth:`full` gives the mask at full size (nearest-neighbour upsampling)."""

    mask: U8
    x0: int
    y0: int
    shape: tuple[int, int]

    def full(self) -> U8:
        H, W = self.shape
        small = np.zeros((H // 2, W // 2), np.uint8)
        h, w = self.mask.shape
        small[self.y0 : self.y0 + h, self.x0 : self.x0 + w] = self.mask
        return np.asarray(cv2.resize(small, (W, H), interpolation=cv2.INTER_NEAREST), np.uint8)


def _darkness(small: U8, params: SegmentParams) -> U8:
    b = params.background_ksize
    smooth = cv2.GaussianBlur(small, (3, 3), 0)
    return np.asarray(cv2.subtract(cv2.blur(smooth, (b, b), borderType=cv2.BORDER_REPLICATE), smooth), np.uint8)


def _elongated(labels: npt.NDArray[np.int32], stats: npt.NDArray[np.int32], lab: int, params: SegmentParams) -> bool:
    x, y, w, h = (int(v) for v in stats[lab, :4])
    area = float(stats[lab, cv2.CC_STAT_AREA])
    if 4 * area < params.min_area_px:
        return False
    comp = (labels[y : y + h, x : x + w] == lab).astype(np.uint8)
    hw = float(cv2.distanceTransform(comp, cv2.DIST_L2, 3).max())
    # Long for its width by area (a curved tube) or by extent (a short straight one, e.g. a catheter just
    # entering the view: 8 x 19 px at half size, 5.7 px wide, fails the area test and a faint wall arc lower
    # down the ladder would be taken instead).
    return area >= params.min_elongation * np.pi * max(hw, 1.0) ** 2 or max(w, h) >= params.min_elongation * 2 * max(
        hw, 1.0
    )


def _small_brightness(image: U8) -> U8:
    H, W = image.shape[:2]
    if H < 8 or W < 8:
        raise TrackingError(f"image of {W}x{H} px is too small to segment")
    return brightness(np.asarray(cv2.resize(image, (W // 2, H // 2), interpolation=cv2.INTER_AREA), np.uint8))


def _grow(darkness: U8, seed_mask: npt.NDArray[np.bool_], cut: float, bridge_px: int) -> npt.NDArray[np.bool_] | None:
    """Pixels darker than ``cut`` connected to the seed (across gaps of ``bridge_px``), gaps closed."""
    low = (darkness > cut).astype(np.uint8)
    g = 2 * bridge_px + 1
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (g, g))
    joined = cv2.dilate(low, k) if bridge_px else low
    _, low_labels = cv2.connectedComponents(joined, connectivity=8)
    keep = low_labels[seed_mask]
    keep = keep[keep > 0]
    if keep.size == 0:
        return None
    mine = low_labels == np.bincount(keep).argmax()
    part = mine & ((low > 0) | seed_mask)
    if bridge_px:  # close the bridged gaps in the mask itself, so the skeleton stays one piece
        part = cv2.morphologyEx(part.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool) & mine
    return np.asarray(part, bool)


def _pieces(
    part: npt.NDArray[np.bool_], tight: npt.NDArray[np.bool_], bridge_px: int
) -> tuple[int, npt.NDArray[np.int32], npt.NDArray[np.int32]]:
    """Connected pieces of ``part`` beyond ``bridge_px`` of ``tight``: ``(count, labels, stats)``."""
    g = 2 * bridge_px + 1
    near = cv2.dilate(tight.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (g, g))) > 0
    n, labels, stats, _ = cv2.connectedComponentsWithStats((part & ~near).astype(np.uint8), connectivity=8)
    return int(n), np.asarray(labels, np.int32), np.asarray(stats, np.int32)


def _drop_faint_pieces(
    darkness: U8, part: npt.NDArray[np.bool_], tight: npt.NDArray[np.bool_], level: float, bridge_px: int
) -> npt.NDArray[np.bool_]:
    """``part`` without its pieces beyond ``bridge_px`` of ``tight`` whose 90th percentile darkness is under
    ``level``: a few px of vessel wall bridged to the tube's tip. The skeleton's longest path took such a piece
    instead of the tube's last few px (its tip bends away from the wall), the gap test then cut the wall part
    off, and the traced tip was 4-7 px short in one view (2.8-4.5 mm of tip error; grey 30 % + gradient +
    texture + noise 5, evaluation seed 41 frames 3 and 4 of bench/stereo_matrix.py: pieces of 21-24 px at 0.40-0.44
    of the tube's contrast). The tube's own bridged fragments are at 0.74-0.9 (see :func:`_fainter_piece`)."""
    if bridge_px == 0:
        return part
    n, labels, _ = _pieces(part, tight, bridge_px)
    out = part.copy()
    for lab in range(1, n):
        if float(np.percentile(darkness[labels == lab], 90)) < level:
            out[labels == lab] = False
    return out


def _fainter_piece(
    darkness: U8, part: npt.NDArray[np.bool_], tight: npt.NDArray[np.bool_], level: float, params: SegmentParams
) -> bool:
    """Whether ``part`` adds, beyond ``params.bridge_px`` of ``tight``, a connected piece more than
    ``params.max_leak`` times ``tight``'s area whose 90th percentile darkness is under ``level``.

    A fragment of the tube itself (cut off by noise or texture, then bridged) is as dark as the tube: its 90th
    percentile is 0.78-0.9 of the tube's contrast on the tuning seeds of bench/stereo_matrix.py (grey 30 % +
    gradient + texture + noise 5), up to 10x the tight growth's area. A vessel's outline is its own, fainter
    structure: with a 20 %-grey catheter the aorta's rim is 0.68-0.69 of the tube's contrast, so the leak test
    above (a quartile under 0.55) let the growth take the whole outline, 12-14x the tube's area, and the trace
    ran along the wall (frame 7 of every tuning seed). A small piece may be as faint and still the tube's: with a
    tight growth of 38 px (a noisy grey 30 % tube in a rectified view of the bm path, tuning seed 13) a 44 px
    piece of the tube's tip was at 0.74; refusing it put the tip 15 mm off."""
    n, labels, stats = _pieces(part, tight, params.bridge_px)
    big = params.max_leak * int(np.count_nonzero(tight))
    for lab in range(1, n):
        if stats[lab, cv2.CC_STAT_AREA] > big and float(np.percentile(darkness[labels == lab], 90)) < level:
            return True
    return False


def _adaptive_dark(small: U8, params: SegmentParams) -> tuple[U8 | None, float, float]:
    """``(binary 0/255 or None, contrast, noise sigma)`` of the adaptive cut (see the module docstring)."""
    from app.vision.acquire import DARKNESS_NOISE_HALF, sensor_noise

    darkness = _darkness(small, params)
    sigma = 2.0 * sensor_noise(small)  # the half-size image's noise is about half the sensor's
    floor = max(params.noise_sigmas * DARKNESS_NOISE_HALF * sigma, 4.0)
    for level in (t for t in params.ladder if t >= floor):
        binary = (darkness > level).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
        lab_img, stat_arr = np.asarray(labels, np.int32), np.asarray(stats, np.int32)
        if n <= 1:
            continue
        order = np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1
        seed = next((int(lab) for lab in order[:5] if _elongated(lab_img, stat_arr, int(lab), params)), None)
        if seed is None:
            continue
        contrast = float(np.percentile(darkness[labels == seed], 90))
        seed_mask = labels == seed
        # Grow from the seed at the lowest cut that does not leak into the vessel's walls (a leak multiplies the
        # area: the walls are long); each retry cuts higher and bridges less. The tightest growth (70 % of the
        # contrast, no bridging) is the reference: a looser one may widen the tube, reach its faint ends and
        # bridge its noisy fragments (the added pixels are mostly the tube's: their upper quartile is 0.6-0.8
        # of its contrast), but not take a wall the catheter touches (8x the area, added pixels at 0.46 of the
        # contrast on random verging rig 1011 of bench/stereo_matrix.py's tuning rigs: the wall's trace was
        # 180 mm off).
        tight = _grow(darkness, seed_mask, max(0.7 * contrast, floor), 0)
        if tight is None:
            tight = seed_mask
        for fraction, bridge in ((params.contrast_fraction, params.bridge_px), (0.5, 1), (0.7, 0)):
            part = _grow(darkness, seed_mask, max(fraction * contrast, floor), bridge)
            if part is None:
                continue
            area = np.count_nonzero(part)
            tight_area = np.count_nonzero(tight | seed_mask)
            if area > params.max_growth * tight_area:  # (of the seed alone, a seed of 8 px lost the tube)
                continue
            added = part & ~tight
            if area > params.max_leak * tight_area and (
                float(np.percentile(darkness[added], 75)) < params.leak_darkness * contrast
            ):
                continue  # mostly faint pixels far more than the tube: a wall
            if _fainter_piece(darkness, part, tight | seed_mask, params.wall_darkness * contrast, params):
                continue
            part = _drop_faint_pieces(
                darkness, part, tight | seed_mask, params.leak_darkness * contrast, params.bridge_px
            )
            return np.where(part, np.uint8(255), np.uint8(0)), contrast, sigma
        return np.where(seed_mask, np.uint8(255), np.uint8(0)), contrast, sigma
    return None, float(np.percentile(darkness, 99.9)), sigma


def mask_diagnosis(image: U8, params: SegmentParams = SegmentParams()) -> str:
    """Why :func:`catheter_mask` finds nothing in ``image``: the strongest dark structure's contrast, the noise,
    and what to try."""
    small = _small_brightness(image)
    if params.dark_max is not None:
        return (
            f"no catheter: no component darker than the fixed dark_max {params.dark_max} (the image's darkest 0.1 % "
            f"is below {np.percentile(small, 0.1):.0f}); drop the override to let the threshold adapt"
        )
    binary, contrast, sigma = _adaptive_dark(small, params)
    if binary is not None:
        return f"a catheter-like structure with contrast {contrast:.0f} grey levels was found"
    return (
        f"no catheter: no thin, elongated structure darker than its surroundings; the darkest is {contrast:.0f} grey "
        f"levels below its local background, image noise sigma {sigma:.1f}. Try: more light or a contrasting "
        f"catheter, check that both cameras see it, or (expert) SegmentParams.dark_max"
    )


def catheter_mask(image: U8, params: SegmentParams = SegmentParams()) -> Blob | None:
    """The catheter's mask in a BGR or grey image, or ``None`` when none is visible (:func:`mask_diagnosis`
    says why).

    Found on a half-size image (``INTER_AREA``: 4x fewer pixels, and less noise; the 2 mm tube stays
    connected and about 2 px wide). The centerline is refined at full resolution afterwards.
    """
    H, W = image.shape[:2]
    small = _small_brightness(image)
    if params.dark_max is not None:
        _, dark = cv2.threshold(small, params.dark_max, 255, cv2.THRESH_BINARY_INV)
    else:
        cut, _, _ = _adaptive_dark(small, params)
        if cut is None:
            return None
        dark = cut
    n, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    if n <= 1:
        return None
    areas = stats[1:, cv2.CC_STAT_AREA]
    best = int(np.argmax(areas)) + 1
    if 4 * areas[best - 1] < params.min_area_px:
        return None
    x, y, w, h = (int(v) for v in stats[best, :4])
    x0, y0, x1, y1 = max(x - 1, 0), max(y - 1, 0), min(x + w + 1, W // 2), min(y + h + 1, H // 2)
    crop = np.where(labels[y0:y1, x0:x1] == best, np.uint8(255), np.uint8(0))
    return Blob(mask=crop, x0=x0, y0=y0, shape=(H, W))


def catheter_contour(mask: U8, dilate_px: int = 2) -> U8:
    """The paper's feature region: Canny edges of the segmented catheter, dilated by ``dilate_px``."""
    edges = cv2.Canny(mask, 50, 150)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
    return np.asarray(cv2.dilate(edges, k), np.uint8)


_OFFSETS = ((0, 1), (1, -1), (1, 0), (1, 1))


def _longest_path(skel: npt.NDArray[np.bool_]) -> npt.NDArray[np.intp]:
    """Pixel coordinates (N, 2) as (row, col) of the longest geodesic path through a skeleton."""
    rr, cc = np.nonzero(skel)
    n = len(rr)
    if n < 2:
        return np.stack([rr, cc], axis=1)
    index = -np.ones(skel.shape, np.intp)
    index[rr, cc] = np.arange(n)
    h, w = skel.shape
    src, dst, wt = [], [], []
    for dr, dc in _OFFSETS:
        r2, c2 = rr + dr, cc + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        j = np.full(n, -1, np.intp)
        j[ok] = index[r2[ok], c2[ok]]
        m = j >= 0
        src.append(np.nonzero(m)[0])
        dst.append(j[m])
        wt.append(np.full(int(m.sum()), float(np.hypot(dr, dc))))
    s, d, wv = np.concatenate(src), np.concatenate(dst), np.concatenate(wt)
    g = sparse.coo_matrix((wv, (s, d)), shape=(n, n)).tocsr()
    dist0 = dijkstra(g, directed=False, indices=0)
    dist0[~np.isfinite(dist0)] = -1
    a = int(np.argmax(dist0))
    dist_a, pred = dijkstra(g, directed=False, indices=a, return_predecessors=True)
    dist_a[~np.isfinite(dist_a)] = -1
    b = int(np.argmax(dist_a))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    idx = np.asarray(path[::-1], np.intp)
    return np.stack([rr[idx], cc[idx]], axis=1)


def _resample(pts: F64, step: float) -> F64:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return pts[:1]
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def _smooth(pts: F64, sigma: float) -> F64:
    if len(pts) < 3:
        return pts
    k = int(max(1, round(3 * sigma)))
    x = np.arange(-k, k + 1)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    g /= g.sum()
    pad = np.concatenate([np.repeat(pts[:1], k, 0), pts, np.repeat(pts[-1:], k, 0)])
    return np.stack([np.convolve(pad[:, i], g, mode="valid") for i in range(2)], axis=1)


def _tangents(pts: F64) -> F64:
    t = np.gradient(pts, axis=0) if len(pts) > 1 else np.array([[1.0, 0.0]])
    return np.asarray(t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12), np.float64)


def _darkest_piece(depth: F64, good: npt.NDArray[np.bool_], fraction: float) -> slice:
    """The longest run of centerline samples not broken by a gap: two or more consecutive samples whose centre
    is less than ``fraction`` of the tube's median depth (``hi - centre`` of the cross profile) below the
    surroundings. The mask's bridging may join the tube's tip to a vessel wall across a few px of lumen (grey
    30 % tube with noise 5 and texture on the tuning seeds: the trace ran 24 px along the wall); the lumen
    there is as bright as the surroundings."""
    if not good.any():
        return slice(0, len(depth))
    gap = depth < fraction * float(np.median(depth[good]))
    cut = gap & (np.r_[gap[1:], False] | np.r_[False, gap[:-1]])  # gaps of at least two samples
    if not cut.any():
        return slice(0, len(depth))
    best, start, best_len = (0, 0), 0, -1
    for i in range(len(cut) + 1):
        if i == len(cut) or cut[i]:
            if i - start > best_len:
                best, best_len = (start, i), i - start
            start = i + 1
    return slice(*best)


def _end_tangent(pts: F64, n: int = 5) -> F64:
    """Unit direction at the last point of ``pts`` from a quadratic fit (in arc length) to its last ``n``."""
    q = pts[-n:]
    if len(q) < 3:
        return np.asarray(_tangents(pts)[-1], np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    if s[-1] <= 0:
        return np.asarray(_tangents(pts)[-1], np.float64)
    d = np.array([np.polyval(np.polyder(np.polyfit(s, q[:, k], 2)), s[-1]) for k in range(2)])
    nd = float(np.linalg.norm(d))
    return np.asarray(d / nd, np.float64) if nd > 0 else np.asarray(_tangents(pts)[-1], np.float64)


def _extend_end(bright: F64, p: F64, t: F64, level: float, max_px: float) -> F64:
    """March from ``p`` along ``t`` until the brightness crosses ``level``; the sub-pixel crossing."""
    s = np.arange(0.0, max_px, 0.25)
    q = p[None, :] + s[:, None] * t[None, :]
    v = map_coordinates(bright, [q[:, 1], q[:, 0]], order=1, mode="nearest")
    above = np.nonzero(v > level)[0]
    if len(above) == 0 or above[0] == 0:
        return p
    i = int(above[0])
    f = (level - v[i - 1]) / max(v[i] - v[i - 1], 1e-9)
    return np.asarray(p + (s[i - 1] + f * 0.25) * t, np.float64)


def trace_centerline(image: U8, blob: Blob, params: SegmentParams = SegmentParams()) -> Centerline2D | None:
    """Ordered sub-pixel centerline of the masked catheter in ``image`` (BGR or grey, the image the blob came
    from; see the module docstring), or ``None``."""
    if 4 * int(np.count_nonzero(blob.mask)) < params.min_area_px:
        return None
    h, w = blob.shape
    mh, mw = blob.mask.shape
    # Work in the blob's box at full size (plus room to march past the ends): no whole-image copies.
    m = 4 * params.profile_halfwidth_px
    bx0, by0 = max(2 * blob.x0 - m, 0), max(2 * blob.y0 - m, 0)
    bx1, by1 = min(2 * (blob.x0 + mw) + m, w), min(2 * (blob.y0 + mh) + m, h)
    box = brightness(image[by0:by1, bx0:bx1]).astype(np.float64)
    off = np.array([bx0, by0], np.float64)
    skel = skeletonize(blob.mask > 0)  # type: ignore[no-untyped-call]
    rc = _longest_path(skel)
    if len(rc) < 3:
        return None
    # Half-size pixel (i, j) covers full-size pixels 2i, 2i+1: its centre is at 2i + 0.5.
    pts = np.stack([2.0 * (rc[:, 1] + blob.x0) + 0.5, 2.0 * (rc[:, 0] + blob.y0) + 0.5], axis=1)
    pts = _resample(_smooth(pts, 1.0), params.step_px)
    if len(pts) < 3:
        return None
    tan = _tangents(_smooth(pts, 2.0))
    nrm = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    # Sub-pixel centre across the tube: midpoint of the two half-contrast edge crossings of the dark run that
    # contains the skeleton point (a neighbouring dark structure, e.g. a vessel wall line, cannot pull it).
    img = box
    pts = pts - off
    hw = params.profile_halfwidth_px
    o = np.arange(-hw, hw + 0.25, 0.5)
    q = pts[:, None, :] + o[None, :, None] * nrm[:, None, :]
    prof = map_coordinates(img, [q[..., 1].ravel(), q[..., 0].ravel()], order=1, mode="nearest").reshape(q.shape[:2])
    lo, hi = prof.min(axis=1), prof.max(axis=1)
    level = 0.5 * (lo + hi)
    outside = prof >= level[:, None]
    c = len(o) // 2
    rows = np.arange(len(pts))
    has_l = outside[:, :c].any(axis=1)
    ia = c - 1 - np.argmax(outside[:, :c][:, ::-1], axis=1)  # last outside sample left of centre
    has_r = outside[:, c + 1 :].any(axis=1)
    ib = c + 1 + np.argmax(outside[:, c + 1 :], axis=1)  # first outside sample right of centre
    good = has_l & has_r & ~outside[:, c] & (hi - lo > 10.0)
    ia1, ib1 = np.minimum(ia + 1, len(o) - 1), np.maximum(ib - 1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        fa = (prof[rows, ia] - level) / (prof[rows, ia] - prof[rows, ia1])
        fb = (level - prof[rows, ib1]) / (prof[rows, ib] - prof[rows, ib1])
    xa = o[ia] + np.clip(np.nan_to_num(fa), 0, 1) * 0.5
    xb = o[ib1] + np.clip(np.nan_to_num(fb), 0, 1) * 0.5
    shift = np.where(good, np.clip(0.5 * (xa + xb), -1.5, 1.5), 0.0)
    pts = pts + shift[:, None] * nrm
    halfwidth = float(np.median(0.5 * (xb - xa)[good])) if good.any() else 1.0
    bg_level = float(np.median(level[good])) if good.any() else float(params.dark_max or 90)
    pts = pts[_darkest_piece(hi - prof[:, c], good, params.gap_fraction)]
    if len(pts) < 3:
        return None
    pts = _smooth(pts, 1.0)
    # March past each end along the curve's own end direction (a quadratic through the last samples): the
    # smoothed tangent lags a bent tip and put the traced apex 0.2-0.6 px beside the tube's end (tuning rigs of
    # bench/stereo_matrix.py), which is up to ~1.5 mm of depth on a verging rig.
    first = _extend_end(img, pts[0], -_end_tangent(pts[::-1]), bg_level, 4 * hw)
    last = _extend_end(img, pts[-1], _end_tangent(pts), bg_level, 4 * hw)
    pts = np.vstack([first, pts, last]) + off
    pts = _resample(pts, params.step_px)
    if len(pts) < 3:
        return None

    # Order: the insertion end is the end nearer the image border; when both ends touch it (the tip has left
    # the view), the lower one (the catheter comes up from the femoral side, paper Fig. 1).
    def border(p: F64) -> float:
        return float(min(p[0], p[1], w - 1 - p[0], h - 1 - p[1]))

    b0, b1 = border(pts[0]), border(pts[-1])
    if (b0 < 3.0 and b1 < 3.0 and pts[-1, 1] > pts[0, 1]) or (not (b0 < 3.0 and b1 < 3.0) and b1 < b0):
        pts = pts[::-1]
    return Centerline2D(points_px=pts, tangent=_tangents(_smooth(pts, 2.0)), halfwidth_px=halfwidth)
