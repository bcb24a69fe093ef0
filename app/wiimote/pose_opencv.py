"""OpenCV's solvePnP as the baseline: SQPnP (any layout, globally optimal) and IPPE (planar beacons).

With 3 points and a guess both fall back to ``solvePnPRefineLM`` from the guess (SQPnP needs 3+ points but
is ambiguous with 3; IPPE needs 4). Every solution is polished by ``solvePnPRefineLM``. IPPE returns both poses
of the planar ambiguity; the lower reprojection error wins, ties broken by closeness to the guess. SQPnP's
result is checked: when it reprojects grossly (a wrong minimum, seen with 4 points in some orders on OpenCV
4.14 and 5.1), POSIT's start and the guess, refined, compete with it by reprojection error.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import ConfigError
from app.wiimote.camera import IRCamera
from app.wiimote.pose import Pose, _planar_candidates, initial_pose, reprojection_error

__all__ = ["OpenCVSolver"]

F64 = npt.NDArray[np.float64]
GROSS_PX = 2.0  # an RMS reprojection error no noise explains: SQPnP fell into a wrong minimum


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
            pose = _refine(
                Pose(np.asarray(R, dtype=np.float64), np.asarray(tv, dtype=np.float64).reshape(3)), img, obj, camera
            )
            err = reprojection_error(pose, img, obj, camera)
            if err <= GROSS_PX:
                return pose
            # SQPnP with only 4 points now and then returns a far-off minimum (RMS 413 px on noise-free points,
            # OpenCV 4.14 and 5.1 alike, for some point orders): try POSIT's start and the guess, refined, and
            # keep whichever fits best.
            cands = [pose] + [_refine(c, img, obj, camera) for c in initial_pose(img, obj, camera)]
            if initial is not None:
                cands.append(_refine(initial, img, obj, camera))
            return min(cands, key=lambda c: reprojection_error(c, img, obj, camera))
        sv = np.linalg.svd(obj - obj.mean(axis=0), compute_uv=False)
        if sv[2] > 0.01 * sv[0]:
            raise ConfigError("--method ippe needs a planar beacon (all 4 LEDs in one plane); use sqpnp")
        # Both poses of the planar ambiguity, each refined: OpenCV 4.14's IPPE is 0.2 px (0.56 mm) off on
        # noise-free points seen head-on; 5.1's is exact. Refining makes both exact.
        cands = [_refine(c, img, obj, camera) for c in _planar_candidates(img, obj, camera)]
        if not cands:
            return None
        errs = [reprojection_error(c, img, obj, camera) for c in cands]
        if initial is not None and len(cands) == 2 and abs(errs[0] - errs[1]) < 0.05:
            d = [np.linalg.norm(c.t - initial.t) for c in cands]
            return cands[int(np.argmin(d))]
        return cands[int(np.argmin(errs))]
