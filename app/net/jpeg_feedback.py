"""JPEG image feedback, the paper's baseline (III.D): encode a camera frame at a quality setting.

Pure: no clocks (the caller stamps ``t_encoded_ns``), no sockets. The surgery site calls
:func:`image_frame_for` per frame in image mode and sends the bytes as a binary WebSocket message.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import ConfigError, ProtocolError, TrackingError
from app.interfaces import Frame
from app.protocol.image_frame import ImageFrame, add_relay, decode_image_frame, encode_image_frame
from app.protocol.telemetry import Relay

__all__ = [
    "DEFAULT_QUALITY",
    "decode_jpeg",
    "encode_jpeg",
    "image_frame_for",
    "image_frames_for_capture",
    "relay_image_frame",
    "wants_images",
]

DEFAULT_QUALITY = 90  # cv2's default is 95; 90 gives about 90 kB for a textured 640x480 frame like the paper's


def encode_jpeg(image: npt.NDArray[np.uint8], quality: int = DEFAULT_QUALITY) -> bytes:
    """JPEG bytes of a ``uint8`` image, ``(H, W)`` grey or ``(H, W, 3)`` BGR, at ``quality`` 1..100."""
    if isinstance(quality, bool) or not isinstance(quality, int) or not 1 <= quality <= 100:
        raise ConfigError(f"JPEG quality must be an integer in 1..100, got {quality!r}")
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3)):
        raise TrackingError(f"expected a uint8 (H, W) or (H, W, 3) image, got {img.dtype} {img.shape}")
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise TrackingError(f"cv2.imencode failed for an image of shape {img.shape}")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> npt.NDArray[np.uint8]:
    """Decode JPEG bytes to a BGR image; raises :class:`ProtocolError` if they are not a JPEG."""
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if arr is None:
        raise ProtocolError("bytes are not a decodable JPEG", "bad_jpeg")
    return arr  # type: ignore[return-value]


def image_frame_for(
    image: npt.NDArray[np.uint8],
    *,
    frame_id: int,
    camera: str,
    t_capture_ns: int,
    t_encoded_ns: int | None = None,
    t_sent_ns: int = 0,
    quality: int = DEFAULT_QUALITY,
    jpeg: bytes | None = None,
) -> bytes:
    """The wire bytes of one image frame (kind 2). Pass ``jpeg`` if already encoded; ``t_encoded_ns``
    defaults to ``t_capture_ns`` (pass the real time after encoding to measure the encoder)."""
    data = jpeg if jpeg is not None else encode_jpeg(image, quality)
    h, w = image.shape[:2]
    return encode_image_frame(
        ImageFrame(
            frame_id=frame_id,
            t_capture_ns=t_capture_ns,
            t_encoded_ns=t_capture_ns if t_encoded_ns is None else t_encoded_ns,
            t_sent_ns=t_sent_ns,
            width=int(w),
            height=int(h),
            camera=camera,
            jpeg=data,
        )
    )


# ---- hooks for the sites (foundation wires them; docs/delay.md, "Image mode") ---------------------------------


def wants_images(mode: str) -> bool:
    """Whether the surgery site sends image frames in feedback ``mode`` (coordinates | images | both)."""
    return mode in ("images", "both")


def image_frames_for_capture(
    frame: Frame,
    *,
    clock_ns: Callable[[], int],
    cameras: tuple[str, ...] = ("front",),
    quality: int = DEFAULT_QUALITY,
) -> list[bytes]:
    """Surgery site, capture thread, image mode: one image frame (kind 2) per camera of ``frame`` present in
    ``cameras``, ``t_encoded_ns`` stamped by ``clock_ns`` after each encoding, ``t_sent_ns`` 0 (the fan-out's
    ``stamp_sent`` sets it per socket: it sits at byte 24 as in telemetry). Publish them on stream 2 so the
    newest image never waits behind, nor replaces, the newest telemetry frame."""
    out = []
    for cam in cameras:
        img = frame.images.get(cam)
        if img is None:
            continue
        data = encode_jpeg(np.asarray(img), quality)
        out.append(
            image_frame_for(
                img,
                frame_id=frame.frame_id & 0xFFFFFFFF,
                camera=cam,
                t_capture_ns=frame.t_capture_ns,
                t_encoded_ns=clock_ns(),
                jpeg=data,
            )
        )
    return out


def relay_image_frame(raw: bytes, relay: Relay) -> tuple[ImageFrame, bytes]:
    """Operation site, on the loop: decode an image frame from the surgery site and set its relay block.
    Returns the decoded frame (relay included, for subscribers) and the bytes to fan out to browsers.
    Raises :class:`ProtocolError` if ``raw`` is not a valid image frame (drop it and keep serving)."""
    out = add_relay(raw, relay)
    return decode_image_frame(out), out
