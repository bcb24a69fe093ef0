"""Stage 1 of the paper's tracker (II.A, Fig. 3): the pre-process filters.

Three filters, applied to a *window* of the frame (the neighbourhood of the previous tip that the time-gradient
stage will search; the whole region of interest when the tip is lost), never to the whole 640x480 frame on the
ordinary path — that is what keeps the tracker above 1,000 frames/s:

1. noise suppression: a small Gaussian blur;
2. masking: pixels outside the region of interest (a rectangle, optionally a free-form mask of the phantom)
   are forced to "no catheter";
3. contrast improvement by adaptive thresholding: the local background is the box mean over
   ``background_ksize`` pixels (``cv2.adaptiveThreshold``'s MEAN_C rule); the *darkness* image is how much
   darker than its background each pixel is (the catheter is a dark tube on a bright, unevenly lit phantom),
   and the binary image is darkness > ``threshold``. The continuous darkness image is kept because the
   sub-pixel tip and the time gradients are measured on it, not on the thresholded bits.

The window is cropped with a margin of half the background kernel, so the local means near the window edge are
the same as they would be on the full frame (no border artefacts that move with the window).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError

__all__ = [
    "PreprocessSettings",
    "Preprocessed",
    "Roi",
    "Window",
    "check_image",
    "crop_grey",
    "preprocess",
    "to_grey",
]

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class PreprocessSettings:
    """Parameters of the pre-process filters (defaults measured on the simulator's front view).

    ``blur_ksize``: odd Gaussian kernel for noise suppression (3 keeps a 4-px catheter sharp, halves the
    sensor noise). ``background_ksize``: odd box size of the local background mean (the adaptive threshold's
    block; several catheter widths so the tube does not darken its own background much).
    ``threshold``: grey levels darker than the local background for a pixel to count as catheter. ``None``
    (the default) = adaptive: the tracker measures the catheter's own contrast against its local background
    (from the acquisition, then from every fix) and thresholds at ``contrast_fraction`` of it, never below
    ``min_threshold`` nor ``noise_sigmas`` times the measured noise — so a black, grey or faint catheter is
    segmented alike; and above the other dark structures near it (``clutter_margin``/``max_fraction``:
    :meth:`adaptive_threshold`). A number is an expert override (the old fixed 50 suited only the simulator's dark tube,
    ~120-150 darker than its background, with walls at most ~30).
    """

    blur_ksize: int = 3
    background_ksize: int = 21
    threshold: int | None = None
    contrast_fraction: float = 0.5
    min_threshold: int = 6
    noise_sigmas: float = 4.0
    fallback_threshold: int = 50
    clutter_margin: float = 0.35
    max_fraction: float = 0.8
    clutter_floor: float = 1.0

    def __post_init__(self) -> None:
        for name in ("blur_ksize", "background_ksize"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0:
                raise TrackingError(f"PreprocessSettings.{name} must be a positive odd integer, got {v}")
        if self.threshold is not None and not 1 <= self.threshold <= 254:
            raise TrackingError(
                f"PreprocessSettings.threshold must be in 1..254 (or None: adaptive), got {self.threshold}"
            )
        if not 0.05 <= self.contrast_fraction <= 0.95:
            raise TrackingError(
                f"PreprocessSettings.contrast_fraction must be in 0.05..0.95, got {self.contrast_fraction}"
            )
        if not 1 <= self.min_threshold <= 254 or not 1 <= self.fallback_threshold <= 254:
            raise TrackingError("PreprocessSettings.min_threshold and fallback_threshold must be in 1..254")

    def adaptive_threshold(self, contrast: float, noise_sigma: float, clutter: float = 0.0) -> int:
        """The binary threshold for a catheter ``contrast`` grey levels darker than its background in an image
        whose darkness noise is ``noise_sigma`` (the override ``threshold`` when set). ``clutter``: how dark the
        darkest *other* structures near the catheter are (vessel walls, shadows); when they come close to the
        catheter's contrast (a faint catheter: walls at 75 % of it) the threshold goes ``clutter_margin`` of the
        way from them to the catheter, so they are not segmented with it, but never above
        ``max_fraction`` of the contrast (the tube must stay segmentable) — and never under ``clutter`` +
        ``clutter_floor`` (the walls themselves are not segmented, even when the catheter's contrast has drifted
        down to just above theirs), unless that is above ``max_fraction`` of the contrast too: then the tube's
        segmentation wins. Why (tuning seeds 100-103, "faint 20 %", full session): where the tip pauses at a wall
        junction the walls' measured darkness rises to 26-27 against the catheter's 28, the floor put the
        threshold at 28 and the tube vanished (seed 103, frames 614-650); capped at 0.8 of the contrast (0.85
        before, for the margin rule alone) and with the wall-aware end fit (:func:`app.vision.motion.locate_tip`)
        that keeps a tube merged with a wall from running along it: lost after 1 s 12 / 13 / 7 / 3 -> 0 on all
        four, p95 5.1 / 4.9 / 5.0 / 5.0 -> 2.2 / 1.8 / 2.2 / 2.0 px. Neither alone: the cap without the
        wall-aware fit (``TrackerSettings.wall_ratio`` off) let the walls in and the tip ran off along them on all
        four seeds (p95 258-281 px); the wall-aware fit with the floor capped only at the contrast itself
        (``max_fraction`` 1.0) locked on 260-280 px away on seeds 102/103; 0.85 / 0.9 lost 2 / 5 frames on seed 100."""
        if self.threshold is not None:
            return self.threshold
        t = max(self.contrast_fraction * contrast, self.noise_sigmas * noise_sigma, float(self.min_threshold))
        if 0.0 < clutter < contrast:
            t = max(t, min(clutter + self.clutter_margin * (contrast - clutter), self.max_fraction * contrast))
            # ... and never under the walls themselves: when the catheter's measured contrast drifts down (it
            # lies along a wall, which darkens its local background) the cap would put the threshold under them
            # (up to ``max_fraction`` of the contrast too: on a faint catheter lying along a wall the walls' measured
            # darkness comes within a grey level or two of the catheter's, and a threshold at it loses the tube)
            if self.clutter_floor > 0:  # 0: the earlier rule, without this floor
                t = max(t, min(clutter + self.clutter_floor, self.max_fraction * contrast))
        return int(min(254, round(t)))


@dataclass(frozen=True, slots=True)
class Roi:
    """The region of interest (the phantom), a rectangle in pixels: x, y, width, height (origin top-left)."""

    x: int
    y: int
    w: int
    h: int

    def __post_init__(self) -> None:
        if self.w <= 0 or self.h <= 0 or self.x < 0 or self.y < 0:
            raise TrackingError(f"ROI needs x, y >= 0 and w, h > 0, got {self.x},{self.y},{self.w},{self.h}")

    @classmethod
    def parse(cls, text: str) -> Roi:
        """Parse ``"x,y,w,h"`` (the CLI's ``--roi``)."""
        try:
            x, y, w, h = (int(float(v)) for v in text.split(","))
        except ValueError as exc:
            raise TrackingError(f"ROI must be 'x,y,w,h' in pixels, got {text!r}") from exc
        return cls(x, y, w, h)

    def clip(self, width: int, height: int) -> Roi:
        """This ROI intersected with a ``width`` x ``height`` image; raises when they do not overlap."""
        x0, y0 = min(self.x, width), min(self.y, height)
        x1, y1 = min(self.x + self.w, width), min(self.y + self.h, height)
        if x1 <= x0 or y1 <= y0:
            raise TrackingError(f"ROI {self.x},{self.y},{self.w},{self.h} lies outside the {width}x{height} image")
        return Roi(x0, y0, x1 - x0, y1 - y0)

    def contains(self, x: float, y: float) -> bool:
        return self.x <= x < self.x + self.w and self.y <= y < self.y + self.h


@dataclass(frozen=True, slots=True)
class Window:
    """A half-open pixel rectangle ``[x0, x1) x [y0, y1)`` of the frame that a stage works on."""

    x0: int
    y0: int
    x1: int
    y1: int

    @classmethod
    def around(cls, cx: float, cy: float, half: int, roi: Roi) -> Window:
        """The square of half-size ``half`` centred on (cx, cy), clipped to ``roi`` (may become small)."""
        ix, iy = round(cx), round(cy)
        x0 = max(roi.x, min(ix - half, roi.x + roi.w - 1))
        y0 = max(roi.y, min(iy - half, roi.y + roi.h - 1))
        x1 = min(roi.x + roi.w, max(ix + half + 1, x0 + 1))
        y1 = min(roi.y + roi.h, max(iy + half + 1, y0 + 1))
        return cls(x0, y0, x1, y1)

    @classmethod
    def of_roi(cls, roi: Roi) -> Window:
        return cls(roi.x, roi.y, roi.x + roi.w, roi.y + roi.h)

    def intersect(self, other: Window) -> Window | None:
        """The common part of two windows, ``None`` when they do not overlap."""
        x0, y0 = max(self.x0, other.x0), max(self.y0, other.y0)
        x1, y1 = min(self.x1, other.x1), min(self.y1, other.y1)
        return Window(x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0


@dataclass(frozen=True, slots=True)
class Preprocessed:
    """The pre-processed window: ``dark`` (uint8, H x W of the window) grey levels darker than the local
    background; ``binary`` (uint8 0/1) the adaptive threshold of it; ``window`` where it sits in the frame."""

    dark: Image
    binary: Image
    window: Window

    def crop(self, window: Window) -> Preprocessed:
        """The part of this result inside ``window`` (which must lie inside :attr:`window`). Exact: the filters
        give the same values whatever window they ran on."""
        w = self.window
        if not (w.x0 <= window.x0 and w.y0 <= window.y0 and window.x1 <= w.x1 and window.y1 <= w.y1):
            raise TrackingError(f"{window} is not inside {w}")
        ys = slice(window.y0 - w.y0, window.y1 - w.y0)
        xs = slice(window.x0 - w.x0, window.x1 - w.x0)
        return Preprocessed(dark=self.dark[ys, xs], binary=self.binary[ys, xs], window=window)


def check_image(image: object) -> Image:
    """Return ``image`` if it is a uint8 (H, W) or (H, W, 3|4) array, else raise :class:`TrackingError`."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise TrackingError("the tracker needs uint8 images (H, W) grey or (H, W, 3) BGR")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4)):
        if image.shape[0] < 8 or image.shape[1] < 8:
            raise TrackingError(f"image of shape {image.shape} is too small to track in (min 8x8)")
        return image
    raise TrackingError(f"the tracker got an image of shape {image.shape}; pass (H, W) grey or (H, W, 3) BGR")


def to_grey(image: Image) -> Image:
    """Grey view of a grey/BGR/BGRA image (no copy for grey)."""
    if image.ndim == 2:
        return image
    code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
    return np.asarray(cv2.cvtColor(image, code), dtype=np.uint8)


def crop_grey(image: Image, x0: int, y0: int, x1: int, y1: int) -> Image:
    """Grey crop ``[y0:y1, x0:x1]`` of a grey or colour frame, converting only the crop (cheap)."""
    return to_grey(image[y0:y1, x0:x1])


def preprocess(
    image: Image,
    window: Window,
    settings: PreprocessSettings,
    roi_mask: Image | None = None,
    threshold: int | None = None,
) -> Preprocessed:
    """Run the three pre-process filters on ``window`` of ``image`` (grey or BGR frame).

    ``roi_mask`` (uint8 H x W of the frame, non-zero inside the phantom) masks free-form regions; the
    rectangular ROI is applied by the caller choosing ``window`` inside it. ``threshold``: the binary
    threshold to use (the tracker's adaptive one); default ``settings.threshold``, else
    ``settings.fallback_threshold``.
    """
    if threshold is None:
        threshold = settings.threshold if settings.threshold is not None else settings.fallback_threshold
    h, w = image.shape[:2]
    m = settings.background_ksize // 2 + settings.blur_ksize // 2
    ex0, ey0 = max(0, window.x0 - m), max(0, window.y0 - m)
    ex1, ey1 = min(w, window.x1 + m), min(h, window.y1 + m)
    grey = crop_grey(image, ex0, ey0, ex1, ey1)
    k = settings.blur_ksize
    smooth = cv2.GaussianBlur(grey, (k, k), 0) if k > 1 else grey
    b = settings.background_ksize
    background = cv2.blur(smooth, (b, b), borderType=cv2.BORDER_REPLICATE)
    dark_full = cv2.subtract(background, smooth)
    sy, sx = window.y0 - ey0, window.x0 - ex0
    dark: Image = np.asarray(dark_full, dtype=np.uint8)[sy : sy + window.height, sx : sx + window.width]
    if roi_mask is not None:
        mask = roi_mask[window.y0 : window.y1, window.x0 : window.x1]
        dark = np.where(mask > 0, dark, 0).astype(np.uint8)
    else:
        dark = np.ascontiguousarray(dark, dtype=np.uint8)
    binary = (dark > threshold).view(np.uint8)
    return Preprocessed(dark=dark, binary=binary, window=window)
