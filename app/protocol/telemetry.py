"""Binary telemetry frames, surgery site -> operation site -> browsers (docs/protocol.md, "Telemetry").

Layout, little endian. A fixed 44-byte head, then optional sections ``tag:u8 len:u16 payload[len]`` until the
end of the WebSocket message. Unknown tags are skipped, so a newer sender can add sections.

    off size field
    0   1    version          u8   = 1
    1   1    kind             u8   = 1 (telemetry)
    2   2    flags            u16  bit0 moving, bit1 tip_valid
    4   4    frame_id         u32
    8   8    t_capture_ns     i64  surgery-site monotonic clock
    16  8    t_processed_ns   i64  2D tracking done
    24  8    t_sent_ns        i64  handed to the socket
    32  4    tip_x_px         f32  origin top-left, x right (NaN when the tip is lost)
    36  4    tip_y_px         f32  y down
    40  4    speed_px_s       f32  along the catheter axis, + = advancing

A tip-only frame is 44 bytes.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from app.errors import ProtocolError

__all__ = [
    "HEAD_SIZE",
    "KIND_TELEMETRY",
    "TELEMETRY_VERSION",
    "Manip",
    "Relay",
    "Shape",
    "Stages",
    "Telemetry",
    "append_relay",
    "capture_on_operation_clock",
    "decode_telemetry",
    "encode_telemetry",
    "on_operation_clock",
    "quantise_shape",
    "stamp_sent",
]

TELEMETRY_VERSION = 1
KIND_TELEMETRY = 1

FLAG_MOVING = 0x0001
FLAG_TIP_VALID = 0x0002

_HEAD = struct.Struct("<BBHIqqqfff")
HEAD_SIZE = _HEAD.size  # 44
_SECTION = struct.Struct("<BH")

TAG_FORCE = 0x01  # f32 force_n
TAG_TIP3D = 0x02  # 3 x f32 tip_mm (left camera frame)
TAG_SHAPE = 0x03  # f32 quantum_mm, 3 x f32 origin_mm, u16 n, n x 3 x i16
TAG_STAGES = 0x04  # i64 t_3d_done_ns
TAG_VELOCITY = 0x05  # f32 vx_px_s, f32 vy_px_s, f32 speed_mm_s (NaN = unknown)
TAG_MANIP = 0x06  # f32 depth_mm, f32 rotation_deg, u32 last_command_seq, i64 t_last_command_applied_ns
TAG_RELAY = 0x10  # i64 t_received_ns, i64 t_relayed_ns, i64 offset_ns, i64 offset_error_ns (operation site)

_F32 = struct.Struct("<f")
_V3 = struct.Struct("<fff")
_SHAPE_HEAD = struct.Struct("<ffffH")
_STAGES = struct.Struct("<q")
_MANIP = struct.Struct("<ffIq")
_RELAY = struct.Struct("<qqqq")

_U32_MAX = 2**32 - 1
_I64_MIN, _I64_MAX = -(2**63), 2**63 - 1
MAX_SHAPE_POINTS = 4096


@dataclass(frozen=True, slots=True)
class Shape:
    """A quantised 3D polyline: ``points_mm = origin_mm + q * quantum_mm`` with ``q`` int16, shape (N, 3)."""

    quantum_mm: float
    origin_mm: tuple[float, float, float]
    q: npt.NDArray[np.int16]

    @property
    def points_mm(self) -> npt.NDArray[np.float64]:
        """The polyline in mm, (N, 3), insertion point first, tip last."""
        return np.asarray(self.origin_mm, dtype=np.float64) + self.q.astype(np.float64) * self.quantum_mm

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Shape):
            return NotImplemented
        return (
            self.quantum_mm == other.quantum_mm
            and self.origin_mm == other.origin_mm
            and np.array_equal(self.q, other.q)
        )

    __hash__ = None  # type: ignore[assignment]


def quantise_shape(points_mm: npt.ArrayLike, quantum_mm: float = 0.05) -> Shape:
    """Quantise a (N, 3) polyline in mm to int16 steps of ``quantum_mm`` around its first point.

    Adds at most ``quantum_mm / 2`` error per coordinate (RMS ``quantum_mm / sqrt(12)``). Raises
    :class:`ProtocolError` when a point is more than 32767 quanta from the origin (choose a coarser quantum).
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ProtocolError(f"shape must be a non-empty (N, 3) array of mm, got shape {pts.shape}", "bad_shape")
    if len(pts) > MAX_SHAPE_POINTS:
        raise ProtocolError(f"shape has {len(pts)} points, at most {MAX_SHAPE_POINTS}", "bad_shape")
    if not np.all(np.isfinite(pts)):
        raise ProtocolError("shape has non-finite coordinates", "bad_shape")
    if not (quantum_mm > 0 and math.isfinite(quantum_mm)):
        raise ProtocolError(f"quantum_mm must be > 0, got {quantum_mm}", "bad_shape")
    quantum = float(np.float32(quantum_mm))
    origin = tuple(float(v) for v in np.asarray(pts[0], dtype=np.float32))
    q = np.rint((pts - np.asarray(origin)) / quantum)
    if np.any(np.abs(q) > 32767):
        raise ProtocolError(
            f"shape spans more than 32767 x {quantum_mm} mm from its first point; use a coarser quantum",
            "bad_shape",
        )
    return Shape(quantum_mm=quantum, origin_mm=origin, q=q.astype(np.int16))  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class Stages:
    """Surgery-site stage timestamps beyond the head (surgery clock, ns)."""

    t_3d_done_ns: int


