"""``telecath calibrate``, ``telecath calibrate-stereo``, ``telecath reconstruct`` (docs/stereo.md).

This is the file-reading adapter around the pure cores: it lists and reads images and videos, shows progress
(tqdm, on stderr), prints the per-view error tables and writes OpenCV FileStorage YAML / JSON lines.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.errors import InputFileError, TrackingError

__all__ = ["IMAGE_EXTS", "VIDEO_EXTS", "list_images", "read_image", "register"]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_EXTS = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm", ".mjpg", ".mjpeg")
U8 = npt.NDArray[np.uint8]
_PARAM_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def list_images(folder: str | Path) -> list[Path]:
    """Image files of a folder, sorted by name. Raises :class:`InputFileError` if missing or empty."""
    d = Path(folder)
    if not d.is_dir():
        raise InputFileError(f"image folder {d} does not exist or is not a folder")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file())
    if not files:
        raise InputFileError(f"no images ({', '.join(IMAGE_EXTS)}) in {d}")
    return files


def read_image(path: str | Path) -> U8:
    """Read an image file as BGR uint8. Raises :class:`InputFileError` when it cannot be decoded."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"image {p} does not exist")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise InputFileError(f"image {p} could not be decoded (corrupt or not an image)")
    return np.asarray(img, np.uint8)


