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

__all__ = [
    "KalmanSettings",
    "PoseKalman",
    "cov_beacon_cam_from_information",
    "measurement_cov",
    "reprojection_jacobian_beacon_cam",
]

F64 = npt.NDArray[np.float64]


def measurement_cov(pose_beacon_cam: Pose, leds_mm: F64, camera: IRCamera, sigma_px: float) -> F64:
    """6x6 covariance of (δp mm, δθ rad) of ``T_beacon_cam`` from one frame with pixel noise ``sigma_px``.

    Perturbation model: ``p' = p + δp`` (beacon frame), ``R' = R exp([δθ])`` (camera axes). The camera-frame
    point is ``X = Rᵀ (M - p)``, so ``∂X/∂δp = -Rᵀ`` and ``∂X/∂δθ = [X]×``.
    """
    _, J = reprojection_jacobian_beacon_cam(pose_beacon_cam, leds_mm, camera)
    H = J.T @ J
    try:
        return np.asarray(sigma_px**2 * np.linalg.inv(H), dtype=np.float64)
    except np.linalg.LinAlgError:
        return np.asarray(sigma_px**2 * np.linalg.pinv(H), dtype=np.float64)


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
    """Process noise and innovation gating.

    Process noise: lower values average more frames when the hand is still at the price of lag when it moves
    (time constant about (r/q)^(1/4)). The values were tuned on ``bench/pose.py``'s *tuning* seeds, scoring held
    and moving frames alike; the benchmark reports on other seeds (see docs/wiimote.md).

    Gating (every update): ``chi2`` is the innovation's squared Mahalanobis distance (6 degrees of freedom for
    a pose fix, 2k for k reprojected LEDs). Beyond ``gate_chi2`` the measurement's covariance is inflated until
    the distance equals the gate (a Huber-like bounded update), so one frame, however wrong, moves the state
    by at most ``sqrt(gate_chi2)`` standard deviations of the prediction (``tests/wiimote/test_kalman.py``).
    Only ``reinit_after`` consecutive gated full (4-LED) fixes re-initialise the filter on the newest fix (a
    real jump, e.g. the hand re-entering the view); a partial (3-LED) frame never does.
    """

    accel_mm_s2: float = 2000.0  # bench/pose.py --tune on its tuning seeds (bench/results/pose_tuning.json)
    ang_accel_rad_s2: float = 0.5
    reset_after_s: float = 0.5  # no measurement for this long -> the next one re-initialises
    gate_chi2: float = 22.5  # χ²(6) at p = 0.999
    reinit_after: int = 8  # consecutive gated 4-LED fixes that re-initialise (80 ms at 100 Hz)


# χ² quantiles at p = 0.999 by degrees of freedom, for the reprojection update of k LEDs (2k dof)
_CHI2_999 = {2: 13.82, 4: 18.47, 6: 22.46, 8: 26.12}


def _inflation(A: F64, R: F64, y: F64, gate: float) -> tuple[float, F64, float]:
    """The smallest ``α ≥ 1`` with ``yᵀ(A + αR)⁻¹y ≤ gate`` (to 1 %): returns (α, (A + αR)⁻¹, χ² at α=1)."""
    Si: F64 = np.asarray(np.linalg.inv(A + R), dtype=np.float64)
    chi2 = float(y @ Si @ y)
    if chi2 <= gate:
        return 1.0, Si, chi2
    lo, hi = 1.0, chi2 / gate
    # the distance falls monotonically in α; bracket the root by doubling, then bisect
    for _ in range(60):
        Si_hi: F64 = np.asarray(np.linalg.inv(A + hi * R), dtype=np.float64)
        if float(y @ Si_hi @ y) <= gate:
            break
        lo, hi = hi, hi * 2.0
    for _ in range(30):  # bisection in log α
        mid = math.sqrt(lo * hi)
        Si_m: F64 = np.asarray(np.linalg.inv(A + mid * R), dtype=np.float64)
        if float(y @ Si_m @ y) <= gate:
            hi, Si_hi = mid, Si_m
        else:
            lo = mid
        if hi / lo < 1.01:
            break
    return hi, Si_hi, chi2


