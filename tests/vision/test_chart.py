"""The navigation chart: Canny edges of a hand-made phantom image."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.errors import TrackingError
from app.vision.chart import ChartSettings, chart_png, navigation_chart


def _vessel_image() -> np.ndarray:
    img = np.full((120, 160), 200, np.uint8)
    cv2.rectangle(img, (20, 50), (140, 70), 90, thickness=-1)  # a horizontal "vessel", walls at y=50 and y=70
    return img


def test_chart_finds_both_walls_and_nothing_in_flat_areas() -> None:
    edges = navigation_chart(_vessel_image())
    assert edges.dtype == np.uint8 and edges.shape == (120, 160)
    assert set(np.unique(edges)) <= {0, 255}
    cols = edges[:, 40:120]
    rows_with_edges = np.nonzero(cols.any(axis=1))[0]
    assert any(abs(r - 50) <= 1 for r in rows_with_edges) and any(abs(r - 70) <= 1 for r in rows_with_edges)
    assert not edges[:40, :].any() and not edges[80:, :].any()


def test_chart_accepts_bgr_and_png_round_trips() -> None:
    bgr = cv2.cvtColor(_vessel_image(), cv2.COLOR_GRAY2BGR)
    png = chart_png(bgr)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(decoded, navigation_chart(bgr))


def test_chart_is_quiet_on_mild_noise() -> None:
    rng = np.random.default_rng(1)
    noise = np.clip(128 + rng.normal(0, 3, (120, 160)), 0, 255).astype(np.uint8)
    assert navigation_chart(noise).mean() < 1.0


@pytest.mark.parametrize(
    "bad", [np.zeros((10, 10), np.float32), np.zeros((10, 10, 2), np.uint8), np.zeros((2, 2), np.uint8)]
)
def test_chart_rejects_bad_images(bad: np.ndarray) -> None:
    with pytest.raises(TrackingError):
        navigation_chart(bad)


def test_chart_settings_validated() -> None:
    with pytest.raises(TrackingError):
        ChartSettings(low=100, high=50)
    with pytest.raises(TrackingError):
        ChartSettings(blur_ksize=4)
