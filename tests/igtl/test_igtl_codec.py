"""CRC-64, header, timestamp and body codecs: golden bytes, round trips, and byte equality with pyigtl."""

from __future__ import annotations

import struct

import crcmod
import numpy as np
import pyigtl
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pyigtl.messages import _igtl_frac_to_nanosec, _igtl_nanosec_to_frac

from app.errors import ProtocolError
from app.igtl.crc64 import CRC64_CHECK, crc64, crc64_pure
from app.igtl.header import (
    HEADER_SIZE,
    Header,
    RawMessage,
    StreamError,
    StreamReader,
    frac_to_nanosec,
    nanosec_to_frac,
    pack_header,
    pack_message,
    split_body,
    timestamp_from_unix_ns,
    unix_ns_from_timestamp,
    unpack_header,
)
from app.igtl.messages import (
    PointItem,
    Points,
    PolyData,
    Position,
    Status,
    TrackingData,
    TrackingElement,
    TrackingType,
    Transform,
    decode,
    encode,
    encode_message,
)

# An implementation telecath did not write: crcmod with the ECMA-182 polynomial, as pyigtl configures it.
_CRCMOD = crcmod.mkCrcFun(0x142F0E1EBA9EA3693, rev=False, initCrc=0, xorOut=0)

IDENTITY_T_BODY = bytes.fromhex(
    "3f800000"
    "00000000"
    "00000000"  # R11 R21 R31 (first column)
    "00000000"
    "3f800000"
    "00000000"
    "00000000"
    "00000000"
    "3f800000"
    "41200000"
    "41a00000"
    "41f00000"  # TX TY TZ = 10, 20, 30
)


@pytest.mark.parametrize("crc", [crc64, crc64_pure], ids=["compiled", "pure"])
def test_crc64_check_value(crc) -> None:  # type: ignore[no-untyped-def]
    assert crc(b"123456789") == CRC64_CHECK == 0x6C40DF5F0B497347
    assert crc(b"") == 0


@pytest.mark.parametrize("crc", [crc64, crc64_pure], ids=["compiled", "pure"])
def test_crc64_golden_transform_body(crc) -> None:  # type: ignore[no-untyped-def]
    assert crc(IDENTITY_T_BODY) == 0xDCD28E1F46E9E6F7


@given(st.binary(max_size=2000))
def test_crc64_matches_crcmod(data: bytes) -> None:
    assert crc64(data) == crc64_pure(data) == _CRCMOD(data)
    half = len(data) // 2
    assert crc64(data[half:], crc64(data[:half])) == crc64(data) == crc64_pure(data[half:], crc64_pure(data[:half]))
    assert crc64(bytearray(data)) == crc64(memoryview(data)) == crc64(data)


def test_header_golden_bytes() -> None:
    ts = timestamp_from_unix_ns(1_600_000_000_500_000_000)
    msg = pack_message("TRANSFORM", "CatheterTip", IDENTITY_T_BODY, timestamp=ts)
    expected = (
        b"\x00\x01"
        + b"TRANSFORM\x00\x00\x00"
        + b"CatheterTip"
        + b"\x00" * 9
        + bytes.fromhex("5f5e100080000000")  # 1600000000 s, 0.5 s
        + bytes.fromhex("0000000000000030")  # 48-byte body
        + bytes.fromhex("dcd28e1f46e9e6f7")
    )
    assert len(expected) == HEADER_SIZE
    assert msg == expected + IDENTITY_T_BODY
    h = unpack_header(msg)
    assert h == Header(1, "TRANSFORM", "CatheterTip", ts, 48, 0xDCD28E1F46E9E6F7)


@given(st.integers(0, 999_999_999))
def test_fraction_matches_reference(ns: int) -> None:
    assert nanosec_to_frac(ns) == _igtl_nanosec_to_frac(ns)
    f = nanosec_to_frac(ns)
    assert frac_to_nanosec(f) == _igtl_frac_to_nanosec(f)
    assert abs(frac_to_nanosec(f) - ns) <= 1


@given(st.integers(0, (2**32 - 1) * 1_000_000_000))
def test_timestamp_round_trip(unix_ns: int) -> None:
    assert abs(unix_ns_from_timestamp(timestamp_from_unix_ns(unix_ns)) - unix_ns) <= 1


def test_header_refuses_bad_fields() -> None:
    good = pack_header(Header(1, "TRANSFORM", "x", 0, 0, 0))
    for bad in (
        b"\x00\x07" + good[2:],  # unknown header version
        good[:2] + b"\xffTRANSFORM\x00\x00" + good[14:],  # non-ASCII type
        good[:2] + b"\x00" * 12 + good[14:],  # empty type
        good[:14] + b"x\x00y" + b"\x00" * 17 + good[34:],  # garbage after NUL
    ):
        with pytest.raises(ProtocolError) as e:
            unpack_header(bad)
        assert e.value.code == "bad_header"
    with pytest.raises(ProtocolError):
        pack_header(Header(1, "TRANSFORM", "x" * 21, 0, 0, 0))