@dataclass(frozen=True, slots=True)
class Manip:
    """The manipulator state at capture: depth, rotation and the last command it applied (for loop delay)."""

    depth_mm: float
    rotation_deg: float
    last_command_seq: int
    t_last_command_applied_ns: int


@dataclass(frozen=True, slots=True)
class Relay:
    """Added by the operation site when it relays a frame (operation-site clock, ns).

    ``offset_ns`` maps surgery time onto operation time: ``t_operation = t_surgery + offset_ns``, known to
    within ``offset_error_ns`` (half the round trip of the clock-sync sample used).
    """

    t_received_ns: int
    t_relayed_ns: int
    offset_ns: int
    offset_error_ns: int


@dataclass(frozen=True, slots=True)
class Telemetry:
    """One telemetry frame. See the module docstring for the wire layout and units."""

    frame_id: int
    t_capture_ns: int
    t_processed_ns: int
    t_sent_ns: int
    tip_px: tuple[float, float] | None
    speed_px_s: float
    moving: bool
    velocity_px_s: tuple[float, float] | None = None
    speed_mm_s: float | None = None
    force_n: float | None = None
    tip_mm: tuple[float, float, float] | None = None
    shape: Shape | None = None
    stages: Stages | None = None
    manip: Manip | None = None
    relay: Relay | None = None
    unknown_sections: tuple[int, ...] = field(default=())


def _check_int(name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ProtocolError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}", "out_of_range")


def _section(tag: int, payload: bytes) -> bytes:
    return _SECTION.pack(tag, len(payload)) + payload


