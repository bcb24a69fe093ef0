"""OpenIGTLink framing: the 58-byte header, the v3 extended header and metadata, timestamps, and a sans-I/O
stream reader (docs/openigtlink.md).

Header (OpenIGTLink ``Documents/Protocol/header.md``), big endian, unused bytes padded with 0::

    off size field
    0   2    V            uint16    header version: 1 (protocol v1/v2), 2 (protocol v3: extended header)
    2   12   TYPE         char[12]  "TRANSFORM", "POINT", ...
    14  20   DEVICE_NAME  char[20]  "CatheterTip", ...
    34  8    TIME_STAMP   uint64    seconds (u32, UNIX epoch) << 32 | fraction of a second (u32); 0 = unused
    42  8    BODY_SIZE    uint64    bytes following the header
    50  8    CRC          uint64    CRC-64 (ECMA-182) of the whole body

With header version 2 the body is ``extended header | content | metadata``; the extended header is
(``Source/igtlutil/igtl_header.h``, ``igtl_extended_header``; the v3 proposal page lists a different order, the
library and pyigtl use this one)::

    0   2   EXT_HEADER_SIZE       uint16  = 12
    2   2   METADATA_HEADER_SIZE  uint16  2 + 8 * count
    4   4   METADATA_SIZE         uint32  bytes of keys and values
    8   4   MSG_ID                uint32

and the metadata, at the end of the body, is ``INDEX_COUNT u16``, then per entry ``KEY_SIZE u16,
VALUE_ENCODING u16 (IANA MIBenum: 3 US-ASCII, 106 UTF-8), VALUE_SIZE u32``, then the keys and values.

The fraction uses OpenIGTLink's own conversion (``igtl_nanosec_to_frac`` in ``igtl_util.c``, a bitwise
approximation of ``ns * 2**32 / 1e9``), so timestamps match the reference library bit for bit.

Pure: no sockets, no clocks.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

from app.errors import ProtocolError
from app.igtl.crc64 import crc64

__all__ = [
    "EXT_HEADER_SIZE",
    "HEADER_SIZE",
    "MAX_BODY_SIZE",
    "Header",
    "RawMessage",
    "StreamError",
    "StreamReader",
    "frac_to_nanosec",
    "nanosec_to_frac",
    "pack_header",
    "pack_message",
    "split_body",
    "timestamp_from_unix_ns",
    "unix_ns_from_timestamp",
    "unpack_header",
]

_HEADER = struct.Struct(">H12s20sQQQ")
HEADER_SIZE = _HEADER.size  # 58
_EXT = struct.Struct(">HHII")
EXT_HEADER_SIZE = _EXT.size  # 12
_META_ENTRY = struct.Struct(">HHI")

MAX_BODY_SIZE = 16 * 1024 * 1024  # larger bodies are refused (and skipped without buffering)
_ENC_ASCII = 3
_ENC_UTF8 = 106


def nanosec_to_frac(nanosec: int) -> int:
    """Nanoseconds (0 .. 999_999_999) -> the 32-bit fraction of a second, as ``igtl_nanosec_to_frac``."""
    base = 1_000_000_000
    mask = 0x80000000
    r = 0
    while mask:
        base = (base + 1) >> 1
        if nanosec >= base:
            r |= mask
            nanosec -= base
        mask >>= 1
    return r


def frac_to_nanosec(frac: int) -> int:
    """The 32-bit fraction of a second -> nanoseconds, as ``igtl_frac_to_nanosec``."""
    base = 1_000_000_000
    mask = 0x80000000
    r = 0
    while mask:
        base = (base + 1) >> 1
        if frac & mask:
            r += base
        mask >>= 1
    return r


def timestamp_from_unix_ns(unix_ns: int) -> int:
    """Wall-clock UNIX time in ns -> the 64-bit OpenIGTLink timestamp (0 for times before 1970 or after 2106)."""
    sec, ns = divmod(unix_ns, 1_000_000_000)
    if not 0 <= sec <= 0xFFFFFFFF:
        return 0
    return (sec << 32) | nanosec_to_frac(ns)


def unix_ns_from_timestamp(timestamp: int) -> int:
    """The 64-bit OpenIGTLink timestamp -> UNIX time in ns (within 1 ns of what was encoded)."""
    return (timestamp >> 32) * 1_000_000_000 + frac_to_nanosec(timestamp & 0xFFFFFFFF)


@dataclass(frozen=True, slots=True)
class Header:
    """One decoded 58-byte header. ``timestamp`` is the raw u64 (see :func:`unix_ns_from_timestamp`)."""

    version: int
    type: str
    device_name: str
    timestamp: int
    body_size: int
    crc: int


def _name(raw: bytes, what: str, code: str) -> str:
    text, _, rest = raw.partition(b"\0")
    if rest.strip(b"\0"):
        raise ProtocolError(f"{what} field has bytes after its NUL terminator; pad with zeros", code)
    try:
        return text.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"{what} field is not ASCII: {text!r}", code) from exc


def _fixed(text: str, size: int, what: str) -> bytes:
    try:
        raw = text.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ProtocolError(f"{what} {text!r} must be ASCII", "bad_name") from exc
    if len(raw) > size or b"\0" in raw:
        raise ProtocolError(f"{what} {text!r} must be at most {size} ASCII characters without NUL", "bad_name")
    return raw


def pack_header(h: Header) -> bytes:
    """Encode a header (58 bytes). Raises :class:`ProtocolError` for names that do not fit their fields."""
    return _HEADER.pack(
        h.version,
        _fixed(h.type, 12, "type name"),
        _fixed(h.device_name, 20, "device name"),
        h.timestamp,
        h.body_size,
        h.crc,
    )


def unpack_header(data: bytes | bytearray | memoryview) -> Header:
    """Decode the first 58 bytes. Raises :class:`ProtocolError` (``bad_header``) naming the wrong field."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"header truncated: {len(data)} of {HEADER_SIZE} bytes", "bad_header")
    version, typ, dev, ts, size, crc = _HEADER.unpack_from(data, 0)
    if version not in (1, 2):
        raise ProtocolError(f"header version {version} is unknown (1 = OpenIGTLink v1/v2, 2 = v3)", "bad_header")
    type_name = _name(typ, "type name", "bad_header")
    if not type_name or not type_name.isprintable() or " " in type_name:
        raise ProtocolError(f"type name {type_name!r} is empty or not printable", "bad_header")
    device = _name(dev, "device name", "bad_header")
    if not device.isprintable():
        raise ProtocolError(f"device name {device!r} is not printable", "bad_header")
    return Header(version, type_name, device, ts, size, crc)


