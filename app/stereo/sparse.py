"""Sparse stereo: match the catheter's centerline along epipolar lines and triangulate it (paper II.B).

The paper reduces correspondence to a 1D search along epipolar lines, which rectification makes image rows
(Fig. 5). Here the search is done on the catheter's centerline only:

1. segment the catheter and trace its sub-pixel centerline in each *distorted* view
   (:mod:`app.stereo.segment`; thresholding is per pixel, so it does not need rectified images);
2. map the centerline points to rectified pixels (``cv2.undistortPoints`` with ``R1, P1`` / ``R2, P2``) — a few
   hundred points instead of remapping two whole images;
3. for each left point, intersect the right centerline with the same row (sub-pixel, linear between samples);
   of several crossings take the one at the most similar relative arc length; a disparity far from its
   neighbours' running median is a mismatch (e.g. where the tip curls back over rows already crossed) and
   is dropped;
4. weight each match by how steeply both curves cross the row (``|sin|`` of the tangent's angle to the
   epipolar line): where the catheter runs along the epipolar lines the crossing is ill-conditioned;
5. triangulate (``Z = f·b/d`` via ``Q``) and smooth (:mod:`app.stereo.centerline`). The tip is triangulated
   from the two traced end points (the apex is a point feature in both views).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from app.interfaces import Shape3D
from app.stereo.centerline import arclength, smooth_centerline
from app.stereo.model import StereoCalibration
from app.stereo.segment import Centerline2D, SegmentParams, catheter_mask, trace_centerline
from app.stereo.stereo_calibration import rectify_points
from app.stereo.triangulate import triangulate_rectified

__all__ = ["RowMatches", "SparseParams", "match_rows", "sparse_reconstruct", "trace_view"]

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class SparseParams:
    """``min_weight``: matches crossing the rows at less than asin(min_weight) are dropped; ``max_jump_px``: a
    disparity this far from its neighbours' running median is a mismatch; ``apex_row_px``: the
    two apexes must be this close in rows to be triangulated as the tip; ``border_px``: an apex this close to the
    image border is where the catheter leaves the view; ``apex_disparity_px``: the apexes' disparity must be
    this close to the matched disparities nearest the tip; ``bandwidth_px``: smoothing kernel along the left
    centerline; ``n_points``: output polyline size."""

    segment: SegmentParams = field(default_factory=SegmentParams)
    min_weight: float = 0.2
    apex_row_px: float = 4.0
    max_jump_px: float = 2.5
    border_px: float = 2.0
    bandwidth_px: float = 6.0
    n_points: int = 80
    apex_disparity_px: float = 3.0


@dataclass(frozen=True, slots=True, eq=False)
class RowMatches:
    """Matched centerline samples: rectified left ``x, y``, disparity ``d``, weight, left arc length ``s``."""

    x: F64
    y: F64
    d: F64
    weight: F64
    s: F64


def trace_view(image: U8, params: SegmentParams) -> Centerline2D | None:
    """Segment and trace the catheter in one distorted view (``None`` if not visible)."""
    blob = catheter_mask(image, params)
    if blob is None:
        return None
    return trace_centerline(image, blob, params)


def _unit_tangents(p: F64) -> F64:
    t = np.gradient(p, axis=0)
    return np.asarray(t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12), np.float64)


def match_rows(left: F64, right: F64) -> RowMatches:
    """Match rectified left centerline points (N, 2) to crossings of the right polyline (M, 2) with each row."""
    sl = arclength(left)
    sr = arclength(right)
    fl = sl / max(sl[-1], 1e-9)
    fr = sr / max(sr[-1], 1e-9)
    y = left[:, 1][:, None]
    y0, y1 = right[:-1, 1][None, :], right[1:, 1][None, :]
    dy = y1 - y0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (y - y0) / dy
    ok = (t >= 0.0) & (t <= 1.0) & (np.abs(dy) > 1e-9)
    xr = right[:-1, 0][None, :] + t * (right[1:, 0] - right[:-1, 0])[None, :]
    fcross = fr[:-1][None, :] + t * (fr[1:] - fr[:-1])[None, :]
    cost = np.where(ok, np.abs(fcross - fl[:, None]), np.inf)
    j = np.argmin(cost, axis=1)
    rows = np.arange(len(left))
    found = np.isfinite(cost[rows, j]) & (cost[rows, j] < 0.25)
    tl = _unit_tangents(left)
    tr = _unit_tangents(right)
    tr_seg = tr[:-1][j] * (1 - np.clip(t[rows, j], 0, 1))[:, None] + tr[1:][j] * np.clip(t[rows, j], 0, 1)[:, None]
    tr_seg /= np.maximum(np.linalg.norm(tr_seg, axis=1, keepdims=True), 1e-12)
    weight = np.minimum(np.abs(tl[:, 1]), np.abs(tr_seg[:, 1]))
    weight[~found] = 0.0
    d = np.where(found, left[:, 0] - np.where(found, xr[rows, j], 0.0), np.nan)
    return RowMatches(x=left[:, 0].copy(), y=left[:, 1].copy(), d=d, weight=weight, s=sl)


def _consistent(d: F64, max_jump_px: float, half: int = 7) -> npt.NDArray[np.bool_]:
    """Disparities (ordered along the catheter) within ``max_jump_px`` of their neighbours' running median."""
    if len(d) < 3:
        return np.ones(len(d), bool)
    # NaN padding: at the ends the window shrinks instead of repeating the (possibly wrong) last value.
    pad = np.concatenate([np.full(half, np.nan), d, np.full(half, np.nan)])
    med = np.nanmedian(np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1), axis=1)
    return np.asarray(np.abs(d - med) <= max_jump_px, bool)