def encode_telemetry(t: Telemetry) -> bytes:
    """Encode one frame. Raises :class:`ProtocolError` for values that do not fit the wire types."""
    _check_int("frame_id", t.frame_id, 0, _U32_MAX)
    for name in ("t_capture_ns", "t_processed_ns", "t_sent_ns"):
        _check_int(name, getattr(t, name), _I64_MIN, _I64_MAX)
    flags = FLAG_MOVING if t.moving else 0
    if t.tip_px is None:
        x = y = math.nan
    else:
        x, y = t.tip_px
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ProtocolError(f"tip_px must be finite or None, got {t.tip_px}", "out_of_range")
        flags |= FLAG_TIP_VALID
    out = [
        _HEAD.pack(
            TELEMETRY_VERSION,
            KIND_TELEMETRY,
            flags,
            t.frame_id,
            t.t_capture_ns,
            t.t_processed_ns,
            t.t_sent_ns,
            x,
            y,
            t.speed_px_s,
        )
    ]
    if t.force_n is not None:
        out.append(_section(TAG_FORCE, _F32.pack(t.force_n)))
    if t.tip_mm is not None:
        out.append(_section(TAG_TIP3D, _V3.pack(*t.tip_mm)))
    if t.shape is not None:
        s = t.shape
        q = np.ascontiguousarray(s.q, dtype="<i2")
        if q.ndim != 2 or q.shape[1] != 3 or len(q) > MAX_SHAPE_POINTS:
            raise ProtocolError(f"shape.q must be (N<={MAX_SHAPE_POINTS}, 3), got {q.shape}", "bad_shape")
        out.append(_section(TAG_SHAPE, _SHAPE_HEAD.pack(s.quantum_mm, *s.origin_mm, len(q)) + q.tobytes()))
    if t.stages is not None:
        out.append(_section(TAG_STAGES, _STAGES.pack(t.stages.t_3d_done_ns)))
    if t.velocity_px_s is not None or t.speed_mm_s is not None:
        vx, vy = t.velocity_px_s if t.velocity_px_s is not None else (math.nan, math.nan)
        sm = t.speed_mm_s if t.speed_mm_s is not None else math.nan
        out.append(_section(TAG_VELOCITY, _V3.pack(vx, vy, sm)))
    if t.manip is not None:
        m = t.manip
        _check_int("manip.last_command_seq", m.last_command_seq, 0, _U32_MAX)
        out.append(
            _section(
                TAG_MANIP, _MANIP.pack(m.depth_mm, m.rotation_deg, m.last_command_seq, m.t_last_command_applied_ns)
            )
        )
    if t.relay is not None:
        r = t.relay
        out.append(_section(TAG_RELAY, _RELAY.pack(r.t_received_ns, r.t_relayed_ns, r.offset_ns, r.offset_error_ns)))
    return b"".join(out)


def on_operation_clock(t_surgery_ns: int, offset_ns: int, offset_error_ns: int) -> int | None:
    """A surgery-site time on the operation site's clock, ``t_surgery_ns + offset_ns`` (RELAY's mapping), or
    None while the operation site's clock sync has no sample yet (``offset_error_ns`` < 0, RELAY's -1)."""
    if offset_error_ns < 0:
        return None
    return t_surgery_ns + offset_ns


def capture_on_operation_clock(frame: Telemetry) -> int | None:
    """When ``frame`` was captured, on the operation site's clock (:func:`on_operation_clock` of its capture time
    and RELAY section); None for a frame not relayed or relayed before the clocks were synchronised. The one
    definition the operation site, the delay statistics, the 3D scene's prediction and the page
    (``captureOnOperationClock`` in ``app/static/protocol.js``, tests/protocol/test_js_mirror.py) use."""
    r = frame.relay
    if r is None:
        return None
    return on_operation_clock(frame.t_capture_ns, r.offset_ns, r.offset_error_ns)


def append_relay(frame: bytes, relay: Relay) -> bytes:
    """Return ``frame`` with a RELAY section appended to its bytes as received (no decode and re-encode here).
    The operation site decodes each frame anyway before relaying it: to refuse a malformed one and to hand the
    recorder and its components the parsed frame; only the relayed bytes come from this function."""
    return frame + _section(
        TAG_RELAY, _RELAY.pack(relay.t_received_ns, relay.t_relayed_ns, relay.offset_ns, relay.offset_error_ns)
    )


_SENT_OFFSET = 24
_I64 = struct.Struct("<q")


def stamp_sent(frame: bytes, t_sent_ns: int) -> bytes:
    """Return ``frame`` with its head's ``t_sent_ns`` replaced (the sender stamps each socket's copy just
    before handing it over, so one encoding serves every subscriber)."""
    if len(frame) < HEAD_SIZE:
        raise ProtocolError(
            f"telemetry frame truncated: {len(frame)} bytes, the head alone is {HEAD_SIZE}", "truncated"
        )
    _check_int("t_sent_ns", t_sent_ns, _I64_MIN, _I64_MAX)
    out = bytearray(frame)
    _I64.pack_into(out, _SENT_OFFSET, t_sent_ns)
    return bytes(out)


