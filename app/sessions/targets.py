"""Target branches for the trainee metrics, in the navigation chart's pixels.

The operation site knows the phantom by name (``HelloMsg.phantom``, rebuilt with the simulator's phantom
library) and the chart camera's model (``HelloMsg.camera_models["front"]``); each branch's distal half is
projected into the chart with OpenCV's model (distortion included). "Reached" then means the tip came within
a few pixels of that half: the catheter is in the branch, not merely at its ostium.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from app.errors import PhantomError

__all__ = ["branch_targets_px"]


def branch_targets_px(
    phantom_name: str, camera_model: Mapping[str, Any], distal_fraction: float = 0.5
) -> dict[str, list[tuple[float, float]]]:
    """Branch name -> polyline (px) of its distal part as the chart camera sees it. Empty when the phantom
    or the camera model is unknown (real cameras without a phantom model: no targets, metric left empty)."""
    try:
        from app.sim.phantom import phantom_by_name

        tree = phantom_by_name(phantom_name) if phantom_name else None
    except PhantomError:
        return {}
    if tree is None or not {"K", "dist", "T_world_camera"} <= set(camera_model):
        return {}
    K = np.asarray(camera_model["K"], dtype=np.float64).reshape(3, 3)
    dist = np.asarray(camera_model["dist"], dtype=np.float64)
    T_camera_world = np.linalg.inv(np.asarray(camera_model["T_world_camera"], dtype=np.float64).reshape(4, 4))
    rvec, _ = cv2.Rodrigues(T_camera_world[:3, :3])
    tvec = T_camera_world[:3, 3]
    out: dict[str, list[tuple[float, float]]] = {}
    for b in tree.branches:
        if b.parent is None:
            continue  # the root (the insertion vessel) is where everyone starts
        pts = np.asarray(b.points_mm, dtype=np.float64)
        pts = pts[int(len(pts) * (1 - distal_fraction)) :]
        if len(pts) == 0:
            continue
        px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, K, dist)
        out[b.name] = [(float(x), float(y)) for x, y in px.reshape(-1, 2)]
    return out