def _orient(left: F64, right: F64) -> F64:
    """Reverse the right polyline when its ends match the left's ends the other way round (by row)."""
    same = abs(left[0, 1] - right[0, 1]) + abs(left[-1, 1] - right[-1, 1])
    swap = abs(left[0, 1] - right[-1, 1]) + abs(left[-1, 1] - right[0, 1])
    return right[::-1].copy() if swap < same else right


def sparse_reconstruct(
    st: StereoCalibration, left: U8, right: U8, params: SparseParams = SparseParams()
) -> Shape3D | None:
    """The catheter's 3D centerline and tip (left camera frame, mm) from a distorted image pair, or ``None``
    when the catheter is not found in both views or too little of it can be matched."""
    cl = trace_view(left, params.segment)
    if cl is None:
        return None
    cr = trace_view(right, params.segment)
    if cr is None:
        return None
    pl = rectify_points(st, "left", cl.points_px)
    pr_raw = rectify_points(st, "right", cr.points_px)
    pr = _orient(pl, pr_raw)
    right_tip = cr.points_px[0] if pr is not pr_raw else cr.points_px[-1]
    # An apex on the image border is where the catheter leaves the view, not its tip.
    tip_visible = _inside(cl.points_px[-1], st.size, params.border_px) and _inside(right_tip, st.size, params.border_px)
    return shape_from_rectified(st, pl, pr, params, tip_visible=tip_visible)


def _inside(p: F64, size: tuple[int, int], margin: float) -> bool:
    return bool(margin <= p[0] <= size[0] - 1 - margin and margin <= p[1] <= size[1] - 1 - margin)


def shape_from_rectified(
    st: StereoCalibration, pl: F64, pr: F64, params: SparseParams, *, tip_visible: bool = True
) -> Shape3D | None:
    """Match, triangulate and smooth two ordered rectified centerlines (insertion end first).

    The tip is triangulated from the two apexes when both are visible and lie on the same row (within
    ``params.apex_row_px``); otherwise it is the end of the smoothed centerline."""
    m = match_rows(pl, pr)
    keep = m.weight >= params.min_weight
    if keep.sum() < 3:
        return None
    keep[keep] = _consistent(m.d[keep], params.max_jump_px)
    if keep.sum() < 3:
        return None
    pts = triangulate_rectified(st, m.x[keep], m.y[keep], m.d[keep])
    s, w = m.s[keep], m.weight[keep]
    # Tip: the two traced apexes, on the mean row (their row difference is the end-detection noise).
    tip = np.full(3, np.nan)
    d_apex = float(pl[-1, 0] - pr[-1, 0])
    # The apexes' disparity must agree with the matched disparities nearest the tip: two apexes that are not the
    # same point (one view's tip hidden or cut short by the segmentation) triangulate tens to hundreds of mm off
    # (bench/stereo.py random rigs: the biggest part of the unseen rig's tip error); then the curve's end is
    # the tip.
    near = m.d[keep][-5:]
    if (
        tip_visible
        and abs(pl[-1, 1] - pr[-1, 1]) <= params.apex_row_px
        and abs(d_apex - float(np.median(near))) <= params.apex_disparity_px
    ):
        tip = triangulate_rectified(st, [pl[-1, 0]], [0.5 * (pl[-1, 1] + pr[-1, 1])], [d_apex])[0]
    if np.all(np.isfinite(tip)):
        pts = np.vstack([pts, tip])
        s = np.append(s, m.s[-1])
        w = np.append(w, 1.0)
    curve = smooth_centerline(s, pts, w, params.bandwidth_px, params.n_points)
    if len(curve) < 2 or not np.all(np.isfinite(curve)):
        return None
    tip_t = tuple(float(v) for v in (tip if np.all(np.isfinite(tip)) else curve[-1]))
    return Shape3D(points_mm=curve, tip_mm=(tip_t[0], tip_t[1], tip_t[2]))
