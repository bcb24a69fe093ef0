"""The paper's calibrated method (section 2.1): pose by non-linear least squares of the reprojection error.

With the camera calibrated offline (fx = fy = 1320 px, s = 0, (Hx, Hy) = (512, 384)) the pose of 4 LEDs
minimises the paper's energy (Formula 1), the squared difference between the measured image points and the
projections of the beacon's LEDs::

    f(R, T) = argmin_{R,T}  Σ_i || m_i - π(K (R M_i + T)) ||²

The paper minimises it with IPOPT; here it is Levenberg-Marquardt on the rotation manifold (``R ← exp(δθ) R``,
``T ← T + δT``, analytic Jacobian), which reaches the same minimum for this unconstrained 6-parameter problem
and is fast enough for 100 Hz in Python. Initialisation: the previous/predicted pose when given, else POSIT
(non-coplanar beacon) or both IPPE poses (planar beacon), keeping the lowest energy.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.wiimote.camera import IRCamera
from app.wiimote.pose import Pose, initial_pose, reprojection_jacobian
from app.wiimote.rotation import exp_so3

__all__ = ["CalibratedSolver", "refine_lm"]

F64 = npt.NDArray[np.float64]


def refine_lm(
    pose: Pose, image_px: F64, object_mm: F64, camera: IRCamera, max_iter: int = 20, tol: float = 1e-10
) -> tuple[Pose, float]:
    """Levenberg-Marquardt on the reprojection energy; returns the pose and its energy (px²)."""
    R, t = pose.R, pose.t
    uv, J = reprojection_jacobian(pose, object_mm, camera)
    r = (uv - image_px).reshape(-1)
    energy = float(r @ r)
    lam = 1e-3
    for _ in range(max_iter):
        JtJ = J.T @ J
        g = J.T @ r
        try:
            d = -np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-9), g)
        except np.linalg.LinAlgError:
            break
        Rn = exp_so3(d[:3]) @ R
        tn = t + d[3:]
        cand = Pose(Rn, tn)
        uvn, Jn = reprojection_jacobian(cand, object_mm, camera)
        if not np.isfinite(uvn).all() or (cand.transform(object_mm)[:, 2] <= 0).any():
            lam *= 10
            continue
        rn = (uvn - image_px).reshape(-1)
        en = float(rn @ rn)
        if en <= energy:
            converged = energy - en <= tol * max(energy, 1e-12) or float(d @ d) < 1e-16
            R, t, J, r, energy = Rn, tn, Jn, rn, en
            lam = max(lam * 0.3, 1e-9)
            if converged:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    return Pose(R, t), energy


class CalibratedSolver:
    """Paper section 2.1 (calibrated camera, reprojection energy). See the module docstring."""

    name = "calibrated"

    def __init__(self, max_iter: int = 20) -> None:
        self.max_iter = max_iter

    def solve(self, image_px: F64, object_mm: F64, camera: IRCamera, initial: Pose | None = None) -> Pose | None:
        n = len(image_px)
        if n < 3 or (n == 3 and initial is None):
            return None
        starts = [initial] if initial is not None else initial_pose(image_px, object_mm, camera)
        best: tuple[Pose, float] | None = None
        for s in starts:
            p, e = refine_lm(s, image_px, object_mm, camera, self.max_iter)
            if best is None or e < best[1]:
                best = (p, e)
        if best is None or not np.isfinite(best[1]):
            return None
        return best[0]
