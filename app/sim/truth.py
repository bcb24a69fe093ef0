"""Ground truth of one simulated frame: the keys of :attr:`app.interfaces.Frame.truth`.

Top level (units in the names; arrays are numpy float64 in memory, lists in JSON):

=====================  ================================================================================
``t_ns``               the simulation time of the frame (the ``now_ns`` given to ``grab``)
``frame_id``           the frame's id
``phantom``            phantom name
``depth_mm``           insertion axis of the manipulator (tip depth + any push into a dead end)
``tip_depth_mm``       arc length of the tip along the lumen from the insertion point
``rotation_deg``       axial rotation of the catheter
``insert_mm_s``        actual insertion speed of the axis; ``commanded_insert_mm_s`` what was asked
``rotate_deg_s``       actual rotation speed; ``commanded_rotate_deg_s`` what was asked
``speed_mm_s``         tip speed along the lumen (signed, + = advancing); 0 at a dead end
``moving``             True when the tip moves (|speed| > 0.05 mm/s or |rotation speed| > 0.5 deg/s)
``force_n``            load-cell force (friction + contact), N
``branch``             branch holding the tip; ``path`` the branches passed, insertion first
``dead_end``           tip at the end of a branch with no continuation
``stopped_reason``     why the manipulator stopped itself (force/depth limit) or ``None``
``tip_world_mm``       (3,) tip apex, world frame (see :mod:`app.sim.phantom`)
``shape_world_mm``     (N, 3) catheter polyline, insertion point to tip, ~1 mm apart
``tip_mm``             (3,) tip in the left-camera frame (the interfaces' convention); absent without "left"
``shape_mm``           (N, 3) shape in the left-camera frame; absent without "left"
``cameras``            per camera name, the dict below
=====================  ================================================================================

Per camera (``truth["cameras"][name]``):

=====================  ================================================================================
``t_capture_ns``       when this camera's image was exposed (differs with a timing offset hard case)
``tip_px``             (2,) tip in *distorted* pixels, origin top-left (``cv2.projectPoints`` convention)
``shape_px``           (N, 2) the shape projected the same way
``tip_cam_mm``         (3,) tip in this camera's frame (OpenCV axes); ``shape_cam_mm`` (N, 3)
``depth_cam_mm``       z of the tip in this camera's frame
``tip_visible``        tip in front of the camera and inside the image
``model``              the camera parameters, as :meth:`app.sim.cameras.CameraModel.to_hello`
``distractors_px``     (M, 2) centres of bubbles/glints drawn in this image (hard case), else empty
=====================  ================================================================================

The 2D truth is the camera's own projection of the 3D truth; with the refraction hard case the image shows
the apparent (refracted) catheter, the truth stays the real one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["truth_to_json"]


def _plain(v: Any, decimals: int) -> Any:
    if isinstance(v, np.ndarray):
        return np.round(v.astype(np.float64), decimals).tolist() if v.dtype.kind == "f" else v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Mapping):
        return {str(k): _plain(x, decimals) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x, decimals) for x in v]
    if isinstance(v, float):
        return round(v, decimals)
    return v


def truth_to_json(truth: Mapping[str, object], decimals: int = 4) -> dict[str, Any]:
    """A JSON-ready copy of a truth dict (arrays to lists, rounded to ``decimals``; 4 = 0.1 µm / 0.0001 px)."""
    out = _plain(truth, decimals)
    assert isinstance(out, dict)
    return out