def _pack_metadata(metadata: Mapping[str, str]) -> tuple[bytes, bytes]:
    head = [struct.pack(">H", len(metadata))]
    body = []
    for key, value in metadata.items():
        k = key.encode("ascii")
        try:
            v, enc = value.encode("ascii"), _ENC_ASCII
        except UnicodeEncodeError:
            v, enc = value.encode("utf-8"), _ENC_UTF8
        head.append(_META_ENTRY.pack(len(k), enc, len(v)))
        body += [k, v]
    return b"".join(head), b"".join(body)


def pack_message(
    type_name: str,
    device_name: str,
    content: bytes,
    *,
    timestamp: int = 0,
    version: int = 1,
    metadata: Mapping[str, str] | None = None,
    message_id: int = 0,
) -> bytes:
    """One complete message: header + body, CRC computed over the body.

    ``version=1`` (OpenIGTLink v1/v2, what 3D Slicer and PLUS accept from any sender) puts ``content`` in the
    body as is; ``version=2`` (v3) prefixes the extended header and appends ``metadata``.
    """
    if version == 1:
        if metadata:
            raise ProtocolError("metadata needs header version 2 (OpenIGTLink v3)", "bad_header")
        body = content
    elif version == 2:
        mh, mb = _pack_metadata(metadata or {})
        body = _EXT.pack(EXT_HEADER_SIZE, len(mh), len(mb), message_id) + content + mh + mb
    else:
        raise ProtocolError(f"header version {version} is unknown (1 or 2)", "bad_header")
    head = Header(version, type_name, device_name, timestamp, len(body), crc64(body))
    return pack_header(head) + body


@dataclass(frozen=True, slots=True)
class RawMessage:
    """A framed, CRC-checked message: its header, its content (extended header and metadata removed)."""

    header: Header
    content: bytes
    metadata: dict[str, str] = field(default_factory=dict)
    message_id: int = 0


