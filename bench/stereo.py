"""Stereo benchmark (issue 5): calibration, rectification, 3D shape and throughput against the simulator's truth.

    .venv/bin/python bench/stereo.py            # full run (~4 min on a quiet machine)
    .venv/bin/python bench/stereo.py --quick    # short run

1. Calibration: Zhang + stereo calibration from ~20 rendered chessboard views per working distance, compared
   with the cameras the simulator used (focal %, principal point px, within the reported 3 sigma?, RMS px);
   baseline: the paper's reported 0.7197 px.
2. Rectification: row error of true projections (OpenCV's rectification vs the paper's Loop-Zhang), and the
   distortion each introduces (midline skew, aspect, area).
3. Shape: simulated frames of a catheter advancing and turning through the arch at 400, 500 and 600 mm;
   sparse epipolar matching vs the paper's block matching on the same frames: centerline RMS / max (mm, each
   reconstructed point to the true polyline), tip error (mm), CPU time of the whole stereo step on one core
   (``time.thread_time``, ``cv2.setNumThreads(1)``), the wire size and the error the wire encoding adds.
   The centerline error is measured both ways: each reconstructed point to the true polyline (is what was
   rebuilt on the catheter?) and each true point seen by both cameras to the reconstruction (was all of it
   rebuilt? a truncated or partial shape scores badly here), plus the share of the visible true length within
   2 mm of the reconstruction ("coverage").
4. A lens the model does not contain: the simulator's cameras use exactly OpenCV's distortion model, so
   calibrating them tests the optimiser, not the model. Here the chessboard is rendered through a *division
   model* lens (Fitzgibbon, ``x_u = x_d / (1 + lambda r_d^2)``) and an *equidistant fisheye* (``r_d = atan r_u``),
   same intrinsics and poses, and calibrated with the OpenCV model the product uses (k1, k2, p1, p2): reprojection
   RMS (the figure comparable with the paper's 0.7197 px on real lenses), focal / principal point error, and the
   ray error across the image (px at the true focal length) between the fitted model and the true lens.

Targets are evaluated in code (``targets`` in the JSON, each with its value, limit and pass/fail): calibration
focal <= 0.3 %, principal point <= 3 px, RMS <= 0.7197 px per camera and distance; for the sparse method at each
distance tip median <= 1.0 mm, centerline RMS <= 1.5 mm in *both* directions, >= 100 frames/s of one core,
<= 600 wire bytes. The hard cases and the foreign lenses are reported, not gated.

Writes ``bench/results/stereo.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from results_io import write_results  # noqa: E402  (bench/results_io.py; this folder is on sys.path)

from app.sim.cameras import paper_stereo_pair  # noqa: E402
from app.sim.chessboard import chessboard_views  # noqa: E402
from app.sim.world import SimWorld  # noqa: E402
from app.stereo.calibration import Detection, detect_corners  # noqa: E402
from app.stereo.loop_zhang import compare_rectifications, loop_zhang  # noqa: E402
from app.stereo.reconstruct import StereoReconstructor  # noqa: E402
from app.stereo.sparse import SparseParams  # noqa: E402
from app.stereo.stereo_calibration import StereoResult, calibrate_stereo, epipolar_errors  # noqa: E402
from app.stereo.wire import shape_section_bytes, to_wire, wire_error_mm  # noqa: E402

PAPER_RMS_PX = 0.7197
TIP3D_BYTES = 15
TARGETS = {
    "focal_err_pct": 0.3,
    "pp_err_px": 3.0,
    "rms_px": PAPER_RMS_PX,
    "tip_err_mm_median": 1.0,
    "centerline_rms_mm_median": 1.5,
    "truth_to_rec_rms_mm_median": 1.5,
    "fps_one_core_min": 100.0,
    "wire_bytes_max": 600,
}
COVER_MM = 2.0  # a true point within this of the reconstruction counts as covered


def _dense(p: np.ndarray, step: float = 0.1) -> np.ndarray:
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    t = np.arange(0, s[-1], step)
    return np.stack([np.interp(t, s, p[:, k]) for k in range(3)], axis=1)


def shape_errors(rec_mm: np.ndarray, truth_mm: np.ndarray, cams: tuple) -> dict[str, float]:
    """Centerline errors both ways (mm), in the left camera's frame like the truth.

    ``rec_to_truth``: each reconstructed point to the dense true polyline. ``truth_to_rec``: each dense true
    point that both cameras see (projects inside both images, in front of them) to the dense reconstruction, so
    a shape that stops short or skips a stretch is penalised; ``coverage``: the share of those true points
    within ``COVER_MM`` of the reconstruction."""
    from scipy.spatial import cKDTree

    from app.sim.cameras import project_points

    left, right = cams
    td = _dense(np.asarray(truth_mm, np.float64))
    d_rt = cKDTree(td).query(rec_mm)[0]
    T = left.T_world_camera  # left camera frame -> world
    world = td @ T[:3, :3].T + T[:3, 3]
    seen = np.ones(len(td), bool)
    for cam in (left, right):
        px, z = project_points(cam, world)
        w, h = cam.size
        seen &= (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    vis = td[seen]
    rd = _dense(np.asarray(rec_mm, np.float64)) if len(rec_mm) > 1 else np.asarray(rec_mm, np.float64)
    d_tr = cKDTree(rd).query(vis)[0] if len(vis) else np.zeros(0)
    return {
        "rec_to_truth_rms": float(np.sqrt(np.mean(d_rt**2))),
        "rec_to_truth_max": float(d_rt.max()),
        "truth_to_rec_rms": float(np.sqrt(np.mean(d_tr**2))) if len(d_tr) else float("nan"),
        "truth_to_rec_max": float(d_tr.max()) if len(d_tr) else float("nan"),
        "coverage": float(np.mean(d_tr <= COVER_MM)) if len(d_tr) else float("nan"),
    }


def calibrate(
    distance: float, n_views: int, seed: int, aligned: bool = False
) -> tuple[StereoResult, dict[str, object], tuple]:
    left, right = paper_stereo_pair(distance_mm=distance, epipolar_aligned=aligned)
    t0 = time.perf_counter()
    views = chessboard_views({"left": left, "right": right}, n_views=n_views, seed=seed)
    dl = [Detection(f"l{i}", detect_corners(v.images["left"], (8, 6))) for i, v in enumerate(views)]
    dr = [Detection(f"r{i}", detect_corners(v.images["right"], (8, 6))) for i, v in enumerate(views)]
    res = calibrate_stereo(dl, dr, (8, 6), 25.0, (640, 480))
    out: dict[str, object] = {"distance_mm": distance, "views": n_views, "seconds": time.perf_counter() - t0}
    for side, cam, mono, final in (
        ("left", left, res.left, res.stereo.left),
        ("right", right, res.right, res.stereo.right),
    ):
        std = mono.camera.std
        entry: dict[str, object] = {"rms_px": float(mono.rms_px), "rejected": len(mono.rejected)}
        # "final": after the joint stereo refinement (what the file holds); "mono": the camera alone.
        for tag, K in (("", final.K), ("mono_", mono.camera.K)):
            err = np.array([K[0, 0] - cam.K[0, 0], K[1, 1] - cam.K[1, 1], K[0, 2] - cam.K[0, 2], K[1, 2] - cam.K[1, 2]])
            entry[f"{tag}focal_err_pct"] = float(100 * max(abs(err[0]) / cam.K[0, 0], abs(err[1]) / cam.K[1, 1]))
            entry[f"{tag}pp_err_px"] = float(np.hypot(err[2], err[3]))
            entry[f"{tag}within_3sigma"] = bool(np.all(np.abs(err) <= 3 * std[:4]))
        out[side] = entry
    T_rl = right.T_camera_world @ left.T_world_camera
    out["stereo_rms_px"] = float(res.stereo.rms)
    out["baseline_err_mm"] = float(abs(res.stereo.baseline_mm - np.linalg.norm(T_rl[:3, 3])))
    # Rectification: rows of true projections of points around the arch.
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-60, 60, 400), rng.uniform(-70, 50, 400), rng.uniform(-60, 60, 400)]
    from app.sim.cameras import project_points

    pl, _ = project_points(left, X)
    pr, _ = project_points(right, X)
    ok = np.all((pl > 2) & (pl < [637, 477]) & (pr > 2) & (pr < [637, 477]), axis=1)
    e_cv = epipolar_errors(res.stereo, pl[ok], pr[ok])
    lz = loop_zhang(res.stereo.F, res.stereo.size)
    ul = cv2.undistortPoints(pl[ok].reshape(-1, 1, 2), res.stereo.left.K, res.stereo.left.dist, P=res.stereo.left.K)
    ur = cv2.undistortPoints(pr[ok].reshape(-1, 1, 2), res.stereo.right.K, res.stereo.right.dist, P=res.stereo.right.K)
    e_lz = np.abs(cv2.perspectiveTransform(ul, lz.H1)[:, 0, 1] - cv2.perspectiveTransform(ur, lz.H2)[:, 0, 1])
    dist = compare_rectifications(res.stereo)
    out["rectification"] = {
        "opencv": {"row_err_max_px": float(e_cv.max()), "row_err_rms_px": float(np.sqrt(np.mean(e_cv**2)))},
        "loop_zhang": {"row_err_max_px": float(e_lz.max()), "row_err_rms_px": float(np.sqrt(np.mean(e_lz**2)))},
        "distortion": {
            m: {s: {"skew_deg": d.skew_deg, "aspect": d.aspect, "area": d.area} for s, d in sides.items()}
            for m, sides in dist.items()
        },
    }
    return res, out, (left, right)


def _foreign_distort(xn: np.ndarray, yn: np.ndarray, kind: str, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted -> distorted normalised coordinates of a lens outside OpenCV's model."""
    r = np.hypot(xn, yn)
    rs = np.where(r < 1e-12, 1e-12, r)
    if kind == "division":  # r_u = r_d / (1 + lam r_d^2)  solved for r_d
        rd = np.where(r < 1e-12, r, (1.0 - np.sqrt(1.0 - 4.0 * lam * r * r)) / (2.0 * lam * rs))
    elif kind == "equidistant":
        rd = np.arctan(r)
    else:
        raise ValueError(f"unknown lens {kind!r}")
    k = np.where(r < 1e-12, 1.0, rd / rs)
    return xn * k, yn * k