def _pyigtl_bytes(m: pyigtl.MessageBase) -> bytes:
    return bytes(m.pack())


def test_transform_bytes_equal_pyigtl() -> None:
    mat = np.array([[0, -1, 0, 1.5], [1, 0, 0, -2.25], [0, 0, 1, 300.0], [0, 0, 0, 1]], dtype=np.float64)
    ref = pyigtl.TransformMessage(mat, timestamp=1_600_000_000.25, device_name="CatheterTip")
    ours = encode_message(Transform(mat), "CatheterTip", timestamp=timestamp_from_unix_ns(1_600_000_000_250_000_000))
    assert ours == _pyigtl_bytes(ref)
    got = decode(split_body(unpack_header(ours), ours[HEADER_SIZE:]))
    assert isinstance(got, Transform)
    np.testing.assert_allclose(got.matrix, mat)


def test_point_bytes_equal_pyigtl() -> None:
    ref = pyigtl.PointMessage(
        positions=[1.0, 2.5, -3.0],
        names="tip",
        groups="Catheter",
        rgba_colors=[255, 64, 0, 255],
        timestamp=5.0,
        device_name="CatheterTipPoint",
    )
    item = PointItem("tip", (1.0, 2.5, -3.0), group="Catheter", rgba=(255, 64, 0, 255))
    ours = encode_message(Points((item,)), "CatheterTipPoint", timestamp=timestamp_from_unix_ns(5_000_000_000))
    assert ours == _pyigtl_bytes(ref)


def test_polydata_bytes_equal_pyigtl() -> None:
    pts = np.array([[0.0, 0, 0], [1, 2, 3], [4, 5, 6.5]])
    lines = np.array([3, 0, 1, 2])
    ref = pyigtl.PolyDataMessage(points=pts, lines=lines, timestamp=7.0, device_name="CatheterShape")
    ours = encode_message(PolyData(pts, ((0, 1, 2),)), "CatheterShape", timestamp=timestamp_from_unix_ns(7 * 10**9))
    assert ours == _pyigtl_bytes(ref)
    got = decode(split_body(unpack_header(ours), ours[HEADER_SIZE:]))
    assert got == PolyData(pts, ((0, 1, 2),))


def test_v3_header_and_metadata_equal_pyigtl() -> None:
    mat = np.eye(4)
    ref = pyigtl.TransformMessage(mat, timestamp=1.0, device_name="CatheterTip")
    ref.header_version = 2
    ref.metadata = {"frame_id": "42"}
    ours = encode_message(
        Transform(mat), "CatheterTip", timestamp=timestamp_from_unix_ns(10**9), version=2, metadata={"frame_id": "42"}
    )
    assert ours == _pyigtl_bytes(ref)
    raw = split_body(unpack_header(ours), ours[HEADER_SIZE:])
    assert raw.metadata == {"frame_id": "42"}
    assert decode(raw) == Transform(mat)


def test_status_golden_bytes() -> None:
    _, content = encode(Status(9, 3, "bad_crc", "CRC mismatch"))
    assert content == (b"\x00\x09" + (3).to_bytes(8, "big") + b"bad_crc" + b"\x00" * 13 + b"CRC mismatch\x00")
    msg = encode_message(Status(1, 0, "up", "link up"), "TelecathLink")
    assert decode(split_body(unpack_header(msg), msg[HEADER_SIZE:])) == Status(1, 0, "up", "link up")


def test_position_layout_is_the_spec_layout() -> None:
    _, content = encode(Position((1.0, 2.0, 3.0), (0.0, 0.0, 0.6, 0.8)))
    assert content == struct.pack(">7f", 1, 2, 3, 0, 0, 0.6, 0.8)
    for n in (12, 24, 28):
        msg = pack_message("POSITION", "p", content[:n])
        got = decode(split_body(unpack_header(msg), msg[HEADER_SIZE:]))
        assert isinstance(got, Position)
        assert got.position_mm == (1.0, 2.0, 3.0)
    assert abs(got.quaternion_xyzw[3] - 0.8) < 1e-6


@given(
    st.lists(st.tuples(*[st.floats(-1e4, 1e4, width=32)] * 3), min_size=2, max_size=50),
)
def test_polydata_round_trip(points: list[tuple[float, float, float]]) -> None:
    pts = np.array(points, dtype=np.float64)
    msg = encode_message(PolyData(pts, (tuple(range(len(pts))),)), "CatheterShape")
    got = decode(split_body(unpack_header(msg), msg[HEADER_SIZE:]))
    assert got == PolyData(pts, (tuple(range(len(pts))),))


