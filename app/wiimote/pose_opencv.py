"""OpenCV's solvePnP as the baseline: SQPnP (any layout, globally optimal) and IPPE (planar beacons).

With 3 points and a guess both fall back to ``solvePnPRefineLM`` from the guess (SQPnP needs 3+ points but
is ambiguous with 3; IPPE needs 4). IPPE returns both poses of the planar ambiguity; the lower reprojection
error wins, ties broken by closeness to the guess.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import ConfigError
from app.wiimote.camera import IRCamera
from app.wiimote.pose import Pose, _planar_candidates, reprojection_error

__all__ = ["OpenCVSolver"]

F64 = npt.NDArray[np.float64]


def _refine(pose: Pose, image_px: F64, object_mm: F64, camera: IRCamera) -> Pose:
    rv, _ = cv2.Rodrigues(pose.R)
    rv, tv = cv2.solvePnPRefineLM(
        object_mm.reshape(-1, 1, 3), image_px.reshape(-1, 1, 2), camera.K, None, rv.copy(), pose.t.reshape(3, 1).copy()
    )
    R, _ = cv2.Rodrigues(rv)
    return Pose(np.asarray(R, dtype=np.float64), np.asarray(tv, dtype=np.float64).reshape(3))


class OpenCVSolver:
    """``method`` "sqpnp" (cv2.SOLVEPNP_SQPNP) or "ippe" (cv2.SOLVEPNP_IPPE, planar beacons only)."""

    def __init__(self, method: Literal["sqpnp", "ippe"] = "sqpnp") -> None:
        self.method = method
        self.name: str = method

    def solve(self, image_px: F64, object_mm: F64, camera: IRCamera, initial: Pose | None = None) -> Pose | None:
        n = len(image_px)
        img = np.ascontiguousarray(image_px, dtype=np.float64)
        obj = np.ascontiguousarray(object_mm, dtype=np.float64)
        if n < 3:
            return None
        if n == 3:
            return None if initial is None else _refine(initial, img, obj, camera)
        if self.method == "sqpnp":
            try:
                ok, rv, tv = cv2.solvePnP(
                    obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), camera.K, None, flags=cv2.SOLVEPNP_SQPNP
                )
            except cv2.error:
                return None
            if not ok:
                return None
            R, _ = cv2.Rodrigues(rv)
            pose = Pose(np.asarray(R, dtype=np.float64), np.asarray(tv, dtype=np.float64).reshape(3))
            # SQPnP with only 4 points now and then returns a far-off minimum (hundreds of px, seen with
            # OpenCV 5.1); when a guess exists, keep whichever of it (refined) and SQPnP fits better.
            if initial is not None and reprojection_error(pose, img, obj, camera) > 2.0:
                alt = _refine(initial, img, obj, camera)
                if reprojection_error(alt, img, obj, camera) < reprojection_error(pose, img, obj, camera):
                    return alt
            return pose
        sv = np.linalg.svd(obj - obj.mean(axis=0), compute_uv=False)
        if sv[2] > 0.01 * sv[0]:
            raise ConfigError("--method ippe needs a planar beacon (all 4 LEDs in one plane); use sqpnp")
        cands = _planar_candidates(img, obj, camera)
        if not cands:
            return None
        errs = [reprojection_error(c, img, obj, camera) for c in cands]
        if initial is not None and len(cands) == 2 and abs(errs[0] - errs[1]) < 0.05:
            d = [np.linalg.norm(c.t - initial.t) for c in cands]
            return cands[int(np.argmin(d))]
        return cands[int(np.argmin(errs))]
