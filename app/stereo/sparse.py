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
    centerline; ``n_points``: output polyline size; ``end_row_px``: two tip ends inside both images further
    apart in rows than this are not the same object (the pair is rejected); ``apex_fit_px``, ``tip_tangent_mm``,
    ``tip_search_mm``: the tip is sought on the line through the curve's last ``tip_tangent_mm`` up to
    ``tip_search_mm`` either way and must reproject within ``apex_fit_px`` of both apexes."""

    segment: SegmentParams = field(default_factory=SegmentParams)
    min_weight: float = 0.2
    apex_row_px: float = 4.0
    max_jump_px: float = 2.5
    border_px: float = 2.0
    bandwidth_px: float = 6.0
    n_points: int = 80
    apex_disparity_px: float = 3.0
    end_row_px: float = 12.0
    apex_fit_px: float = 3.0
    tip_tangent_mm: float = 4.0
    tip_search_mm: float = 25.0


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
    inside = (_inside(cl.points_px[-1], st.size, params.border_px), _inside(right_tip, st.size, params.border_px))
    return shape_from_rectified(st, pl, pr, params, tip_visible=all(inside), ends_inside=inside)


def _inside(p: F64, size: tuple[int, int], margin: float) -> bool:
    return bool(margin <= p[0] <= size[0] - 1 - margin and margin <= p[1] <= size[1] - 1 - margin)


def shape_from_rectified(
    st: StereoCalibration,
    pl: F64,
    pr: F64,
    params: SparseParams,
    *,
    tip_visible: bool = True,
    ends_inside: tuple[bool, bool] = (False, False),
) -> Shape3D | None:
    """Match, triangulate and smooth two ordered rectified centerlines (insertion end first).

    ``ends_inside``: whether the left and the right traced tip ends lie inside their images (not on the border).
    When both do, they are the same point and must lie on the same rectified row (within ``params.end_row_px``);
    otherwise the two traces are not the same object (e.g. one view's segmentation took a vessel wall) and
    the pair is rejected (``None``) rather than matched into a shape tens of mm off.

    The tip is fitted to both apexes on the line that continues the matched curve's end (see :func:`_fit_tip`);
    when the apexes do not fit it, they are triangulated directly if they lie on the same row (within
    ``params.apex_row_px``); otherwise it is the end of the smoothed centerline."""
    if all(ends_inside) and abs(pl[-1, 1] - pr[-1, 1]) > params.end_row_px:
        return None
    m = match_rows(pl, pr)
    keep = m.weight >= params.min_weight
    if keep.sum() < 3:
        return None
    keep[keep] = _consistent(m.d[keep], params.max_jump_px)
    if keep.sum() < 3:
        return None
    pts = triangulate_rectified(st, m.x[keep], m.y[keep], m.d[keep])
    s, w = m.s[keep], m.weight[keep]
    tip = np.full(3, np.nan)
    if tip_visible:
        body = smooth_centerline(s, pts, w, params.bandwidth_px, params.n_points)
        if len(body) >= 2 and np.all(np.isfinite(body)):
            tip = _fit_tip(st, body, pl[-1], pr[-1], params)
        if not np.all(np.isfinite(tip)):
            tip = _apex_tip(st, m, keep, pl, pr, params)
    if np.all(np.isfinite(tip)):
        pts = np.vstack([pts, tip])
        s = np.append(s, max(m.s[-1], float(s.max())))
        w = np.append(w, 1.0)
    curve = smooth_centerline(s, pts, w, params.bandwidth_px, params.n_points)
    if len(curve) < 2 or not np.all(np.isfinite(curve)):
        return None
    if np.all(np.isfinite(tip)):
        curve[-1] = tip  # the smoother pulls the end back towards its neighbours; the tip is measured
    tip_t = tuple(float(v) for v in (tip if np.all(np.isfinite(tip)) else curve[-1]))
    return Shape3D(points_mm=curve, tip_mm=(tip_t[0], tip_t[1], tip_t[2]))


def _apex_tip(
    st: StereoCalibration, m: RowMatches, keep: npt.NDArray[np.bool_], pl: F64, pr: F64, params: SparseParams
) -> F64:
    """The two apexes triangulated on their mean row, if they agree with the matched disparities near the tip."""
    d_apex = float(pl[-1, 0] - pr[-1, 0])
    # The apexes' disparity must agree with the matched disparities nearest the tip: two apexes that are not the
    # same point (one view's tip hidden or cut short by the segmentation) triangulate tens to hundreds of mm off.
    near = m.d[keep][-5:]
    if (
        abs(pl[-1, 1] - pr[-1, 1]) <= params.apex_row_px
        and abs(d_apex - float(np.median(near))) <= params.apex_disparity_px
    ):
        return np.asarray(
            triangulate_rectified(st, [pl[-1, 0]], [0.5 * (pl[-1, 1] + pr[-1, 1])], [d_apex])[0], np.float64
        )
    return np.full(3, np.nan)


def _project_rect(st: StereoCalibration, X_left: F64) -> tuple[F64, F64]:
    """Rectified pixels (N, 2) in the left and right views of points (N, 3) in the left camera frame."""
    h = np.hstack([X_left @ st.R1.T, np.ones((len(X_left), 1))])
    a, b = h @ st.P1.T, h @ st.P2.T
    return a[:, :2] / a[:, 2:3], b[:, :2] / b[:, 2:3]


def _fit_tip(st: StereoCalibration, body: F64, apex_l: F64, apex_r: F64, params: SparseParams) -> F64:
    """The tip on the line continuing the matched curve's end, placed to reproject best onto both apexes.

    Triangulating the two apexes directly turns their along-the-tube detection error into disparity wherever
    the tube's end is not perpendicular to the epipolar lines (0.7 px there is ~1.5 mm of depth on a 130 mm
    baseline at 550 mm: the largest part of the tip error on the tuning rigs of bench/stereo_matrix.py). On the
    line the depth comes from the matched centerline and the apexes only say how far along it the tip is.
    ``nan`` when the apexes do not fit the line (within ``params.apex_fit_px`` in both views)."""
    arc = arclength(body[::-1])
    k = int(np.searchsorted(arc, params.tip_tangent_mm))
    k = min(max(k, 1), len(body) - 1)
    end = body[-1]
    direction = end - body[-1 - k]
    n = float(np.linalg.norm(direction))
    if not n > 0:
        return np.full(3, np.nan)
    direction = direction / n
    t = np.arange(-params.tip_search_mm, params.tip_search_mm + 1e-9, 0.05)
    X = end[None, :] + t[:, None] * direction[None, :]
    ql, qr = _project_rect(st, X)
    el = np.linalg.norm(ql - apex_l[None, :], axis=1)
    er = np.linalg.norm(qr - apex_r[None, :], axis=1)
    i = int(np.argmin(el**2 + er**2))
    if el[i] > params.apex_fit_px or er[i] > params.apex_fit_px or i in (0, len(t) - 1):
        return np.full(3, np.nan)
    return np.asarray(X[i], np.float64)
