"""Pose benchmark: a variation matrix on held-out seeds, and the paper's Table 1 evaluation (section 3), both on
the simulated Wiimote (simulation: not like for like with the paper's real Wiimote on a robot arm).

Variation matrix (:data:`VARIATIONS`): beacon shapes, LED dropouts, faster motion, noise, distance, with the
estimator on a mis-specified rig (wrong intrinsics and σ) and every frame scored (held and moving; a frame
without a pose counts as the last one shown); per axis median, p99 and max of |error|, the frames with fewer
than 4 LEDs, per seed and the worst seed, for the two-model (still/moving IMM) filter against per-frame PnP and
the one-model Kalman filter on the same frames, and the baseline row of the same run; per row also what an
unbiased estimator at the one-frame Cramér-Rao bound would score on the ratio targets
(:func:`unbiased_floor`). The filter is tuned with ``--tune`` on :data:`TUNING_SEEDS` only; figures come from
:data:`EVAL_SEEDS`.

A robot-arm-like sweep (:func:`app.wiimote.simulated.robot_sweep`: 12 known stations 1-2 m from the beacon,
held 1.2 s, smooth 0.8 s moves) is rendered by the simulator into byte-exact HID reports at 100 Hz with
0.5 px Gaussian noise and integer quantisation; the real decoder, correspondence tracker, every pose method and
the filters run on them in the same run. Errors are measured while a station is held (from 0.3 s after
arrival, as a robot measurement would be), against the simulator's ground truth, for the beacon in the camera
frame (``T_cam_beacon``, OpenCV axes: x right, y down, z depth), as in Table 1: mean |error| and standard
deviation per axis, translation in cm, rotation (about the camera's x, y, z axes) in degrees.

The physical limit: the Cramér-Rao lower bound of one frame's translation (σ² (JᵀJ)⁻¹ of the reprojection
model at the true pose, σ = noise combined with quantisation), and that bound divided by the Kalman filter's
effective averaging (its steady-state variance reduction, measured by a Monte-Carlo run of the same filter on
measurements drawn exactly at the bound). Times: µs per frame of correspondence + pose (+ filter), one core.

Usage: ``.venv/bin/python bench/pose.py [--quick] [--tune] [--matrix-only]``; writes ``bench/results/pose.json``.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from results_io import write_results

from app.wiimote import reports as rp
from app.wiimote.beacon import DEFAULT_BEACON, PLANAR_BEACON, Beacon
from app.wiimote.camera import PAPER_CAMERA, IRCamera
from app.wiimote.imm import IMMSettings, PoseIMM
from app.wiimote.kalman import KalmanSettings, PoseKalman, measurement_cov
from app.wiimote.pipeline import PosePipeline, make_solver
from app.wiimote.pose import Pose, pose_covariance
from app.wiimote.rotation import exp_so3, log_so3
from app.wiimote.simulated import HandPose, SimulatedWiimote, robot_sweep

PAPER = {
    "rot_mean_deg": (0.16212, 0.28624),
    "t_mean_cm": (0.38446, 0.41119, 4.94116),
    "rot_std_deg": (0.40264, 0.53502),
    "t_std_cm": (0.62005, 0.64124, 2.22287),
}
TARGET_T_CM = (0.04, 0.04, 0.5)
TARGET_ROT_DEG = 0.05


@functools.lru_cache(maxsize=48)  # the tuning grid scores the same frames many times
def render(
    beacon: Beacon,
    seconds: float,
    noise_px: float,
    seed: int,
    *,
    camera: IRCamera = PAPER_CAMERA,
    dropout: float = 0.0,
    speed: float = 1.0,
    depth_mm: float | None = None,
) -> list[tuple[int, np.ndarray, Pose, bool]]:
    """Frames (t_ns, points_px, true T_cam_beacon, in_hold) through the real encoder + decoder.

    ``camera`` is the simulated sensor's true intrinsics (the estimator may assume others), ``dropout`` the
    share of frames with one LED missing, ``speed`` runs the sweep that many times faster, ``depth_mm`` puts
    every station at that distance."""

    def traj(t: float) -> HandPose:
        h = robot_sweep(t * speed)
        return h if depth_mm is None else replace(h, z_mm=-depth_mm)

    sim = SimulatedWiimote(beacon, camera, noise_px=noise_px, seed=seed, trajectory=traj, dropout=dropout)
    for out in [*rp.ir_init_sequence(rp.IR_MODE_EXTENDED), rp.encode_report_mode(0x33)]:
        sim.handle_output(out)
    frames = []
    for k in range(int(seconds * 100)):
        t_ns = k * 10_000_000
        (data,) = sim.tick(t_ns)
        rep = rp.decode_input(data)
        assert isinstance(rep, rp.DataReport)
        pts = np.array([(p.u, p.v) for p in rep.ir_points], dtype=float).reshape(-1, 2)
        tau = (t_ns * 1e-9 * speed) % 2.0
        frames.append((t_ns, pts, sim.last_truth.inverse(), 0.6 <= tau <= 1.2))  # type: ignore[union-attr]
    return frames


def errors(est: Pose, truth: Pose) -> tuple[np.ndarray, np.ndarray]:
    dt = est.t - truth.t
    drot = np.degrees(log_so3(est.R @ truth.R.T))
    return dt, drot


def effective_averaging(
    beacon: Beacon,
    sigma: float,
    pose_cb: Pose,
    frames: int = 600,
    seed: int = 1,
    settings: KalmanSettings | None = None,
    imm: IMMSettings | None = None,
) -> np.ndarray:
    """Per-axis variance reduction of the filter (``imm`` given: the two-model one) on camera-frame
    translation, static pose, CRLB noise."""
    rng = np.random.default_rng(seed)
    T = pose_cb.inverse()
    cov = measurement_cov(T, beacon.points, PAPER_CAMERA, sigma)
    L = np.linalg.cholesky(cov + 1e-15 * np.eye(6))
    kf: PoseKalman | PoseIMM = PoseIMM(imm) if imm is not None else PoseKalman(settings)
    raw, filt = [], []
    for k in range(frames):
        d = L @ rng.standard_normal(6)
        meas = Pose(T.R @ exp_so3(d[3:]), T.t + d[:3])
        out = kf.update(k * 10_000_000, meas, cov)
        if k >= frames // 3:
            raw.append(meas.inverse().t - pose_cb.t)
            filt.append(out.inverse().t - pose_cb.t)
    return np.var(raw, axis=0) / np.var(filt, axis=0)


def run(
    beacon: Beacon,
    methods: list[str],
    seconds: float,
    noise_px: float,
    seed: int,
    settings: KalmanSettings | None = None,
) -> dict:
    frames = render(beacon, seconds, noise_px, seed)
    sigma = math.sqrt(noise_px**2 + 1.0 / 12.0)
    hold = [f for f in frames if f[3] and len(f[1]) == 4]
    crlb = np.array([np.sqrt(np.diag(pose_covariance(f[2], beacon.points, PAPER_CAMERA, sigma))[3:]) for f in hold])
    crlb_t = np.sqrt(np.mean(crlb**2, axis=0))
    n_eff = effective_averaging(beacon, sigma, hold[len(hold) // 2][2], settings=settings)
    n_eff_imm = effective_averaging(beacon, sigma, hold[len(hold) // 2][2], imm=IMMSettings())
    out: dict = {
        "beacon": [list(p) for p in beacon.leds_mm],
        "planar": beacon.planar,
        "frames": len(frames),
        "hold_frames": len(hold),
        "noise_px": noise_px,
        "sigma_eff_px": sigma,
        "crlb_t_cm": (crlb_t / 10).tolist(),
        "kalman_effective_averaging": n_eff.tolist(),
        "crlb_t_filtered_cm": (crlb_t / np.sqrt(n_eff) / 10).tolist(),
        "imm_effective_averaging": n_eff_imm.tolist(),
        "crlb_t_imm_cm": (crlb_t / np.sqrt(n_eff_imm) / 10).tolist(),
        "methods": {},
    }
    for m in methods:
        for filt in ("none", "kalman", "imm"):
            kf = {"none": None, "kalman": PoseKalman(settings), "imm": PoseIMM()}[filt]
            pipe = PosePipeline(beacon, make_solver(m), kf, sigma_px=sigma)
            dts, drs, times, cpu, missing, mv_t, mv_r = [], [], [], [], 0, [], []
            for t_ns, pts, truth, in_hold in frames:
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                res = pipe.process(t_ns, pts)
                cpu.append(time.thread_time_ns() - c0)
                times.append(time.perf_counter_ns() - t0)
                if not in_hold and res.filtered is not None:
                    mv_t.append(res.filtered.t - truth.t)
                    mv_r.append(np.degrees(log_so3(res.filtered.R @ truth.R.T)))
                if not in_hold or len(pts) < 4:
                    continue
                if res.filtered is None:
                    missing += 1
                    continue
                dt, dr = errors(res.filtered, truth)
                dts.append(dt)
                drs.append(dr)
            dts_a, drs_a = np.array(dts), np.array(drs)
            us = np.array(times) / 1000.0
            rms_t = np.sqrt(np.mean(dts_a**2, axis=0))
            out["methods"][f"{m}/{filt}"] = {
                "t_mean_cm": (np.mean(np.abs(dts_a), axis=0) / 10).tolist(),
                "t_std_cm": (np.std(dts_a, axis=0) / 10).tolist(),
                "t_rms_cm": (rms_t / 10).tolist(),
                "rot_mean_deg": np.mean(np.abs(drs_a), axis=0).tolist(),
                "rot_std_deg": np.std(drs_a, axis=0).tolist(),
                "us_median": float(np.median(us)),
                "us_p99": float(np.percentile(us, 99)),
                "cpu_us_median": float(np.median(cpu) / 1000.0),
                "cpu_us_p99": float(np.percentile(cpu, 99) / 1000.0),
                "missing_hold_frames": missing,
                "moving_t_rms_cm": (np.sqrt(np.mean(np.square(mv_t), axis=0)) / 10).tolist(),
                "moving_rot_rms_deg": np.sqrt(np.mean(np.square(mv_r), axis=0)).tolist(),
                "rms_over_bound": (
                    rms_t / (crlb_t / np.sqrt({"none": 1.0, "kalman": n_eff, "imm": n_eff_imm}[filt]))
                ).tolist(),
            }
    return out


def table(name: str, res: dict) -> str:
    lines = [
        f"\n== {name} beacon, {res['hold_frames']} held frames, noise {res['noise_px']} px "
        f"(σ_eff {res['sigma_eff_px']:.3f} px) ==",
        f"{'method/filter':26s} {'Rx°':>7s} {'Ry°':>7s} {'Rz°':>7s} {'Tx cm':>7s} {'Ty cm':>7s} {'Tz cm':>7s}"
        f" {'µs med':>7s} {'µs p99':>7s} {'cpu med':>7s} {'RMS/bound (x,y,z)':>20s}",
    ]
    pm, ps = PAPER["rot_mean_deg"], PAPER["t_mean_cm"]
    lines.append(
        f"{'paper Table 1 mean':26s} {pm[0]:7.3f} {pm[1]:7.3f} {'-':>7s} {ps[0]:7.3f} {ps[1]:7.3f} {ps[2]:7.3f}"
    )
    lines.append(f"{'target (Kalman) mean':26s} {0.05:7.3f} {0.05:7.3f} {0.05:7.3f} {0.04:7.3f} {0.04:7.3f} {0.5:7.3f}")
    for k, v in res["methods"].items():
        for stat in ("mean", "std"):
            r, t = v[f"rot_{stat}_deg"], v[f"t_{stat}_cm"]
            extra = (
                (
                    f" {v['us_median']:7.0f} {v['us_p99']:7.0f} {v['cpu_us_median']:7.0f} "
                    + " ".join(f"{x:6.2f}" for x in v["rms_over_bound"])
                )
                if stat == "mean"
                else ""
            )
            lines.append(
                f"{(k + ' ' + stat):26s} {r[0]:7.3f} {r[1]:7.3f} {r[2]:7.3f} {t[0]:7.3f} {t[1]:7.3f} {t[2]:7.3f}{extra}"
            )
    c, cf, ne = res["crlb_t_cm"], res["crlb_t_filtered_cm"], res["kalman_effective_averaging"]
    lines.append(f"{'CRLB 1 frame (std)':26s} {'':23s} {c[0]:7.3f} {c[1]:7.3f} {c[2]:7.3f}")
    lines.append(
        f"{'CRLB / Kalman averaging':26s} {'':23s} {cf[0]:7.3f} {cf[1]:7.3f} {cf[2]:7.3f}   "
        f"(N_eff {ne[0]:.1f}, {ne[1]:.1f}, {ne[2]:.1f})"
    )
    ci, ni = res["crlb_t_imm_cm"], res["imm_effective_averaging"]
    lines.append(
        f"{'CRLB / IMM averaging':26s} {'':23s} {ci[0]:7.3f} {ci[1]:7.3f} {ci[2]:7.3f}   "
        f"(N_eff {ni[0]:.1f}, {ni[1]:.1f}, {ni[2]:.1f})"
    )
    return "\n".join(lines)


# --- the variation matrix (issue 17 item 5, issue 21 items 3-4) ------------------------------------------------
# A real rig's estimator does not know its camera exactly: the simulated sensor's intrinsics differ from the
# paper's (which the estimator assumes) by an offset we chose as the residual of an offline calibration (0.3-0.4 %
# focal length, 1-1.5 px principal point; not a measured Wiimote), and the estimator assumes σ = 0.5 px noise
# while the sensor has 0.6 px. Every row but "exact model" runs this mis-specified rig.
RIG_CAMERA = IRCamera(fx=1320.0 * 1.003, fy=1320.0 * 1.004, cx=512.0 + 1.5, cy=384.0 - 1.0)
ASSUMED_SIGMA_PX = math.sqrt(0.5**2 + 1.0 / 12.0)
TUNING_SEEDS = (101, 102)
EVAL_SEEDS = (1, 2, 3)
SMALL_BEACON = Beacon(tuple(tuple(0.5 * c for c in p) for p in DEFAULT_BEACON.leds_mm))
SHORT_STALK = Beacon((*DEFAULT_BEACON.leds_mm[:3], (40.0, -10.0, -60.0)))


@dataclass(frozen=True)
class Variation:
    beacon: Beacon = DEFAULT_BEACON
    noise_px: float = 0.6
    dropout: float = 0.0
    speed: float = 1.0
    depth_mm: float | None = None
    camera: IRCamera = RIG_CAMERA
    sigma_px: float = ASSUMED_SIGMA_PX
    note: str = field(default="")


VARIATIONS: dict[str, Variation] = {
    "baseline": Variation(note="default beacon, 1-2 m sweep, 0.6 px noise, integer blobs, mis-specified rig"),
    "dropout 3 %": Variation(dropout=0.03, note="one LED missing in 3 % of frames (the issue-17 case)"),
    "dropout 10 %": Variation(dropout=0.10),
    "faster motion 2.5x": Variation(speed=2.5, note="0.32 s moves, peak ~1.5 m/s"),
    "fast 2.5x + dropout 3 %": Variation(speed=2.5, dropout=0.03),
    "noise 1.2 px": Variation(noise_px=1.2),
    "far (every station at 2 m)": Variation(depth_mm=2000.0),
    "near (every station at 1 m)": Variation(depth_mm=1000.0),
    "small beacon (155 mm, 125 mm stalk)": Variation(beacon=SMALL_BEACON),
    "short stalk (60 mm)": Variation(beacon=SHORT_STALK),
    "planar beacon": Variation(beacon=PLANAR_BEACON),
    "exact model (σ, intrinsics known)": Variation(
        camera=PAPER_CAMERA, sigma_px=math.sqrt(0.6**2 + 1.0 / 12.0), note="reference: what mis-specification costs"
    ),
}
# [0] is scored against the targets and [1] (no filter) is the same-run baseline; [2] is the one-model
# constant-velocity filter this replaced (process noise 2000 mm/s², 0.5 rad/s²), for the before/after.
ESTIMATORS = ("calibrated + IMM", "per-frame PnP (SQPnP)", "calibrated + one-model Kalman")


def _estimator(name: str, v: Variation, settings: IMMSettings | None) -> PosePipeline:
    if name == ESTIMATORS[0]:
        return PosePipeline(v.beacon, make_solver("calibrated"), PoseIMM(settings), sigma_px=v.sigma_px)
    if name == ESTIMATORS[2]:
        return PosePipeline(v.beacon, make_solver("calibrated"), PoseKalman(), sigma_px=v.sigma_px)
    return PosePipeline(v.beacon, make_solver("sqpnp"), None, sigma_px=v.sigma_px)


def score(frames: list, pipe: PosePipeline) -> dict:
    """Every frame counts: a frame without a pose shows the user the last one (counted as such)."""
    et, er, held, shown = [], [], [], None
    no_pose = 0
    for t_ns, pts, truth, in_hold in frames:
        res = pipe.process(t_ns, pts)
        if res.filtered is not None:
            shown = res.filtered
        else:
            no_pose += 1
        if shown is None:
            continue  # before the first fix: nothing on screen yet (start-up; counted in no_pose)
        et.append(np.abs(shown.t - truth.t))
        er.append(np.abs(np.degrees(log_so3(shown.R @ truth.R.T))))
        held.append(in_hold)
    et_a, er_a, h = np.array(et), np.array(er), np.array(held)
    kf = pipe.kalman
    return {
        "frames": len(frames),
        "frames_lt4_leds": int(sum(len(f[1]) < 4 for f in frames)),
        "frames_3_leds": int(sum(len(f[1]) == 3 for f in frames)),
        "no_pose_frames": no_pose,
        "t_median_mm": np.median(et_a, axis=0).tolist(),
        "t_mean_mm": np.mean(et_a, axis=0).tolist(),
        "t_p99_mm": np.percentile(et_a, 99, axis=0).tolist(),
        "t_max_mm": np.max(et_a, axis=0).tolist(),
        "t_mean_held_mm": np.mean(et_a[h], axis=0).tolist(),
        "t_mean_moving_mm": np.mean(et_a[~h], axis=0).tolist(),
        "t_p99_moving_mm": np.percentile(et_a[~h], 99, axis=0).tolist(),
        "rot_median_deg": np.median(er_a, axis=0).tolist(),
        "rot_p99_deg": np.percentile(er_a, 99, axis=0).tolist(),
        "rot_max_deg": np.max(er_a, axis=0).tolist(),
        "gated_updates": None if kf is None else kf.gated,
        "partial_updates": None if kf is None else kf.partial_updates,
        "point_updates": None if kf is None else kf.point_updates,
        "filter_resets": None if kf is None else kf.resets,
    }


def _worst(per_seed: dict[str, dict]) -> dict:
    """Per key the worst (largest) value over the seeds, axis by axis, and which seed it came from."""
    out: dict = {}
    for key in next(iter(per_seed.values())):
        vals = {s: r[key] for s, r in per_seed.items() if r[key] is not None}
        if not vals:
            out[key] = None
            continue
        arr = np.array(list(vals.values()), dtype=float)
        out[key] = arr.max(axis=0).tolist()
        if arr.ndim == 2:
            out[key + "_seed"] = [list(vals)[i] for i in arr.argmax(axis=0)]
    return out


def unbiased_floor(frames: list, beacon: Beacon, sigma_px: float, draws: int = 20, seed: int = 0) -> dict:
    """What the targets' ratios are for an unbiased estimator at the one-frame Cramér-Rao bound on these
    frames: each frame's error drawn from N(0, σ_i²) per axis, σ_i from that frame's true pose (4 LEDs; the
    frames with fewer use their 4-LED bound, which flatters them). Median over ``draws`` Monte-Carlo runs.

    A single Gaussian has p99/median = 2.576/0.674 = 3.82 whatever its σ; the frames' σ_i differ (1-2 m,
    tilts), a scale mixture, which only raises it. So below 3 the target is out of reach for any unbiased
    estimator that does not beat the bound; a filter beats it by averaging, more on held frames than on moves,
    which widens the mixture again."""
    sig = np.array([np.sqrt(np.diag(pose_covariance(f[2], beacon.points, PAPER_CAMERA, sigma_px))[3:]) for f in frames])
    rng = np.random.default_rng(seed)
    p99, mx = [], []
    for _ in range(draws):
        e = np.abs(rng.standard_normal(sig.shape)) * sig
        med = np.median(e, axis=0)
        p99.append(np.percentile(e, 99, axis=0) / med)
        mx.append(e.max(axis=0) / med)
    return {
        "p99_over_median": np.median(p99, axis=0).tolist(),
        "max_over_median": np.median(mx, axis=0).tolist(),
        "gaussian_p99_over_median": 2.5758 / 0.6745,
    }


def _ratios(r: dict) -> dict:
    med = np.array(r["t_median_mm"])
    return {
        "p99_over_median": (np.array(r["t_p99_mm"]) / med).tolist(),
        "max_over_median": (np.array(r["t_max_mm"]) / med).tolist(),
    }


def matrix(
    seconds: float,
    seeds: tuple[int, ...],
    settings: IMMSettings | None = None,
    rows: tuple[str, ...] | None = None,
    estimators: tuple[str, ...] = ESTIMATORS,
) -> dict:
    """One row per variation, each estimator scored per seed on the same frames; targets checked per seed."""
    out: dict = {}
    for name, v in VARIATIONS.items():
        if rows is not None and name not in rows:
            continue
        per: dict[str, dict[str, dict]] = {e: {} for e in estimators}
        checks: dict[str, dict] = {}
        for seed in seeds:
            frames = render(
                v.beacon, seconds, v.noise_px, seed, camera=v.camera, dropout=v.dropout, speed=v.speed,
                depth_mm=v.depth_mm,
            )  # fmt: skip
            for e in estimators:
                r = score(frames, _estimator(e, v, settings))
                r.update(_ratios(r))
                per[e][str(seed)] = r
            if len(estimators) < 2:
                continue
            k, b = per[ESTIMATORS[0]][str(seed)], per[ESTIMATORS[1]][str(seed)]
            checks[str(seed)] = {
                "p99_le_3x_median": bool(max(k["p99_over_median"]) <= 3.0),
                "max_le_6x_median": bool(max(k["max_over_median"]) <= 6.0),
                "p99_le_pnp_p99": bool(all(a <= c for a, c in zip(k["t_p99_mm"], b["t_p99_mm"], strict=True))),
                "max_le_pnp_max": bool(all(a <= c for a, c in zip(k["t_max_mm"], b["t_max_mm"], strict=True))),
            }
        floor = unbiased_floor(
            render(v.beacon, seconds, v.noise_px, seeds[0], camera=v.camera, dropout=v.dropout, speed=v.speed,
                   depth_mm=v.depth_mm),
            v.beacon, math.sqrt(v.noise_px**2 + 1.0 / 12.0),
        ) if len(estimators) > 1 else None  # fmt: skip
        out[name] = {
            "note": v.note,
            "unbiased_one_frame_floor": floor,
            "per_seed": per,
            "worst_seed": {e: _worst(per[e]) for e in estimators},
            "targets_per_seed": checks,
            "targets_all_seeds": {c: all(checks[s][c] for s in checks) for c in next(iter(checks.values()), {})},
        }
    base = out.get("baseline")
    if base is not None:
        bk = np.array(base["worst_seed"][ESTIMATORS[0]]["t_p99_mm"])
        for row in out.values():
            rk = np.array(row["worst_seed"][ESTIMATORS[0]]["t_p99_mm"])
            row["p99_vs_baseline"] = (rk / bk).tolist()
    return out


def matrix_table(mx: dict) -> str:
    e0 = ESTIMATORS[0]
    lines = [
        f"\n== variation matrix: {e0}, worst evaluation seed, every frame (mm, |error| per axis) ==",
        f"{'variation':36s} {'<4 LED':>6s} {'median x,y,z':>17s} {'p99 x,y,z':>17s} {'max x,y,z':>18s}"
        f" {'p99/med':>5s} {'max/med':>6s} {'PnP p99 x,y,z':>17s} {'PnP max x,y,z':>18s} {'1-model p99':>17s}"
        f" {'1-model max':>17s} {'floor p99/med':>13s} {'p99 vs base':>11s}",
    ]

    def f3(a: list, w: int = 5, d: int = 1) -> str:
        return ",".join(f"{x:{w}.{d}f}" for x in a)

    for name, row in mx.items():
        k, b = row["worst_seed"][e0], row["worst_seed"][ESTIMATORS[1]]
        o = row["worst_seed"].get(ESTIMATORS[2], {"t_p99_mm": [math.nan] * 3, "t_max_mm": [math.nan] * 3})
        fl = (row.get("unbiased_one_frame_floor") or {}).get("p99_over_median", [math.nan])
        lines.append(
            f"{name:36s} {k['frames_lt4_leds']:6.0f} {f3(k['t_median_mm'])} {f3(k['t_p99_mm'])} "
            f"{f3(k['t_max_mm'], 5, 1)} {max(k['p99_over_median']):5.2f} {max(k['max_over_median']):6.2f} "
            f"{f3(b['t_p99_mm'])} {f3(b['t_max_mm'], 5, 1)} {f3(o['t_p99_mm'])} {f3(o['t_max_mm'])} {min(fl):13.2f}"
            f" {max(row.get('p99_vs_baseline', [float('nan')])):11.2f}"
        )
    return "\n".join(lines)


def still_rotation_deg(seconds: float, seed: int, settings: IMMSettings | None) -> float:
    """Table-1 style: worst-axis mean |rotation error| (deg) of calibrated + IMM on held 4-LED frames of the
    exact model at 0.5 px (what :func:`run` reports), on ``seed``."""
    frames = render(DEFAULT_BEACON, seconds, 0.5, seed)
    pipe = PosePipeline(DEFAULT_BEACON, make_solver("calibrated"), PoseIMM(settings), sigma_px=math.sqrt(0.25 + 1 / 12))
    drs = []
    for t_ns, pts, truth, in_hold in frames:
        res = pipe.process(t_ns, pts)
        if in_hold and len(pts) == 4 and res.filtered is not None:
            drs.append(np.abs(errors(res.filtered, truth)[1]))
    return float(np.mean(drs, axis=0).max())


TUNE_ROWS = ("baseline", "dropout 3 %", "faster motion 2.5x")


def tune(seconds: float) -> dict:
    """Grid over the two-model filter (still and moving process noise, switching rate) on the tuning seeds only.

    Objective: the worst row's worst-axis p99 (z divided by 10, as depth is 10x less certain) over
    :data:`TUNE_ROWS`, every frame counted; constraint: Table-1 still rotation ≤ the 0.05° target on the
    first tuning seed. Prints the grid; returns it and the best settings."""
    grid = []
    for still in ((5.0, 0.003), (20.0, 0.01), (80.0, 0.03)):
        for moving in ((2000.0, 0.5), (4000.0, 1.0)):
            for rate in (1.0, 4.0):
                st = IMMSettings(
                    still=KalmanSettings(accel_mm_s2=still[0], ang_accel_rad_s2=still[1]),
                    moving=KalmanSettings(accel_mm_s2=moving[0], ang_accel_rad_s2=moving[1]),
                    to_moving_hz=rate,
                    to_still_hz=rate,
                )
                mx = matrix(seconds, TUNING_SEEDS, st, TUNE_ROWS, ESTIMATORS[:1])
                obj = max(max(np.array(r["worst_seed"][ESTIMATORS[0]]["t_p99_mm"]) / [1, 1, 10]) for r in mx.values())
                rot = still_rotation_deg(seconds, TUNING_SEEDS[0], st)
                g = {"still": still, "moving": moving, "switch_hz": rate, "objective": float(obj), "still_rot_deg": rot}
                grid.append(g)
                print(f"still {still} moving {moving} switch {rate:3.1f} Hz: worst p99 (z/10) {obj:.3f} mm, "
                      f"still rotation {rot:.3f}°", flush=True)  # fmt: skip
    ok = [g for g in grid if g["still_rot_deg"] <= TARGET_ROT_DEG] or grid
    best = min(ok, key=lambda g: g["objective"])
    print("best:", best)
    return {"seeds": TUNING_SEEDS, "rows": TUNE_ROWS, "grid": grid, "best": best, "filter": "IMMSettings"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="8 s runs and 2 evaluation seeds instead of 12 s and 3")
    ap.add_argument("--noise", type=float, default=0.5, help="pixel noise σ (default 0.5)")
    ap.add_argument("--seed", type=int, default=EVAL_SEEDS[0], help="seed of the Table-1 run (an evaluation seed)")
    ap.add_argument("--tune", action="store_true", help="grid the Kalman noise on the tuning seeds, then exit")
    ap.add_argument("--matrix-only", action="store_true", help="skip the Table-1 run")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "pose.json"))
    args = ap.parse_args()
    seconds = 8.0 if args.quick else 12.0  # the matrix runs 12 rows x seeds x 2 estimators
    from app.wiimote import fastpath

    warm = fastpath.warm_up()
    print(f"compiled fast path: {f'numba, warmed up in {warm:.1f} s' if fastpath.active() else 'off (numpy)'}")
    if args.tune:
        t = tune(seconds)
        write_results(Path(args.out).with_name("pose_tuning.json"), t, quick=args.quick)
        return 0
    seeds = EVAL_SEEDS[:2] if args.quick else EVAL_SEEDS
    t0 = time.perf_counter()
    mx = matrix(seconds, seeds)
    print(matrix_table(mx))
    print(f"matrix: {time.perf_counter() - t0:.0f} s")
    worst_name = max(mx, key=lambda n: max(mx[n]["p99_vs_baseline"]))
    if args.matrix_only:
        return 0
    results = {
        "default (non-coplanar)": run(
            DEFAULT_BEACON, ["calibrated", "dual-quaternion", "sqpnp"], seconds, args.noise, args.seed
        ),
        "planar": run(
            PLANAR_BEACON, ["calibrated", "dual-quaternion", "sqpnp", "ippe"], seconds / 2, args.noise, args.seed
        ),
    }
    for name, res in results.items():
        print(table(name, res))
    k = results["default (non-coplanar)"]["methods"]["calibrated/imm"]
    ok_t = all(a <= b for a, b in zip(k["t_mean_cm"], TARGET_T_CM, strict=True))
    ok_r = max(k["rot_mean_deg"]) <= TARGET_ROT_DEG
    ok_b = max(k["rms_over_bound"]) <= 1.5
    ok_us = k["cpu_us_median"] <= 100.0
    verdict = {"translation_target": ok_t, "rotation_target": ok_r, "within_1.5x_bound": ok_b, "le_100us": ok_us}
    print("\ncalibrated + IMM vs targets:", verdict)
    try:
        import os

        load = os.getloadavg()
        print(f"load average during the run: {load[0]:.1f} on {os.cpu_count()} cores (times are wall µs and CPU µs)")
    except OSError:
        load = (float("nan"),) * 3
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_results(
        Path(args.out),
        {
            "quick": args.quick,
            "seconds": seconds,
            "seeds": {
                "tuning": list(TUNING_SEEDS),
                "evaluation": list(seeds),
                "table1": args.seed,
                "note": "IMMSettings (the two-model filter) were tuned on the tuning seeds (bench/pose.py"
                " --tune, bench/results/pose_tuning.json); the one-model KalmanSettings by the previous --tune on"
                " the same seeds; every figure here is from evaluation seeds",
            },
            "rig": {
                "true_camera": {"fx": RIG_CAMERA.fx, "fy": RIG_CAMERA.fy, "cx": RIG_CAMERA.cx, "cy": RIG_CAMERA.cy},
                "assumed_camera": "PAPER_CAMERA (1320, 1320, 512, 384)",
                "assumed_sigma_px": ASSUMED_SIGMA_PX,
                "note": "every matrix row but 'exact model' runs the estimator with these wrong intrinsics"
                " and σ; the Table-1 run uses the exact model",
            },
            "matrix": mx,
            "matrix_worst_row": worst_name,
            "matrix_targets": {
                "p99_le_3x_median": "p99 |error| <= 3x median, every axis (a Gaussian error has 3.82x; see"
                " unbiased_one_frame_floor per row: met only where a systematic error, here the rig's wrong"
                " intrinsics, dominates the median)",
                "max_le_6x_median": "max |error| <= 6x median, every axis",
                "p99_le_pnp_p99/max_le_pnp_max": "no worse than per-frame PnP of the same points",
            },
            "paper_comparison_note": "simulation vs the paper's real Wiimote on a robot arm: not like for like",
            "paper": PAPER,
            "targets": {"t_mean_cm": TARGET_T_CM, "rot_mean_deg": TARGET_ROT_DEG},
            "verdict": verdict,
            "fast_path": fastpath.active(),
            "load_average": list(load),
            "results": results,
        },
        quick=args.quick,
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
