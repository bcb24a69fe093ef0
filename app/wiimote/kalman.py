"""Constant-velocity Kalman filter on a 6-DoF pose (paper section 2.3, "standard Kalman model"), with the
rotation handled as an error state (multiplicative EKF, Markley 2003).

What is filtered is the Wiimote's pose in the beacon frame, ``T_beacon_cam`` (position ``p`` mm, orientation
``q`` wxyz = R_beacon_cam): that is the hand that moves, so constant velocity is a sensible motion model for it.
State: nominal ``p, v`` (mm, mm/s), ``q``, ``ω`` (rad/s, camera axes) and a 12-vector error state
``[δp, δv, δθ, δω]`` with covariance ``P``; ``q_true = q ⊗ exp(δθ/2)`` (δθ in camera axes). Process noise is
white acceleration (``accel_mm_s2``) and white angular acceleration (``ang_accel_rad_s2``). Measurements are a
pose from a solver with its full 6x6 covariance (the Cramér-Rao bound of that frame, :func:`measurement_cov`),
so the depth-heavy, rotation-translation-correlated uncertainty of a 4-LED fix is weighted correctly.

Time is passed in (``t_ns``); the filter never reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.wiimote import fastpath
from app.wiimote.camera import IRCamera
from app.wiimote.pose import Pose
from app.wiimote.rotation import exp_so3, log_so3, matrix_to_quat, quat_mul, quat_to_matrix

__all__ = ["KalmanSettings", "PoseKalman", "cov_beacon_cam_from_information", "measurement_cov"]

F64 = npt.NDArray[np.float64]


def measurement_cov(pose_beacon_cam: Pose, leds_mm: F64, camera: IRCamera, sigma_px: float) -> F64:
    """6x6 covariance of (δp mm, δθ rad) of ``T_beacon_cam`` from one frame with pixel noise ``sigma_px``.

    Perturbation model: ``p' = p + δp`` (beacon frame), ``R' = R exp([δθ])`` (camera axes). The camera-frame
    point is ``X = Rᵀ (M - p)``, so ``∂X/∂δp = -Rᵀ`` and ``∂X/∂δθ = [X]×``.
    """
    R, p = pose_beacon_cam.R, pose_beacon_cam.t
    X = (leds_mm - p) @ R
    iz = 1.0 / X[:, 2]
    x, y = X[:, 0] * iz, X[:, 1] * iz
    n = len(X)
    dpi = np.zeros((n, 2, 3))
    dpi[:, 0, 0] = camera.fx * iz
    dpi[:, 0, 2] = -camera.fx * x * iz
    dpi[:, 1, 1] = camera.fy * iz
    dpi[:, 1, 2] = -camera.fy * y * iz
    dX = np.zeros((n, 3, 6))
    dX[:, :, :3] = -R.T
    a, b, c = X[:, 0], X[:, 1], X[:, 2]
    dX[:, 0, 4], dX[:, 0, 5] = -c, b  # [X]x
    dX[:, 1, 3], dX[:, 1, 5] = c, -a
    dX[:, 2, 3], dX[:, 2, 4] = -b, a
    J = np.einsum("nij,njk->nik", dpi, dX).reshape(2 * n, 6)
    H = J.T @ J
    try:
        return sigma_px**2 * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return sigma_px**2 * np.linalg.pinv(H)


def cov_beacon_cam_from_information(pose_cam_beacon: Pose, info: F64, sigma_px: float) -> F64:
    """:func:`measurement_cov` from a solver's JᵀJ over ``T_cam_beacon``'s (δθ_L, δt) (``R' = exp(δθ) R``).

    With ``T_beacon_cam = (Rᵀ, -Rᵀt)``: ``δθ_R = -δθ_L`` and ``δp = -Rᵀ δt - Rᵀ[t]× δθ_L``; the covariance is
    mapped through that Jacobian A: ``σ² A (JᵀJ)⁻¹ Aᵀ``.
    """
    R, t = pose_cam_beacon.R, pose_cam_beacon.t
    if fastpath.active():
        cov, ok = fastpath.cov_from_information(
            np.ascontiguousarray(R), np.ascontiguousarray(t), np.ascontiguousarray(info), sigma_px
        )
        if ok:
            return cov  # type: ignore[no-any-return]
    Rt = R.T
    A = np.zeros((6, 6))
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    A[0:3, 0:3] = -Rt @ tx
    A[0:3, 3:6] = -Rt
    A[3:6, 0:3] = -np.eye(3)
    try:
        C = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        C = np.linalg.pinv(info)
    return sigma_px**2 * (A @ C @ A.T)


@dataclass(frozen=True, slots=True)
class KalmanSettings:
    """Process noise and gating.

    Tuned on the robot sweep of ``bench/pose.py`` (0.5 px noise, default beacon): lower noise averages more
    frames when the hand is still (rotation error 0.12° -> 0.05°) at the price of lag when it moves (time
    constant about (r/q)^(1/4): ~0.2 s here). A fix further than ``gate_chi2`` from the prediction re-initialises
    the filter, so a fast hand motion snaps instead of dragging behind. Raise both noises for a snappier feel.
    """

    accel_mm_s2: float = 100.0
    ang_accel_rad_s2: float = 0.1
    reset_after_s: float = 0.5  # no measurement for this long -> the next one re-initialises
    gate_chi2: float = 200.0  # Mahalanobis² of a fix beyond which it re-initialises (teleport / re-acquisition)


class PoseKalman:
    """See the module docstring. ``update`` returns the filtered ``T_beacon_cam``."""

    def __init__(self, settings: KalmanSettings | None = None) -> None:
        self.settings = settings or KalmanSettings()
        self.t_ns: int | None = None
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.w = np.zeros(3)
        self.P = np.eye(12)
        self._I = np.eye(12)
        self._q_cache: tuple[float, F64] | None = None
        self._f_cache: tuple[float, F64] | None = None
        self._idx = np.array([0, 1, 2, 6, 7, 8])
        self.resets = 0  # re-initialisations (gap, gate or singular innovation), for diagnostics
        self.last_chi2 = float("nan")

    @property
    def initialised(self) -> bool:
        return self.t_ns is not None

    def reset(self) -> None:
        self.t_ns = None

    def pose(self) -> Pose:
        return Pose(quat_to_matrix(self.q), self.p.copy())

    def predicted(self, t_ns: int) -> Pose | None:
        """The pose extrapolated to ``t_ns`` without changing the state (``None`` before the first fix)."""
        if self.t_ns is None or (t_ns - self.t_ns) * 1e-9 > self.settings.reset_after_s:
            return None
        dt = max(0.0, (t_ns - self.t_ns) * 1e-9)
        if fastpath.active():
            R, p = fastpath.predicted(self.q, self.w, self.p, self.v, float(dt))
            return Pose(R, p)
        R = quat_to_matrix(self.q) @ exp_so3(self.w * dt)
        return Pose(R, self.p + self.v * dt)

    def _process_noise(self, dt: float) -> F64:
        # white acceleration / angular acceleration, integrated over dt (cached: dt is nearly always 10 ms)
        if self._q_cache is not None and self._q_cache[0] == dt:
            return self._q_cache[1]
        qa, qw = self.settings.accel_mm_s2**2, self.settings.ang_accel_rad_s2**2
        d3, d2 = dt**3 / 3.0, dt**2 / 2.0
        Qm = np.zeros((12, 12))
        for off, s in ((0, qa), (6, qw)):
            for i in range(3):
                a, b = off + i, off + 3 + i
                Qm[a, a], Qm[a, b], Qm[b, a], Qm[b, b] = d3 * s, d2 * s, d2 * s, dt * s
        self._q_cache = (dt, Qm)
        return Qm

    def _predict(self, t_ns: int) -> None:
        assert self.t_ns is not None
        dt = max(0.0, (t_ns - self.t_ns) * 1e-9)
        self.t_ns = t_ns
        if dt == 0.0:
            return
        self.p = self.p + self.v * dt
        half = 0.5 * self.w * dt
        ang = float(np.linalg.norm(half))
        dq = np.array([math.cos(ang), *(half * (math.sin(ang) / ang if ang > 1e-12 else 1.0))])
        self.q = quat_mul(self.q, dq)
        self.q /= np.linalg.norm(self.q)
        if self._f_cache is None or self._f_cache[0] != dt:
            F0 = self._I.copy()
            F0[0:3, 3:6] = np.eye(3) * dt
            F0[6:9, 9:12] = np.eye(3) * dt
            self._f_cache = (dt, F0)
        F = self._f_cache[1].copy()
        F[6:9, 6:9] = exp_so3(-self.w * dt)
        self.P = F @ self.P @ F.T + self._process_noise(dt)

    def update(self, t_ns: int, meas: Pose, cov: F64) -> Pose:
        """Fuse one measured ``T_beacon_cam`` with covariance ``cov`` (6x6 over δp, δθ) taken at ``t_ns``."""
        s = self.settings
        if self.t_ns is None or (t_ns - self.t_ns) * 1e-9 > s.reset_after_s:
            return self._init(t_ns, meas, cov)
        if fastpath.active():
            return self._update_fast(t_ns, meas, cov)
        self._predict(t_ns)
        Rn = quat_to_matrix(self.q)
        y = np.concatenate([meas.t - self.p, log_so3(Rn.T @ meas.R)])
        Pm = self.P
        # H selects δp (0:3) and δθ (6:9)
        idx = self._idx
        S = Pm[np.ix_(idx, idx)] + cov
        try:
            Si = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return self._init(t_ns, meas, cov)
        self.last_chi2 = float(y @ Si @ y)
        if self.last_chi2 > s.gate_chi2:
            self.resets += 1
            return self._init(t_ns, meas, cov)
        K = Pm[:, idx] @ Si
        dx = K @ y
        self.p = self.p + dx[0:3]
        self.v = self.v + dx[3:6]
        dth = dx[6:9]
        self.q = matrix_to_quat(Rn @ exp_so3(dth))
        self.w = self.w + dx[9:12]
        P = Pm - K @ Pm[idx, :]
        self.P = 0.5 * (P + P.T)  # symmetrised: the short form is as good as Joseph's at this conditioning
        return self.pose()

    def _update_fast(self, t_ns: int, meas: Pose, cov: F64) -> Pose:
        assert self.t_ns is not None
        dt = max(0.0, (t_ns - self.t_ns) * 1e-9)
        self._process_noise(dt)
        if self._f_cache is None or self._f_cache[0] != dt:
            F0 = self._I.copy()
            F0[0:3, 3:6] = np.eye(3) * dt
            F0[6:9, 9:12] = np.eye(3) * dt
            self._f_cache = (dt, F0)
        assert self._q_cache is not None
        p, v, q, w, P, chi2, status = fastpath.kalman_step(
            self.p,
            self.v,
            self.q,
            self.w,
            self.P,
            dt,
            self._f_cache[1],
            self._q_cache[1],
            np.ascontiguousarray(meas.t),
            np.ascontiguousarray(meas.R),
            np.ascontiguousarray(cov),
            self.settings.gate_chi2,
        )
        self.last_chi2 = float(chi2)
        if status != 0:
            if status == 1:
                self.resets += 1
            return self._init(t_ns, meas, cov)
        self.t_ns = t_ns
        self.p, self.v, self.q, self.w, self.P = p, v, q, w, P
        return Pose(quat_to_matrix(q), p.copy())

    def _init(self, t_ns: int, meas: Pose, cov: F64) -> Pose:
        self.t_ns = t_ns
        self.p = meas.t.copy()
        self.v = np.zeros(3)
        self.q = matrix_to_quat(meas.R)
        self.w = np.zeros(3)
        self.P = np.zeros((12, 12))
        self.P[0:3, 0:3] = cov[0:3, 0:3]
        self.P[6:9, 6:9] = cov[3:6, 3:6]
        self.P[0:3, 6:9] = cov[0:3, 3:6]
        self.P[6:9, 0:3] = cov[3:6, 0:3]
        self.P[3:6, 3:6] = np.eye(3) * 500.0**2
        self.P[9:12, 9:12] = np.eye(3) * 3.0**2
        return self.pose()