def _detect_folder(folder: str | Path, inner: tuple[int, int], label: str) -> tuple[list[object], tuple[int, int]]:
    from tqdm import tqdm

    from app.stereo.calibration import Detection, detect_corners

    files = list_images(folder)
    dets: list[object] = []
    size: tuple[int, int] | None = None
    for f in tqdm(files, desc=f"corners {label}", unit="view", file=sys.stderr, leave=False):
        img = read_image(f)
        s = (img.shape[1], img.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise InputFileError(
                f"{f} is {s[0]}x{s[1]} but the first view is {size[0]}x{size[1]}; one camera, one size"
            )
        dets.append(Detection(f.name, detect_corners(img, inner)))
    assert size is not None
    return dets, size


def _print_mono(res: object, label: str) -> None:
    from app.stereo.calibration import CalibrationResult

    assert isinstance(res, CalibrationResult)
    cam = res.camera
    print(f"{label}: {len(res.used)} views used, RMS reprojection error {cam.rms:.4f} px")
    print(f"  {'view':<32} {'RMS px':>8}")
    for name, e in zip(res.used, res.per_view_rms_px, strict=True):
        print(f"  {name:<32} {e:8.4f}")
    for name, why in res.rejected:
        print(f"  {name:<32} rejected: {why}")
    values = [cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist[:5]]
    print(f"  {'parameter':<10} {'value':>12} {'std dev':>10}")
    for i, (n, v) in enumerate(zip(_PARAM_NAMES, values, strict=True)):
        sd = cam.std[i] if i < cam.std.size else math.nan
        print(f"  {n:<10} {v:12.5f} {sd:10.5f}")


def _calibrate(args: argparse.Namespace) -> int:
    from app.stereo.calib_io import write_camera
    from app.stereo.calibration import calibrate_camera, parse_inner

    inner = parse_inner(args.inner)
    dets, size = _detect_folder(args.images, inner, "camera")
    res = calibrate_camera(dets, inner, args.square_mm, size, k3=args.k3)  # type: ignore[arg-type]
    _print_mono(res, "camera")
    write_camera(args.out, res.camera, comment=f"telecath calibrate: {len(res.used)} views of {args.images}")
    print(f"wrote {args.out}")
    return 0


def _calibrate_stereo(args: argparse.Namespace) -> int:
    from app.stereo.calib_io import write_stereo
    from app.stereo.calibration import parse_inner
    from app.stereo.loop_zhang import compare_rectifications
    from app.stereo.stereo_calibration import calibrate_stereo

    inner = parse_inner(args.inner)
    dl, sl = _detect_folder(args.left, inner, "left")
    dr, sr = _detect_folder(args.right, inner, "right")
    if sl != sr:
        raise InputFileError(f"left views are {sl[0]}x{sl[1]} but right views are {sr[0]}x{sr[1]}")
    res = calibrate_stereo(dl, dr, inner, args.square_mm, sl, k3=args.k3)  # type: ignore[arg-type]
    _print_mono(res.left, "left camera")
    _print_mono(res.right, "right camera")
    st = res.stereo
    print("after joint stereo refinement (written to the file):")
    for side, cam in (("left", st.left), ("right", st.right)):
        vals = "  ".join(
            f"{n}={v:.5g}" for n, v in zip(_PARAM_NAMES, [cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist], strict=True)
        )
        print(f"  {side:<6} {vals}")
    print(f"stereo: {len(res.used)} pairs used, RMS {st.rms:.4f} px, baseline {st.baseline_mm:.2f} mm")
    for name, why in res.rejected:
        print(f"  {name:<40} rejected: {why}")
    print("  T (mm) =", np.array2string(st.T.ravel(), precision=3))
    print("  rectification distortion (skew deg, aspect, area):")
    for method, sides in compare_rectifications(st).items():
        for side, m in sides.items():
            print(f"    {method:<11} {side:<6} {m.skew_deg:8.3f} {m.aspect:8.4f} {m.area:8.4f}")
    write_stereo(args.out, st, comment=f"telecath calibrate-stereo: {len(res.used)} pairs")
    print(f"wrote {args.out}")
    return 0


def _frames(left: str, right: str) -> Iterator[tuple[str, U8, U8]]:
    """(label, left, right) for two image files, two folders of images or two videos."""
    import cv2

    pl, pr = Path(left), Path(right)
    for p in (pl, pr):
        if not p.exists():
            raise InputFileError(f"{p} does not exist")
    if pl.is_dir() and pr.is_dir():
        fl, fr = list_images(pl), list_images(pr)
        if len(fl) != len(fr):
            raise InputFileError(f"{pl} holds {len(fl)} images but {pr} holds {len(fr)}; they must pair up")
        for a, b in zip(fl, fr, strict=True):
            yield a.name, read_image(a), read_image(b)
        return
    if pl.suffix.lower() in VIDEO_EXTS or pr.suffix.lower() in VIDEO_EXTS:
        cl, cr = cv2.VideoCapture(str(pl)), cv2.VideoCapture(str(pr))
        try:
            if not (cl.isOpened() and cr.isOpened()):
                raise InputFileError(f"cannot open the videos {pl} and {pr} (corrupt or unsupported codec)")
            i = 0
            while True:
                ok1, fa = cl.read()
                ok2, fb = cr.read()
                if not (ok1 and ok2):
                    break
                yield str(i), np.asarray(fa, np.uint8), np.asarray(fb, np.uint8)
                i += 1
            if i == 0:
                raise InputFileError(f"no frames could be read from {pl} and {pr}")
        finally:
            cl.release()
            cr.release()
        return
    yield pl.name, read_image(pl), read_image(pr)


def _shape_json(shape: object) -> dict[str, object]:
    from app.interfaces import Shape3D

    if shape is None:
        return {"points_mm": [], "tip_mm": None}
    assert isinstance(shape, Shape3D)
    return {
        "points_mm": np.round(shape.points_mm, 3).tolist(),
        "tip_mm": [round(float(v), 3) for v in shape.tip_mm],
    }


def _reconstruct(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.stereo.reconstruct import StereoReconstructor
    from app.stereo.segment import SegmentParams, mask_diagnosis

    seg = SegmentParams(dark_max=args.dark_max)
    if args.method == "bm":
        from app.stereo.block_matching import BMParams

        rec = StereoReconstructor(args.stereo, method="bm", bm=BMParams(segment=seg))
    else:
        from app.stereo.sparse import SparseParams

        rec = StereoReconstructor(args.stereo, sparse=SparseParams(segment=seg))
    out_lines: list[str] = []
    found = 0
    missed: list[str] = []
    for label, a, b in tqdm(_frames(args.left, args.right), desc="reconstruct", unit="frame", file=sys.stderr):
        try:
            shape = rec.reconstruct(a, b)
        except TrackingError as exc:
            raise TrackingError(f"frame {label}: {exc}") from exc
        found += shape is not None
        if shape is None and len(missed) < 3:  # say why, for the first few frames without a shape
            missed.append(f"frame {label}: left: {mask_diagnosis(a, seg)}; right: {mask_diagnosis(b, seg)}")
        out_lines.append(json.dumps(_shape_json(shape)))
    for line in missed:
        print(line, file=sys.stderr)
    text = "\n".join(out_lines) + "\n"
    if args.out == "-":
        sys.stdout.write(text)
    else:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {len(out_lines)} frame(s), catheter found in {found}, to {args.out}", file=sys.stderr)
    return 0 if found else 1


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``calibrate``, ``calibrate-stereo`` and ``reconstruct`` to ``telecath``."""
    c = sub.add_parser(
        "calibrate",
        help="calibrate one camera from chessboard views (Zhang's method)",
        description="Calibrate one camera from a folder of chessboard views (Zhang's method): prints the "
        "per-view errors, RMS, parameter σ and rejected views, and writes OpenCV FileStorage YAML (docs/stereo.md).",
    )
    c.add_argument("--images", required=True, help="folder of chessboard images")
    c.add_argument("--inner", default="8x6", help="inner corners per row x per column (default 8x6)")
    c.add_argument("--square-mm", type=float, required=True, help="chessboard square size in mm")
    c.add_argument("--k3", action="store_true", help="also estimate k3 (default: the paper's k1, k2, p1, p2)")
    c.add_argument("--out", required=True, help="output OpenCV FileStorage YAML")
    c.set_defaults(func=_calibrate)

    s = sub.add_parser(
        "calibrate-stereo",
        help="calibrate a stereo pair from paired chessboard views",
        description="Calibrate a stereo pair from paired chessboard views (each camera, then the pair) and "
        "compare OpenCV's and Loop-Zhang rectification; writes OpenCV FileStorage YAML (docs/stereo.md).",
    )
    s.add_argument("--left", required=True, help="folder of left-camera chessboard images")
    s.add_argument("--right", required=True, help="folder of right-camera images, same poses in the same order")
    s.add_argument("--inner", default="8x6", help="inner corners per row x per column (default 8x6)")
    s.add_argument("--square-mm", type=float, required=True, help="chessboard square size in mm")
    s.add_argument("--k3", action="store_true", help="also estimate k3 (default: k1, k2, p1, p2)")
    s.add_argument("--out", required=True, help="output OpenCV FileStorage YAML")
    s.set_defaults(func=_calibrate_stereo)

    r = sub.add_parser(
        "reconstruct",
        help="3D catheter shape from a stereo image pair, two folders or two videos",
        description="Reconstruct the 3D catheter (left camera frame, mm) from a stereo image pair, two folders or "
        "two videos with a stereo calibration; one JSON object per frame (docs/stereo.md).",
    )
    r.add_argument("--stereo", required=True, help="stereo calibration YAML (telecath calibrate-stereo)")
    r.add_argument("--left", required=True, help="left image, folder of images or video")
    r.add_argument("--right", required=True, help="right image, folder of images or video")
    r.add_argument("--method", choices=("sparse", "bm"), default="sparse", help="correspondence (default sparse)")
    r.add_argument(
        "--dark-max",
        type=int,
        default=None,
        help="expert override: a fixed brightness (0-255) the catheter is below (default: measured from each image)",
    )
    r.add_argument("--out", default="-", help="output JSON lines, one object per frame (default stdout)")
    r.set_defaults(func=_reconstruct)
