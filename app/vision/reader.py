"""Offline frame reading for ``telecath track`` (an adapter: the only I/O in :mod:`app.vision`).

INPUT is a video file (anything ``cv2.VideoCapture`` reads: MJPG/AVI, MP4, ...) or a folder of images (PNG, JPEG,
BMP, TIFF; sorted by name, so ``000012.png`` style names keep their order). Frames come out grey or BGR as
stored, with a capture time from the frame rate: ``t = frame / fps``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import InputFileError

__all__ = ["IMAGE_SUFFIXES", "FrameIn", "iter_frames", "video_fps"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


@dataclass(frozen=True, slots=True)
class FrameIn:
    index: int  # 0-based position in the input; messages and ``telecath track``'s CSV say ``index + 1``
    t_ns: int
    image: npt.NDArray[np.uint8]
    name: str


def video_fps(path: Path) -> float | None:
    """The frame rate a video file declares, or ``None`` (folders, or a file that does not say)."""
    if path.is_dir():
        return None
    cap = cv2.VideoCapture(str(path))
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS)) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return fps if 0 < fps < 10_000 else None


def _check_size(fr: FrameIn, first: tuple[int, ...] | None) -> tuple[int, ...]:
    shape = fr.image.shape
    if first is not None and shape[:2] != first[:2]:
        raise InputFileError(
            f"frame {fr.index + 1} ({fr.name}) is {shape[1]}x{shape[0]} but the stream started at "
            f"{first[1]}x{first[0]}; all frames must have one size (split the input where the size changes)"
        )
    return first or shape


def iter_frames(path: Path, fps: float) -> Iterator[FrameIn]:
    """Yield the frames of a video file or image folder. Raises :class:`InputFileError` for a missing or
    unreadable input, an empty folder, an undecodable image, or a frame whose size differs from the first."""
    if fps <= 0:
        raise InputFileError(f"frame rate must be > 0, got {fps}")
    if not path.exists():
        raise InputFileError(f"input {path} does not exist; pass a video file or a folder of images")
    first: tuple[int, ...] | None = None
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not files:
            raise InputFileError(
                f"folder {path} holds no images ({', '.join(IMAGE_SUFFIXES)}); pass a folder of frames or a video"
            )
        for i, f in enumerate(files):
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None or img.dtype != np.uint8:
                raise InputFileError(f"frame {i + 1}: cannot read image {f} (corrupt, or not 8-bit); fix or remove it")
            if img.ndim == 3 and img.shape[2] == 4:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
            fr = FrameIn(i, round(i * 1e9 / fps), np.asarray(img, dtype=np.uint8), f.name)
            first = _check_size(fr, first)
            yield fr
        return
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise InputFileError(f"cannot open video {path} (unknown format or corrupt); pass a video or a folder")
        i = 0
        while True:
            ok, img = cap.read()
            if not ok or img is None:
                break
            fr = FrameIn(i, round(i * 1e9 / fps), np.asarray(img, np.uint8), f"{path.name}#{i}")
            first = _check_size(fr, first)
            yield fr
            i += 1
        if i == 0:
            raise InputFileError(f"video {path} has no readable frames (corrupt or empty)")
    finally:
        cap.release()