def reprojection_jacobian_beacon_cam(pose_beacon_cam: Pose, leds_mm: F64, camera: IRCamera) -> tuple[F64, F64]:
    """Projections (k, 2) of ``leds_mm`` seen from ``T_beacon_cam`` and their Jacobian (2k, 6) over (δp, δθ)
    with the perturbation model of :func:`measurement_cov`. Skew is taken as 0 (the paper's s = 0)."""
    R, p = pose_beacon_cam.R, pose_beacon_cam.t
    X = (leds_mm - p) @ R
    iz = 1.0 / X[:, 2]
    x, y = X[:, 0] * iz, X[:, 1] * iz
    n = len(X)
    uv = np.stack([camera.fx * x + camera.cx, camera.fy * y + camera.cy], axis=1)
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
    return uv, np.einsum("nij,njk->nik", dpi, dX).reshape(2 * n, 6)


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
        self.gated = 0  # updates whose innovation was beyond the gate (bounded by inflating their covariance)
        self.partial_updates = 0  # reprojection updates from fewer than 4 LEDs
        self.point_updates = 0  # reprojection updates of any size (a planar beacon's 4-LED frames too)
        self.last_chi2 = float("nan")  # the last update's innovation χ² (before any inflation)
        self.last_logdet = float("nan")  # and log det of its innovation covariance (a model likelihood, imm.py)
        self.last_gated = False  # whether the last update was beyond the gate
        self._gated_run = 0

    @property
    def initialised(self) -> bool:
        return self.t_ns is not None

    def reset(self) -> None:
        self.t_ns = None

    def pose(self) -> Pose:
        return Pose(quat_to_matrix(self.q), self.p.copy())

    def _stale(self, t_ns: int) -> bool:
        return self.t_ns is None or (t_ns - self.t_ns) * 1e-9 > self.settings.reset_after_s

    def predicted(self, t_ns: int) -> Pose | None:
        """The pose extrapolated to ``t_ns`` without changing the state (``None`` before the first fix)."""
        if self.t_ns is None or self._stale(t_ns):
            return None
        dt = max(0.0, (t_ns - self.t_ns) * 1e-9)
        if fastpath.active():
            R, p = fastpath.predicted(self.q, self.w, self.p, self.v, float(dt))
            return Pose(R, p)
        R = quat_to_matrix(self.q) @ exp_so3(self.w * dt)
        return Pose(R, self.p + self.v * dt)

    def prior(self, t_ns: int) -> tuple[Pose, F64] | None:
        """The predicted pose and its 12x12 error covariance at ``t_ns``, state unchanged (``None`` if stale)."""
        pose = self.predicted(t_ns)
        if pose is None or self.t_ns is None:
            return None
        dt = max(0.0, (t_ns - self.t_ns) * 1e-9)
        if dt == 0.0:
            return pose, self.P.copy()
        F = self._I.copy()
        F[0:3, 3:6] = np.eye(3) * dt
        F[6:9, 9:12] = np.eye(3) * dt
        F[6:9, 6:9] = exp_so3(-self.w * dt)
        return pose, F @ self.P @ F.T + self._process_noise(dt)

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
        """Fuse one measured ``T_beacon_cam`` with covariance ``cov`` (6x6 over δp, δθ) taken at ``t_ns``.

        Gated as :class:`KalmanSettings` says: an innovation beyond ``gate_chi2`` is down-weighted to the gate."""
        if self._stale(t_ns):
            return self._init(t_ns, meas, cov)
        if fastpath.active():
            out = self._update_fast(t_ns, meas, cov)
            if out is not None:
                return out
        return self._update_ref(t_ns, meas, cov)

    def _update_ref(self, t_ns: int, meas: Pose, cov: F64) -> Pose:
        s = self.settings
        self._predict(t_ns)
        Rn = quat_to_matrix(self.q)
        y = np.concatenate([meas.t - self.p, log_so3(Rn.T @ meas.R)])
        Pm = self.P
        # H selects δp (0:3) and δθ (6:9)
        idx = self._idx
        try:
            alpha, Si, chi2 = _inflation(Pm[np.ix_(idx, idx)], cov, y, s.gate_chi2)
        except np.linalg.LinAlgError:
            return self._init(t_ns, meas, cov)
        self.last_chi2 = chi2
        self.last_logdet = float(np.linalg.slogdet(Pm[np.ix_(idx, idx)] + cov)[1])
        self.last_gated = alpha > 1.0
        if alpha > 1.0:
            self.gated += 1
            self._gated_run += 1
            if self._gated_run >= s.reinit_after:  # the hand really is elsewhere: snap to it
                self.resets += 1
                return self._init(t_ns, meas, cov)
        else:
            self._gated_run = 0
        K = Pm[:, idx] @ Si
        self._apply(K @ y, Rn)
        P = Pm - K @ Pm[idx, :]
        self.P = 0.5 * (P + P.T)  # symmetrised: the short form is as good as Joseph's at this conditioning
        return self.pose()

    def _apply(self, dx: F64, Rn: F64) -> None:
        self.p = self.p + dx[0:3]
        self.v = self.v + dx[3:6]
        self.q = matrix_to_quat(Rn @ exp_so3(dx[6:9]))
        self.w = self.w + dx[9:12]

    def update_points(self, t_ns: int, image_px: F64, leds_mm: F64, camera: IRCamera, sigma_px: float) -> Pose | None:
        """Fuse a partial frame: the pixels (k, 2) of k LEDs (``leds_mm`` (k, 3), same order), through their
        reprojection from the predicted pose (iterated EKF, 2k scalar measurements, pixel noise ``sigma_px``).

        For frames with fewer than four LEDs: no 3-point pose is solved (P3P has up to four solutions), the
        frame only pulls the prediction along the directions its pixels observe. Gated like :meth:`update`
        (the gate scaled to 2k degrees of freedom) and never re-initialising. ``None`` (and no change) when the
        filter has no recent state or the prediction puts an LED behind the camera.
        """
        if self._stale(t_ns):
            return None
        img = np.asarray(image_px, dtype=float).reshape(-1, 2)
        leds = np.asarray(leds_mm, dtype=float).reshape(-1, 3)
        k = len(img)
        if k == 0 or len(leds) != k:
            raise ValueError(f"update_points needs as many LEDs as pixels, got {len(leds)} and {k}")
        pose0 = self.predicted(t_ns)
        assert pose0 is not None
        if ((leds - pose0.t) @ pose0.R)[:, 2].min() <= 1.0:
            return None
        self._predict(t_ns)
        s = self.settings
        gate = s.gate_chi2 * _CHI2_999.get(2 * k, 2 * k + 3.0 * math.sqrt(4 * k)) / _CHI2_999[6]
        z = img.ravel()
        Rn, p0 = quat_to_matrix(self.q), self.p.copy()
        idx = self._idx
        Pm = self.P
        Pss = Pm[np.ix_(idx, idx)]
        Rm = np.eye(2 * k) * sigma_px**2
        delta = np.zeros(6)
        alpha: float | None = None
        K = np.zeros((12, 2 * k))
        H = np.zeros((2 * k, 6))
        dx = np.zeros(12)
        for _ in range(5):  # iterated EKF: relinearise at the updated pose (converges in 2-3 steps)
            uv, H = reprojection_jacobian_beacon_cam(Pose(Rn @ exp_so3(delta[3:]), p0 + delta[:3]), leds, camera)
            if not np.isfinite(uv).all():
                break
            r = z - uv.ravel()
            A = H @ Pss @ H.T
            if alpha is None:
                try:
                    alpha, _, self.last_chi2 = _inflation(A, Rm, r, gate)
                except np.linalg.LinAlgError:
                    return self.pose()
                self.last_logdet = float(np.linalg.slogdet(A + Rm)[1])
            try:
                Si = np.linalg.inv(A + alpha * Rm)
            except np.linalg.LinAlgError:
                return self.pose()
            K = Pm[:, idx] @ H.T @ Si
            dx = K @ (r + H @ delta)
            step = dx[idx] - delta
            delta = dx[idx]
            if np.abs(step[:3]).max() < 1e-4 and np.abs(step[3:]).max() < 1e-8:
                break
        self.partial_updates += k < 4
        self.point_updates += 1
        self.last_gated = alpha is not None and alpha > 1.0
        if self.last_gated:
            self.gated += 1
        self._apply(dx, Rn)
        P = Pm - K @ H @ Pm[idx, :]
        self.P = 0.5 * (P + P.T)
        return self.pose()

    def _update_fast(self, t_ns: int, meas: Pose, cov: F64) -> Pose | None:
        assert self.t_ns is not None
        dt = max(0.0, (t_ns - self.t_ns) * 1e-9)
        self._process_noise(dt)
        if self._f_cache is None or self._f_cache[0] != dt:
            F0 = self._I.copy()
            F0[0:3, 3:6] = np.eye(3) * dt
            F0[6:9, 9:12] = np.eye(3) * dt
            self._f_cache = (dt, F0)
        assert self._q_cache is not None
        p, v, q, w, P, chi2, logdet, status = fastpath.kalman_step(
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
        self.last_logdet = float(logdet)
        if status == 1:
            return None  # beyond the gate: the reference path bounds the update (rare, so numpy is fine)
        if status != 0:
            return self._init(t_ns, meas, cov)
        self._gated_run = 0
        self.last_gated = False
        self.t_ns = t_ns
        self.p, self.v, self.q, self.w, self.P = p, v, q, w, P
        return Pose(quat_to_matrix(q), p.copy())

    def _init(self, t_ns: int, meas: Pose, cov: F64) -> Pose:
        self.t_ns = t_ns
        self._gated_run = 0
        self.last_chi2, self.last_logdet, self.last_gated = float("nan"), float("nan"), False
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
