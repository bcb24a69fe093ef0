"""Two-model pose filter (interacting multiple model, IMM; Blom & Bar-Shalom 1988): a *still* and a *moving*
constant-velocity model of the Wiimote, mixed by how well each explains the frames.

One constant-velocity filter has to choose its process noise: low noise averages many frames while the hand
is still (what the paper's Table 1 measures) but lags when it moves; high noise follows moves but barely
averages. The IMM runs both (:class:`app.wiimote.kalman.PoseKalman` with the ``still`` and ``moving``
:class:`~app.wiimote.kalman.KalmanSettings`) and, every frame:

1. **mixes** them: model j starts from the mixture of both states weighted by ``μ_i Π_ij`` (Π the Markov
   switching matrix, from the switching rates), states compared in model j's error-state tangent space
   (``δθ = log(R_jᵀ R_i)``) and the spread of the means added to the covariance;
2. **updates** each model with the frame (a 4-LED pose fix, or a 3-LED reprojection update: both gated, see
   :class:`~app.wiimote.kalman.KalmanSettings`);
3. **reweights** ``μ_j ∝ c_j Λ_j`` with Λ_j the model's innovation likelihood, made robust: its χ² enters as
   Huber's ρ beyond the gate (linear in the Mahalanobis distance), so one outlier cannot flip the model;
4. **outputs** the μ-weighted pose (again through the tangent space of the more probable model).

Only the moving model's gate counts toward re-initialisation: ``reinit_after`` of its fixes in a row beyond
the gate re-initialise both models on the newest fix. A 3-LED frame never does (as in ``PoseKalman``).

Hand-written: no maintained Python library does an IMM over an error-state (multiplicative) rotation filter
(FilterPy's ``IMMEstimator`` mixes plain vectors and is unmaintained since 2018). Pure: time passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from app.wiimote import fastpath
from app.wiimote.camera import IRCamera
from app.wiimote.kalman import KalmanSettings, PoseKalman
from app.wiimote.pose import Pose
from app.wiimote.rotation import exp_so3, log_so3, matrix_to_quat, quat_to_matrix

__all__ = ["IMMSettings", "PoseIMM"]

F64 = npt.NDArray[np.float64]
_NEVER = 1 << 30  # the models' own re-initialisation is off: the IMM decides


@dataclass(frozen=True, slots=True)
class IMMSettings:
    """The two models and how they switch.

    ``still``/``moving``: each model's process noise (white acceleration mm/s², angular rad/s²) and gate.
    ``to_moving_hz``/``to_still_hz``: switching rates (per second; per frame ``1 - exp(-rate·dt)``).
    ``min_weight``: neither model's probability falls below this (so either can take over within a frame or
    two). Values: ``bench/pose.py --tune`` on its tuning seeds (``bench/results/pose_tuning.json``).
    """

    still: KalmanSettings = field(default_factory=lambda: KalmanSettings(accel_mm_s2=5.0, ang_accel_rad_s2=0.003))
    moving: KalmanSettings = field(default_factory=lambda: KalmanSettings(accel_mm_s2=4000.0, ang_accel_rad_s2=1.0))
    to_moving_hz: float = 1.0
    to_still_hz: float = 1.0
    min_weight: float = 1e-3
    reinit_after: int = 8  # consecutive moving-model fixes beyond its gate that re-initialise (80 ms)


def _huber(chi2: float, gate: float) -> float:
    """Huber's ρ on the Mahalanobis distance d = sqrt(χ²): d² inside the gate, linear beyond it."""
    if not math.isfinite(chi2):
        return 2.0 * gate * 1e3
    return chi2 if chi2 <= gate else 2.0 * math.sqrt(gate * chi2) - gate