def split_body(header: Header, body: bytes) -> RawMessage:
    """Check the CRC and split a body into content and metadata. Raises :class:`ProtocolError`
    (``bad_crc``, ``bad_body``)."""
    if len(body) != header.body_size:
        raise ProtocolError(f"body is {len(body)} bytes, header says {header.body_size}", "bad_body")
    got = crc64(body)
    if got != header.crc:
        raise ProtocolError(
            f"CRC mismatch on {header.type} {header.device_name!r}: header 0x{header.crc:016x}, body 0x{got:016x}",
            "bad_crc",
        )
    if header.version == 1:
        return RawMessage(header, body)
    if len(body) < EXT_HEADER_SIZE:
        raise ProtocolError(f"v3 body of {len(body)} bytes is shorter than the extended header", "bad_body")
    ext_size, mh_size, mb_size, msg_id = _EXT.unpack_from(body, 0)
    if ext_size < EXT_HEADER_SIZE or ext_size + mh_size + mb_size > len(body):
        raise ProtocolError(
            f"extended header sizes ({ext_size} + {mh_size} + {mb_size}) do not fit a {len(body)}-byte body",
            "bad_body",
        )
    content = body[ext_size : len(body) - mh_size - mb_size]
    metadata = _unpack_metadata(body[len(body) - mh_size - mb_size :], mh_size) if mh_size else {}
    return RawMessage(header, bytes(content), metadata, msg_id)


def _unpack_metadata(meta: bytes, head_size: int) -> dict[str, str]:
    (count,) = struct.unpack_from(">H", meta, 0)
    if 2 + 8 * count != head_size:
        raise ProtocolError(f"metadata header of {head_size} bytes cannot hold {count} entries", "bad_body")
    out: dict[str, str] = {}
    off = head_size
    for i in range(count):
        ksize, enc, vsize = _META_ENTRY.unpack_from(meta, 2 + 8 * i)
        if off + ksize + vsize > len(meta):
            raise ProtocolError(f"metadata entry {i} runs past the end of the body", "bad_body")
        key, value = meta[off : off + ksize], meta[off + ksize : off + ksize + vsize]
        off += ksize + vsize
        try:
            out[key.decode("ascii")] = value.decode("ascii" if enc == _ENC_ASCII else "utf-8")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"metadata entry {i} is not valid text (encoding {enc})", "bad_body") from exc
    return out


@dataclass(frozen=True, slots=True)
class StreamError:
    """A message the reader could frame but not accept; the stream stays in sync after it."""

    error: ProtocolError
    header: Header | None  # None when the header itself was malformed


class StreamReader:
    """Sans-I/O framing of an inbound byte stream: ``feed(bytes)`` then iterate ``events()``.

    Yields :class:`RawMessage` for good messages and :class:`StreamError` for bad ones. A malformed header
    still declares a body size, so the reader skips that many bytes and stays in sync; bodies larger than
    ``max_body`` are refused and skipped as they arrive, never buffered.
    """

    def __init__(self, max_body: int = MAX_BODY_SIZE) -> None:
        self._buf = bytearray()
        self._max_body = max_body
        self._skip = 0

    def feed(self, data: bytes) -> None:
        if self._skip:
            n = min(self._skip, len(data))
            self._skip -= n
            data = data[n:]
        self._buf += data

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def events(self) -> Iterator[RawMessage | StreamError]:
        while not self._skip and len(self._buf) >= HEADER_SIZE:
            raw_size = int.from_bytes(self._buf[42:50], "big")
            try:
                header = unpack_header(self._buf)
            except ProtocolError as exc:
                self._discard(raw_size)
                yield StreamError(exc, None)
                continue
            if header.body_size > self._max_body:
                self._discard(header.body_size)
                yield StreamError(
                    ProtocolError(f"body of {header.body_size} bytes exceeds {self._max_body}", "too_large"), header
                )
                continue
            end = HEADER_SIZE + header.body_size
            if len(self._buf) < end:
                return
            body = bytes(self._buf[HEADER_SIZE:end])
            del self._buf[:end]
            try:
                yield split_body(header, body)
            except ProtocolError as exc:
                yield StreamError(exc, header)

    def _discard(self, body_size: int) -> None:
        total = HEADER_SIZE + body_size
        have = min(total, len(self._buf))
        del self._buf[:have]
        self._skip = total - have
