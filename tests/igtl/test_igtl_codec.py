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