class PoseIMM:
    """Drop-in for :class:`PoseKalman` in :class:`app.wiimote.pipeline.PosePipeline`: ``update``,
    ``update_points``, ``predicted``, ``prior``, ``pose``, ``reset``; counters ``gated``, ``partial_updates``,
    ``point_updates``, ``resets``; ``mu`` = (P(still), P(moving)). See the module docstring."""

    def __init__(self, settings: IMMSettings | None = None) -> None:
        self.settings = s = settings or IMMSettings()
        self.models = (
            PoseKalman(replace(s.still, reinit_after=_NEVER)),
            PoseKalman(replace(s.moving, reinit_after=_NEVER)),
        )
        self.mu = np.array([0.5, 0.5])
        self.resets = 0
        self.gated = 0
        self.partial_updates = 0  # 3-LED frames fused through their reprojection
        self.point_updates = 0  # reprojection updates of any size (a planar beacon's 4-LED frames too)
        self.last_chi2 = float("nan")
        self._gated_run = 0
        self._out: Pose | None = None

    # --- the PoseKalman interface -------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self.models[1].initialised

    @property
    def t_ns(self) -> int | None:
        return self.models[1].t_ns

    def reset(self) -> None:
        for m in self.models:
            m.reset()

    def pose(self) -> Pose:
        """The μ-weighted ``T_beacon_cam`` after the last update."""
        return self._out if self._out is not None else self.models[1].pose()

    def predicted(self, t_ns: int) -> Pose | None:
        preds = [m.predicted(t_ns) for m in self.models]
        if preds[0] is None or preds[1] is None:
            return None
        return _combine(preds[0], preds[1], self.mu)

    def prior(self, t_ns: int) -> tuple[Pose, F64] | None:
        """The μ-weighted prediction and its 12x12 covariance (spread of the two means included)."""
        p0, p1 = (m.prior(t_ns) for m in self.models)
        if p0 is None or p1 is None:
            return None
        pr = (p0, p1)
        j = int(np.argmax(self.mu))
        ref = pr[j][0]
        ds = [_delta_pose(ref, p[0], self.models[i]) for i, p in enumerate(pr)]
        mean = self.mu[0] * ds[0] + self.mu[1] * ds[1]
        P = sum(self.mu[i] * (pr[i][1] + np.outer(ds[i] - mean, ds[i] - mean)) for i in range(2))
        return _apply_pose(ref, mean), np.asarray(P, dtype=np.float64)

    def update(self, t_ns: int, meas: Pose, cov: F64) -> Pose:
        """Fuse one measured ``T_beacon_cam`` (6x6 ``cov`` over δp, δθ); see :meth:`PoseKalman.update`."""
        if not self.initialised or self.models[1]._stale(t_ns):
            return self._init(t_ns, meas, cov)
        c = self._mix(t_ns)
        for m in self.models:
            m.update(t_ns, meas, cov)
        mv = self.models[1]
        if mv.last_gated:
            self._gated_run += 1
            if self._gated_run >= self.settings.reinit_after:  # the hand really is elsewhere: snap to it
                self.resets += 1
                return self._init(t_ns, meas, cov)
        else:
            self._gated_run = 0
        self._reweight(c)
        return self._output()

    def update_points(self, t_ns: int, image_px: F64, leds_mm: F64, camera: IRCamera, sigma_px: float) -> Pose | None:
        """A partial (3-LED) frame through both models' reprojection updates; see
        :meth:`PoseKalman.update_points`. ``None`` (no change) without a recent state."""
        if not self.initialised or self.models[1]._stale(t_ns):
            return None
        for m in self.models:  # both must accept the frame before anything changes
            pred = m.predicted(t_ns)
            if pred is None or ((np.asarray(leds_mm, dtype=float) - pred.t) @ pred.R)[:, 2].min() <= 1.0:
                return None
        c = self._mix(t_ns)
        outs = [m.update_points(t_ns, image_px, leds_mm, camera, sigma_px) for m in self.models]
        if outs[0] is None or outs[1] is None:  # cannot happen after the check above; keep the mixed prior
            self.mu = c
            return None
        self.partial_updates += len(np.asarray(image_px).reshape(-1, 2)) < 4
        self.point_updates += 1
        self._reweight(c)
        return self._output()

    # --- the IMM steps ------------------------------------------------------------------------------------
    def _transition(self, t_ns: int) -> F64:
        t0 = self.models[1].t_ns
        dt = 0.0 if t0 is None else max(0.0, (t_ns - t0) * 1e-9)
        a = 1.0 - math.exp(-self.settings.to_moving_hz * dt)
        b = 1.0 - math.exp(-self.settings.to_still_hz * dt)
        return np.array([[1.0 - a, a], [b, 1.0 - b]])

    def _mix(self, t_ns: int) -> F64:
        """Mix the models' states in place; returns the predicted model probabilities c."""
        Pi = self._transition(t_ns)
        c = self.mu @ Pi
        w = (Pi * self.mu[:, None]) / c[None, :]  # w[i, j] = μ_i|j
        m0, m1 = self.models
        if fastpath.active():
            p, v, q, om, P = fastpath.imm_mix(
                np.stack([m0.p, m1.p]), np.stack([m0.v, m1.v]), np.stack([m0.q, m1.q]), np.stack([m0.w, m1.w]),
                np.stack([m0.P, m1.P]), w,
            )  # fmt: skip
            for j, m in enumerate(self.models):
                m.p, m.v, m.q, m.w, m.P = p[j], v[j], q[j], om[j], P[j]
            return np.asarray(c, dtype=np.float64)
        states = [(m.p.copy(), m.v.copy(), quat_to_matrix(m.q), m.w.copy(), m.P.copy()) for m in self.models]
        for j, m in enumerate(self.models):
            pj, vj, Rj, wj, _ = states[j]
            ds = []
            for i in range(2):
                pi, vi, Ri, wi, _ = states[i]
                ds.append(np.concatenate([pi - pj, vi - vj, log_so3(Rj.T @ Ri), wi - wj]))
            mean = w[0, j] * ds[0] + w[1, j] * ds[1]
            P = np.zeros((12, 12))
            for i in range(2):
                e = ds[i] - mean
                P += w[i, j] * (states[i][4] + np.outer(e, e))
            m.p = pj + mean[0:3]
            m.v = vj + mean[3:6]
            m.q = matrix_to_quat(Rj @ exp_so3(mean[6:9]))
            m.w = wj + mean[9:12]
            m.P = 0.5 * (P + P.T)
        return np.asarray(c, dtype=np.float64)

    def _reweight(self, c: F64) -> None:
        logl = []
        for m in self.models:
            ld = m.last_logdet if math.isfinite(m.last_logdet) else 1e6
            logl.append(-0.5 * (_huber(m.last_chi2, m.settings.gate_chi2) + ld))
        top = max(logl)
        mu = [float(c[j]) * math.exp(logl[j] - top) for j in range(2)]
        floor = self.settings.min_weight
        mu = [max(x / sum(mu), floor) for x in mu]
        self.mu = np.array(mu) / sum(mu)
        j = int(np.argmax(self.mu))
        self.last_chi2 = self.models[j].last_chi2
        if self.models[j].last_gated:
            self.gated += 1

    def _output(self) -> Pose:
        a, b = self.models[0].pose(), self.models[1].pose()
        self._out = _combine(a, b, self.mu)
        return self._out

    def _init(self, t_ns: int, meas: Pose, cov: F64) -> Pose:
        for m in self.models:
            m._init(t_ns, meas, cov)
        self.mu = np.array([0.5, 0.5])
        self._gated_run = 0
        self._out = self.models[1].pose()
        return self._out