def _expect(tag: int, payload: memoryview, size: int) -> None:
    if len(payload) != size:
        raise ProtocolError(f"section 0x{tag:02x} must be {size} bytes, got {len(payload)}", "bad_section")


def decode_telemetry(data: bytes | bytearray | memoryview) -> Telemetry:
    """Decode one frame. Raises :class:`ProtocolError` naming the first thing that is wrong."""
    buf = memoryview(data)
    if len(buf) < HEAD_SIZE:
        raise ProtocolError(f"telemetry frame truncated: {len(buf)} bytes, the head alone is {HEAD_SIZE}", "truncated")
    version, kind, flags, frame_id, t_cap, t_proc, t_sent, x, y, speed = _HEAD.unpack_from(buf, 0)
    if version != TELEMETRY_VERSION:
        raise ProtocolError(
            f"telemetry version {version} is not supported (this build speaks "
            f"{TELEMETRY_VERSION}); upgrade the older site",
            "bad_version",
        )
    if kind != KIND_TELEMETRY:
        raise ProtocolError(f"binary message kind {kind} is unknown (1 = telemetry)", "unknown_type")
    tip = (x, y) if flags & FLAG_TIP_VALID else None
    if tip is not None and not (math.isfinite(x) and math.isfinite(y)):
        raise ProtocolError("tip flagged valid but not finite", "out_of_range")
    fields: dict[str, object] = {}
    unknown: list[int] = []
    off = HEAD_SIZE
    while off < len(buf):
        if len(buf) - off < _SECTION.size:
            raise ProtocolError(f"section header truncated at byte {off}", "truncated")
        tag, n = _SECTION.unpack_from(buf, off)
        off += _SECTION.size
        if off + n > len(buf):
            raise ProtocolError(
                f"section 0x{tag:02x} at byte {off - 3} claims {n} bytes, only {len(buf) - off} left", "truncated"
            )
        p = buf[off : off + n]
        off += n
        if tag == TAG_FORCE:
            _expect(tag, p, 4)
            fields["force_n"] = _F32.unpack(p)[0]
        elif tag == TAG_TIP3D:
            _expect(tag, p, 12)
            fields["tip_mm"] = _V3.unpack(p)
        elif tag == TAG_SHAPE:
            if len(p) < _SHAPE_HEAD.size:
                raise ProtocolError("shape section truncated", "truncated")
            quantum, ox, oy, oz, count = _SHAPE_HEAD.unpack_from(p, 0)
            _expect(tag, p, _SHAPE_HEAD.size + 6 * count)
            q = np.frombuffer(p[_SHAPE_HEAD.size :], dtype="<i2").reshape(count, 3).astype(np.int16)
            fields["shape"] = Shape(quantum_mm=quantum, origin_mm=(ox, oy, oz), q=q)
        elif tag == TAG_STAGES:
            _expect(tag, p, _STAGES.size)
            fields["stages"] = Stages(*_STAGES.unpack(p))
        elif tag == TAG_VELOCITY:
            _expect(tag, p, 12)
            vx, vy, sm = _V3.unpack(p)
            fields["velocity_px_s"] = None if math.isnan(vx) else (vx, vy)
            fields["speed_mm_s"] = None if math.isnan(sm) else sm
        elif tag == TAG_MANIP:
            _expect(tag, p, _MANIP.size)
            fields["manip"] = Manip(*_MANIP.unpack(p))
        elif tag == TAG_RELAY:
            _expect(tag, p, _RELAY.size)
            fields["relay"] = Relay(*_RELAY.unpack(p))
        else:
            unknown.append(tag)
    return Telemetry(
        frame_id=frame_id,
        t_capture_ns=t_cap,
        t_processed_ns=t_proc,
        t_sent_ns=t_sent,
        tip_px=tip,
        speed_px_s=speed,
        moving=bool(flags & FLAG_MOVING),
        unknown_sections=tuple(unknown),
        **fields,  # type: ignore[arg-type]
    )
