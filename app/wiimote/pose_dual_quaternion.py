"""The paper's dual-quaternion method (section 2.2; Walker, Shao & Volz 1991; Phong, Horaud, Yassine & Tao 1995).

The pose is the unit dual quaternion ``q = r + ε s``: real part ``r`` the rotation, dual part ``s`` the
translation, with ``(1 0ᵀ; 0 R) = W(r)ᵀ Q(r)`` (Formula 8) and ``(0, t) = 2 W(r)ᵀ s`` (Formula 9). An image
point (x, y) (normalised coordinates) defines two planes through the optical centre, with normals
``n_x = (1, 0, -x)`` and ``n_y = (0, 1, -y)``; the LED must lie on both, which is bilinear in (r, s)::

    rᵀ A_i r + 2 rᵀ B_i s = 0,   A_i = Q(m_x)ᵀ W(M_i),  B_i = Q(m_x)ᵀ
    rᵀ C_i r + 2 rᵀ D_i s = 0,   C_i = Q(m_y)ᵀ W(M_i),  D_i = Q(m_y)ᵀ

with ``m_x = (0, n_x)``, ``m_y = (0, n_y)``, ``M_i = (0, X_i, Y_i, Z_i)``. The objective (Formula 12) is the sum
of their squares subject to ``r·r = 1`` and ``r·s = 0``; it is minimised here by Gauss-Newton steps on the
Lagrangian (a KKT system with both multipliers, i.e. sequential quadratic programming), re-weighting each
point's two equations by 1/Z_i so that the algebraic residual becomes the image-plane residual. The paper says
this method needs no calibration; its equations use normalised image coordinates, so the intrinsics are used
here as in the calibrated method (we state this choice rather than guess what the paper did).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.wiimote.camera import IRCamera
from app.wiimote.pose import Pose, initial_pose, reprojection_error
from app.wiimote.rotation import matrix_to_quat, quat_mul, quat_to_matrix

__all__ = ["DualQuaternionSolver", "Q", "W", "dual_quaternion_from_pose", "pose_from_dual_quaternion"]

F64 = npt.NDArray[np.float64]


def Q(q: F64) -> F64:
    """Left-multiplication matrix: q p = Q(q) p (Formula 2)."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def W(q: F64) -> F64:
    """Right-multiplication matrix: p q = W(q) p (Formula 2)."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def _Qb(v: F64) -> F64:
    n = len(v)
    out = np.zeros((n, 4, 4))
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    out[:, 1, 0], out[:, 2, 0], out[:, 3, 0] = x, y, z
    out[:, 0, 1], out[:, 0, 2], out[:, 0, 3] = -x, -y, -z
    out[:, 1, 2], out[:, 1, 3], out[:, 2, 1], out[:, 2, 3], out[:, 3, 1], out[:, 3, 2] = -z, y, z, -x, -y, x
    return out


def _Wb(v: F64) -> F64:
    n = len(v)
    out = np.zeros((n, 4, 4))
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    out[:, 1, 0], out[:, 2, 0], out[:, 3, 0] = x, y, z
    out[:, 0, 1], out[:, 0, 2], out[:, 0, 3] = -x, -y, -z
    out[:, 1, 2], out[:, 1, 3], out[:, 2, 1], out[:, 2, 3], out[:, 3, 1], out[:, 3, 2] = z, -y, -z, x, y, -x
    return out


def dual_quaternion_from_pose(pose: Pose) -> tuple[F64, F64]:
    """(r, s) of ``T_cam_beacon``: r = quat(R), s = ½ (0, t) r."""
    r = matrix_to_quat(pose.R)
    s = 0.5 * quat_mul(np.array([0.0, *pose.t]), r)
    return r, s


def pose_from_dual_quaternion(r: F64, s: F64) -> Pose:
    """Formulas 8 and 9: R from W(r)ᵀQ(r), t from 2 W(r)ᵀ s."""
    n = float(np.linalg.norm(r))
    r, s = r / n, s / n
    t = 2.0 * (W(r).T @ s)
    return Pose(quat_to_matrix(r), t[1:])


class DualQuaternionSolver:
    """Paper section 2.2. See the module docstring."""

    name = "dual-quaternion"

    def __init__(self, max_iter: int = 15) -> None:
        self.max_iter = max_iter

    def _solve_from(self, xy: F64, object_mm: F64, start: Pose) -> Pose:
        n = len(xy)
        normals = np.zeros((2 * n, 3))
        normals[0::2, 0] = 1.0
        normals[0::2, 2] = -xy[:, 0]
        normals[1::2, 1] = 1.0
        normals[1::2, 2] = -xy[:, 1]
        Bm = np.transpose(_Qb(normals), (0, 2, 1))  # B_i, D_i = Q(m)ᵀ
        Wm = _Wb(np.repeat(object_mm, 2, axis=0))
        A = Bm @ Wm  # A_i, C_i = Q(m)ᵀ W(M)
        As = A + np.transpose(A, (0, 2, 1))
        r, s = dual_quaternion_from_pose(start)
        for _ in range(self.max_iter):
            # weights 1/Z_i of the current estimate turn plane distances into image-plane residuals
            p = pose_from_dual_quaternion(r, s)
            z = p.transform(object_mm)[:, 2]
            w = np.repeat(1.0 / np.where(z > 1e-6, z, 1e-6), 2)
            Ar = A @ r  # (2n, 4)
            Bs = Bm @ s
            e = w * (Ar @ r + 2.0 * (Bs @ r))
            Jr = w[:, None] * (As @ r + 2.0 * Bs)
            Js = w[:, None] * (2.0 * np.einsum("kij,i->kj", Bm, r))
            J = np.concatenate([Jr, Js], axis=1)  # (2n, 8)
            C = np.zeros((2, 8))
            C[0, :4] = 2.0 * r
            C[1, :4] = s
            C[1, 4:] = r
            c = np.array([r @ r - 1.0, r @ s])
            K = np.zeros((10, 10))
            K[:8, :8] = J.T @ J + 1e-12 * np.eye(8)
            K[:8, 8:] = C.T
            K[8:, :8] = C
            rhs = np.concatenate([-J.T @ e, -c])
            try:
                d = np.linalg.solve(K, rhs)[:8]
            except np.linalg.LinAlgError:
                break
            r = r + d[:4]
            s = s + d[4:]
            # project back onto the constraint manifold (r·r = 1, r·s = 0) after the linearised step
            nr = float(np.linalg.norm(r))
            r, s = r / nr, s / nr
            s = s - (r @ s) * r
            if float(d @ d) < 1e-20:
                break
        return pose_from_dual_quaternion(r, s)

    def solve(self, image_px: F64, object_mm: F64, camera: IRCamera, initial: Pose | None = None) -> Pose | None:
        n = len(image_px)
        if n < 3 or (n == 3 and initial is None):
            return None
        xy = camera.normalize(image_px)
        starts = [initial] if initial is not None else initial_pose(image_px, object_mm, camera)
        best: tuple[Pose, float] | None = None
        for st in starts:
            p = self._solve_from(xy, object_mm, st)
            if not np.isfinite(p.t).all():
                continue
            e = reprojection_error(p, image_px, object_mm, camera)
            if best is None or e < best[1]:
                best = (p, e)
        return None if best is None or not np.isfinite(best[1]) else best[0]
