"""OpenIGTLink message bodies: pure encode/decode of TRANSFORM, POSITION, POINT, POLYDATA, TDATA and STATUS.

Layouts follow OpenIGTLink ``Documents/Protocol/{transform,position,point,polydata,status}.md`` and the
reference C library (``Source/igtlutil/igtl_*.c``), all big endian:

- TRANSFORM (48 bytes): 12 float32 ``R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ`` - the three rotation
  *columns* of the 4x4 matrix, then the translation in mm.
- POSITION (28 bytes): float32 ``X Y Z`` (mm) then the quaternion ``OX OY OZ W`` (x, y, z, w order). The
  library also accepts 12 bytes (position only) and 24 bytes (x, y, z of a unit quaternion, w >= 0 implied);
  :func:`decode` does too. Note: pyigtl 0.3.4's ``PositionMessage`` does not follow this layout (it packs a
  POINT-like record with a quaternion), so pyigtl cannot read a standard POSITION.
- POINT (136 bytes per point): ``name char[64], group char[32], R G B A uint8, X Y Z float32 (mm),
  diameter float32 (mm), owner char[20]``.
- POLYDATA: 10 uint32 counts (``NPOINTS, NVERTICES, SIZE_VERTICES, NLINES, SIZE_LINES, NPOLYGONS,
  SIZE_POLYGONS, NTRIANGLE_STRIPS, SIZE_TRIANGLE_STRIPS, NATTRIBUTES``; ``SIZE_*`` in bytes), the points as
  float32 xyz, then each cell array as uint32 ``(n, i0, .., i(n-1))`` records. telecath sends one LINES cell
  (the centerline) and no attributes.
- TDATA (70 bytes per element; ``Source/igtlutil/igtl_tdata.h``): ``name char[20], type uint8 (1 tracker, 2 6D,
  3 3D = tip position only, 4 5D), reserved uint8, 12 float32`` laid out as TRANSFORM's. Byte-for-byte the
  reference library's ``Testing/igtlutil/igtl_test_data_tdata.h`` (tests/igtl/test_igtl_codec.py).
- STATUS (30 + text + 1 bytes): ``code uint16, subcode int64, error name char[20]``, then the status text,
  NUL-terminated as the C++ library writes it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import numpy.typing as npt

from app.errors import ProtocolError
from app.igtl.header import RawMessage, pack_message

__all__ = [
    "KNOWN_TYPES",
    "IgtlMessage",
    "PointItem",
    "Points",
    "PolyData",
    "Position",
    "Status",
    "StatusCode",
    "TrackingData",
    "TrackingElement",
    "TrackingType",
    "Transform",
    "decode",
    "encode",
    "encode_message",
]


class StatusCode(IntEnum):
    """STATUS codes of the OpenIGTLink specification (status.md)."""

    INVALID = 0
    OK = 1
    UNKNOWN_ERROR = 2
    PANIC = 3  # emergency
    NOT_FOUND = 4
    ACCESS_DENIED = 5
    BUSY = 6
    TIMEOUT = 7  # time out / connection lost
    OVERFLOW = 8
    CHECKSUM_ERROR = 9
    CONFIG_ERROR = 10
    RESOURCE_ERROR = 11
    UNKNOWN_INSTRUCTION = 12  # illegal/unknown instruction, unknown command received
    NOT_READY = 13
    MANUAL_MODE = 14
    DISABLED = 15
    NOT_PRESENT = 16
    UNKNOWN_VERSION = 17
    HARDWARE_FAILURE = 18
    SHUTDOWN = 19


@dataclass(frozen=True, slots=True)
class Transform:
    """A 4x4 homogeneous transform (rotation/affine part + translation in mm), float64 array (4, 4)."""

    matrix: npt.NDArray[np.float64]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Transform) and np.array_equal(self.matrix, other.matrix)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, slots=True)
class Position:
    """Position in mm and orientation as a unit quaternion in (x, y, z, w) order."""

    position_mm: tuple[float, float, float]
    quaternion_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True, slots=True)
class PointItem:
    """One named point (a fiducial) of a POINT message."""

    name: str
    position_mm: tuple[float, float, float]
    group: str = ""
    rgba: tuple[int, int, int, int] = (255, 255, 0, 255)
    diameter_mm: float = 0.0
    owner: str = ""


@dataclass(frozen=True, slots=True)
class Points:
    """A POINT message: any number of named points."""

    items: tuple[PointItem, ...]


@dataclass(frozen=True, slots=True)
class PolyData:
    """Points (N, 3) in mm and polylines as tuples of point indices (VTK LINES cells)."""

    points_mm: npt.NDArray[np.float64]
    lines: tuple[tuple[int, ...], ...] = ()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PolyData):
            return False
        return np.array_equal(self.points_mm, other.points_mm) and self.lines == other.lines

    __hash__ = None  # type: ignore[assignment]


class TrackingType(IntEnum):
    """TDATA instrument types (``IGTL_TDATA_TYPE_*``)."""

    TRACKER = 1
    SIX_D = 2  # a regular instrument: position and orientation
    THREE_D = 3  # only the tip position is defined
    FIVE_D = 4


@dataclass(frozen=True, slots=True)
class TrackingElement:
    """One tracked instrument of a TDATA message: name (<= 20 ASCII), type, 4x4 transform (mm)."""

    name: str
    matrix: npt.NDArray[np.float64]
    type: int = TrackingType.SIX_D

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, TrackingElement)
            and (self.name, self.type) == (other.name, other.type)
            and np.array_equal(self.matrix, other.matrix)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, slots=True)
class TrackingData:
    """A TDATA message: any number of tracked instruments in one message."""

    elements: tuple[TrackingElement, ...]


@dataclass(frozen=True, slots=True)
class Status:
    """Device status: code (:class:`StatusCode`), device-specific subcode, short error name, free text."""

    code: int
    subcode: int = 0
    error_name: str = ""
    text: str = ""


IgtlMessage = Transform | Position | Points | PolyData | TrackingData | Status
KNOWN_TYPES = ("TRANSFORM", "POSITION", "POINT", "POLYDATA", "TDATA", "STATUS")

_TRANSFORM = struct.Struct(">12f")
_POSITION = struct.Struct(">7f")
_POINT = struct.Struct(">64s32s4B3ff20s")
_POLY_HEAD = struct.Struct(">10I")
_STATUS = struct.Struct(">Hq20s")
_TDATA = struct.Struct(">20sBx12f")


def _ascii(text: str, size: int, what: str) -> bytes:
    try:
        raw = text.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ProtocolError(f"{what} {text!r} must be ASCII", "bad_value") from exc
    if len(raw) > size:
        raise ProtocolError(f"{what} {text!r} is longer than {size} bytes", "bad_value")
    return raw


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace")


def _cells(cells: tuple[tuple[int, ...], ...]) -> npt.NDArray[np.uint32]:
    flat: list[int] = []
    for c in cells:
        flat.append(len(c))
        flat.extend(c)
    return np.asarray(flat, dtype=">u4")


def _columns(matrix: npt.ArrayLike) -> list[float]:
    """The 12 floats of TRANSFORM/TDATA: the rotation columns, then the translation."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ProtocolError(f"transform must be a finite 4x4 matrix, got shape {m.shape}", "bad_value")
    return [*m[:3, 0], *m[:3, 1], *m[:3, 2], *m[:3, 3]]