def _foreign_undistort(xd: np.ndarray, yd: np.ndarray, kind: str, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Distorted -> undistorted normalised coordinates (closed form for both lenses)."""
    r = np.hypot(xd, yd)
    rs = np.where(r < 1e-12, 1e-12, r)
    ru = r / (1.0 + lam * r * r) if kind == "division" else np.tan(r)
    k = np.where(r < 1e-12, 1.0, ru / rs)
    return xd * k, yd * k


class _ForeignRays:
    """The 2x2 sub-pixel rays of every pixel through the foreign lens (what ``app.sim.chessboard`` shades)."""

    def __init__(self, cam: object, kind: str, lam: float) -> None:
        w, h = cam.size  # type: ignore[attr-defined]
        K = cam.K  # type: ignore[attr-defined]
        self.rays = []
        for oy in (-0.25, 0.25):
            for ox in (-0.25, 0.25):
                v, u = np.mgrid[0:h, 0:w].astype(np.float64)
                yd = (v + oy - K[1, 2]) / K[1, 1]
                xd = (u + ox - K[0, 2]) / K[0, 0]
                self.rays.append(_foreign_undistort(xd, yd, kind, lam))


FOREIGN_LENSES = {"division lambda=-0.5": ("division", -0.5), "equidistant fisheye": ("equidistant", 0.0)}


def foreign_lens_calibration(kind: str, lam: float, distance: float, n_views: int, seed: int) -> dict[str, object]:
    """Render the board through a lens OpenCV's model does not contain, calibrate with that model, compare."""
    from app.sim import chessboard as cb

    left, right = paper_stereo_pair(distance_mm=distance)
    pin = {n: replace(c, dist=np.zeros(5)) for n, c in (("left", left), ("right", right))}
    # Board poses placed (fully visible) with the pinhole cameras; barrel lenses only pull corners inwards.
    views = chessboard_views(pin, n_views=n_views, seed=seed)
    rng = np.random.default_rng(seed + 1)
    rays = {n: _ForeignRays(c, kind, lam) for n, c in pin.items()}
    det: dict[str, list[Detection]] = {"left": [], "right": []}
    for i, v in enumerate(views):
        for n, c in pin.items():
            img = cb._shade(c, rays[n], v.T_camera_board[n], 25.0, rng)  # type: ignore[arg-type]
            det[n].append(Detection(f"{n[0]}{i}", detect_corners(img, (8, 6))))
    res = calibrate_stereo(det["left"], det["right"], (8, 6), 25.0, (640, 480))
    out: dict[str, object] = {"lens": kind, "lambda": lam, "distance_mm": distance, "views": n_views}
    for side, cam, mono, final in (
        ("left", left, res.left, res.stereo.left),
        ("right", right, res.right, res.stereo.right),
    ):
        K = final.K
        f_err = 100 * max(abs(K[0, 0] - cam.K[0, 0]) / cam.K[0, 0], abs(K[1, 1] - cam.K[1, 1]) / cam.K[1, 1])
        # Ray error across the image: a grid of pixels undistorted by the fitted model vs the true lens.
        v, u = np.mgrid[4:476:8, 4:636:8].astype(np.float64)
        px = np.stack([u.ravel(), v.ravel()], axis=1)
        xd, yd = (px[:, 0] - cam.K[0, 2]) / cam.K[0, 0], (px[:, 1] - cam.K[1, 2]) / cam.K[1, 1]
        xt, yt = _foreign_undistort(xd, yd, kind, lam)
        fit = cv2.undistortPoints(px.reshape(-1, 1, 2), K, final.dist).reshape(-1, 2)
        ray_err = cam.K[0, 0] * np.hypot(fit[:, 0] - xt, fit[:, 1] - yt)
        out[side] = {
            "rms_px": float(mono.rms_px),
            "rejected": len(mono.rejected),
            "focal_err_pct": float(f_err),
            "pp_err_px": float(np.hypot(K[0, 2] - cam.K[0, 2], K[1, 2] - cam.K[1, 2])),
            "dist_fitted": [float(x) for x in np.ravel(final.dist)],
            "ray_err_px_median": float(np.median(ray_err)),
            "ray_err_px_max": float(ray_err.max()),
        }
        # the lens's own strength: how far the image corner's ray is from where a pinhole puts it (px)
        xc, yc = -cam.K[0, 2] / cam.K[0, 0], -cam.K[1, 2] / cam.K[1, 1]
        xu, yu = _foreign_undistort(np.array([xc]), np.array([yc]), kind, lam)
        out[side]["lens_displacement_corner_px"] = float(cam.K[0, 0] * np.hypot(xu[0] - xc, yu[0] - yc))  # type: ignore[index]
    out["stereo_rms_px"] = float(res.stereo.rms)
    T_rl = right.T_camera_world @ left.T_world_camera
    out["baseline_err_mm"] = float(abs(res.stereo.baseline_mm - np.linalg.norm(T_rl[:3, 3])))
    return out


def evaluate_targets(runs: list[dict]) -> dict[str, dict[str, object]]:
    """Every target per distance (and camera): value, limit and whether it was met."""
    t: dict[str, dict[str, object]] = {}

    def check(name: str, value: float, limit: float, most: bool = True) -> None:
        ok = bool(np.isfinite(value) and (value <= limit if most else value >= limit))
        t[name] = {"value": float(value), "limit": float(limit), "met": ok}

    for r in runs:
        c, s = r["calibration"], r["shape"]["sparse"]
        d = f"{c['distance_mm']:.0f}mm"
        for side in ("left", "right"):
            for key in ("focal_err_pct", "pp_err_px", "rms_px"):
                check(f"{d}_{side}_{key}", c[side][key], TARGETS[key])
        for key in ("tip_err_mm_median", "centerline_rms_mm_median", "truth_to_rec_rms_mm_median"):
            check(f"{d}_sparse_{key}", s[key], TARGETS[key])
        check(f"{d}_sparse_found_every_frame", s["found"], s["frames"], most=False)
        check(f"{d}_sparse_fps_one_core", s["fps_one_core"], TARGETS["fps_one_core_min"], most=False)
        check(f"{d}_sparse_wire_bytes_max", s["wire_bytes_max"], TARGETS["wire_bytes_max"])
    return t


def shape_run(res: StereoResult, cams: tuple, n_frames: int, seed: int, hard: object = None) -> dict[str, object]:
    left, right = cams
    world = SimWorld(
        cameras=("left", "right"),
        camera_models={"left": left, "right": right},
        initial_depth_mm=90.0,
        seed=seed,
        hard=hard,  # type: ignore[arg-type]
    )
    frames = []
    t = 0
    for i in range(n_frames):
        world.command(12.0, 45.0 if (i // 10) % 2 == 0 else -45.0, t)
        t += 250_000_000
        world.update(t)
        frames.append(world.grab(t))
    cv2.setNumThreads(1)
    out: dict[str, object] = {}
    dense_rec = StereoReconstructor(res.stereo, sparse=replace(SparseParams(), n_points=600))
    for method in ("sparse", "bm"):
        rec = StereoReconstructor(res.stereo, method=method)  # type: ignore[arg-type]
        rec.reconstruct(frames[0].images["left"], frames[0].images["right"])  # warm up
        rms, mx, tip, cpu, wire_b, wire_add, found = [], [], [], [], [], [], 0
        t2r, t2r_max, cover = [], [], []
        for f in frames:
            t0 = time.thread_time()
            shape = rec.reconstruct(f.images["left"], f.images["right"])
            q = to_wire(shape) if shape is not None else None
            cpu.append(time.thread_time() - t0)
            if shape is None or q is None:
                cover.append(0.0)  # nothing rebuilt: none of the visible catheter is covered
                continue
            found += 1
            e = shape_errors(shape.points_mm, f.truth["shape_mm"], cams)
            rms.append(e["rec_to_truth_rms"])
            mx.append(e["rec_to_truth_max"])
            t2r.append(e["truth_to_rec_rms"])
            t2r_max.append(e["truth_to_rec_max"])
            cover.append(e["coverage"])
            tip.append(float(np.linalg.norm(np.asarray(shape.tip_mm) - np.asarray(f.truth["tip_mm"]))))
            wire_b.append(shape_section_bytes(q[0]) + TIP3D_BYTES)
            if method == "sparse":
                dense = dense_rec.reconstruct(f.images["left"], f.images["right"])
                if dense is not None:
                    wire_add.append(wire_error_mm(dense.points_mm, q[0]))
        cpu_ms = 1e3 * np.asarray(cpu)
        out[method] = {
            "frames": len(frames),
            "found": found,
            "centerline_rms_mm_median": float(np.median(rms)),
            "centerline_rms_mm_p90": float(np.percentile(rms, 90)),
            "centerline_max_mm_median": float(np.median(mx)),
            "truth_to_rec_rms_mm_median": float(np.median(t2r)),
            "truth_to_rec_rms_mm_p90": float(np.percentile(t2r, 90)),
            "truth_to_rec_max_mm_median": float(np.median(t2r_max)) if t2r_max else None,
            "coverage_median": float(np.median(cover)),
            "coverage_min": float(np.min(cover)),
            "tip_err_mm_median": float(np.median(tip)),
            "tip_err_mm_p90": float(np.percentile(tip, 90)),
            "cpu_ms_median": float(np.median(cpu_ms)),
            "cpu_ms_p99": float(np.percentile(cpu_ms, 99)),
            "fps_one_core": float(1e3 / np.median(cpu_ms)),
            "wire_bytes_max": int(max(wire_b)),
            "wire_added_rms_mm_max": float(max(wire_add)) if wire_add else None,
        }
    cv2.setNumThreads(-1)
    return out


def arch_run(res: StereoResult, cams: tuple, seed: int = 2) -> dict[str, object]:
    """The catheter pushed over the arch (tip turned away from the branches), 150-290 mm deep: the curve
    crosses rows twice and its top runs along the epipolar lines."""
    from app.sim.catheter import rotation_for_branch

    left, right = cams
    world = SimWorld(
        cameras=("left", "right"), camera_models={"left": left, "right": right}, initial_depth_mm=0.0, seed=seed
    )
    rot = (rotation_for_branch(world.tree, "left_subclavian") + 180.0) % 360.0
    world.catheter.rotation_deg = rot
    out: dict[str, object] = {}
    for method in ("sparse", "bm"):
        rec = StereoReconstructor(res.stereo, method=method)  # type: ignore[arg-type]
        rms, tip, found, n, t2r, cover = [], [], 0, 0, [], []
        for depth in range(150, 291, 10):
            world.catheter.advance(depth - world.catheter.depth_mm)
            f = world.grab(0)
            n += 1
            shape = rec.reconstruct(f.images["left"], f.images["right"])
            if shape is None:
                cover.append(0.0)
                continue
            found += 1
            e = shape_errors(shape.points_mm, f.truth["shape_mm"], cams)
            rms.append(e["rec_to_truth_rms"])
            t2r.append(e["truth_to_rec_rms"])
            cover.append(e["coverage"])
            tip.append(float(np.linalg.norm(np.asarray(shape.tip_mm) - np.asarray(f.truth["tip_mm"]))))
        world.catheter.advance(150 - world.catheter.depth_mm)
        out[method] = {
            "frames": n,
            "found": found,
            "centerline_rms_mm_median": float(np.median(rms)),
            "centerline_rms_mm_p90": float(np.percentile(rms, 90)),
            "truth_to_rec_rms_mm_median": float(np.median(t2r)),
            "truth_to_rec_rms_mm_p90": float(np.percentile(t2r, 90)),
            "coverage_median": float(np.median(cover)),
            "coverage_min": float(np.min(cover)),
            "tip_err_mm_median": float(np.median(tip)),
            "tip_err_mm_p90": float(np.percentile(tip, 90)),
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (~40 s)")
    ap.add_argument("--views", type=int, default=20)
    args = ap.parse_args()
    n_frames = 16 if args.quick else 48
    distances = (400.0, 500.0, 600.0)
    results: dict[str, object] = {"quick": args.quick, "paper_rms_px": PAPER_RMS_PX, "runs": []}
    print(
        f"stereo benchmark ({'quick' if args.quick else 'full'}): {args.views} chessboard views, "
        f"{n_frames} frames per distance, one core"
    )
    for i, dist in enumerate(distances):
        res, cal, cams = calibrate(dist, args.views, seed=100 + i)
        shape = shape_run(res, cams, n_frames, seed=7 + i)
        results["runs"].append({"calibration": cal, "shape": shape})  # type: ignore[union-attr]
    runs = results["runs"]  # type: ignore[assignment]
    # Hard cases of the simulator at 500 mm (the aligned rig needs its own calibration).
    from app.sim.render import HardCases

    hard_cases = {
        "bubbles=8": HardCases(bubbles=8),
        "epipolar_aligned": HardCases(epipolar_aligned=True),
        "timing_offset=5ms": HardCases(timing_offset_ms=5.0),
        "refraction": HardCases(refraction=True),
    }
    base_res, _, base_cams = calibrate(500.0, args.views, seed=101)
    res_al, _, cams_al = calibrate(500.0, args.views, seed=101, aligned=True)
    hard_out: dict[str, object] = {}
    for name, hc in hard_cases.items():
        res_h, cams_h = (res_al, cams_al) if hc.epipolar_aligned else (base_res, base_cams)
        hard_out[name] = shape_run(res_h, cams_h, max(8, n_frames // 2), seed=21, hard=hc)
    hard_out["arch_crossing"] = arch_run(base_res, base_cams)
    hard_out["arch_crossing+aligned"] = arch_run(res_al, cams_al)
    results["hard_cases_500mm"] = hard_out
    foreign = {
        name: foreign_lens_calibration(k, lam, 500.0, args.views, seed=101) for name, (k, lam) in FOREIGN_LENSES.items()
    }
    results["foreign_lens_500mm"] = foreign
    targets = evaluate_targets(runs)
    results["targets"] = targets
    results["targets_met"] = all(bool(v["met"]) for v in targets.values())

    print("\n== calibration vs the simulator's cameras (targets: focal <= 0.3 %, pp <= 3 px, RMS <= 0.7197 px)")
    print("   (final = after the joint stereo refinement, written to the file; mono = the camera calibrated alone)")
    print(
        f"{'dist mm':>8} {'cam':>6} {'focal %':>8} {'pp px':>7} {'3σ ok':>6} {'mono f %':>9} {'mono pp':>8} "
        f"{'RMS px':>7} {'rej':>4}"
    )
    for r in runs:
        c = r["calibration"]
        for side in ("left", "right"):
            s = c[side]
            print(
                f"{c['distance_mm']:8.0f} {side:>6} {s['focal_err_pct']:8.3f} {s['pp_err_px']:7.2f} "
                f"{s['within_3sigma']!s:>6} {s['mono_focal_err_pct']:9.3f} {s['mono_pp_err_px']:8.2f} "
                f"{s['rms_px']:7.3f} {s['rejected']:4d}"
            )
        print(f"{'':8} {'stereo':>6} RMS {c['stereo_rms_px']:.3f} px, baseline error {c['baseline_err_mm']:.3f} mm")

    print("\n== rectification (true projections; row error px) and its distortion (skew deg / aspect / area)")
    print(f"{'dist mm':>8} {'method':>11} {'row max':>8} {'row rms':>8}   {'left':>24}   {'right':>24}")
    for r in runs:
        c = r["calibration"]
        rect = c["rectification"]
        for m in ("opencv", "loop_zhang"):
            dd = rect["distortion"][m]
            fmt = [f"{dd[s]['skew_deg']:6.2f} {dd[s]['aspect']:6.3f} {dd[s]['area']:6.3f}" for s in ("left", "right")]
            print(
                f"{c['distance_mm']:8.0f} {m:>11} {rect[m]['row_err_max_px']:8.4f} {rect[m]['row_err_rms_px']:8.4f}"
                f"   {fmt[0]:>24}   {fmt[1]:>24}"
            )

    print(
        "\n== 3D shape vs truth (targets: tip median <= 1.0 mm, centerline RMS <= 1.5 mm both ways, "
        ">= 100 fps, <= 600 B)"
    )
    print("   (cl: reconstruction -> truth; t->r: visible truth -> reconstruction RMS; cover: worst frame's share of")
    print(f"    the visible truth within {COVER_MM} mm of the reconstruction)")
    print(
        f"{'dist mm':>8} {'method':>7} {'found':>6} {'cl RMS':>7} {'cl p90':>7} {'cl max':>7} {'t->r':>6} {'cover':>6} "
        f"{'tip med':>8} "
        f"{'tip p90':>8} {'ms/frame':>9} {'p99 ms':>7} {'fps':>6} {'wire B':>7} {'wire +mm':>9}"
    )
    for r in runs:
        dist = r["calibration"]["distance_mm"]
        for m in ("sparse", "bm"):
            s = r["shape"][m]
            add = s["wire_added_rms_mm_max"]
            cells = [
                f"{dist:8.0f}",
                f"{m:>7}",
                f"{s['found']:3d}/{s['frames']:<2d}",
                f"{s['centerline_rms_mm_median']:7.2f}",
                f"{s['centerline_rms_mm_p90']:7.2f}",
                f"{s['centerline_max_mm_median']:7.2f}",
                f"{s['truth_to_rec_rms_mm_median']:6.2f}",
                f"{s['coverage_min']:6.2f}",
                f"{s['tip_err_mm_median']:8.2f}",
                f"{s['tip_err_mm_p90']:8.2f}",
                f"{s['cpu_ms_median']:9.2f}",
                f"{s['cpu_ms_p99']:7.2f}",
                f"{s['fps_one_core']:6.0f}",
                f"{s['wire_bytes_max']:7d}",
                "" if add is None else f"{add:9.3f}",
            ]
            print(" ".join(cells))
    print("\n== hard cases at 500 mm (same metrics)")
    for name, r in hard_out.items():
        for m in ("sparse", "bm"):
            s = r[m]
            cl = f"cl RMS {s['centerline_rms_mm_median']:5.2f} (p90 {s['centerline_rms_mm_p90']:5.2f})"
            cl += f" truth->rec {s['truth_to_rec_rms_mm_median']:5.2f} coverage min {s['coverage_min']:4.2f}"
            tip = f"tip {s['tip_err_mm_median']:5.2f} (p90 {s['tip_err_mm_p90']:5.2f}) mm"
            print(f"{name:>18} {m:>7} found {s['found']:3d}/{s['frames']:<3d} {cl}  {tip}")
    print("\n== calibration through a lens OpenCV's model does not contain (500 mm; fitted: k1, k2, p1, p2)")
    print(
        f"{'lens':>22} {'cam':>6} {'lens px':>8} {'RMS px':>7} {'focal %':>8} {'pp px':>6} {'ray err med':>11} "
        f"{'ray err max':>11}"
    )
    for name, fl in foreign.items():
        for side in ("left", "right"):
            e = fl[side]
            print(
                f"{name:>22} {side:>6} {e['lens_displacement_corner_px']:8.1f} {e['rms_px']:7.3f} "
                f"{e['focal_err_pct']:8.3f} {e['pp_err_px']:6.2f} {e['ray_err_px_median']:11.2f} "
                f"{e['ray_err_px_max']:11.2f}"
            )
    print(
        f"   (lens px: how far the image corner's ray is from a pinhole's; paper RMS {PAPER_RMS_PX} px on real lenses)"
    )
    print("\n== targets (sparse method; calibration per camera)")
    for name, v in targets.items():
        if not v["met"]:
            print(f"   NOT MET {name}: {v['value']:.3f} (limit {v['limit']:g})")
    print(f"   {sum(bool(v['met']) for v in targets.values())}/{len(targets)} met")
    ratio = np.median([r["shape"]["bm"]["cpu_ms_median"] / r["shape"]["sparse"]["cpu_ms_median"] for r in runs])
    print(f"\nblock matching / sparse CPU time: {ratio:.2f}x (median over distances)")
    results["bm_over_sparse_cpu"] = float(ratio)
    out = ROOT / "bench" / "results" / "stereo.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_results(out, results, quick=args.quick)
    print(f"wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
