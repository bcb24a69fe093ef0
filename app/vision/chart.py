"""The master side's navigation chart: Canny edges of a reference image of the phantom (paper II.A, last part).

The paper builds the chart with Canny edge detection of the EVE phantom: Gaussian blurring, image gradients,
non-maximum suppression along the gradient direction, and hysteresis thresholding that keeps weak edges only
where they connect to strong ones. :func:`navigation_chart` is exactly that, on ``cv2.Canny`` (which does the
gradients, non-maximum suppression and hysteresis) after an explicit Gaussian blur. The chart is in the same
pixel frame as the tip coordinates (origin top-left, x right, y down), so the operation site draws the tip path
on it without any transform. It is computed once per session from one reference frame, not per frame.

Defaults (measured on the simulator's front view, see docs/tracking.md): a 5x5 Gaussian (sigma 1.4, Canny's
own example) and hysteresis thresholds 40/100 on the 3x3 Sobel magnitude with the L2 norm, which keep both
vessel walls and the catheter outline and drop the rendering noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import TrackingError

__all__ = ["ChartSettings", "chart_png", "navigation_chart", "reference_chart_png", "stretch_contrast"]

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class ChartSettings:
    """Canny parameters of the navigation chart.

    ``blur_ksize``/``blur_sigma``: Gaussian noise reduction (odd kernel size, pixels).
    ``low``/``high``: hysteresis thresholds on the gradient magnitude (``low`` < ``high``); pixels above
    ``high`` are edges, pixels between are edges only when connected to one.
    ``aperture``: Sobel aperture (3, 5 or 7). ``l2_gradient``: use the exact L2 gradient norm.
    """

    blur_ksize: int = 5
    blur_sigma: float = 1.4
    low: float = 40.0
    high: float = 100.0
    aperture: int = 3
    l2_gradient: bool = True
    #: ``None`` = the fixed ``low``/``high`` above (tuned on the simulator's front view); a fraction such as 0.10
    #: = ``high`` is the gradient magnitude that only this share of the image's (non-flat) pixels exceed and
    #: ``low`` = 0.4 x ``high``, so a dim or low-contrast real photograph still gives a chart (docs/tracking.md,
    #: the retina example; tests/stereo/test_real_images.py).
    edge_share: float | None = None

    def __post_init__(self) -> None:
        if self.blur_ksize < 1 or self.blur_ksize % 2 == 0:
            raise TrackingError(f"chart blur_ksize must be a positive odd integer, got {self.blur_ksize}")
        if not 0 <= self.low < self.high:
            raise TrackingError(f"chart thresholds need 0 <= low < high, got low={self.low} high={self.high}")
        if self.edge_share is not None and not 0.0 < self.edge_share < 1.0:
            raise TrackingError(f"chart edge_share must be in (0, 1) or None, got {self.edge_share}")
        if self.aperture not in (3, 5, 7):
            raise TrackingError(f"chart aperture must be 3, 5 or 7, got {self.aperture}")


def _to_grey(raw: npt.NDArray[np.generic]) -> Image:
    if not isinstance(raw, np.ndarray) or raw.dtype != np.uint8:
        raise TrackingError("navigation_chart needs a uint8 image (H, W) grey or (H, W, 3) BGR")
    image = np.asarray(raw, dtype=np.uint8)
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY), dtype=np.uint8)
    raise TrackingError(f"navigation_chart got an image of shape {image.shape}; pass (H, W) or (H, W, 3)")


def navigation_chart(image: npt.NDArray[np.generic], settings: ChartSettings | None = None) -> Image:
    """Return the Canny edge image (``uint8`` (H, W), 255 on edges, 0 elsewhere) of a reference image.

    Call once per session on a frame of the phantom (ideally with the catheter pulled back). Raises
    :class:`app.errors.TrackingError` for a non-uint8 or oddly shaped image.
    """
    s = settings or ChartSettings()
    grey = _to_grey(image)
    if grey.shape[0] < 3 or grey.shape[1] < 3:
        raise TrackingError(f"navigation_chart needs an image of at least 3x3 pixels, got {grey.shape}")
    blurred = cv2.GaussianBlur(grey, (s.blur_ksize, s.blur_ksize), s.blur_sigma)
    low, high = s.low, s.high
    if s.edge_share is not None:
        gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=s.aperture)
        gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=s.aperture)
        mag = cv2.magnitude(gx, gy)
        live = mag[mag > 1e-3]
        high = float(np.percentile(live, 100.0 * (1.0 - s.edge_share))) if live.size else s.high
        low = 0.4 * high
    edges = cv2.Canny(blurred, low, high, apertureSize=s.aperture, L2gradient=s.l2_gradient)
    return np.ascontiguousarray(edges, dtype=np.uint8)


def chart_png(image: npt.NDArray[np.generic], settings: ChartSettings | None = None) -> bytes:
    """The navigation chart of ``image`` encoded as a PNG (grey, 8 bit): what the chart message carries."""
    ok, buf = cv2.imencode(".png", navigation_chart(image, settings))
    if not ok:  # pragma: no cover - imencode of a valid uint8 image does not fail
        raise TrackingError("could not encode the navigation chart as PNG")
    return bytes(buf.tobytes())


def stretch_contrast(grey: Image) -> Image:
    """Stretch the 0.5..99.5 percentile range to 0..255: Canny's fixed thresholds then see the phantom's walls
    whatever the exposure (a low-contrast, X-ray-like reference has a gradient too weak for them otherwise)."""
    lo, hi = np.percentile(grey, [0.5, 99.5])
    if hi - lo < 1:
        return grey
    return np.asarray(np.clip((grey.astype(np.float32) - lo) * (255.0 / (hi - lo)), 0, 255), dtype=np.uint8)


def reference_chart_png(image: npt.NDArray[np.generic]) -> bytes:
    """The chart the surgery site sends (``ChartMsg``): :func:`chart_png` of the contrast-stretched
    (:func:`stretch_contrast`) grey reference image (paper II.A, master side)."""
    return chart_png(stretch_contrast(_to_grey(image)))
