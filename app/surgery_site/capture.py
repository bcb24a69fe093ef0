"""Real cameras as a :class:`app.interfaces.FrameSource`: ``cv2.VideoCapture`` on device indices, video files
or URLs, one camera or a stereo pair, time-stamped at capture.

This is an adapter (it reads the clock and blocks on the device); the simulator
(:class:`app.sim.world.SimWorld`) is the other source behind the same interface. With two cameras, both are
``grab()``-ed first and then ``retrieve()``-d, so the pair is as close in time as the driver allows; each
frame gets the time stamp taken right after the grabs. A video file is replayed at its own frame rate
(``realtime=True``) or as fast as it is read; at its end the source raises :class:`app.errors.DeviceError`
(or starts again with ``loop=True``).

Spec strings (CLI flags): ``"0"`` (device 0 as "front"), ``"video.avi"``, ``"rtsp://..."``,
``"left=0,right=1"``, ``"left=rec/left.avi,right=rec/right.avi"``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import ConfigError, DeviceError
from app.interfaces import Frame

__all__ = ["VideoCaptureSource", "parse_capture_spec"]

log = logging.getLogger(__name__)

Source = int | str


def parse_capture_spec(spec: str) -> dict[str, Source]:
    """``"0"`` -> ``{"front": 0}``; ``"left=0,right=1"`` -> ``{"left": 0, "right": 1}``; paths/URLs kept."""
    spec = spec.strip()
    if not spec:
        raise ConfigError("empty camera spec; give a device index (0), a video file, a URL or left=..,right=..")
    out: dict[str, Source] = {}
    parts = spec.split(",") if "=" in spec else [f"front={spec}"]
    for part in parts:
        name, sep, value = part.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise ConfigError(f"camera spec part {part!r} must look like name=source (e.g. left=0)")
        v = value.strip()
        out[name.strip()] = int(v) if v.isdigit() else v
    return out


def _is_url(s: str) -> bool:
    return "://" in s


class VideoCaptureSource:
    """One or more ``cv2.VideoCapture`` s behind the :class:`app.interfaces.FrameSource` interface."""

    def __init__(
        self,
        sources: Mapping[str, Source] | Source,
        *,
        loop: bool = False,
        realtime: bool = True,
        size: tuple[int, int] | None = None,
        fps: float | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        named = dict(sources) if isinstance(sources, Mapping) else {"front": sources}
        if not named:
            raise ConfigError("no camera given")
        self._clock = clock
        self._loop = loop
        self._caps: dict[str, cv2.VideoCapture] = {}
        self._is_file: dict[str, bool] = {}
        self._frame_id = 0
        self._next_due_ns: int | None = None
        try:
            for name, src in named.items():
                self._caps[name] = self._open(name, src, size, fps)
        except DeviceError:
            self.close()
            raise
        self._realtime = realtime and all(self._is_file.values())
        reported = [c.get(cv2.CAP_PROP_FPS) for c in self._caps.values()]
        good = [f for f in reported if f and np.isfinite(f) and 0 < f < 1000]
        self._fps = float(fps or (min(good) if good else 30.0))

    def _open(self, name: str, src: Source, size: tuple[int, int] | None, fps: float | None) -> cv2.VideoCapture:
        if isinstance(src, str) and src.isdigit():
            src = int(src)
        if isinstance(src, int):
            if src < 0:
                raise DeviceError(f"camera {name!r}: device index {src} is negative; use 0, 1, ...")
            cap = cv2.VideoCapture(src)
            if not cap.isOpened():
                cap.release()
                raise DeviceError(
                    f"camera {name!r}: no camera at device index {src}; check that it is plugged in and "
                    "permitted (ls /dev/video*, group 'video'), or give a video file instead"
                )
            if size is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
            if fps is not None:
                cap.set(cv2.CAP_PROP_FPS, fps)
            self._is_file[name] = False
            return cap
        if not _is_url(src) and not Path(src).is_file():
            raise DeviceError(f"camera {name!r}: video file {src!r} does not exist")
        cap = cv2.VideoCapture(src)
        ok = cap.isOpened()
        if ok and not _is_url(src):
            ok, first = cap.read()
            ok = ok and first is not None
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        if not ok:
            cap.release()
            raise DeviceError(
                f"camera {name!r}: cannot read video {src!r} (unknown format, corrupt or empty); "
                "MJPG .avi and MP4 files written by 'telecath sim record' are known to work"
            )
        self._is_file[name] = not _is_url(src)
        return cap

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self._caps)

    @property
    def fps(self) -> float:
        return self._fps

    def grab(self, now_ns: int | None = None) -> Frame:
        """Capture one frame from every camera; ``now_ns`` is ignored (real cameras stamp themselves)."""
        if not self._caps:
            raise DeviceError("the capture source is closed")
        if self._realtime:
            now = self._clock()
            if self._next_due_ns is not None and now < self._next_due_ns:
                time.sleep((self._next_due_ns - now) * 1e-9)  # pace a file replay at its frame rate
            self._next_due_ns = max(now, self._next_due_ns or now) + int(1e9 / self._fps)
        for name, cap in self._caps.items():
            if not cap.grab():
                if self._loop and self._is_file[name]:
                    for c in self._caps.values():
                        c.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    return self.grab(now_ns)
                what = "video ended" if self._is_file[name] else "camera stopped delivering frames"
                raise DeviceError(f"camera {name!r}: {what}")
        t_ns = self._clock()
        images: dict[str, npt.NDArray[np.uint8]] = {}
        for name, cap in self._caps.items():
            ok, img = cap.retrieve()
            if not ok or img is None:
                raise DeviceError(f"camera {name!r}: could not decode the frame")
            images[name] = np.asarray(img, dtype=np.uint8)
        self._frame_id += 1
        return Frame(self._frame_id, t_ns, images, None)

    def close(self) -> None:
        for cap in self._caps.values():
            cap.release()
        self._caps.clear()
