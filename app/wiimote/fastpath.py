"""Compiled (numba) kernels for the per-frame hot path: assignment, Gauss-Newton pose, covariance, Kalman step,
the two-model filter's mixing.

At 4 points, 6x6 and 12x12 matrices, numpy's per-call overhead (about 1 µs a call, some 150 calls a frame)
is what a frame costs in Python; these kernels do the same arithmetic in one compiled call each. They mirror the
numpy reference code line by line (``pose_calibrated.gauss_newton``, ``kalman.PoseKalman``,
``correspondence.CorrespondenceTracker.assign``, ``kalman.cov_beacon_cam_from_information``, ``imm.PoseIMM``),
which stays the specification and the fallback: ``tests/wiimote/test_fastpath.py`` checks both give the same numbers.

The kernels are used only after :func:`warm_up` compiled them (or loaded them from numba's on-disk cache):
a cold compile takes seconds, so nothing compiles behind a caller's back; ``bench/pose.py`` warms up, a
long-running service may call ``warm_up()`` once at start. ``enabled`` is False when numba is not installed
(or set it False to force the reference code). Camera skew is taken as 0 here (the paper's s = 0).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.jit import AVAILABLE, njit

__all__ = ["AVAILABLE", "active", "enabled", "warm_up"]

enabled = AVAILABLE
_ready = False


def active() -> bool:
    """True when the compiled kernels are to be used (numba present, enabled, warmed up)."""
    return enabled and _ready


def warm_up() -> float:
    """Compile (or load from cache) every kernel with the argument types the callers use; returns seconds."""
    global _ready
    if not AVAILABLE:
        return 0.0
    import time

    t0 = time.perf_counter()
    R, t = np.eye(3), np.array([0.0, 0.0, 1500.0])
    leds = np.array([[-150.0, 90.0, 0.0], [160.0, 70.0, 0.0], [-50.0, -120.0, 0.0], [40.0, -10.0, -250.0]])
    img = np.array([[400.0, 460.0], [650.0, 450.0], [470.0, 280.0], [550.0, 370.0]])
    gauss_newton(R, t, leds, img, 1320.0, 1320.0, 512.0, 384.0, 4, 1e-7, 1e-4)
    gauss_newton(R, t, leds[:3].copy(), img[:3].copy(), 1320.0, 1320.0, 512.0, 384.0, 4, 1e-7, 1e-4)
    perms = np.zeros((24, 4), dtype=np.intp)
    assign(img, R, t, leds, perms, 1320.0, 1320.0, 512.0, 384.0)
    cov_from_information(R, t, np.eye(6), 0.5)
    kalman_step(
        t,
        t,
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.zeros(3),
        np.eye(12),
        0.01,
        np.eye(12),
        np.eye(12),
        t,
        R,
        np.eye(6),
        200.0,
    )
    predicted(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), t, t, 0.01)
    two = np.zeros((2, 3))
    quats = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    imm_mix(two, two, quats, two, np.stack([np.eye(12), np.eye(12)]), np.full((2, 2), 0.5))
    combine_poses(R, t, R, t, 0.5)
    _ready = True
    return time.perf_counter() - t0


@njit(cache=True, fastmath=False)
def exp_so3(w0: float, w1: float, w2: float) -> np.ndarray:
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-16:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    R = np.empty((3, 3))
    R[0, 0] = 1.0 - b * (w1 * w1 + w2 * w2)
    R[0, 1] = -a * w2 + b * w0 * w1
    R[0, 2] = a * w1 + b * w0 * w2
    R[1, 0] = a * w2 + b * w0 * w1
    R[1, 1] = 1.0 - b * (w0 * w0 + w2 * w2)
    R[1, 2] = -a * w0 + b * w1 * w2
    R[2, 0] = -a * w1 + b * w0 * w2
    R[2, 1] = a * w0 + b * w1 * w2
    R[2, 2] = 1.0 - b * (w0 * w0 + w1 * w1)
    return R


@njit(cache=True)
def mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q[0], q[1], q[2], q[3] = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q[0], q[1], q[2], q[3] = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q[0], q[1], q[2], q[3] = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q[0], q[1], q[2], q[3] = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    sign = -1.0 if q[0] < 0 else 1.0
    for i in range(4):
        q[i] = sign * q[i] / n
    return q


@njit(cache=True)
def quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0 else 0.0
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = 1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)
    return R


@njit(cache=True)
def log_so3(R: np.ndarray) -> np.ndarray:
    q = mat_to_quat(R)
    n = math.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    out = np.empty(3)
    f = 2.0 if n < 1e-12 else 2.0 * math.atan2(n, q[0]) / n
    for i in range(3):
        out[i] = q[i + 1] * f
    return out


@njit(cache=True)
def _mm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B with plain loops (numba compiles BLAS-backed ``@`` slowly; these matrices are 12x12 at most)."""
    n, m, k = A.shape[0], B.shape[1], A.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            s = 0.0
            for r in range(k):
                s += A[i, r] * B[r, j]
            out[i, j] = s
    return out


