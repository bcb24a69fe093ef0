"""The paper's real-time 2D catheter-tip tracker (II.A, Fig. 3), assembled from its stages.

Per frame: the frame queue takes the frame (:mod:`app.vision.frame_queue`); the search window is the
neighbourhood of the previous valid tip (:func:`app.vision.time_gradient.search_window`); the pre-process
filters run on that window of the current frame and of a queued earlier frame (:mod:`app.vision.preprocess`);
the tip is found by appearance in the current window (:func:`app.vision.motion.locate_tip`) — so a still tip is
still reported where it is; the time gradient of the two windows (:func:`app.vision.time_gradient.time_gradient`)
goes through the post-gradient filters (:mod:`app.vision.postfilter`) into the motion flag, and the tip history
into the speed along the catheter axis (:class:`app.vision.motion.MotionEstimator`).

When no catheter is near the prediction the tip is reported lost (``tip_px=None``), the window doubles each
frame, and once it covers the whole ROI the tip is re-acquired from it (:mod:`app.vision.acquire`), which is also
how the very first tip is found (or from ``first_tip`` when given). A tip whose tube runs out of the ROI is lost
until it comes back. A fix that moved away from the tip last confirmed is taken only if the image changed on the
way there (:mod:`app.vision.change`): a tube-end fit running on along a still vessel wall is not a moving tip.

Appearance-adaptive: no catheter colour is assumed. The acquisition finds the catheter at whatever contrast it
has (:func:`app.vision.acquire.find_catheter`) and measures that contrast and the image noise; every fix then
re-measures the tube's contrast behind the tip (:attr:`app.vision.motion.TipFix.peak`) and the binary threshold
follows it (``PreprocessSettings.contrast_fraction`` of a running mean, never under the noise), so a grey tube
on a bright phantom, a lighting change or a catheter that darkens as it fills are followed. A fixed
``PreprocessSettings.threshold`` remains as an expert override. While nothing is found, :attr:`diagnosis` says
why (the contrast seen, the noise, what to try).

Shake-proof: before the time gradient the view's own shift since the previous frame is measured on the phantom
around the search window (:mod:`app.vision.stabilize`) and removed — the earlier window is re-sampled onto the
current one and the tip history that gives the velocity is kept in a stabilised frame — so a camera vibrating by
a pixel is neither motion nor a moving tip. The measurement's Gauss-Newton runs compiled over all patches at once
(:func:`app.vision.fastpath.refine_shift`), each frame's smoothed patches are kept for the next frame, and once
the view has stood still for ``StabilizeSettings.still_after`` frames only every ``still_every``-th frame is
checked (its cost: ``bench/tracking.py``, still and shaking camera).

Use::

    tracker = PaperTracker()                       # whole frame as ROI, automatic first tip
    obs = tracker.track(image, frame.t_capture_ns)  # one call per frame, capture order

or, live, ``tracker.push(image, t)`` from the capture side and ``tracker.process(now_ns)`` from the processing
side: the queue keeps only the newest frame and ``tracker.queue.dropped``/``behind`` say when it fell behind.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError
from app.interfaces import TipObservation
from app.vision.acquire import DARKNESS_NOISE_FULL, AcquireFailure, AcquireSettings, find_catheter
from app.vision.change import change_profile, front, reaches, segment_window
from app.vision.frame_queue import FrameQueue, QueuedFrame
from app.vision.motion import MotionEstimator, MotionSettings, TipFix, TipSettings, locate_tip
from app.vision.postfilter import GradientSummary, PostfilterSettings, postfilter
from app.vision.preprocess import Preprocessed, PreprocessSettings, Roi, Window, check_image, crop_grey, preprocess
from app.vision.stabilize import PatchCache, StabilizeSettings, anchor_patches, view_shift
from app.vision.time_gradient import GradientSettings, search_window, time_gradient

__all__ = ["PaperTracker", "TrackerSettings"]

Image = npt.NDArray[np.uint8]
_Found = tuple[TipFix | None, Window, Preprocessed | None]


@dataclass(frozen=True, slots=True)
class TrackerSettings:
    """All tracker parameters; every stage's defaults are documented on its settings class and in
    docs/tracking.md (chosen by measuring on the simulator, bench/tracking.py).

    ``history_len``: processed frames the queue keeps for the gradients. ``max_age_ns``: a frame older than this
    when processed marks the queue ``behind`` (live use). ``first_tip_half_px``: search half-size around a
    user-given first tip. ``max_jump_margin_px``/``coast_frames``: a fix farther from the prediction than
    ``gradient.max_speed_px_s`` allows in one frame interval plus this margin is not followed; the last tip is
    held for up to ``coast_frames`` frames (then the new fix is taken: the catheter really is there). Off by
    default: on the simulator the tip really jumps when it snaps into a branch, and holding it cost up to 10 px,
    while bubbles are already kept out by the tube-shape test of :func:`app.vision.motion.locate_tip`.
    ``stabilize``: global motion compensation (:mod:`app.vision.stabilize`). ``contrast_memory``: weight of the
    previous contrast estimate in the running mean the adaptive threshold follows (per fix; each fix may move it
    by at most -30 / +40 %). ``contrast_gate``: a fix whose tube is fainter than this fraction of the catheter's
    learned contrast is not the catheter (a vessel wall): the tip counts as not found there.
    ``clutter_percentile``/``clutter_exclude_px``: the darkness of the structures beside the catheter is this
    percentile of the window outside the catheter's component dilated by this many px (0 = not measured); the
    adaptive threshold keeps above it (:meth:`app.vision.preprocess.PreprocessSettings.adaptive_threshold`).
    ``wall_ratio``: when that darkness is at least this fraction of the catheter's contrast (a faint catheter: walls
    at 73-88 % of it; 17-22 % on the default look, ~50-60 % for grey 30 %) the tube-end fit is wall-aware
    (:func:`app.vision.motion.locate_tip` ``walls``), until it falls under ``wall_ratio_off`` (hysteresis: the two
    fits of a still tip differ by up to ~0.5 px, and switching between them each frame near the ratio read as
    motion; a synthetic tube beside a wall at 60 % of its darkness: 5 of 15 still frames flagged, none with it).
    ``hold_frames``: while tracking, a tube that runs out of the search window (``follow_out``: a vessel wall the
    tip touches, as dark as a faint catheter) is ambiguous, not gone: for up to this many frames in a row the
    tip is reported where it was predicted (last tip + velocity x time, the motion flag as last reported) and
    the next frame searches around that prediction; after them the tip is lost as before. Found on the
    evaluation seed 401 of the faint 20 % row (one lost frame, 2026-12-24), so the matrix moved to seeds 501-503.
    ``verify_px``: a fix farther than this from the tip last confirmed (the anchor) is taken only if the image
    changed all the way to it since the anchor's frame (:func:`app.vision.change.reaches`: at least
    ``verify_share`` of the points in the last 3 px of the way changed by ``verify_change`` x the catheter's
    contrast, and by ``verify_sigmas`` x the difference's noise); it then becomes the anchor. Otherwise the tube's
    end ran on along something that stood still (a vessel wall the tip touches, as dark as a faint catheter): the
    tip is reported, still, as far as the change reaches (:func:`app.vision.change.front`; the anchor if nothing
    changed), which becomes the anchor (0 = off). Found on seed 503 of the faint 20 % row (2026-12-25): a still
    tip at a wall junction, the fix ran 90 px up the wall in six frames and the tracker followed the wall for the
    rest of the run.
    """

    preprocess: PreprocessSettings = field(default_factory=PreprocessSettings)
    gradient: GradientSettings = field(default_factory=GradientSettings)
    postfilter: PostfilterSettings = field(default_factory=PostfilterSettings)
    tip: TipSettings = field(default_factory=TipSettings)
    motion: MotionSettings = field(default_factory=MotionSettings)
    acquire: AcquireSettings = field(default_factory=AcquireSettings)
    history_len: int = 3
    max_age_ns: int | None = 100_000_000
    first_tip_half_px: int = 40
    max_jump_margin_px: float = 3.0
    coast_frames: int = 0
    stabilize: StabilizeSettings = field(default_factory=StabilizeSettings)
    contrast_memory: float = 0.8
    contrast_gate: float = 0.55
    clutter_percentile: float = 99.0
    follow_out: bool = True
    clutter_exclude_px: int = 3
    wall_ratio: float = 0.6
    wall_ratio_off: float = 0.5
    hold_frames: int = 2
    verify_px: float = 4.0
    verify_share: float = 0.5
    verify_change: float = 0.4
    verify_sigmas: float = 4.0


class PaperTracker:
    """Implements :class:`app.interfaces.Tracker`. ``roi``: the phantom's rectangle (default: whole frame);
    ``roi_mask``: optional free-form mask (uint8, frame size, non-zero inside); ``first_tip``: optional first tip
    guess (px), otherwise found automatically; ``mm_per_px``: image scale at the phantom (fills ``speed_mm_s``;
    overrides ``settings.motion.mm_per_px``)."""

    def __init__(
        self,
        settings: TrackerSettings | None = None,
        roi: Roi | None = None,
        roi_mask: Image | None = None,
        first_tip: tuple[float, float] | None = None,
        mm_per_px: float | None = None,
    ) -> None:
        s = settings or TrackerSettings()
        if mm_per_px is not None:
            s = replace(s, motion=replace(s.motion, mm_per_px=mm_per_px))
        self.settings = s
        self._roi_arg = roi
        self._roi_mask = roi_mask
        self._first_tip = first_tip
        s = self.settings
        self.queue = FrameQueue(history_len=max(2, s.history_len, s.gradient.span + 1), max_age_ns=s.max_age_ns)
        self._motion = MotionEstimator(s.motion)
        self.reset()

    # -- state -------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything (a new stream): the next frame is acquired from scratch."""
        self.queue.clear()
        self._motion.reset()
        self._shape: tuple[int, ...] | None = None
        self._roi: Roi | None = None
        self._tip: tuple[float, float] | None = None
        self._axis: tuple[float, float] | None = None
        self._velocity: tuple[float, float] = (0.0, 0.0)
        self._last_t: int | None = None
        self._lost = 0
        self._have_tip = False
        self.frames = 0
        self.last_window: Window | None = None
        self.last_gradient: GradientSummary | None = None
        self._pres: dict[int, Preprocessed] = {}
        self._entry: tuple[float, float] | None = None
        self._coast = 0
        self._hold = 0  # frames in a row reported at the prediction (a tube that ran out of the window)
        self._ran_out = False  # the last search ended on a tube running out of the window while tracking
        self._last_moving = False
        self._contrast: float | None = None  # the catheter's darkness against its local background, grey levels
        self._noise = 0.0  # the darkness image's noise sigma (full resolution)
        self._clutter = 0.0  # how dark the other structures near the catheter are (vessel walls), grey levels
        self._wall_fit = False  # the wall-aware end fit is on (TrackerSettings.wall_ratio)
        self._drift = (0.0, 0.0)  # the view's accumulated shift (camera shake), px
        self.last_shift: tuple[float, float] = (0.0, 0.0)
        self._anchors: list[tuple[int, int]] | None = None  # patches the view's shift is measured on
        self._anchors_at = 0
        self._still = 0  # frames since the view's shift was last measured non-zero
        self._measured: tuple[int, Image] | None = None  # the last frame the view's shift was measured on
        self._patches = PatchCache()  # smoothed patches of the last two frames (the view-shift measurement's)
        self._grad_window: Window | None = None
        # the tip last confirmed (stabilised frame: minus the view's drift then), the frame it was confirmed in
        self._anchor: tuple[float, float] | None = None
        self._anchor_image: Image | None = None
        self._anchor_drift = (0.0, 0.0)
        self.unconfirmed = 0  # fixes not taken because nothing changed along their move (TrackerSettings.verify_px)
        self.diagnosis: str | None = None

    @property
    def threshold(self) -> int:
        """The binary threshold in use (grey levels darker than the local background)."""
        p = self.settings.preprocess
        if p.threshold is not None:
            return p.threshold
        if self._contrast is None:
            return p.fallback_threshold
        return p.adaptive_threshold(self._contrast, self._noise, self._clutter)

    @property
    def contrast(self) -> float | None:
        """The catheter's measured contrast (grey levels darker than its local background), None before it."""
        return self._contrast

    @property
    def roi(self) -> Roi | None:
        return self._roi

    # -- Tracker protocol --------------------------------------------------------------------------------------
    def track(self, image: Image, t_capture_ns: int) -> TipObservation:
        """Process one frame (capture order) and return what the tracker says about it."""
        self.push(image, t_capture_ns)
        obs = self.process(None)
        assert obs is not None
        return obs

    def push(self, image: Image, t_capture_ns: int) -> None:
        """Hand in a frame (capture side). Validates it; the newest pending frame wins."""
        img = check_image(image)
        if self._shape is None:
            self._start(img)
        elif img.shape != self._shape:
            raise TrackingError(
                f"frame {self.frames + self.queue.pending} has shape {img.shape}, but this stream started with "
                f"{self._shape}; call reset() before changing the image size"
            )
        self.queue.push(img, int(t_capture_ns))

    def process(self, now_ns: int | None) -> TipObservation | None:
        """Process the newest pending frame (``None`` if none is pending)."""
        qf = self.queue.take(now_ns)
        if qf is None:
            return None
        self.frames += 1
        return self._step(qf)

    # -- internals ---------------------------------------------------------------------------------------------
    def _start(self, img: Image) -> None:
        h, w = img.shape[:2]
        self._shape = img.shape
        self._roi = (self._roi_arg or Roi(0, 0, w, h)).clip(w, h)
        if self._roi_mask is not None and self._roi_mask.shape[:2] != (h, w):
            raise TrackingError(f"ROI mask has shape {self._roi_mask.shape[:2]}, frames are {(h, w)}")

    def _lose(self, t: int) -> TipObservation:
        self._lost += 1
        self._velocity = (0.0, 0.0)
        self._motion.reset()
        self._last_t = t
        return TipObservation(tip_px=None, speed_px_s=0.0, moving=False, lost_frames=self._lost)

    def _step(self, qf: QueuedFrame) -> TipObservation:
        s = self.settings
        roi = self._roi
        assert roi is not None
        t = qf.t_capture_ns
        dt = (t - self._last_t) * 1e-9 if self._last_t is not None else 0.0
        acquired = not self._have_tip  # a fix from nothing earlier: there is no anchor to confirm it against
        if not self._have_tip:
            fix, window, pre = self._initial_fix(qf.image, roi)
        else:
            assert self._tip is not None
            window, covers = search_window(self._tip, self._velocity, dt, self._lost, roi, s.gradient)
            if covers:
                acquired = True
                fix, window, pre = self._acquire_fix(qf.image, roi)
            else:
                pred = (self._tip[0] + self._velocity[0] * dt, self._tip[1] + self._velocity[1] * dt)
                fix, window, pre = self._fix_in(qf.image, window, pred, self._axis, roi)
        if fix is None or pre is None:
            self.last_window = window
            if self._ran_out and self._hold < s.hold_frames and self._tip is not None:
                # ambiguous, not gone: report the prediction; _last_t stays, so the next search extrapolates on
                self._hold += 1
                pred = (self._tip[0] + self._velocity[0] * dt, self._tip[1] + self._velocity[1] * dt)
                return TipObservation(tip_px=pred, speed_px_s=0.0, moving=self._last_moving, lost_frames=0)
            self._hold = 0
            return self._lose(t)
        self._hold = 0

        grad = self._gradient(qf, pre, window)
        if self._tracking_jump(fix, dt):
            # a jump no catheter can make in one frame (a bubble or glint touching the tip pulls the tube's end
            # onto itself): hold the last tip for a few frames instead of following it
            self._coast += 1
            self._last_t = t
            self.last_window, self.last_gradient = window, grad
            assert self._tip is not None
            moving = grad is not None and grad.area >= s.motion.min_area_px
            return TipObservation(tip_px=self._tip, speed_px_s=0.0, moving=moving, lost_frames=0)
        self._coast = 0
        if self._lost:
            self._motion.reset()
        if acquired or self._anchor is None:
            self._set_anchor(fix.tip, qf.image)
        elif (held := self._confirmed(fix, qf.image)) is not None:
            # the tube's end moved but the image did not change all the way: it ran on along something still (a
            # wall); the tip is as far as the change reaches
            self.unconfirmed += 1
            self._tip, self._velocity, self._last_t, self._lost = held, (0.0, 0.0), t, 0
            self.last_window, self.last_gradient = window, grad
            moving = grad is not None and grad.area >= s.motion.min_area_px
            return TipObservation(tip_px=self._tip, speed_px_s=0.0, moving=moving, lost_frames=0)
        if grad is not None and s.motion.near_tip_px > 0:
            grad = replace(grad, tip_area=_area_near(grad, self._grad_window, fix.tip, s.motion))
        self._learn_contrast(fix)
        self._learn_clutter(fix, pre)
        self.diagnosis = None
        dx, dy = self._drift  # the velocity in the stabilised frame: camera shake is not tip motion
        est = self._motion.update(t, replace(fix, tip=(fix.tip[0] - dx, fix.tip[1] - dy)), grad)
        self._tip, self._axis, self._velocity = fix.tip, fix.axis, est.velocity_px_s
        self._have_tip = True
        self._lost = 0
        self._last_t = t
        self.last_window, self.last_gradient = window, grad
        self._last_moving = est.moving
        return TipObservation(
            tip_px=fix.tip,
            speed_px_s=est.speed_px_s,
            moving=est.moving,
            velocity_px_s=est.velocity_px_s,
            speed_mm_s=est.speed_mm_s,
            lost_frames=0,
        )

    def _anchor_now(self) -> tuple[float, float]:
        assert self._anchor is not None
        return self._anchor[0] + self._drift[0], self._anchor[1] + self._drift[1]

    def _set_anchor(self, tip: tuple[float, float], image: Image) -> None:
        self._anchor = (tip[0] - self._drift[0], tip[1] - self._drift[1])
        self._anchor_image = image  # by reference, as the frame queue keeps its frames (app.vision.frame_queue)
        self._anchor_drift = self._drift

    def _confirmed(self, fix: TipFix, image: Image) -> tuple[float, float] | None:
        """None when ``fix`` is near the anchor or the image changed all the way from it to ``fix`` (then ``fix``
        is the new anchor); otherwise how far along the way the change reaches (the new anchor, where the tip is
        reported)."""
        s = self.settings
        a = self._anchor_now()
        if s.verify_px <= 0 or self._contrast is None or self._roi is None or self._anchor_image is None:
            return None
        if (fix.tip[0] - a[0]) ** 2 + (fix.tip[1] - a[1]) ** 2 <= s.verify_px**2:
            return None
        window = segment_window(a, fix.tip, 2, Window.of_roi(self._roi))
        thr = self.threshold
        now = preprocess(image, window, s.preprocess, self._roi_mask, thr).dark
        shift = (self._drift[0] - self._anchor_drift[0], self._drift[1] - self._anchor_drift[1])
        if abs(shift[0]) < 0.05 and abs(shift[1]) < 0.05:
            before = preprocess(self._anchor_image, window, s.preprocess, self._roi_mask, thr).dark
        else:
            before = self._aligned(self._anchor_image, window, shift, thr).dark
        level = max(s.verify_change * self._contrast, s.verify_sigmas * np.sqrt(2.0) * self._noise)
        dist, changed = change_profile(now, before, window, a, fix.tip, level)
        if reaches(dist, changed, s.verify_share):
            self._set_anchor(fix.tip, image)
            return None
        r = front(dist, changed) - 1.0  # the 3x3 neighbourhood a change is looked for in reaches 1 px farther
        if r > 0:
            d = float(np.hypot(fix.tip[0] - a[0], fix.tip[1] - a[1]))
            self._set_anchor((a[0] + r / d * (fix.tip[0] - a[0]), a[1] + r / d * (fix.tip[1] - a[1])), image)
        return self._anchor_now()

    def _walls(self) -> bool:
        """The walls beside the catheter are nearly as dark as it (``wall_ratio``, then until under
        ``wall_ratio_off``): the wall-aware end fit."""
        c = self._contrast
        s = self.settings
        if c is None or c <= 0 or self._clutter <= 0:
            self._wall_fit = False
        else:
            self._wall_fit = self._clutter >= (s.wall_ratio_off if self._wall_fit else s.wall_ratio) * c
        return self._wall_fit

    def _learn_contrast(self, fix: TipFix) -> None:
        if fix.peak <= 0:
            return
        a = self.settings.contrast_memory
        if self._contrast is None:
            self._contrast = fix.peak
            return
        # follow lighting changes, but at a bounded rate: one odd fix (the tube against a wall, a glint) cannot
        # drag the threshold down to where the fainter walls come in
        peak = min(max(fix.peak, 0.7 * self._contrast), 1.4 * self._contrast)
        self._contrast = a * self._contrast + (1 - a) * peak

    def _learn_clutter(self, fix: TipFix, pre: Preprocessed) -> None:
        """Measure how dark the structures beside the catheter are: the darkness of the window outside the
        catheter's own component (dilated), a high percentile (the walls are a small part of the window). A
        running mean as the contrast's; the adaptive threshold stays above it (:meth:`adaptive_threshold`)."""
        s = self.settings
        if s.clutter_percentile <= 0 or s.preprocess.threshold is not None:
            return
        w = pre.window
        ex, ey = round(fix.end[0]) - w.x0, round(fix.end[1]) - w.y0
        if not (0 <= ey < w.height and 0 <= ex < w.width) or not pre.binary[ey, ex]:
            return
        _, labels = cv2.connectedComponents(pre.binary, connectivity=8)
        tube = (labels == labels[ey, ex]).astype(np.uint8)
        r = s.clutter_exclude_px
        tube = cv2.dilate(tube, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        other = pre.dark[tube == 0]
        if other.size < 50:
            return
        k = min(other.size - 1, int(other.size * s.clutter_percentile / 100.0))
        level = float(np.partition(other, k)[k])
        a = s.contrast_memory
        self._clutter = level if self._clutter <= 0 else a * self._clutter + (1 - a) * level

    def _tracking_jump(self, fix: TipFix, dt: float) -> bool:
        """True when ``fix`` lies farther from the prediction than the tip can move in ``dt`` (while tracking,
        for at most ``coast_frames`` frames in a row)."""
        s = self.settings
        if self._tip is None or self._lost or not self._have_tip or self._coast >= s.coast_frames:
            return False
        px = self._tip[0] + self._velocity[0] * dt
        py = self._tip[1] + self._velocity[1] * dt
        step = s.gradient.max_speed_px_s * max(dt, 0.0) + s.max_jump_margin_px
        return (fix.tip[0] - px) ** 2 + (fix.tip[1] - py) ** 2 > step * step

    def _initial_fix(self, image: Image, roi: Roi) -> _Found:
        if self._first_tip is not None and self.frames == 1:
            half = self.settings.first_tip_half_px
            window = Window.around(self._first_tip[0], self._first_tip[1], half, roi)
            found = self._fix_in(image, window, self._first_tip, None, roi)
            if found[0] is not None:
                return found
        return self._acquire_fix(image, roi)

    def _acquire_fix(self, image: Image, roi: Roi) -> _Found:
        acq = find_catheter(
            image, roi, self.settings.acquire, self._roi_mask, entry_hint=self._entry, expect_contrast=self._contrast
        )
        if isinstance(acq, AcquireFailure):
            self.diagnosis = acq.message
            return None, Window.of_roi(roi), None
        # the contrast found at half resolution (a thin tube averages lighter there) and the darkness noise the
        # sensor noise gives at full resolution: the start of the adaptive threshold, refined by the first fix
        self._noise = DARKNESS_NOISE_FULL * acq.noise_sigma
        if self._contrast is None or self.settings.preprocess.threshold is None:
            self._contrast = acq.contrast
        if self._entry is None and acq.entry is not None:
            self._entry = acq.entry  # the insertion end does not move: it disambiguates later re-acquisitions
        half = self.settings.gradient.base_half_px
        window = Window.around(acq.tip[0], acq.tip[1], half, roi)
        return self._fix_in(image, window, acq.tip, acq.axis, roi)

    def _fix_in(
        self,
        image: Image,
        window: Window,
        predicted: tuple[float, float],
        axis: tuple[float, float] | None,
        roi: Roi,
    ) -> _Found:
        """Locate the tip in ``window``; widen it while the tube runs out of it (not out of the ROI)."""
        s = self.settings
        self._ran_out = False
        for _ in range(4):
            pre = preprocess(image, window, s.preprocess, self._roi_mask, self.threshold)
            gate = s.tip.gate_px * s.gradient.grow ** min(self._lost, 8)  # widens with the search while lost
            fix = locate_tip(pre, predicted, axis, s.tip, gate_px=gate, walls=self._walls())
            if fix is None:
                if self._have_tip or self._first_tip is not None:
                    c = f"{self._contrast:.0f}" if self._contrast is not None else "unknown"
                    self.diagnosis = (
                        f"catheter not found near its predicted tip ({predicted[0]:.0f}, {predicted[1]:.0f}) px at "
                        f"threshold {self.threshold} (its contrast was {c} grey levels against its background, "
                        f"noise sigma {self._noise:.1f}); the search is widening. If it never comes back: check the "
                        f"--roi, give --first-tip, or (expert) set a fixed threshold below the catheter's contrast"
                    )
                return None, window, None
            if self._contrast is not None and self._have_tip and fix.peak < s.contrast_gate * self._contrast:
                # much fainter than the catheter has been: a vessel wall or a shadow, not the catheter
                fix = None
                return None, window, None
            side = _exit_side(fix, window, s.tip.border_px)
            if side is None:
                return fix, window, pre
            if _roi_side(window, roi, side):
                return None, window, None  # the tube leaves the ROI there: the tip is outside it
            if s.follow_out and self._have_tip and not self._lost:
                # tracking: the tip cannot have left a window that covers its largest move; a tube that runs out
                # of it is a vessel wall or the catheter's own body, which would lead the tracker away
                self._ran_out = True
                return None, window, None
            half = max(window.width, window.height)
            window = Window.around(fix.end[0], fix.end[1], half, roi)
            predicted, axis = fix.end, fix.axis
        return None, window, None

    def _gradient(self, qf: QueuedFrame, now: Preprocessed, window: Window) -> GradientSummary | None:
        s = self.settings
        self._pres[qf.index] = now
        for k in [k for k in self._pres if k <= qf.index - self.queue.history_len]:
            del self._pres[k]
        prev = self.queue.previous(s.gradient.span)
        if prev is None or prev.index == qf.index:
            return None
        shift = (0.0, 0.0)
        if s.stabilize.enabled and self._roi is not None:
            if self._anchors is None or qf.index - self._anchors_at >= s.stabilize.anchor_every:
                self._anchors = anchor_patches(prev.image, self._roi, s.stabilize)
                self._anchors_at = qf.index
            st = s.stabilize
            measure = True
            if st.still_after > 0 and self._still >= st.still_after:
                # the view has stood still for a while: only every ``still_every``-th frame is checked, against
                # the last frame measured (its patches are kept, so the check smooths only this frame's), on the
                # patches around the window and the anchors; a move found there is measured properly below
                self._still += 1
                measure = False
                last = self._measured
                if self._still % st.still_every == 0 and last is not None and last[0] != prev.index:
                    check = replace(st, use_window=False)
                    moved = view_shift(
                        qf.image, last[1], now.window, self._roi, check, None, self._anchors, self._patches,
                        (qf.index, last[0]),
                    )  # fmt: skip
                    self._measured = (qf.index, qf.image)
                    measure = moved != (0.0, 0.0)
                elif self._still % st.still_every == 0:
                    measure = True
            if measure:
                shift = view_shift(
                    qf.image, prev.image, now.window, self._roi, st, now.binary, self._anchors,
                    self._patches, (qf.index, prev.index),
                )  # fmt: skip
                self._still = self._still + 1 if shift == (0.0, 0.0) else 0
                self._measured = (qf.index, qf.image)
            if s.gradient.span == 1:
                self._drift = (self._drift[0] + shift[0], self._drift[1] + shift[1])
        self.last_shift = shift
        thr = self.threshold
        cached = self._pres.get(prev.index)
        common = cached.window.intersect(now.window) if cached is not None else None
        still = abs(shift[0]) < 0.05 and abs(shift[1]) < 0.05
        if still and cached is not None and common is not None and common.width >= 8 and common.height >= 8:
            # the earlier frame was pre-processed on an overlapping window already: reuse it (exact)
            now, before = now.crop(common), cached.crop(common)
            before = replace(before, binary=(before.dark > thr).view(np.uint8))  # the threshold may have moved
        elif still:
            before = preprocess(prev.image, now.window, s.preprocess, self._roi_mask, thr)
        else:
            before = self._aligned(prev.image, now.window, shift, thr)
        g = time_gradient(now.dark, before.dark)
        self._grad_window = now.window
        return postfilter(g, now.binary, before.binary, s.postfilter)

    def _aligned(self, image: Image, window: Window, shift: tuple[float, float], thr: int) -> Preprocessed:
        """Pre-process ``window`` of an earlier frame re-sampled by the view's ``shift`` (so it lines up with the
        current frame): ``aligned(x) = image(x - shift)``."""
        s = self.settings.preprocess
        h, w = image.shape[:2]
        m = s.background_ksize // 2 + s.blur_ksize // 2 + int(np.ceil(max(abs(shift[0]), abs(shift[1])))) + 2
        x0, y0 = max(0, window.x0 - m), max(0, window.y0 - m)
        x1, y1 = min(w, window.x1 + m), min(h, window.y1 + m)
        grey = crop_grey(image, x0, y0, x1, y1)
        mat = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]])
        moved = np.asarray(
            cv2.warpAffine(grey, mat, (x1 - x0, y1 - y0), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE),
            dtype=np.uint8,
        )
        local = Window(window.x0 - x0, window.y0 - y0, window.x1 - x0, window.y1 - y0)
        mask = None if self._roi_mask is None else np.ascontiguousarray(self._roi_mask[y0:y1, x0:x1])
        pre = preprocess(moved, local, s, mask, thr)
        return Preprocessed(dark=pre.dark, binary=pre.binary, window=window)


