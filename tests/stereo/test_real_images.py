"""Issue 17 item 6: real images no one here made (shipped inside scikit-image's wheel, no download).

The Middlebury 2014 motorcycle pair with ground-truth disparity scores the block-matching path's StereoBM
settings against OpenCV's StereoSGBM (bench/stereo_matrix.py has the figures and the times); the retinal
photograph must give a navigation chart whose edges are the vessels (docs/tracking.md)."""

from __future__ import annotations

import cv2
import numpy as np
import skimage.data
from skimage.filters import sato

from app.stereo.block_matching import BMParams, stereo_bm
from app.vision.chart import ChartSettings, navigation_chart


def _bad_share(raw: np.ndarray, min_disp: int, gt: np.ndarray) -> float:
    valid = np.isfinite(gt)
    has = raw > (min_disp - 1) * 16
    bad = valid & (~has | (np.abs(raw.astype(np.float32) / 16.0 - gt) > 2.0))
    return float(bad.sum() / valid.sum())


def test_block_matching_on_the_middlebury_motorcycle_pair_holds_its_score() -> None:
    left, right, gt = skimage.data.stereo_motorcycle()
    gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left, right))
    num = int(np.ceil((float(gt[np.isfinite(gt)].max()) + 8) / 16.0)) * 16
    bm = _bad_share(stereo_bm(BMParams(), 0, num).compute(gl, gr), 0, gt)
    sgbm = cv2.StereoSGBM_create(  # type: ignore[attr-defined]
        minDisparity=0, numDisparities=num, blockSize=5, P1=200, P2=800, disp12MaxDiff=1,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )  # fmt: skip
    sg = _bad_share(sgbm.compute(gl, gr), 0, gt)
    # measured (bench/stereo_matrix.py): StereoBM 27.3 %, StereoSGBM 20.1 % of the ground-truth pixels off by > 2 px
    assert bm < 0.30, bm
    assert sg < 0.23, sg
    assert sg < bm  # the semi-global matcher is the better one on a textured real scene


def test_the_navigation_chart_of_a_real_retina_photograph_follows_its_vessels() -> None:
    bgr = cv2.resize(cv2.cvtColor(skimage.data.retina(), cv2.COLOR_RGB2BGR), (640, 640), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    fov = cv2.erode((grey > 25).astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    # reference vessels, not made by the chart's code: skimage's Sato tubeness on the green channel
    tube = sato(bgr[:, :, 1].astype(float) / 255.0, sigmas=(2, 3), black_ridges=True)
    vessel = (tube > np.percentile(tube[fov], 92)) & fov
    near_vessel = cv2.dilate(vessel.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0

    def score(chart: np.ndarray) -> tuple[float, float]:
        edges = (chart > 0) & fov
        near_edge = cv2.dilate(chart, np.ones((7, 7), np.uint8)) > 0
        return float((near_edge & vessel).sum() / vessel.sum()), float(
            (edges & near_vessel).sum() / max(edges.sum(), 1)
        )

    recall, precision = score(navigation_chart(bgr, ChartSettings(edge_share=0.10)))
    assert recall > 0.9 and precision > 0.85, (recall, precision)  # measured 0.98 / 0.92
    # the fixed thresholds tuned on the simulator keep only the strongest vessel edges of a real photograph
    fixed_recall, _ = score(navigation_chart(bgr))
    assert fixed_recall < 0.4, fixed_recall


def test_edge_share_is_validated() -> None:
    import pytest

    from app.errors import TrackingError

    with pytest.raises(TrackingError, match="edge_share"):
        ChartSettings(edge_share=1.5)