def _matrix(v: tuple[float, ...]) -> npt.NDArray[np.float64]:
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = v[0:3], v[3:6], v[6:9], v[9:12]
    return m


def encode(msg: IgtlMessage) -> tuple[str, bytes]:
    """Return ``(type name, content bytes)`` of a message. Raises :class:`ProtocolError` on bad values."""
    if isinstance(msg, Transform):
        return "TRANSFORM", _TRANSFORM.pack(*_columns(msg.matrix))
    if isinstance(msg, TrackingData):
        out_t = []
        for e in msg.elements:
            if not 0 <= int(e.type) <= 0xFF:
                raise ProtocolError(f"TDATA element type {e.type} does not fit uint8", "bad_value")
            out_t.append(_TDATA.pack(_ascii(e.name, 20, "TDATA element name"), int(e.type), *_columns(e.matrix)))
        return "TDATA", b"".join(out_t)
    if isinstance(msg, Position):
        return "POSITION", _POSITION.pack(*msg.position_mm, *msg.quaternion_xyzw)
    if isinstance(msg, Points):
        out = []
        for p in msg.items:
            out.append(
                _POINT.pack(
                    _ascii(p.name, 64, "point name"),
                    _ascii(p.group, 32, "point group"),
                    *p.rgba,
                    *p.position_mm,
                    p.diameter_mm,
                    _ascii(p.owner, 20, "point owner"),
                )
            )
        return "POINT", b"".join(out)
    if isinstance(msg, PolyData):
        pts = np.asarray(msg.points_mm, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ProtocolError(f"polydata points must be (N, 3), got {pts.shape}", "bad_value")
        n = len(pts)
        idx = [i for c in msg.lines for i in c]
        if idx and (min(idx) < 0 or max(idx) >= n):
            raise ProtocolError(f"polydata line index out of range 0..{n - 1}", "bad_value")
        lines = _cells(msg.lines)
        head = _POLY_HEAD.pack(n, 0, 0, len(msg.lines), 4 * len(lines), 0, 0, 0, 0, 0)
        return "POLYDATA", head + pts.astype(">f4").tobytes() + lines.tobytes()
    if isinstance(msg, Status):
        if not 0 <= msg.code <= 0xFFFF:
            raise ProtocolError(f"status code {msg.code} does not fit uint16", "bad_value")
        text = msg.text.encode("utf-8").replace(b"\0", b" ")
        return "STATUS", _STATUS.pack(msg.code, msg.subcode, _ascii(msg.error_name, 20, "error name")) + text + b"\0"
    raise TypeError(f"not an OpenIGTLink message: {type(msg).__name__}")


def encode_message(
    msg: IgtlMessage, device_name: str, *, timestamp: int = 0, version: int = 1, metadata: dict[str, str] | None = None
) -> bytes:
    """Header + body of one message, ready for the socket."""
    type_name, content = encode(msg)
    return pack_message(type_name, device_name, content, timestamp=timestamp, version=version, metadata=metadata)


def _size(type_name: str, content: bytes, ok: bool, expected: str) -> None:
    if not ok:
        raise ProtocolError(f"{type_name} content is {len(content)} bytes, expected {expected}", "bad_body_size")


def decode(raw: RawMessage) -> IgtlMessage:
    """Decode a framed message's content. Raises :class:`ProtocolError` with ``unknown_type`` or
    ``bad_body_size``."""
    t, c = raw.header.type, raw.content
    if t == "TRANSFORM":
        _size(t, c, len(c) == 48, "48")
        return Transform(_matrix(_TRANSFORM.unpack(c)))
    if t == "TDATA":
        _size(t, c, len(c) % _TDATA.size == 0, f"a multiple of {_TDATA.size}")
        elements = []
        for off in range(0, len(c), _TDATA.size):
            name, typ, *vals = _TDATA.unpack_from(c, off)
            elements.append(TrackingElement(_text(name), _matrix(tuple(vals)), typ))
        return TrackingData(tuple(elements))
    if t == "POSITION":
        _size(t, c, len(c) in (12, 24, 28), "12, 24 or 28")
        v = struct.unpack(f">{len(c) // 4}f", c)
        if len(v) == 3:
            return Position(v[0:3])
        if len(v) == 6:
            w = math.sqrt(max(0.0, 1.0 - v[3] ** 2 - v[4] ** 2 - v[5] ** 2))
            return Position(v[0:3], (v[3], v[4], v[5], w))
        return Position(v[0:3], v[3:7])
    if t == "POINT":
        _size(t, c, len(c) % _POINT.size == 0, f"a multiple of {_POINT.size}")
        items = []
        for off in range(0, len(c), _POINT.size):
            name, group, r, g, b, a, x, y, z, d, owner = _POINT.unpack_from(c, off)
            items.append(PointItem(_text(name), (x, y, z), _text(group), (r, g, b, a), d, _text(owner)))
        return Points(tuple(items))
    if t == "POLYDATA":
        return _decode_polydata(c)
    if t == "STATUS":
        _size(t, c, len(c) >= _STATUS.size, f"at least {_STATUS.size}")
        code, sub, name = _STATUS.unpack_from(c, 0)
        text = c[_STATUS.size :].split(b"\0", 1)[0].decode("utf-8", errors="replace")
        return Status(code, sub, _text(name), text)
    raise ProtocolError(
        f"message type {t!r} is not handled here; telecath accepts {', '.join(KNOWN_TYPES)}", "unknown_type"
    )


def _decode_polydata(c: bytes) -> PolyData:
    _size("POLYDATA", c, len(c) >= _POLY_HEAD.size, f"at least {_POLY_HEAD.size}")
    npts, _nv, sv, nl, sl, _np, sp, _ns, ss, nattr = _POLY_HEAD.unpack_from(c, 0)
    need = _POLY_HEAD.size + 12 * npts + sv + sl + sp + ss
    _size("POLYDATA", c, len(c) == need or (nattr > 0 and len(c) > need), f"{need} for its declared counts")
    off = _POLY_HEAD.size
    pts = np.frombuffer(c, dtype=">f4", count=3 * npts, offset=off).reshape(npts, 3).astype(np.float64)
    off += 12 * npts + sv
    flat = np.frombuffer(c, dtype=">u4", count=sl // 4, offset=off).astype(np.int64)
    lines: list[tuple[int, ...]] = []
    i = 0
    while i < len(flat) and len(lines) < nl:
        k = int(flat[i])
        if i + 1 + k > len(flat):
            raise ProtocolError("POLYDATA LINES cell runs past SIZE_LINES", "bad_body_size")
        lines.append(tuple(int(v) for v in flat[i + 1 : i + 1 + k]))
        i += 1 + k
    return PolyData(pts, tuple(lines))