def _delta_pose(ref: Pose, other: Pose, _m: PoseKalman | None = None) -> F64:
    """12-vector error state of ``other`` about ``ref`` (velocities taken equal: poses only)."""
    d = np.zeros(12)
    d[0:3] = other.t - ref.t
    d[6:9] = log_so3(ref.R.T @ other.R)
    return d


def _apply_pose(ref: Pose, d: F64) -> Pose:
    return Pose(ref.R @ exp_so3(d[6:9]), ref.t + d[0:3])


def _combine(a: Pose, b: Pose, mu: F64) -> Pose:
    """μ-weighted mean of two poses, in the tangent space of the more probable one."""
    if fastpath.active():
        if mu[0] >= mu[1]:
            R, t = fastpath.combine_poses(a.R, a.t, b.R, b.t, float(mu[1]))
        else:
            R, t = fastpath.combine_poses(b.R, b.t, a.R, a.t, float(mu[0]))
        return Pose(R, t)
    if mu[0] >= mu[1]:
        return Pose(a.R @ exp_so3(mu[1] * log_so3(a.R.T @ b.R)), a.t + mu[1] * (b.t - a.t))
    return Pose(b.R @ exp_so3(mu[0] * log_so3(b.R.T @ a.R)), b.t + mu[0] * (a.t - b.t))
