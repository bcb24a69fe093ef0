"""Binary image frames (JPEG feedback, the paper's baseline, III.D), surgery site -> operation site -> browsers.

Same version-1 head style as telemetry (:mod:`app.protocol.telemetry`), binary kind 2. Little endian:

    off size field
    0   1    version          u8   = 1
    1   1    kind             u8   = 2 (image)
    2   2    flags            u16  bit0: a 32-byte RELAY block follows the camera name
    4   4    frame_id         u32  the capture's frame id (same as the telemetry frame of that capture)
    8   8    t_capture_ns     i64  surgery-site monotonic clock
    16  8    t_encoded_ns     i64  JPEG encoding done
    24  8    t_sent_ns        i64  handed to the socket
    32  2    width            u16  px
    34  2    height           u16  px
    36  1    camera_len       u8   1..32
    37  n    camera           ASCII name ("front", "left", ...)
    [   32   relay            4 x i64: t_received_ns, t_relayed_ns, offset_ns, offset_error_ns (operation site)]
    ...      jpeg             the JPEG file (starts with FF D8) to the end of the message

Added by the delay helper (issue 8); mirrored in docs/protocol.md and the browser's decoder by foundation.
The operation site adds the relay block with :func:`add_relay` without touching the JPEG.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from app.errors import ProtocolError
from app.protocol.telemetry import Relay

__all__ = [
    "IMAGE_HEAD_SIZE",
    "KIND_IMAGE",
    "ImageFrame",
    "add_relay",
    "decode_image_frame",
    "encode_image_frame",
    "peek_kind",
]

IMAGE_VERSION = 1
KIND_IMAGE = 2
FLAG_RELAY = 0x0001
MAX_CAMERA_LEN = 32

_HEAD = struct.Struct("<BBHIqqqHHB")
IMAGE_HEAD_SIZE = _HEAD.size  # 37
_RELAY = struct.Struct("<qqqq")
_I64_MIN, _I64_MAX = -(2**63), 2**63 - 1
_SOI = b"\xff\xd8"


@dataclass(frozen=True, slots=True)
class ImageFrame:
    """One JPEG image of one camera with its stage times (surgery clock, ns)."""

    frame_id: int
    t_capture_ns: int
    t_encoded_ns: int
    t_sent_ns: int
    width: int
    height: int
    camera: str
    jpeg: bytes
    relay: Relay | None = None


def _check_int(name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ProtocolError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}", "out_of_range")


def _camera_bytes(camera: str) -> bytes:
    try:
        name = camera.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ProtocolError(f"camera name must be ASCII, got {camera!r}", "out_of_range") from exc
    if not 1 <= len(name) <= MAX_CAMERA_LEN:
        raise ProtocolError(f"camera name must be 1..{MAX_CAMERA_LEN} characters, got {camera!r}", "out_of_range")
    return name


def encode_image_frame(f: ImageFrame) -> bytes:
    """Encode one image frame. Raises :class:`ProtocolError` for values that do not fit the wire types."""
    _check_int("frame_id", f.frame_id, 0, 2**32 - 1)
    for name in ("t_capture_ns", "t_encoded_ns", "t_sent_ns"):
        _check_int(name, getattr(f, name), _I64_MIN, _I64_MAX)
    _check_int("width", f.width, 1, 65535)
    _check_int("height", f.height, 1, 65535)
    if not f.jpeg.startswith(_SOI):
        raise ProtocolError("jpeg must be a JPEG file (starting with FF D8)", "bad_jpeg")
    cam = _camera_bytes(f.camera)
    flags = FLAG_RELAY if f.relay is not None else 0
    head = _HEAD.pack(
        IMAGE_VERSION, KIND_IMAGE, flags, f.frame_id, f.t_capture_ns, f.t_encoded_ns, f.t_sent_ns,
        f.width, f.height, len(cam),
    )  # fmt: skip
    parts = [head, cam]
    if f.relay is not None:
        r = f.relay
        parts.append(_RELAY.pack(r.t_received_ns, r.t_relayed_ns, r.offset_ns, r.offset_error_ns))
    parts.append(f.jpeg)
    return b"".join(parts)


def peek_kind(data: bytes | bytearray | memoryview) -> int:
    """The binary kind of a message (1 telemetry, 2 image) without decoding it; raises on a short message."""
    if len(data) < 2:
        raise ProtocolError(f"binary message of {len(data)} bytes has no head", "truncated")
    return int(data[1])


def decode_image_frame(data: bytes | bytearray | memoryview) -> ImageFrame:
    """Decode one image frame. Raises :class:`ProtocolError` naming the first thing that is wrong."""
    buf = memoryview(data)
    if len(buf) < IMAGE_HEAD_SIZE:
        raise ProtocolError(
            f"image frame truncated: {len(buf)} bytes, the head alone is {IMAGE_HEAD_SIZE}", "truncated"
        )
    version, kind, flags, frame_id, t_cap, t_enc, t_sent, w, h, cam_len = _HEAD.unpack_from(buf, 0)
    if version != IMAGE_VERSION:
        raise ProtocolError(f"image frame version {version} is not supported (this build speaks 1)", "bad_version")
    if kind != KIND_IMAGE:
        raise ProtocolError(f"binary message kind {kind} is not an image frame (2)", "unknown_type")
    if not 1 <= cam_len <= MAX_CAMERA_LEN:
        raise ProtocolError(f"camera name length {cam_len} outside 1..{MAX_CAMERA_LEN}", "out_of_range")
    off = IMAGE_HEAD_SIZE
    if len(buf) < off + cam_len:
        raise ProtocolError("image frame truncated inside the camera name", "truncated")
    try:
        camera = bytes(buf[off : off + cam_len]).decode("ascii")
    except UnicodeDecodeError as exc:
        raise ProtocolError("camera name is not ASCII", "out_of_range") from exc
    off += cam_len
    relay = None
    if flags & FLAG_RELAY:
        if len(buf) < off + _RELAY.size:
            raise ProtocolError("image frame truncated inside the relay block", "truncated")
        relay = Relay(*_RELAY.unpack_from(buf, off))
        off += _RELAY.size
    jpeg = bytes(buf[off:])
    if not jpeg.startswith(_SOI):
        raise ProtocolError("image frame payload is not a JPEG (no FF D8 start marker)", "bad_jpeg")
    if w == 0 or h == 0:
        raise ProtocolError(f"image size {w}x{h} is empty", "out_of_range")
    return ImageFrame(frame_id, t_cap, t_enc, t_sent, w, h, camera, jpeg, relay)


def add_relay(data: bytes, relay: Relay) -> bytes:
    """Return the image frame ``data`` with its relay block set (the operation site's hot path).

    Copies the JPEG once; raises :class:`ProtocolError` if ``data`` is not an image frame.
    """
    if len(data) < IMAGE_HEAD_SIZE or data[1] != KIND_IMAGE:
        raise ProtocolError("add_relay needs an image frame (binary kind 2)", "unknown_type")
    flags = int.from_bytes(data[2:4], "little")
    cam_end = IMAGE_HEAD_SIZE + data[36]
    rest = data[cam_end + _RELAY.size :] if flags & FLAG_RELAY else data[cam_end:]
    block = _RELAY.pack(relay.t_received_ns, relay.t_relayed_ns, relay.offset_ns, relay.offset_error_ns)
    return data[:2] + (flags | FLAG_RELAY).to_bytes(2, "little") + data[4:cam_end] + block + rest
