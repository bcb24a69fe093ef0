"""``telecath track``: run the paper's 2D tracker offline over a video file or a folder of images.

Writes one CSV row per frame: ``frame,t,tip_x,tip_y,speed,moving`` (frame numbered from 1, as the simulator's
truth ``frame_id`` and PNG names are; t in seconds from the frame rate, first frame at 0; tip in pixels with origin
top-left, speed in px/s along the catheter axis (positive = advancing), moving 0/1; tip and speed are empty while
the tip is lost). Lines end in LF. A run that fails leaves no CSV behind. Given a ``telecath sim record`` folder,
it tracks that folder's ``front`` video.
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
import time
from pathlib import Path

from app.errors import ConfigError, InputFileError, TrackingError
from app.vision import fastpath
from app.vision.preprocess import Roi
from app.vision.reader import IMAGE_SUFFIXES, iter_frames, video_fps
from app.vision.tracker import PaperTracker

__all__ = ["register", "run_track"]

log = logging.getLogger("telecath.track")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov", ".webm", ".mpg", ".mpeg")


def _parse_xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise ConfigError(f"--first-tip must be 'x,y' in pixels, got {text!r}") from exc
    return x, y


def resolve_input(path: Path) -> Path:
    """The file or folder to read for INPUT: a ``telecath sim record`` folder (it holds ``meta.json``) means its
    ``front`` video (else its ``front`` PNGs); a folder with videos but no images says which file to pass."""
    if not path.is_dir():
        return path
    if (path / "meta.json").is_file():
        for candidate in (path / "front.avi", path / "front"):
            if candidate.exists():
                return candidate
    videos = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
    has_images = any(p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir())
    if videos and not has_images:
        raise InputFileError(
            f"folder {path} holds videos, not images: pass one of them, e.g. "
            f"telecath track {videos[0]} (found {', '.join(v.name for v in videos)})"
        )
    return path


def run_track(
    input_path: Path,
    out: Path,
    roi: Roi | None = None,
    first_tip: tuple[float, float] | None = None,
    fps: float | None = None,
) -> dict[str, float]:
    """Track every frame of ``input_path`` into CSV ``out``; returns a summary (frames, lost, fps...).

    The CSV is written to ``out``'s name + ``.part`` and renamed into place only when every frame was tracked,
    so a failed run (missing or corrupt input, a frame of another size) leaves no CSV, not a header-only one."""
    input_path = resolve_input(input_path)
    rate = fps or video_fps(input_path) or 30.0
    fastpath.warm_up()  # a long video: the compiled kernels pay for their load at once
    tracker = PaperTracker(roi=roi, first_tip=first_tip)
    part = out.with_name(out.name + ".part")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fh = part.open("w", newline="")
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write the CSV there ({exc.strerror}); choose a writable path") from exc
    n = lost = moving = 0
    busy = 0.0
    try:
        with fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(["frame", "t", "tip_x", "tip_y", "speed", "moving"])
            for fr in iter_frames(input_path, rate):
                t0 = time.perf_counter()
                try:
                    obs = tracker.track(fr.image, fr.t_ns)
                except TrackingError as exc:
                    raise InputFileError(f"frame {fr.index + 1} ({fr.name}): {exc}") from exc
                busy += time.perf_counter() - t0
                n += 1
                t_s = f"{fr.t_ns / 1e9:.6f}"
                frame = fr.index + 1  # 1-based: frame N is the simulator's truth frame_id N and PNG 00000N.png
                if obs.tip_px is None:
                    lost += 1
                    w.writerow([frame, t_s, "", "", "", 0])
                else:
                    moving += obs.moving
                    tip_x, tip_y = obs.tip_px
                    w.writerow([frame, t_s, f"{tip_x:.3f}", f"{tip_y:.3f}", f"{obs.speed_px_s:.3f}", int(obs.moving)])
        os.replace(part, out)
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    return {
        "frames": n,
        "lost": lost,
        "moving": moving,
        "fps_input": rate,
        "track_fps": n / busy if busy > 0 else 0.0,
    }


def _handler(args: argparse.Namespace) -> int:
    roi = Roi.parse(args.roi) if args.roi else None
    first = _parse_xy(args.first_tip) if args.first_tip else None
    if args.fps is not None and args.fps <= 0:
        raise ConfigError(f"--fps must be > 0, got {args.fps}")
    summary = run_track(Path(args.input), Path(args.out), roi=roi, first_tip=first, fps=args.fps)
    print(
        f"tracked {summary['frames']} frames at {summary['fps_input']:g} fps -> {args.out}: "
        f"{summary['lost']} lost, {summary['moving']} moving; tracker {summary['track_fps']:.0f} frames/s"
    )
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``telecath track``."""
    p = sub.add_parser(
        "track",
        help="track the catheter tip in a video or image folder (paper II.A) into a CSV",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "input", help="video file, folder of images sorted by name, or a `telecath sim record` folder (its front.avi)"
    )
    p.add_argument("--out", required=True, help="CSV to write (frame,t,tip_x,tip_y,speed,moving)")
    p.add_argument("--roi", help="region of interest x,y,w,h in pixels (default: whole frame)")
    p.add_argument("--first-tip", help="first tip guess x,y in pixels (default: found automatically)")
    p.add_argument("--fps", type=float, help="frame rate for t (default: the video's, else 30)")
    p.set_defaults(func=_handler)
