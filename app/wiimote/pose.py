"""The pose type, the :class:`PoseSolver` interface, and what every solver shares (reprojection, Jacobian,
covariance, initialisation).

Convention (stated once for :mod:`app.wiimote`): a :class:`Pose` is ``T_cam_beacon``, the beacon in the IR
camera frame: ``X_cam = R @ X_beacon + t``; camera frame OpenCV (x right, y down, z forward), mm; image
pixels OpenCV (u right, v down) after the sensor's mirrored x is undone. The Wiimote's pose relative to the
beacon is the inverse, ``T_beacon_cam`` (:meth:`Pose.inverse`), and that is what :mod:`app.wiimote.stream`
publishes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
import numpy.typing as npt

from app.wiimote.camera import IRCamera
from app.wiimote.rotation import log_so3, matrix_to_quat

__all__ = [
    "Pose",
    "PoseSolver",
    "initial_pose",
    "pose_covariance",
    "posit_batch",
    "reprojection_error",
    "reprojection_jacobian",
]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class Pose:
    """``T_cam_beacon``: rotation ``R`` (3, 3) and translation ``t`` (3,) in mm."""

    R: F64
    t: F64

    def inverse(self) -> Pose:
        """``T_beacon_cam``: the camera (Wiimote) in the beacon frame."""
        Rt = self.R.T
        return Pose(Rt, -Rt @ self.t)

    @property
    def rvec(self) -> F64:
        """Rodrigues rotation vector (rad) of ``R``."""
        return log_so3(self.R)

    @property
    def quat_wxyz(self) -> F64:
        return matrix_to_quat(self.R)

    def transform(self, pts: F64) -> F64:
        """(N, 3) beacon points -> camera frame."""
        return pts @ self.R.T + self.t


@runtime_checkable
class PoseSolver(Protocol):
    """Pose from 2D-3D correspondences of one frame.

    ``image_px`` (N, 2) pixels and ``object_mm`` (N, 3) beacon points, row i matching row i, N = 3 or 4.
    ``initial`` is a guess (the previous or predicted pose); with N = 3 a solver may need it. Returns ``None``
    when it cannot give a pose (too few points, degenerate layout, no convergence).
    """

    name: str

    def solve(self, image_px: F64, object_mm: F64, camera: IRCamera, initial: Pose | None = None) -> Pose | None: ...


def reprojection_error(pose: Pose, image_px: F64, object_mm: F64, camera: IRCamera) -> float:
    """RMS reprojection error in pixels (inf if a point is behind the camera)."""
    uv = camera.project(pose.transform(object_mm))
    if not np.isfinite(uv).all():
        return float("inf")
    return float(np.sqrt(np.mean(np.sum((uv - image_px) ** 2, axis=1))))


def reprojection_jacobian(pose: Pose, object_mm: F64, camera: IRCamera) -> tuple[F64, F64]:
    """Projections (N, 2) and their Jacobian (2N, 6) w.r.t. (δθ, δt) with ``R' = exp(δθ) R``, ``t' = t + δt``."""
    RM = object_mm @ pose.R.T
    X = RM + pose.t
    z = X[:, 2]
    iz = 1.0 / z
    x, y = X[:, 0] * iz, X[:, 1] * iz
    uv = np.stack([camera.fx * x + camera.cx, camera.fy * y + camera.cy], axis=1)
    n = len(X)
    dpi = np.zeros((n, 2, 3))
    dpi[:, 0, 0] = camera.fx * iz
    dpi[:, 0, 2] = -camera.fx * x * iz
    dpi[:, 1, 1] = camera.fy * iz
    dpi[:, 1, 2] = -camera.fy * y * iz
    # d(exp(δθ) RM)/dδθ = -[RM]x
    a, b, c = RM[:, 0], RM[:, 1], RM[:, 2]
    dX = np.zeros((n, 3, 6))
    dX[:, 0, 1], dX[:, 0, 2] = c, -b
    dX[:, 1, 0], dX[:, 1, 2] = -c, a
    dX[:, 2, 0], dX[:, 2, 1] = b, -a
    dX[:, 0, 3] = dX[:, 1, 4] = dX[:, 2, 5] = 1.0
    J = np.einsum("nij,njk->nik", dpi, dX).reshape(2 * n, 6)
    return uv, J


def pose_covariance(pose: Pose, object_mm: F64, camera: IRCamera, sigma_px: float) -> F64:
    """Cramér-Rao bound (6, 6) of (δθ rad, δt mm) for isotropic Gaussian pixel noise ``sigma_px``.

    The inverse Fisher information ``σ² (JᵀJ)⁻¹`` of the reprojection model; the least-squares solution
    attains it to first order.
    """
    _, J = reprojection_jacobian(pose, object_mm, camera)
    return np.asarray(sigma_px**2 * np.linalg.pinv(J.T @ J), dtype=np.float64)


def posit_batch(norm_xy: F64, object_mm: F64, iterations: int = 12) -> tuple[F64, F64]:
    """DeMenthon-Davis POSIT for 4 non-coplanar points, batched over hypotheses.

    ``norm_xy`` (H, 4, 2) normalised image coordinates of H correspondence hypotheses, all against the same
    ``object_mm`` (4, 3). Returns R (H, 3, 3) and t (H, 3) of ``T_cam_beacon``. Used to initialise the
    iterative solvers and to rank correspondence hypotheses.
    """
    A = object_mm[1:] - object_mm[0]
    B = np.linalg.inv(A)  # (3, 3): non-coplanar beacon
    h = norm_xy.shape[0]
    eps = np.zeros((h, 4))
    x, y = norm_xy[..., 0], norm_xy[..., 1]
    for _ in range(iterations):
        xp = x * (1 + eps)
        yp = y * (1 + eps)
        I_ = (xp[:, 1:] - xp[:, :1]) @ B.T
        J_ = (yp[:, 1:] - yp[:, :1]) @ B.T
        n1 = np.linalg.norm(I_, axis=1, keepdims=True)
        n2 = np.linalg.norm(J_, axis=1, keepdims=True)
        i = I_ / n1
        j = J_ / n2
        k = np.cross(i, j)
        k /= np.linalg.norm(k, axis=1, keepdims=True)
        z0 = 2.0 / (n1 + n2)[:, 0]
        eps = np.concatenate([np.zeros((h, 1)), (A @ k.T).T / z0[:, None]], axis=1)
    j = np.cross(k, i)
    R = np.stack([i, j, k], axis=1)
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    t = np.stack([x[:, 0] * z0, y[:, 0] * z0, z0], axis=1) - np.einsum("hij,j->hi", R, object_mm[0])
    return R, t


def _planar_candidates(image_px: F64, object_mm: F64, camera: IRCamera) -> list[Pose]:
    # IPPE returns both poses of the planar two-fold ambiguity; needs the object in its own z = 0 plane.
    c = object_mm.mean(axis=0)
    _, _, Vt = np.linalg.svd(object_mm - c)
    if np.linalg.det(Vt) < 0:
        Vt[2] *= -1
    local = (object_mm - c) @ Vt.T
    local[:, 2] = 0.0
    try:
        _n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            local.reshape(-1, 1, 3),
            image_px.reshape(-1, 1, 2).astype(np.float64),
            camera.K,
            None,
            flags=cv2.SOLVEPNP_IPPE,
        )
    except cv2.error:
        return []
    out = []
    for rv, tv in zip(rvecs, tvecs, strict=False):
        Rl, _ = cv2.Rodrigues(rv)
        R = Rl @ Vt
        out.append(Pose(R, tv.reshape(3) - R @ c))
    return out


def initial_pose(image_px: F64, object_mm: F64, camera: IRCamera) -> list[Pose]:
    """Candidate starting poses for 4 correspondences without a prior: POSIT (non-coplanar beacon) or both
    IPPE poses (planar beacon). Empty when N != 4."""
    if len(image_px) != 4:
        return []
    s = np.linalg.svd(object_mm - object_mm.mean(axis=0), compute_uv=False)
    if s[2] < 0.01 * s[0]:
        return _planar_candidates(image_px, object_mm, camera)
    R, t = posit_batch(camera.normalize(image_px)[None], object_mm)
    return [Pose(R[0], t[0])]
