"""Stereo appearance/disturbance matrix and real images (issue 17 items 3, 5, 6).

    .venv/bin/python bench/stereo_matrix.py            # 2 evaluation seeds x 8 frames per row, 4 random rigs
    .venv/bin/python bench/stereo_matrix.py --quick    # 1 seed x 6 frames, 2 random rigs

1. Appearance matrix on the paper's rig (the shipped ``calibration/sim_stereo.yaml``): catheter grey level and
   width, lighting gradient, wall texture, sensor noise, one row per variation against the baseline row (the
   default dark tube) of the same run; sparse method (the default) and block matching.
2. Random verging rigs (:func:`app.sim.cameras.random_verging_rig`, mid-grey catheter): where the error comes
   from. Per rig, the same frames are reconstructed with the rig's *true* calibration, with a calibration from
   24 rendered chessboard views (as a user would), and from the true 2D centerlines (no segmentation): the
   differences are the calibration's and the segmentation's shares; the mean error vector is the offset.
3. Middlebury 2014 "motorcycle" (``skimage.data.stereo_motorcycle()``, real photographs with ground-truth
   disparity, made by no one here): the block-matching path's StereoBM settings vs OpenCV's StereoSGBM in the
   same run: share of pixels (with ground truth) whose disparity is off by > 2 px (no disparity counts as
   off), and the CPU time on one core.

Tuning used world seeds 4, 9, 13, 21, 30 and rig seeds 1000-1004; this bench evaluates on other seeds (named in
the JSON). Writes ``bench/results/stereo_matrix.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "bench"))
from results_io import write_results  # noqa: E402  (bench/results_io.py)

from app.sim.cameras import random_verging_rig  # noqa: E402
from app.sim.render import RenderSettings  # noqa: E402
from app.sim.world import SimWorld  # noqa: E402
from app.stereo.block_matching import BMParams, stereo_bm  # noqa: E402
from app.stereo.model import CameraCalibration, StereoCalibration  # noqa: E402
from app.stereo.reconstruct import StereoReconstructor  # noqa: E402
from app.stereo.sparse import SparseParams, shape_from_rectified, sparse_reconstruct  # noqa: E402
from app.stereo.stereo_calibration import calibrate_stereo, rectify, rectify_points  # noqa: E402

TUNING_WORLD_SEEDS = (4, 9, 13, 21, 30)
TUNING_RIG_SEEDS = (1000, 1001, 1002, 1003, 1004)
EVAL_WORLD_SEEDS = (41, 42)
EVAL_RIG_SEEDS = (2000, 2001, 2002, 2003)
SIM_STEREO = ROOT / "calibration" / "sim_stereo.yaml"
TARGET_TIP_MM, TARGET_CL_MM = 1.0, 1.0

ROWS: dict[str, dict[str, object]] = {
    "baseline (dark tube)": {},
    "grey 50 %": {"catheter_contrast": 0.5},
    "grey 30 %": {"catheter_contrast": 0.3},
    "grey 20 %": {"catheter_contrast": 0.2},
    "width 2 px": {"catheter_width_px": 2.0},
    "width 6 px": {"catheter_width_px": 6.0},
    "light gradient 60": {"light_gradient": 60.0},
    "wall texture 10 %": {"wall_texture": 0.10},
    "noise sigma 5": {"noise_sigma": 5.0},
    "grey 30 % + gradient + texture + noise 5": {
        "catheter_contrast": 0.3,
        "light_gradient": 60.0,
        "wall_texture": 0.10,
        "noise_sigma": 5.0,
    },
}


def _dense(p: np.ndarray, step: float = 0.1) -> np.ndarray:
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    t = np.arange(0, s[-1], step)
    return np.stack([np.interp(t, s, p[:, k]) for k in range(3)], axis=1)


def _errors(shape: object, truth: dict[str, object]) -> tuple[float, float, np.ndarray]:
    td = _dense(np.asarray(truth["shape_mm"]))
    pts = np.asarray(shape.points_mm)  # type: ignore[attr-defined]
    d = np.min(np.linalg.norm(pts[:, None, :] - td[None], axis=2), axis=1)
    e = np.asarray(shape.tip_mm) - np.asarray(truth["tip_mm"])  # type: ignore[attr-defined]
    return float(np.sqrt(np.mean(d**2))), float(np.linalg.norm(e)), e


def _frames(models: dict[str, object] | None, look: dict[str, object], seed: int, n: int) -> list[object]:
    kw: dict[str, object] = {"camera_models": models} if models else {}
    world = SimWorld(
        cameras=("left", "right"),
        initial_depth_mm=90.0,
        seed=seed,
        render=RenderSettings(**look),
        **kw,  # type: ignore[arg-type]
    )
    out, t = [], 0
    for i in range(n):
        world.command(12.0, 45.0 if (i // 4) % 2 == 0 else -45.0, t)
        t += 250_000_000
        world.update(t)
        out.append(world.grab(t))
    return out


OUTLIER_MM = 3.0


def _summary(errs: list[tuple[float, float, np.ndarray] | None]) -> dict[str, object]:
    """Every frame counts: a frame without a shape is 'not found' (``lost``) and is in the found share; a found
    frame whose tip is more than ``OUTLIER_MM`` off is counted (``tip_over_3mm``) and listed by index."""
    ok = [e for e in errs if e is not None]
    res: dict[str, object] = {
        "frames": len(errs),
        "found": len(ok),
        "lost": len(errs) - len(ok),
        "lost_frames": [i for i, e in enumerate(errs) if e is None],
        "tip_over_3mm": sum(1 for e in ok if e[1] > OUTLIER_MM),
        "tip_over_3mm_frames": [i for i, e in enumerate(errs) if e is not None and e[1] > OUTLIER_MM],
    }
    if ok:
        cl = np.array([e[0] for e in ok])
        tip = np.array([e[1] for e in ok])
        res.update(
            centerline_rms_mm_median=float(np.median(cl)),
            tip_err_mm_median=float(np.median(tip)),
            tip_err_mm_p90=float(np.percentile(tip, 90)),
            tip_err_mm_max=float(tip.max()),
            offset_mm=[round(float(v), 3) for v in np.mean([e[2] for e in ok], axis=0)],
        )
    return res


def appearance_matrix(seeds: tuple[int, ...], n: int) -> dict[str, object]:
    recs = {"sparse": StereoReconstructor(SIM_STEREO), "bm": StereoReconstructor(SIM_STEREO, method="bm")}
    out: dict[str, object] = {}
    for name, look in ROWS.items():
        frames = [f for s in seeds for f in _frames(None, look, s, n)]
        row: dict[str, object] = {"render": look}
        for m, rec in recs.items():
            errs = []
            for f in frames:
                shape = rec.reconstruct(f.images["left"], f.images["right"])
                errs.append(None if shape is None else _errors(shape, f.truth))
            row[m] = _summary(errs)
        out[name] = row
        s = row["sparse"]
        print(f"  {name:42s} sparse found {s['found']}/{s['frames']} tip {s.get('tip_err_mm_median', float('nan')):.2f} "  # noqa: E501
              f"cl {s.get('centerline_rms_mm_median', float('nan')):.2f} | bm found {row['bm']['found']}", flush=True)  # type: ignore[index]  # fmt: skip
    return out


def _true_stereo(L: object, R: object) -> StereoCalibration:
    T_rl = R.T_camera_world @ L.T_world_camera  # type: ignore[attr-defined]
    cal = [CameraCalibration(c.K, c.dist, (640, 480)) for c in (L, R)]  # type: ignore[attr-defined]
    return rectify(cal[0], cal[1], T_rl[:3, :3], T_rl[:3, 3])


def _calibrated(L: object, R: object, seed: int, views: int = 24) -> StereoCalibration:
    from app.sim.chessboard import chessboard_views
    from app.stereo.calibration import Detection, detect_corners

    vs = chessboard_views({"left": L, "right": R}, n_views=views, seed=seed)  # type: ignore[dict-item]
    dl = [Detection(f"l{i}", detect_corners(v.images["left"], (8, 6))) for i, v in enumerate(vs)]
    dr = [Detection(f"r{i}", detect_corners(v.images["right"], (8, 6))) for i, v in enumerate(vs)]
    return calibrate_stereo(dl, dr, (8, 6), 25.0, (640, 480)).stereo


def _visible(p: np.ndarray) -> np.ndarray:
    return p[(p[:, 0] >= 0) & (p[:, 0] < 640) & (p[:, 1] >= 0) & (p[:, 1] < 480)]


def rig_matrix(seeds: tuple[int, ...], n: int, calibrate_first: int) -> dict[str, object]:
    out: dict[str, object] = {}
    for k, seed in enumerate(seeds):
        L, R, desc = random_verging_rig(seed)
        frames = _frames({"left": L, "right": R}, {"catheter_contrast": 0.3}, seed, n)
        true = _true_stereo(L, R)
        cals: dict[str, StereoCalibration] = {"true calibration": true}
        if k < calibrate_first:
            cals["24-view calibration"] = _calibrated(L, R, seed)
        row: dict[str, object] = {"rig": {a: round(b, 2) for a, b in desc.items()}}
        for name, st in cals.items():
            errs = []
            for f in frames:
                shape = sparse_reconstruct(st, f.images["left"], f.images["right"])
                errs.append(None if shape is None else _errors(shape, f.truth))
            row[name] = _summary(errs)
        for name, st in cals.items():  # no segmentation: the true 2D centerlines (the matching + calibration)
            errs2 = []
            for f in frames:
                c = f.truth["cameras"]
                pl = rectify_points(st, "left", _visible(np.asarray(c["left"]["shape_px"])))
                pr = rectify_points(st, "right", _visible(np.asarray(c["right"]["shape_px"])))
                shape = shape_from_rectified(st, pl, pr, SparseParams()) if len(pl) > 3 and len(pr) > 3 else None
                errs2.append(None if shape is None else _errors(shape, f.truth))
            row[f"{name}, true 2D centerlines"] = _summary(errs2)
        out[f"rig {seed}"] = row
        parts = " | ".join(
            f"{n_}: tip {r.get('tip_err_mm_median', float('nan')):.2f} cl {r.get('centerline_rms_mm_median', float('nan')):.2f} "  # noqa: E501
            f"found {r['found']}/{r['frames']}"
            for n_, r in row.items()
            if n_ != "rig" and isinstance(r, dict)
        )
        print(
            f"  rig {seed} (vergence {desc['vergence_deg']:.1f} deg, {desc['distance_mm']:.0f} mm): {parts}", flush=True
        )
    return out


def middlebury(repeats: int) -> dict[str, object]:
    """StereoBM with the block-matching path's settings vs StereoSGBM on the Middlebury 2014 motorcycle pair."""
    import skimage.data

    left, right, gt = skimage.data.stereo_motorcycle()
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    valid = np.isfinite(gt)
    num = int(np.ceil((float(gt[valid].max()) + 8) / 16.0)) * 16
    bm = stereo_bm(BMParams(), 0, num)
    bs = 5
    sgbm = cv2.StereoSGBM_create(  # type: ignore[attr-defined]
        minDisparity=0, numDisparities=num, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=1,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )  # fmt: skip
    cv2.setNumThreads(1)
    out: dict[str, object] = {
        "source": "skimage.data.stereo_motorcycle() (Middlebury 2014, quarter size)",
        "size": [int(gl.shape[1]), int(gl.shape[0])],
        "gt_pixels": int(valid.sum()),
        "num_disparities": num,
    }
    for name, m in (("block matching (StereoBM, the bm path's settings)", bm), ("StereoSGBM", sgbm)):
        times = []
        for _ in range(repeats):
            t0 = time.thread_time()
            raw = m.compute(gl, gr)
            times.append(time.thread_time() - t0)
        d = raw.astype(np.float32) / 16.0
        has = raw > m.getMinDisparity() * 16 - 16
        err = np.abs(d - gt)
        bad = valid & (~has | (err > 2.0))
        out[name] = {
            "bad_2px_share": float(bad.sum() / valid.sum()),
            "bad_2px_share_where_matched": float((valid & has & (err > 2.0)).sum() / max((valid & has).sum(), 1)),
            "matched_share": float((valid & has).sum() / valid.sum()),
            "cpu_ms_median": float(1e3 * np.median(times)),
        }
    cv2.setNumThreads(-1)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rigs", help="comma-separated rig seeds instead of the evaluation rigs (tuning runs)")
    ap.add_argument("--worlds", help="comma-separated world seeds instead of the evaluation seeds (tuning runs)")
    ap.add_argument("--rigs-only", action="store_true", help="only the random-rig matrix (tuning runs)")
    ap.add_argument("--out", help="results file (default bench/results/stereo_matrix.json)")
    args = ap.parse_args(argv)
    seeds = EVAL_WORLD_SEEDS[:1] if args.quick else EVAL_WORLD_SEEDS
    rigs = EVAL_RIG_SEEDS[:2] if args.quick else EVAL_RIG_SEEDS
    if args.worlds:
        seeds = tuple(int(v) for v in args.worlds.split(","))
    if args.rigs:
        rigs = tuple(int(v) for v in args.rigs.split(","))
    n = 6 if args.quick else 8
    res: dict[str, object] = {
        "quick": args.quick,
        "tuning_seeds": {"world": list(TUNING_WORLD_SEEDS), "rigs": list(TUNING_RIG_SEEDS)},
        "evaluation_seeds": {"world": list(seeds), "rigs": list(rigs)},
        "targets": {"tip_err_mm_median": TARGET_TIP_MM, "centerline_rms_mm_median": TARGET_CL_MM},
    }
    if args.rigs_only:
        print(f"== random verging rigs {list(rigs)}, grey 30 % catheter, {n} frames each")
        res["random_rigs"] = rig_matrix(rigs, n, calibrate_first=len(rigs))
        out = Path(args.out) if args.out else ROOT / "bench" / "results" / "stereo_matrix_tuning.json"
        write_results(out, res, quick=bool(res.get("quick")))
        print(f"wrote {out}")
        return 0
    print("== Middlebury 2014 motorcycle: block matching vs StereoSGBM (one core)")
    mb = middlebury(3)
    for k, v in mb.items():
        if isinstance(v, dict):
            print(f"  {k:52s} bad>2px {100 * v['bad_2px_share']:5.1f} % (where matched {100 * v['bad_2px_share_where_matched']:5.1f} %, "  # noqa: E501
                  f"matched {100 * v['matched_share']:5.1f} %)  {v['cpu_ms_median']:7.1f} ms")  # fmt: skip
    res["middlebury_motorcycle"] = mb
    print(f"== appearance matrix, paper rig, world seeds {list(seeds)}, {n} frames each")
    res["appearance"] = appearance_matrix(seeds, n)
    print(f"== random verging rigs {list(rigs)}, grey 30 % catheter, {n} frames each")
    res["random_rigs"] = rig_matrix(rigs, n, calibrate_first=1 if args.quick else len(rigs))
    # the worst rows (what the README quotes)
    app_rows = {k: v["sparse"] for k, v in res["appearance"].items()}  # type: ignore[index, union-attr]
    rig_rows = {
        f"{k}, {c}": v[c]  # type: ignore[index]
        for k, v in res["random_rigs"].items()  # type: ignore[union-attr]
        for c in ("24-view calibration", "true calibration")
        if c in v  # type: ignore[operator]
    }

    def worst(rows: dict[str, dict[str, object]], key: str) -> dict[str, object]:
        def val(r: dict[str, object]) -> float:
            return float("inf") if r["found"] != r["frames"] else float(r[key])  # type: ignore[arg-type]

        name = max(rows, key=lambda k: val(rows[k]))
        return {"row": name, **rows[name]}

    res["worst"] = {
        "appearance_tip": worst(app_rows, "tip_err_mm_median"),
        "appearance_centerline": worst(app_rows, "centerline_rms_mm_median"),
        "rigs_tip": worst(rig_rows, "tip_err_mm_median"),
        "rigs_centerline": worst(rig_rows, "centerline_rms_mm_median"),
    }
    # Every row against the targets (all frames found, none off by more than OUTLIER_MM, both medians met).
    failing = {}
    for name, r in {**app_rows, **rig_rows}.items():
        why = []
        if r["found"] != r["frames"]:
            why.append(f"{r['lost']} of {r['frames']} frames not found")
        if r.get("tip_over_3mm"):
            why.append(f"{r['tip_over_3mm']} frames with the tip > {OUTLIER_MM:g} mm off")
        if float(r.get("tip_err_mm_median", float("inf"))) > TARGET_TIP_MM:  # type: ignore[arg-type]
            why.append(f"tip median {r.get('tip_err_mm_median', float('nan')):.2f} mm > {TARGET_TIP_MM:g}")
        if float(r.get("centerline_rms_mm_median", float("inf"))) > TARGET_CL_MM:  # type: ignore[arg-type]
            why.append(f"centerline RMS {r.get('centerline_rms_mm_median', float('nan')):.2f} mm > {TARGET_CL_MM:g}")
        if why:
            failing[name] = "; ".join(why)
    res["rows_failing_targets"] = failing
    for k, v in failing.items():
        print(f"FAILS {k}: {v}")
    for k, v in res["worst"].items():  # type: ignore[union-attr]
        print(f"worst {k}: {v}")
    out = Path(args.out) if args.out else ROOT / "bench" / "results" / "stereo_matrix.json"
    write_results(out, res, quick=bool(res.get("quick")))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
