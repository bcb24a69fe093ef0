"""Which IR blob is which LED (paper section 2.3, point sorting + point tracking).

The sensor reports up to 4 blobs in no particular order. Two stages:

* **Acquisition ("sorting")**: with all 4 blobs visible and no prior, every one of the 24 assignments is a
  hypothesis; batched POSIT (non-coplanar beacon) or IPPE (planar beacon) gives each a pose, and the
  hypotheses are sorted by reprojection error. The best wins if it fits (``acquire_px``) and clearly beats
  the runner-up (``ambiguity_ratio``); an asymmetric non-coplanar beacon makes the right one stand out.
* **Tracking**: with a predicted pose (previous frame, or the Kalman prediction) the LEDs are projected and
  the visible blobs (1-4) are assigned by the minimum-total-distance assignment among all partial
  permutations, gated at ``gate_px``. A missing blob simply leaves its LED unassigned; when the gate fails
  the tracker falls back to acquisition (re-acquisition) as soon as 4 blobs are visible.

Pure: no clock, no I/O; the caller passes the predicted pose in.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.wiimote import fastpath
from app.wiimote.camera import IRCamera
from app.wiimote.pose import Pose, _planar_candidates, posit_batch

__all__ = ["Assignment", "CorrespondenceTracker", "acquire"]

F64 = npt.NDArray[np.float64]
_PERMS = {k: np.array(list(itertools.permutations(range(4), k)), dtype=np.intp) for k in range(1, 5)}


@dataclass(frozen=True, slots=True, eq=False)
class Assignment:
    """``image_px`` (k, 2) blobs and ``led_index`` (k,) the LED each one is; ``mode`` tells how it was found."""

    image_px: F64
    led_index: npt.NDArray[np.intp]
    mode: str  # "acquired" | "tracked"
    guess: Pose | None = None


def acquire(
    points_px: F64, leds_mm: F64, camera: IRCamera, acquire_px: float = 6.0, ambiguity_ratio: float = 3.0
) -> Assignment | None:
    """Sort the 24 assignments of 4 blobs by reprojection error; ``None`` when no clear winner."""
    if len(points_px) != 4:
        return None
    perms = _PERMS[4]
    planar = np.linalg.svd(leds_mm - leds_mm.mean(axis=0), compute_uv=False)
    if planar[2] < 0.01 * planar[0]:
        errs: list[float] = []
        poses: list[Pose | None] = []
        for p in perms:
            inv = np.argsort(p)  # image row j is LED p[j] -> LED i is image row inv[i]
            best: tuple[float, Pose | None] = (np.inf, None)
            for c in _planar_candidates(points_px[inv], leds_mm, camera):
                e = float(_rms(camera, c.R[None], c.t[None], leds_mm, points_px[inv][None])[0])
                if e < best[0]:
                    best = (e, c)
            errs.append(best[0])
            poses.append(best[1])
        err = np.array(errs)
    else:
        invs = np.argsort(perms, axis=1)
        img = points_px[invs]  # (24, 4, 2) image points ordered by LED
        R, t = posit_batch(camera.normalize(img.reshape(-1, 2)).reshape(24, 4, 2), leds_mm)
        err = _rms(camera, R, t, leds_mm, img)
        poses = [Pose(R[i], t[i]) for i in range(24)]
    order = np.argsort(err)
    e0, e1 = err[order[0]], err[order[1]]
    if not np.isfinite(e0) or e0 > acquire_px or e1 < ambiguity_ratio * max(e0, 0.5):
        return None
    p = perms[order[0]]
    return Assignment(np.asarray(points_px, dtype=float), p.copy(), "acquired", poses[order[0]])


def _rms(camera: IRCamera, R: F64, t: F64, leds: F64, img: F64) -> F64:
    X = np.einsum("hij,nj->hni", R, leds) + t[:, None, :]
    z = X[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * X[..., 0] / z + camera.cx
        v = camera.fy * X[..., 1] / z + camera.cy
    e = np.sqrt(np.mean((u - img[..., 0]) ** 2 + (v - img[..., 1]) ** 2, axis=1))
    e[(z <= 0).any(axis=1) | ~np.isfinite(e)] = np.inf
    return np.asarray(e, dtype=np.float64)


class CorrespondenceTracker:
    """Frame-to-frame correspondence with fallback to acquisition. See the module docstring."""

    def __init__(self, leds_mm: F64, camera: IRCamera, gate_px: float = 25.0, acquire_px: float = 6.0) -> None:
        self.leds = np.asarray(leds_mm, dtype=float)
        self.camera = camera
        self.gate_px = gate_px
        self.acquire_px = acquire_px

    def assign(self, points_px: F64, predicted: Pose | None) -> Assignment | None:
        """Assign this frame's blobs (k, 2) to LEDs given the predicted pose (``None`` = lost)."""
        pts = np.asarray(points_px, dtype=float).reshape(-1, 2)
        k = len(pts)
        if k == 0:
            return None
        if predicted is not None and fastpath.active():
            cam = self.camera
            best, worst = fastpath.assign(
                pts,
                np.ascontiguousarray(predicted.R),
                np.ascontiguousarray(predicted.t),
                self.leds,
                _PERMS[k],
                cam.fx,
                cam.fy,
                cam.cx,
                cam.cy,
            )
            if best >= 0 and worst <= self.gate_px**2:
                return Assignment(pts, _PERMS[k][best].copy(), "tracked", predicted)
        elif predicted is not None:
            proj = self.camera.project(predicted.transform(self.leds))
            if np.isfinite(proj).all():
                d2 = ((pts[:, None, :] - proj[None, :, :]) ** 2).sum(axis=2)  # (k, 4)
                perms = _PERMS[k]
                cost = d2[np.arange(k)[None, :], perms]  # (P, k)
                best = int(np.argmin(cost.sum(axis=1)))
                if float(cost[best].max()) <= self.gate_px**2:
                    return Assignment(pts, perms[best].copy(), "tracked", predicted)
        return acquire(pts, self.leds, self.camera, self.acquire_px)