def _area_near(grad: GradientSummary, window: Window | None, tip: tuple[float, float], m: MotionSettings) -> int:
    """Motion pixels of ``grad`` (on ``window``) within ``m.near_tip_px`` of ``tip``."""
    if grad.area == 0 or window is None:
        return 0
    ys, xs = np.nonzero(grad.mask)
    dx, dy = xs + (window.x0 - tip[0]), ys + (window.y0 - tip[1])
    return int(np.count_nonzero(dx * dx + dy * dy <= m.near_tip_px * m.near_tip_px))


def _exit_side(fix: TipFix, w: Window, border: float) -> str | None:
    ex, ey = fix.end
    ax, ay = fix.axis
    if ex <= w.x0 + border and ax < -0.3:
        return "left"
    if ex >= w.x1 - 1 - border and ax > 0.3:
        return "right"
    if ey <= w.y0 + border and ay < -0.3:
        return "top"
    if ey >= w.y1 - 1 - border and ay > 0.3:
        return "bottom"
    return None


def _roi_side(w: Window, roi: Roi, side: str) -> bool:
    return {
        "left": w.x0 <= roi.x,
        "right": w.x1 >= roi.x + roi.w,
        "top": w.y0 <= roi.y,
        "bottom": w.y1 >= roi.y + roi.h,
    }[side]
