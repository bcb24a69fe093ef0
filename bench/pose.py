"""Pose benchmark: the paper's Table 1 evaluation (section 3) on the simulated Wiimote.

A robot-arm-like sweep (:func:`app.wiimote.simulated.robot_sweep`: 12 known stations 1-2 m from the beacon,
held 1.2 s, smooth 0.8 s moves) is rendered by the simulator into byte-exact HID reports at 100 Hz with
0.5 px Gaussian noise and integer quantisation; the real decoder, correspondence tracker, every pose method and
the Kalman filter run on them in the same run. Errors are measured while a station is held (from 0.3 s after
arrival, as a robot measurement would be), against the simulator's ground truth, for the beacon in the camera
frame (``T_cam_beacon``, OpenCV axes: x right, y down, z depth), as in Table 1: mean |error| and standard
deviation per axis, translation in cm, rotation (about the camera's x, y, z axes) in degrees.

The physical limit: the Cramér-Rao lower bound of one frame's translation (σ² (JᵀJ)⁻¹ of the reprojection
model at the true pose, σ = noise combined with quantisation), and that bound divided by the Kalman filter's
effective averaging (its steady-state variance reduction, measured by a Monte-Carlo run of the same filter on
measurements drawn exactly at the bound). Times: µs per frame of correspondence + pose (+ filter), one core.

Usage: ``.venv/bin/python bench/pose.py [--quick]``; writes ``bench/results/pose.json``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from results_io import write_results

from app.wiimote import reports as rp
from app.wiimote.beacon import DEFAULT_BEACON, PLANAR_BEACON, Beacon
from app.wiimote.camera import PAPER_CAMERA
from app.wiimote.kalman import KalmanSettings, PoseKalman, measurement_cov
from app.wiimote.pipeline import PosePipeline, make_solver
from app.wiimote.pose import Pose, pose_covariance
from app.wiimote.rotation import exp_so3, log_so3
from app.wiimote.simulated import SimulatedWiimote, robot_sweep

PAPER = {
    "rot_mean_deg": (0.16212, 0.28624),
    "t_mean_cm": (0.38446, 0.41119, 4.94116),
    "rot_std_deg": (0.40264, 0.53502),
    "t_std_cm": (0.62005, 0.64124, 2.22287),
}
TARGET_T_CM = (0.04, 0.04, 0.5)
TARGET_ROT_DEG = 0.05


def render(beacon: Beacon, seconds: float, noise_px: float, seed: int) -> list[tuple[int, np.ndarray, Pose, bool]]:
    """Frames (t_ns, points_px, true T_cam_beacon, in_hold) through the real encoder + decoder."""
    sim = SimulatedWiimote(beacon, noise_px=noise_px, seed=seed, trajectory=robot_sweep)
    for out in [*rp.ir_init_sequence(rp.IR_MODE_EXTENDED), rp.encode_report_mode(0x33)]:
        sim.handle_output(out)
    frames = []
    for k in range(int(seconds * 100)):
        t_ns = k * 10_000_000
        (data,) = sim.tick(t_ns)
        rep = rp.decode_input(data)
        assert isinstance(rep, rp.DataReport)
        pts = np.array([(p.u, p.v) for p in rep.ir_points], dtype=float).reshape(-1, 2)
        tau = (t_ns * 1e-9) % 2.0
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
) -> np.ndarray:
    """Per-axis variance reduction of the Kalman filter on camera-frame translation, static pose, CRLB noise."""
    rng = np.random.default_rng(seed)
    T = pose_cb.inverse()
    cov = measurement_cov(T, beacon.points, PAPER_CAMERA, sigma)
    L = np.linalg.cholesky(cov + 1e-15 * np.eye(6))
    kf = PoseKalman(settings)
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
        "methods": {},
    }
    for m in methods:
        for filt in ("none", "kalman"):
            pipe = PosePipeline(
                beacon, make_solver(m), PoseKalman(settings) if filt == "kalman" else None, sigma_px=sigma
            )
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
                "rms_over_bound": (rms_t / (crlb_t / (np.sqrt(n_eff) if filt == "kalman" else 1.0))).tolist(),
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
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one pass of 6 stations (12 s) instead of 24 s")
    ap.add_argument("--noise", type=float, default=0.5, help="pixel noise σ (default 0.5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "pose.json"))
    args = ap.parse_args()
    seconds = 12.0 if args.quick else 24.0
    from app.wiimote import fastpath

    warm = fastpath.warm_up()
    print(f"compiled fast path: {f'numba, warmed up in {warm:.1f} s' if fastpath.active() else 'off (numpy)'}")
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
    k = results["default (non-coplanar)"]["methods"]["calibrated/kalman"]
    ok_t = all(a <= b for a, b in zip(k["t_mean_cm"], TARGET_T_CM, strict=True))
    ok_r = max(k["rot_mean_deg"]) <= TARGET_ROT_DEG
    ok_b = max(k["rms_over_bound"]) <= 1.5
    ok_us = k["cpu_us_median"] <= 100.0
    verdict = {"translation_target": ok_t, "rotation_target": ok_r, "within_1.5x_bound": ok_b, "le_100us": ok_us}
    print("\ncalibrated + Kalman vs targets:", verdict)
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
