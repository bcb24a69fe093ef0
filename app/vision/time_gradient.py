"""Stage 3 of the paper's tracker (II.A, Fig. 3): the time-gradient algorithm and its search area.

"The time-gradient algorithm takes time gradients of the images in the frame queue. As the insertion speed is
finite and limited, it concentrates on a neighborhood of the previous valid catheter tip position to limit the
search area and decrease the processing time."

- :func:`search_window` is that neighbourhood: a square around the tip predicted from the previous valid tip and
  its velocity, whose half-size covers the largest move the manipulator allows in one frame interval plus a
  margin; each lost frame doubles it, until it covers the whole region of interest (then the tracker re-acquires
  the tip from the whole ROI, :mod:`app.vision.acquire`).
- :func:`time_gradient` is the signed temporal difference of the pre-processed (darkness) windows of the current
  frame and of a queued earlier frame, over the same pixels: positive where the catheter newly appeared (the
  advancing tip), negative where it left (a pull-back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError
from app.vision.preprocess import Roi, Window

__all__ = ["GradientSettings", "search_window", "time_gradient"]

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class GradientSettings:
    """Search-area and gradient parameters.

    ``base_half_px``: half-size of the search square around the predicted tip when tracking (covers the tip's
    bent end and the prediction error). ``max_speed_px_s``: the largest tip speed in the image the search must
    cover (the manipulator's 20 mm/s at ~2 px/mm is 40 px/s; doubled for safety). ``span``: how many queued
    frames back the gradient reaches (1 = consecutive frames; more = more sensitive to slow motion but longer
    lag after a stop). ``grow``: factor the half-size grows by per lost frame.
    """

    base_half_px: int = 24
    max_speed_px_s: float = 120.0
    span: int = 1
    grow: float = 2.0

    def __post_init__(self) -> None:
        if self.base_half_px < 4:
            raise TrackingError(f"GradientSettings.base_half_px must be >= 4, got {self.base_half_px}")
        if self.span < 1:
            raise TrackingError(f"GradientSettings.span must be >= 1, got {self.span}")
        if self.grow <= 1.0:
            raise TrackingError(f"GradientSettings.grow must be > 1, got {self.grow}")
        if self.max_speed_px_s < 0:
            raise TrackingError(f"GradientSettings.max_speed_px_s must be >= 0, got {self.max_speed_px_s}")


def search_window(
    tip: tuple[float, float],
    velocity_px_s: tuple[float, float],
    dt_s: float,
    lost_frames: int,
    roi: Roi,
    settings: GradientSettings,
) -> tuple[Window, bool]:
    """The neighbourhood of the previous valid ``tip`` to search in the next frame, ``dt_s`` later.

    Returns ``(window, covers_roi)``; ``covers_roi`` is True when the widened search has reached the whole
    region of interest (the caller then re-acquires globally).
    """
    dt = min(max(dt_s, 0.0), 1.0)
    px = tip[0] + velocity_px_s[0] * dt
    py = tip[1] + velocity_px_s[1] * dt
    reach = settings.max_speed_px_s * dt * (1 + lost_frames)
    half = (settings.base_half_px + reach) * settings.grow ** min(lost_frames, 16)
    if half >= max(roi.w, roi.h):
        return Window.of_roi(roi), True
    h = math.ceil(half)
    return Window.around(px, py, h, roi), False


def time_gradient(current: Image, previous: Image) -> npt.NDArray[np.int16]:
    """Signed time gradient ``current - previous`` of two pre-processed windows of the same frame pixels
    (int16, same shape). Positive where the pixel got darker (catheter arrived)."""
    if current.shape != previous.shape:
        raise TrackingError(f"time gradient needs windows of one shape, got {current.shape} and {previous.shape}")
    return np.asarray(cv2.subtract(current, previous, dtype=cv2.CV_16S), dtype=np.int16)
