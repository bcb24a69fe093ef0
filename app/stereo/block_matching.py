"""Dense stereo by block matching, as in the paper (II.B): StereoBM with its pre- and post-filters.

The paper rectifies both views, computes the disparity map with OpenCV's block matcher (sliding sums of
absolute differences along the row, a pre-filter that normalises brightness and a post-filter that removes
weak and speckled matches) and reads the catheter's disparities inside its feature region (Canny contour,
dilated). Here:

1. remap both distorted views to the rectified pair (:func:`app.stereo.stereo_calibration.remap_pair`);
2. segment the catheter in the rectified left view and trace its centerline (:mod:`app.stereo.segment`);
3. run ``cv2.StereoBM`` on the band of rows around the catheter only (same disparities, a fraction of the
   work), with the disparity search range derived from the working distance (``z_range_mm``);
   pre-filter ``PREFILTER_XSOBEL``; post-filters: texture threshold, uniqueness ratio, speckle filter,
   left-right check (``disp12MaxDiff``);
4. at each centerline point take the median valid disparity in a small window inside the feature region;
5. triangulate via ``Q`` (``Z = f·b/d``) and smooth as the sparse method does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from app.interfaces import Shape3D
from app.stereo.centerline import arclength, smooth_centerline
from app.stereo.model import StereoCalibration
from app.stereo.segment import SegmentParams, brightness, catheter_contour, catheter_mask, trace_centerline
from app.stereo.stereo_calibration import RectifyMaps, remap_pair
from app.stereo.triangulate import disparity_for_depth, triangulate_rectified

__all__ = ["BMParams", "BlockMatcher", "stereo_bm"]

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class BMParams:
    """StereoBM settings (see OpenCV's ``StereoBM``) and the working distance that sets the search range."""

    segment: SegmentParams = field(default_factory=SegmentParams)
    z_range_mm: tuple[float, float] = (400.0, 620.0)
    block_size: int = 11
    prefilter_cap: int = 31
    prefilter_size: int = 9
    texture_threshold: int = 10
    uniqueness_ratio: int = 10
    speckle_window: int = 60
    speckle_range: int = 16
    disp12_max_diff: int = 2
    window_px: int = 3
    outlier_px: float = 1.5
    isolate_px: int = 3
    bandwidth_px: float = 6.0
    n_points: int = 80


def _isolate(img: U8, mask: U8, grow_px: int) -> U8:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1, 2 * grow_px + 1))
    keep = cv2.dilate(mask, k)
    bg = cv2.mean(img, mask=cv2.bitwise_not(keep))[0]
    out = np.full_like(img, round(bg))
    cv2.copyTo(img, keep, out)
    return out


def stereo_bm(p: BMParams, min_disp: int, num_disp: int) -> cv2.StereoBM:
    """``cv2.StereoBM`` with the block-matching path's settings (also scored on the Middlebury pair:
    bench/stereo_matrix.py, tests/stereo/test_real_images.py)."""
    bm: cv2.StereoBM = cv2.StereoBM_create(numDisparities=num_disp, blockSize=p.block_size)  # type: ignore[attr-defined]
    bm.setMinDisparity(min_disp)
    bm.setPreFilterType(cv2.STEREO_BM_PREFILTER_XSOBEL)
    bm.setPreFilterCap(p.prefilter_cap)
    bm.setPreFilterSize(p.prefilter_size)
    bm.setTextureThreshold(p.texture_threshold)
    bm.setUniquenessRatio(p.uniqueness_ratio)
    bm.setSpeckleWindowSize(p.speckle_window)
    bm.setSpeckleRange(p.speckle_range)
    bm.setDisp12MaxDiff(p.disp12_max_diff)
    return bm


