"""Stage 4 of the paper's tracker (II.A, Fig. 3): the post-gradient filters.

"The post-gradient filters suppress the noise in the gradient image and make it useful for the
motion-detection algorithm." Three filters on the signed time gradient of a window:

1. a magnitude threshold above the sensor noise of a frame difference (``noise_level``, raised to
   ``noise_sigmas`` times the noise measured in this very gradient when that is higher);
2. support masking: only changes on or next to the catheter (the union of both frames' adaptive-threshold
   images, dilated by ``support_dilate`` px) count, so lighting flicker, glints and bubbles elsewhere in the
   window do not;
3. despeckling: a pixel counts only with at least ``min_neighbours`` of its 8 neighbours also above the
   threshold, which removes the isolated pixels left by noise but keeps the 1-px-thin rim a slowly moving tube
   end leaves (a 3x3 morphological opening, ``open=True``, removes those too: measured worse on the simulator).

What comes out is the *motion mask* and a few numbers the motion-detection stage uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError
from app.vision import fastpath

__all__ = ["GradientSummary", "PostfilterSettings", "postfilter"]

Image = npt.NDArray[np.uint8]

_K3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True, slots=True)
class PostfilterSettings:
    """``noise_level``: grey levels of darkness change below which a pixel is noise (about 4.5 sigma of the
    difference of two pre-processed frames with the simulator's sensor noise, sigma 2 before the blur; raise
    it for noisier cameras). ``support_dilate``: px of catheter
    neighbourhood kept. ``min_neighbours``: despeckling (0 = off). ``open``: 3x3 opening instead.
    ``noise_sigmas``: the threshold is also at least this many sigmas of the gradient's own noise, measured on
    the tube in the window (robust median), so noisier images (the simulator's X-ray style, a real camera)
    raise it by themselves: X-ray-style flag 91.4 % -> 95.3 %, silicone style unchanged (0 = off)."""

    noise_level: int = 5
    noise_sigmas: float = 3.0
    support_dilate: int = 2
    min_neighbours: int = 1
    open: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.noise_level <= 254:
            raise TrackingError(f"PostfilterSettings.noise_level must be in 1..254, got {self.noise_level}")
        if self.support_dilate < 0:
            raise TrackingError(f"PostfilterSettings.support_dilate must be >= 0, got {self.support_dilate}")


@dataclass(frozen=True, slots=True)
class GradientSummary:
    """``mask``: uint8 0/1 motion pixels of the window. ``area``: their count. ``advance``/``retreat``: summed
    positive/negative gradient on the mask (grey levels x px; catheter arriving / leaving). ``tip_area``: the
    motion pixels near the tip (the tracker fills it once the tip is known; None = not measured)."""

    mask: Image
    area: int
    advance: float
    retreat: float
    tip_area: int | None = None


def postfilter(
    gradient: npt.NDArray[np.int16],
    support_now: Image,
    support_before: Image,
    settings: PostfilterSettings,
) -> GradientSummary:
    """Suppress noise in a signed gradient window; ``support_*`` are the 0/1 catheter masks of both frames."""
    if gradient.shape != support_now.shape or gradient.shape != support_before.shape:
        raise TrackingError("postfilter needs the gradient and both support masks of one window shape")
    if fastpath.active() and not settings.open:
        mask, area, advance, retreat = fastpath.postfilter_mask(
            np.ascontiguousarray(gradient), np.ascontiguousarray(support_now), np.ascontiguousarray(support_before),
            float(settings.noise_level), float(settings.noise_sigmas), settings.support_dilate,
            settings.min_neighbours,
        )  # fmt: skip
        return GradientSummary(mask=mask, area=area, advance=advance, retreat=retreat)
    return _postfilter_numpy(gradient, support_now, support_before, settings)


def _postfilter_numpy(
    gradient: npt.NDArray[np.int16],
    support_now: Image,
    support_before: Image,
    settings: PostfilterSettings,
) -> GradientSummary:
    """The reference code of :func:`postfilter` (and of :func:`app.vision.fastpath.postfilter_mask`)."""
    mag = np.abs(gradient)
    support = cv2.bitwise_or(support_now, support_before)
    level = float(settings.noise_level)
    if settings.noise_sigmas > 0:
        # the noise of this very gradient, measured on the tube (the background's darkness is clipped at 0):
        # 1.4826 x the median absolute value is sigma for Gaussian noise, and the moving tube end is a small
        # part of the tube in the window, so it does not move the median
        on_tube = mag[support > 0]
        if on_tube.size >= 20:
            level = max(level, settings.noise_sigmas * 1.4826 * float(np.median(on_tube)))
    strong = (mag > level).view(np.uint8)
    if settings.support_dilate > 0:
        k = 2 * settings.support_dilate + 1
        support = cv2.dilate(support, np.ones((k, k), np.uint8))
    mask = cv2.bitwise_and(strong, support)
    if settings.open and mask.shape[0] >= 3 and mask.shape[1] >= 3:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _K3)
    elif settings.min_neighbours > 0:
        count = cv2.filter2D(mask, -1, _K3, borderType=cv2.BORDER_CONSTANT)  # self + neighbours (0/1 values)
        mask = cv2.bitwise_and(mask, (count > settings.min_neighbours).view(np.uint8))
    out: Image = np.asarray(mask, dtype=np.uint8)
    area = int(cv2.countNonZero(out))
    if area == 0:
        return GradientSummary(mask=out, area=0, advance=0.0, retreat=0.0)
    g = gradient[out > 0].astype(np.float64)
    return GradientSummary(mask=out, area=area, advance=float(g[g > 0].sum()), retreat=float(-g[g < 0].sum()))