def test_decode_refuses_wrong_body_size_and_unknown_type() -> None:
    for typ, content in (("TRANSFORM", b"\x00" * 47), ("POSITION", b"\x00" * 20), ("POINT", b"\x00" * 100)):
        msg = pack_message(typ, "x", content)
        with pytest.raises(ProtocolError) as e:
            decode(split_body(unpack_header(msg), msg[HEADER_SIZE:]))
        assert e.value.code == "bad_body_size"
    msg = pack_message("FOOBAR", "x", b"")
    with pytest.raises(ProtocolError) as e:
        decode(split_body(unpack_header(msg), msg[HEADER_SIZE:]))
    assert e.value.code == "unknown_type"


def test_crc_mismatch_refused() -> None:
    msg = bytearray(encode_message(Transform(np.eye(4)), "x"))
    msg[-1] ^= 1
    with pytest.raises(ProtocolError) as e:
        split_body(unpack_header(msg), bytes(msg[HEADER_SIZE:]))
    assert e.value.code == "bad_crc"


def test_stream_reader_resyncs_after_bad_messages() -> None:
    good = encode_message(Transform(np.eye(4)), "a")
    bad_version = b"\x00\x09" + good[2:]
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    huge = pack_header(Header(1, "TRANSFORM", "h", 0, 200_000, 0))
    stream = good + bad_version + bad_crc + huge + b"\x00" * 1000
    r = StreamReader(max_body=4096)
    events = []
    for i in range(0, len(stream), 7):  # dribble the bytes in
        r.feed(stream[i : i + 7])
        events += list(r.events())
    kinds = [e.error.code if isinstance(e, StreamError) else type(e).__name__ for e in events]
    assert kinds == ["RawMessage", "bad_header", "bad_crc", "too_large"]
    assert r.buffered == 0
    # the oversized body is skipped as it arrives, then the stream is in sync again
    r.feed(b"\x00" * (200_000 - 1000))
    assert list(r.events()) == []
    r.feed(good)
    assert [type(e).__name__ for e in r.events()] == ["RawMessage"]


# The reference library's own TDATA test message (OpenIGTLink Testing/igtlutil/igtl_test_data_tdata.h): header
# (version 1, "TDATA", "DeviceName", timestamp 1234567890, 210-byte body, CRC) and three 6D elements.
_TDATA_ELEMENT = (
    "bf7473cd3e4959e6"  # R11 R21
    "be63dd98be4959e6"  # R31 R12
    "3e12491b3f7852d6"  # R22 R32
    "3e63dd983f7852d6"  # R13 R23
    "bdc830ae42383660"  # R33 TX
    "419bc46742383660"  # TY TZ
)
GOLDEN_TDATA = bytes.fromhex(
    "0001" + "54444154410000000000000000" [:24] + "4465766963654e616d65" + "00" * 10
    + "00000000499602d2" + "00000000000000d2" + "5c7cebfd27676877"
    + "".join(f"547261636b65723{i}" + "00" * 12 + "0200" + _TDATA_ELEMENT for i in "012")
)  # fmt: skip
_TDATA_VALUES = (
    -0.954892, 0.196632, -0.222525, -0.196632, 0.142857, 0.970014,
    0.222525, 0.970014, -0.0977491, 46.0531, 19.4709, 46.0531,
)  # fmt: skip


def test_tdata_golden_message_of_the_reference_library() -> None:
    m = np.eye(4)
    v = _TDATA_VALUES
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = v[0:3], v[3:6], v[6:9], v[9:12]
    msg = TrackingData(tuple(TrackingElement(f"Tracker{i}", m, TrackingType.SIX_D) for i in range(3)))
    data = encode_message(msg, "DeviceName", timestamp=1234567890)
    assert len(GOLDEN_TDATA) == HEADER_SIZE + 3 * 70
    assert data == GOLDEN_TDATA
    reader = StreamReader()
    reader.feed(GOLDEN_TDATA)
    (raw,) = list(reader.events())
    assert isinstance(raw, RawMessage) and raw.header.type == "TDATA"
    back = decode(raw)
    assert isinstance(back, TrackingData) and [e.name for e in back.elements] == ["Tracker0", "Tracker1", "Tracker2"]
    assert back.elements[0].type == TrackingType.SIX_D
    np.testing.assert_allclose(back.elements[2].matrix, m, atol=1e-5)


def test_tdata_bad_sizes_and_names_are_refused() -> None:
    with pytest.raises(ProtocolError, match="multiple of 70"):
        decode(RawMessage(Header(1, "TDATA", "x", 0, 69, 0), b"\0" * 69))
    with pytest.raises(ProtocolError, match="longer than 20"):
        encode(TrackingData((TrackingElement("x" * 21, np.eye(4)),)))
    with pytest.raises(ProtocolError, match="finite 4x4"):
        encode(TrackingData((TrackingElement("tip", np.full((4, 4), np.nan)),)))