class BlockMatcher:
    """Block-matching reconstruction for one calibrated pair (holds the remap tables and the matcher)."""

    def __init__(self, st: StereoCalibration, maps: RectifyMaps, params: BMParams | None = None) -> None:
        self.st = st
        self.maps = maps
        self.params = p = params or BMParams()
        d_near = disparity_for_depth(st, p.z_range_mm[0])
        d_far = disparity_for_depth(st, p.z_range_mm[1])
        lo, hi = min(d_near, d_far), max(d_near, d_far)
        self.min_disp = math.floor(lo) - 2
        self.num_disp = math.ceil((hi - self.min_disp + 2) / 16.0) * 16
        self.bm = stereo_bm(p, self.min_disp, self.num_disp)

    def disparity(self, rl: U8, rr: U8, rows: tuple[int, int], cols: tuple[int, int]) -> F64:
        """Float disparity (px) of the rectified left view in the box ``rows`` x ``cols`` (``nan`` where
        invalid). StereoBM runs on a wider box so that every left column of ``cols`` can see its whole search
        range in the right view (disparities do not depend on the crop: both views are cut alike)."""
        y0, y1 = rows
        w = rl.shape[1]
        pad = self.params.block_size
        dmax = self.min_disp + self.num_disp
        c0 = max(0, cols[0] - max(dmax, 0) - pad)
        c1 = min(w, cols[1] - min(self.min_disp, 0) + pad)
        bl = np.ascontiguousarray(rl[y0:y1, c0:c1])
        br = np.ascontiguousarray(rr[y0:y1, c0:c1])
        raw = self.bm.compute(bl, br)
        d = raw.astype(np.float64) / 16.0
        d[raw <= (self.min_disp - 1) * 16] = np.nan
        return np.asarray(d[:, cols[0] - c0 : cols[1] - c0])

    def reconstruct(self, left: U8, right: U8) -> Shape3D | None:
        """The catheter's shape from a distorted pair, or ``None`` when it is not found or not matched."""
        p = self.params
        rl, rr = remap_pair(self.maps, brightness(left), brightness(right))
        blob = catheter_mask(rl, p.segment)
        if blob is None:
            return None
        cl = trace_centerline(rl, blob, p.segment)
        if cl is None:
            return None
        blob_r = catheter_mask(rr, p.segment)
        if blob_r is None:
            return None
        # Paper II.B: separate the catheter from the vessel model first. Outside a dilated catheter mask both
        # views are flattened to one grey, so the vessel's walls (parallel to the catheter) cannot be matched.
        rl, rr = _isolate(rl, blob.full(), p.isolate_px), _isolate(rr, blob_r.full(), p.isolate_px)
        h, w = rl.shape
        half = p.block_size // 2 + p.window_px + 1
        xs, ys = cl.points_px[:, 0], cl.points_px[:, 1]
        y0, y1 = max(int(ys.min()) - half, 0), min(math.ceil(ys.max()) + half + 1, h)
        x0, x1 = max(int(xs.min()) - half, 0), min(math.ceil(xs.max()) + half + 1, w)
        disp = self.disparity(rl, rr, (y0, y1), (x0, x1))
        # The paper's feature region: the catheter's Canny contour, dilated; only disparities inside it count.
        full = blob.full()[y0:y1, x0:x1]
        region = catheter_contour(full, dilate_px=2) | full
        disp[region == 0] = np.nan
        xi = np.rint(xs).astype(int) - x0
        yi = np.rint(ys).astype(int) - y0
        r = p.window_px
        hh, ww = disp.shape
        vals = np.full(len(xi), np.nan)
        for k, (x, y) in enumerate(zip(xi, yi, strict=True)):
            win = disp[max(y - r, 0) : min(y + r + 1, hh), max(x - r, 0) : min(x + r + 1, ww)]
            good = win[np.isfinite(win)]
            if good.size:
                vals[k] = float(np.median(good))
        # Post-filter along the catheter: a disparity far from its neighbours' running median is a mismatch.
        ok = np.isfinite(vals)
        if ok.sum() < 3:
            return None
        idx = np.nonzero(ok)[0]
        v = vals[idx]
        k = 7
        pad_v = np.concatenate([np.repeat(v[:1], k, 0), v, np.repeat(v[-1:], k, 0)])
        med = np.median(np.lib.stride_tricks.sliding_window_view(pad_v, 2 * k + 1), axis=1)
        good_i = idx[np.abs(v - med) <= p.outlier_px]
        if len(good_i) < 3:
            return None
        pts = triangulate_rectified(self.st, xs[good_i], ys[good_i], vals[good_i])
        s = arclength(cl.points_px)[good_i]
        curve = smooth_centerline(s, pts, np.ones(len(s)), p.bandwidth_px, p.n_points)
        if len(curve) < 2 or not np.all(np.isfinite(curve)):
            return None
        tip = curve[-1]
        return Shape3D(points_mm=curve, tip_mm=(float(tip[0]), float(tip[1]), float(tip[2])))
