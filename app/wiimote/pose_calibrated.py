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

from app.wiimote import fastpath
from app.wiimote.camera import IRCamera
from app.wiimote.pose import Pose, initial_pose
from app.wiimote.rotation import exp_so3

__all__ = ["CalibratedSolver", "refine_lm"]

F64 = npt.NDArray[np.float64]


def _residual_jacobian(R: F64, t: F64, M: F64, img: F64, cam: IRCamera) -> tuple[F64, F64, bool]:
    """Residuals (2N,) = projection - measurement and their Jacobian (2N, 6) w.r.t. (δθ, δt), R' = exp(δθ) R.

    Written out by hand (no einsum) because at 4 points numpy's per-call overhead is the cost."""
    RM = M @ R.T
    X = RM + t
    z = X[:, 2]
    ok = bool((z > 1e-6).all())
    iz = 1.0 / np.where(z > 1e-6, z, 1e-6)
    x = X[:, 0] * iz
    y = X[:, 1] * iz
    n = len(M)
    r = np.empty(2 * n)
    r[0::2] = cam.fx * x + cam.cx - img[:, 0]
    r[1::2] = cam.fy * y + cam.cy - img[:, 1]
    a, b, c = RM[:, 0], RM[:, 1], RM[:, 2]
    fu, fv = cam.fx * iz, cam.fy * iz
    J = np.empty((2 * n, 6))
    J[0::2, 0] = -fu * x * b
    J[0::2, 1] = fu * (c + x * a)
    J[0::2, 2] = -fu * b
    J[0::2, 3] = fu
    J[0::2, 4] = 0.0
    J[0::2, 5] = -fu * x
    J[1::2, 0] = -fv * (c + y * b)
    J[1::2, 1] = fv * y * a
    J[1::2, 2] = fv * a
    J[1::2, 3] = 0.0
    J[1::2, 4] = fv
    J[1::2, 5] = -fv * y
    return r, J, ok


def refine_lm(
    pose: Pose,
    image_px: F64,
    object_mm: F64,
    camera: IRCamera,
    max_iter: int = 20,
    tol_rad: float = 1e-9,
    tol_mm: float = 1e-6,
    rel_tol: float = 1e-6,
) -> tuple[Pose, float]:
    """Levenberg-Marquardt on the reprojection energy; returns the pose and its energy (px²).

    Stops when a step moves less than ``tol_rad`` / ``tol_mm`` (1e-9 rad is 1.5e-6 px at 1.5 m) or lowers the
    energy by less than ``rel_tol`` of it (a pose change far below the noise), so a warm start from the previous
    frame takes 2-3 iterations."""
    R, t = pose.R, pose.t
    r, J, _ = _residual_jacobian(R, t, object_mm, image_px, camera)
    energy = float(r @ r)
    lam = 1e-6
    eye = np.eye(6)
    for _ in range(max_iter):
        H = J.T @ J
        g = J.T @ r
        try:
            d = np.asarray(-np.linalg.solve(H + lam * (eye * H.diagonal() + 1e-12 * eye), g), dtype=np.float64)
        except np.linalg.LinAlgError:
            break
        Rn = exp_so3(d[:3]) @ R
        tn = t + d[3:]
        rn, Jn, ok = _residual_jacobian(Rn, tn, object_mm, image_px, camera)
        en = float(rn @ rn)
        small = abs(d[0]) + abs(d[1]) + abs(d[2]) < tol_rad and abs(d[3]) + abs(d[4]) + abs(d[5]) < tol_mm
        if ok and en <= energy:
            gain = energy - en
            R, t, r, J, energy = Rn, tn, rn, Jn, en
            lam = max(lam * 0.1, 1e-9)
            if small or gain <= rel_tol * energy:
                break
        elif small or (ok and en <= energy * (1 + 1e-12) + 1e-18):
            break  # at the minimum: the step is below rounding
        else:
            lam = max(lam, 1e-4) * 10
            if lam > 1e8:
                break
    return Pose(R, t), energy


def gauss_newton(
    pose: Pose,
    image_px: F64,
    object_mm: F64,
    camera: IRCamera,
    max_iter: int = 4,
    tol_rad: float = 1e-7,
    tol_mm: float = 1e-4,
) -> tuple[Pose, float, F64] | None:
    """Plain Gauss-Newton from a close guess (the tracked/predicted pose): 1-3 iterations at 100 Hz.

    Returns (pose, energy px², JᵀJ at the solution) or ``None`` if it does not settle (the caller then runs
    :func:`refine_lm`). The energy is the linearised prediction ``|r + J d|²`` of the last step, exact to second
    order in a step that is already below ``tol`` (1e-7 rad is 1.5e-4 px at 1.5 m).
    """
    if fastpath.active():
        Rf, tf, e, Hf, okf = fastpath.gauss_newton(
            np.ascontiguousarray(pose.R),
            np.ascontiguousarray(pose.t),
            np.ascontiguousarray(object_mm),
            np.ascontiguousarray(image_px, dtype=np.float64),
            camera.fx,
            camera.fy,
            camera.cx,
            camera.cy,
            max_iter,
            tol_rad,
            tol_mm,
        )
        return (Pose(Rf, tf), float(e), Hf) if okf else None
    R, t = pose.R, pose.t
    for _ in range(max_iter):
        r, J, ok = _residual_jacobian(R, t, object_mm, image_px, camera)
        if not ok:
            return None
        H = J.T @ J
        try:
            d = np.asarray(-np.linalg.solve(H, J.T @ r), dtype=np.float64)
        except np.linalg.LinAlgError:
            return None
        R = exp_so3(d[:3]) @ R
        t = t + d[3:]
        if abs(d[0]) + abs(d[1]) + abs(d[2]) < tol_rad and abs(d[3]) + abs(d[4]) + abs(d[5]) < tol_mm:
            e = r + J @ d
            return Pose(R, t), float(e @ e), H
    return None


class CalibratedSolver:
    """Paper section 2.1 (calibrated camera, reprojection energy). See the module docstring.

    With a guess (tracking) it runs :func:`gauss_newton` and falls back to Levenberg-Marquardt; without one it
    starts LM from POSIT / both IPPE poses. After each solve ``last_energy`` (px²) and ``last_information``
    (JᵀJ over (δθ, δt), ``R' = exp(δθ) R``; ``None`` after LM) describe the fit, so the pipeline need not
    recompute them.
    """

    name = "calibrated"

    def __init__(self, max_iter: int = 20) -> None:
        self.max_iter = max_iter
        self.last_energy = float("nan")
        self.last_information: F64 | None = None

    def solve(self, image_px: F64, object_mm: F64, camera: IRCamera, initial: Pose | None = None) -> Pose | None:
        n = len(image_px)
        self.last_information = None
        if n < 3 or (n == 3 and initial is None):
            return None
        if initial is not None:
            fast = gauss_newton(initial, image_px, object_mm, camera)
            if fast is not None:
                self.last_energy, self.last_information = fast[1], fast[2]
                return fast[0]
        starts = [initial] if initial is not None else initial_pose(image_px, object_mm, camera)
        best: tuple[Pose, float] | None = None
        for s in starts:
            p, e = refine_lm(s, image_px, object_mm, camera, self.max_iter)
            if best is None or e < best[1]:
                best = (p, e)
        if best is None or not np.isfinite(best[1]):
            return None
        self.last_energy = best[1]
        return best[0]