@njit(cache=True)
def _mmt(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B.T."""
    n, m, k = A.shape[0], B.shape[0], A.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            s = 0.0
            for r in range(k):
                s += A[i, r] * B[j, r]
            out[i, j] = s
    return out


@njit(cache=True)
def _tmm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A.T @ B."""
    n, m, k = A.shape[1], B.shape[1], A.shape[0]
    out = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            s = 0.0
            for r in range(k):
                s += A[r, i] * B[r, j]
            out[i, j] = s
    return out


@njit(cache=True)
def _chol_solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
    """Solve A x = b for symmetric positive definite A (Cholesky, no LAPACK dispatch)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return np.zeros(n), False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x, True


@njit(cache=True)
def _chol_logdet(A: np.ndarray) -> float:
    """log det of a symmetric positive definite A (its Cholesky factor's diagonal); inf if not positive."""
    n = A.shape[0]
    L = np.zeros((n, n))
    out = 0.0
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return np.inf
                L[i, i] = math.sqrt(s)
                out += 2.0 * math.log(L[i, i])
            else:
                L[i, j] = s / L[j, j]
    return out


@njit(cache=True)
def _chol_inv(A: np.ndarray) -> tuple[np.ndarray, bool]:
    n = A.shape[0]
    out = np.empty((n, n))
    e = np.zeros(n)
    for j in range(n):
        e[:] = 0.0
        e[j] = 1.0
        x, ok = _chol_solve(A, e)
        if not ok:
            return out, False
        out[:, j] = x
    return out, True


@njit(cache=True)
def gauss_newton(
    R0: np.ndarray,
    t0: np.ndarray,
    M: np.ndarray,
    img: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    max_iter: int,
    tol_rad: float,
    tol_mm: float,
) -> Any:
    """Mirror of :func:`app.wiimote.pose_calibrated.gauss_newton`: (R, t, energy, JᵀJ, ok)."""
    n = M.shape[0]
    R = R0.copy()
    t = t0.copy()
    r = np.empty(2 * n)
    J = np.empty((2 * n, 6))
    H = np.zeros((6, 6))
    for _ in range(max_iter):
        for i in range(n):
            a = R[0, 0] * M[i, 0] + R[0, 1] * M[i, 1] + R[0, 2] * M[i, 2]
            b = R[1, 0] * M[i, 0] + R[1, 1] * M[i, 1] + R[1, 2] * M[i, 2]
            c = R[2, 0] * M[i, 0] + R[2, 1] * M[i, 1] + R[2, 2] * M[i, 2]
            z = c + t[2]
            if z <= 1e-6:
                return R, t, 0.0, H, False
            iz = 1.0 / z
            x = (a + t[0]) * iz
            y = (b + t[1]) * iz
            r[2 * i] = fx * x + cx - img[i, 0]
            r[2 * i + 1] = fy * y + cy - img[i, 1]
            fu, fv = fx * iz, fy * iz
            J[2 * i, 0] = -fu * x * b
            J[2 * i, 1] = fu * (c + x * a)
            J[2 * i, 2] = -fu * b
            J[2 * i, 3] = fu
            J[2 * i, 4] = 0.0
            J[2 * i, 5] = -fu * x
            J[2 * i + 1, 0] = -fv * (c + y * b)
            J[2 * i + 1, 1] = fv * y * a
            J[2 * i + 1, 2] = fv * a
            J[2 * i + 1, 3] = 0.0
            J[2 * i + 1, 4] = fv
            J[2 * i + 1, 5] = -fv * y
        g = np.zeros(6)
        for p in range(6):
            s = 0.0
            for k in range(2 * n):
                s += J[k, p] * r[k]
            g[p] = -s
            for q in range(p, 6):
                s = 0.0
                for k in range(2 * n):
                    s += J[k, p] * J[k, q]
                H[p, q] = s
                H[q, p] = s
        d, ok = _chol_solve(H, g)
        if not ok:
            return R, t, 0.0, H, False
        R = _mm(exp_so3(d[0], d[1], d[2]), R)
        for i in range(3):
            t[i] += d[3 + i]
        if abs(d[0]) + abs(d[1]) + abs(d[2]) < tol_rad and abs(d[3]) + abs(d[4]) + abs(d[5]) < tol_mm:
            e = 0.0
            for k in range(2 * n):
                s = r[k]
                for p in range(6):
                    s += J[k, p] * d[p]
                e += s * s
            return R, t, e, H, True
    return R, t, 0.0, H, False


@njit(cache=True)
def assign(
    pts: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    leds: np.ndarray,
    perms: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
) -> Any:
    """Mirror of the tracking branch of ``CorrespondenceTracker.assign``: (best permutation index, its max
    squared distance), or (-1, inf) when a projected LED is behind the camera."""
    k = pts.shape[0]
    proj = np.empty((4, 2))
    for j in range(4):
        X = R[0, 0] * leds[j, 0] + R[0, 1] * leds[j, 1] + R[0, 2] * leds[j, 2] + t[0]
        Y = R[1, 0] * leds[j, 0] + R[1, 1] * leds[j, 1] + R[1, 2] * leds[j, 2] + t[1]
        Z = R[2, 0] * leds[j, 0] + R[2, 1] * leds[j, 1] + R[2, 2] * leds[j, 2] + t[2]
        if Z <= 0:
            return -1, np.inf
        proj[j, 0] = fx * X / Z + cx
        proj[j, 1] = fy * Y / Z + cy
    d2 = np.empty((k, 4))
    for i in range(k):
        for j in range(4):
            d2[i, j] = (pts[i, 0] - proj[j, 0]) ** 2 + (pts[i, 1] - proj[j, 1]) ** 2
    best, best_cost, best_max = -1, np.inf, np.inf
    for p in range(perms.shape[0]):
        s, m = 0.0, 0.0
        for i in range(k):
            c = d2[i, perms[p, i]]
            s += c
            if c > m:
                m = c
        if s < best_cost:
            best, best_cost, best_max = p, s, m
    return best, best_max


@njit(cache=True)
def cov_from_information(R: np.ndarray, t: np.ndarray, info: np.ndarray, sigma: float) -> Any:
    """Mirror of :func:`app.wiimote.kalman.cov_beacon_cam_from_information`: (cov, ok)."""
    C, ok = _chol_inv(info)
    if not ok:
        return C, False
    A = np.zeros((6, 6))
    tx = np.zeros((3, 3))
    tx[0, 1], tx[0, 2], tx[1, 0], tx[1, 2], tx[2, 0], tx[2, 1] = -t[2], t[1], t[2], -t[0], -t[1], t[0]
    RtTx = _tmm(R, tx)
    for i in range(3):
        for j in range(3):
            A[i, j] = -RtTx[i, j]
            A[i, 3 + j] = -R[j, i]
        A[3 + i, i] = -1.0
    out = _mmt(_mm(A, C), A)
    for i in range(6):
        for j in range(6):
            out[i, j] *= sigma * sigma
    return out, True


@njit(cache=True)
def kalman_step(
    p: np.ndarray,
    v: np.ndarray,
    q: np.ndarray,
    w: np.ndarray,
    P: np.ndarray,
    dt: float,
    Fbase: np.ndarray,
    Qm: np.ndarray,
    mp: np.ndarray,
    mR: np.ndarray,
    cov: np.ndarray,
    gate: float,
) -> Any:
    """Mirror of ``PoseKalman._predict`` + the update of ``PoseKalman.update``: (p, v, q, w, P, chi2, logdet,
    status) with status 0 = fused, 1 = beyond the gate, 2 = singular innovation; ``logdet`` is log det of the
    innovation covariance (for a model's likelihood, :mod:`app.wiimote.imm`)."""
    p = p.copy()
    v = v.copy()
    q = q.copy()
    w = w.copy()
    if dt > 0.0:
        for i in range(3):
            p[i] += v[i] * dt
        h0, h1, h2 = 0.5 * w[0] * dt, 0.5 * w[1] * dt, 0.5 * w[2] * dt
        ang = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
        f = math.sin(ang) / ang if ang > 1e-12 else 1.0
        b0, b1, b2, b3 = math.cos(ang), h0 * f, h1 * f, h2 * f
        a0, a1, a2, a3 = q[0], q[1], q[2], q[3]
        q[0] = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
        q[1] = a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2
        q[2] = a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1
        q[3] = a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0
        qn = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
        for i in range(4):
            q[i] /= qn
        F = Fbase.copy()
        F[6:9, 6:9] = exp_so3(-w[0] * dt, -w[1] * dt, -w[2] * dt)
        P = _mmt(_mm(F, P), F) + Qm
    Rn = quat_to_mat(q)
    y = np.empty(6)
    for i in range(3):
        y[i] = mp[i] - p[i]
    y[3:6] = log_so3(_tmm(Rn, mR))
    idx = np.array([0, 1, 2, 6, 7, 8])
    S = np.empty((6, 6))
    PH = np.empty((12, 6))
    for a in range(12):
        for b in range(6):
            PH[a, b] = P[a, idx[b]]
    for a in range(6):
        for b in range(6):
            S[a, b] = P[idx[a], idx[b]] + cov[a, b]
    Si, ok = _chol_inv(S)
    if not ok:
        return p, v, q, w, P, np.inf, np.inf, 2
    chi2 = 0.0
    for a in range(6):
        for b in range(6):
            chi2 += y[a] * Si[a, b] * y[b]
    logdet = _chol_logdet(S)
    if chi2 > gate:
        return p, v, q, w, P, chi2, logdet, 1
    K = _mm(PH, Si)
    dx = np.zeros(12)
    for a in range(12):
        for b in range(6):
            dx[a] += K[a, b] * y[b]
    for i in range(3):
        p[i] += dx[i]
        v[i] += dx[3 + i]
        w[i] += dx[9 + i]
    q = mat_to_quat(_mm(Rn, exp_so3(dx[6], dx[7], dx[8])))
    KHP = _mmt(K, PH)  # K @ P[idx, :] (P symmetric)
    Pn = np.empty((12, 12))
    for a in range(12):
        for b in range(12):
            Pn[a, b] = 0.5 * ((P[a, b] - KHP[a, b]) + (P[b, a] - KHP[b, a]))
    return p, v, q, w, Pn, chi2, logdet, 0


@njit(cache=True)
def predicted(q: np.ndarray, w: np.ndarray, p: np.ndarray, v: np.ndarray, dt: float) -> Any:
    """Mirror of ``PoseKalman.predicted``: (R, p) of ``T_beacon_cam`` extrapolated by ``dt``."""
    R = _mm(quat_to_mat(q), exp_so3(w[0] * dt, w[1] * dt, w[2] * dt))
    pn = np.empty(3)
    for i in range(3):
        pn[i] = p[i] + v[i] * dt
    return R, pn


@njit(cache=True)
def imm_mix(p: np.ndarray, v: np.ndarray, q: np.ndarray, w: np.ndarray, P: np.ndarray, wts: np.ndarray) -> Any:
    """Mirror of ``PoseIMM._mix`` for two models: ``p, v, w`` (2, 3), ``q`` (2, 4), ``P`` (2, 12, 12) and
    ``wts[i, j]`` = μ_i|j; returns the mixed (p, v, q, w, P), model j's mixture in its own tangent space."""
    R = np.empty((2, 3, 3))
    R[0] = quat_to_mat(q[0])
    R[1] = quat_to_mat(q[1])
    po, vo, qo, wo, Po = np.empty((2, 3)), np.empty((2, 3)), np.empty((2, 4)), np.empty((2, 3)), np.empty((2, 12, 12))
    for j in range(2):
        ds = np.zeros((2, 12))
        for i in range(2):
            if i == j:
                continue
            th = log_so3(_tmm(R[j], R[i]))
            for a in range(3):
                ds[i, a] = p[i, a] - p[j, a]
                ds[i, 3 + a] = v[i, a] - v[j, a]
                ds[i, 6 + a] = th[a]
                ds[i, 9 + a] = w[i, a] - w[j, a]
        mean = np.zeros(12)
        for i in range(2):
            for a in range(12):
                mean[a] += wts[i, j] * ds[i, a]
        Pn = np.zeros((12, 12))
        for i in range(2):
            for a in range(12):
                ea = ds[i, a] - mean[a]
                for b in range(12):
                    Pn[a, b] += wts[i, j] * (P[i, a, b] + ea * (ds[i, b] - mean[b]))
        for a in range(12):
            for b in range(12):
                Po[j, a, b] = 0.5 * (Pn[a, b] + Pn[b, a])
        for a in range(3):
            po[j, a] = p[j, a] + mean[a]
            vo[j, a] = v[j, a] + mean[3 + a]
            wo[j, a] = w[j, a] + mean[9 + a]
        qo[j] = mat_to_quat(_mm(R[j], exp_so3(mean[6], mean[7], mean[8])))
    return po, vo, qo, wo, Po


@njit(cache=True)
def combine_poses(Ra: np.ndarray, ta: np.ndarray, Rb: np.ndarray, tb: np.ndarray, wb: float) -> Any:
    """Mirror of ``imm._combine``: the pose ``wb`` of the way from a to b (a's tangent space)."""
    th = log_so3(_tmm(Ra, Rb))
    R = _mm(Ra, exp_so3(wb * th[0], wb * th[1], wb * th[2]))
    t = np.empty(3)
    for i in range(3):
        t[i] = ta[i] + wb * (tb[i] - ta[i])
    return R, t
