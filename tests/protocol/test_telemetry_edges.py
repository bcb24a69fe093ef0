"""Binary telemetry at its edges: every refusal names what was wrong (and carries its code), every range ends
exactly where the wire type does, and every length field is the whole u16. Deterministic (no random inputs), so
each rule is checked the same way on every run; scripts/mutation counts on these (docs/testing.md)."""

from __future__ import annotations

import math
import re
import struct

import numpy as np
import pytest

from app.errors import ProtocolError
from app.protocol.telemetry import (
    HEAD_SIZE,
    MAX_SHAPE_POINTS,
    Manip,
    Relay,
    Shape,
    Stages,
    Telemetry,
    append_relay,
    decode_telemetry,
    encode_telemetry,
    quantise_shape,
    stamp_sent,
)

U32_MAX = 2**32 - 1
I64_MIN, I64_MAX = -(2**63), 2**63 - 1


def tip_only(**kw: object) -> Telemetry:
    fields: dict[str, object] = {
        "frame_id": 7,
        "t_capture_ns": 1,
        "t_processed_ns": 2,
        "t_sent_ns": 3,
        "tip_px": (1.5, 2.5),
        "speed_px_s": 0.25,
        "moving": False,
    }
    return Telemetry(**{**fields, **kw})  # type: ignore[arg-type]


def check_refusal(call: object, code: str, match: str) -> None:
    with pytest.raises(ProtocolError, match=match) as info:
        call()  # type: ignore[operator]
    assert info.value.code == code, info.value


# ---- the head ----------------------------------------------------------------------------------------------


def test_flags_say_moving_and_tip_valid_independently() -> None:
    for moving in (False, True):
        for tip in (None, (1.0, 2.0)):
            raw = encode_telemetry(tip_only(moving=moving, tip_px=tip))
            (flags,) = struct.unpack_from("<H", raw, 2)
            assert flags == (1 if moving else 0) | (2 if tip is not None else 0)
            out = decode_telemetry(raw)
            assert out.moving is moving and out.tip_px == tip


def test_integer_fields_span_exactly_their_wire_types() -> None:
    for fid in (0, U32_MAX):
        assert decode_telemetry(encode_telemetry(tip_only(frame_id=fid))).frame_id == fid
    for name in ("t_capture_ns", "t_processed_ns", "t_sent_ns"):
        for v in (I64_MIN, I64_MAX):
            assert getattr(decode_telemetry(encode_telemetry(tip_only(**{name: v}))), name) == v
    for name, lo, hi in (
        ("frame_id", 0, U32_MAX),
        ("t_capture_ns", I64_MIN, I64_MAX),
        ("t_processed_ns", I64_MIN, I64_MAX),
        ("t_sent_ns", I64_MIN, I64_MAX),
    ):
        for bad in (lo - 1, hi + 1, True, 1.0, None):
            check_refusal(
                lambda name=name, bad=bad: encode_telemetry(tip_only(**{name: bad})),
                "out_of_range",
                rf"^{name} must be an integer in \[{lo}, {hi}\], got {bad!r}$",
            )


def test_manip_sequence_spans_u32_and_is_refused_by_name_outside() -> None:
    for seq in (0, U32_MAX):
        out = decode_telemetry(encode_telemetry(tip_only(manip=Manip(1.0, 2.0, seq, -5))))
        assert out.manip == Manip(1.0, 2.0, seq, -5)
    for bad in (-1, U32_MAX + 1):
        check_refusal(
            lambda bad=bad: encode_telemetry(tip_only(manip=Manip(1.0, 2.0, bad, 0))),
            "out_of_range",
            r"^manip\.last_command_seq must be an integer in \[0, 4294967295\]",
        )


def test_a_tip_must_be_finite_in_both_coordinates() -> None:
    for tip in ((math.nan, 1.0), (1.0, math.nan), (math.inf, 1.0), (1.0, -math.inf)):
        check_refusal(
            lambda tip=tip: encode_telemetry(tip_only(tip_px=tip)), "out_of_range", r"tip_px must be finite or None"
        )
    good = encode_telemetry(tip_only(tip_px=(1.0, 2.0)))
    for x, y in ((math.nan, 1.0), (1.0, math.nan)):
        bad = good[:32] + struct.pack("<ff", x, y) + good[40:]
        check_refusal(lambda bad=bad: decode_telemetry(bad), "out_of_range", r"^tip flagged valid but not finite$")


def test_head_refusals_name_the_problem() -> None:
    raw = encode_telemetry(tip_only())
    check_refusal(
        lambda: decode_telemetry(raw[:43]), "truncated", r"^telemetry frame truncated: 43 bytes, the head alone is 44$"
    )
    check_refusal(
        lambda: decode_telemetry(b"\x02" + raw[1:]),
        "bad_version",
        r"^telemetry version 2 is not supported \(this build speaks 1\); upgrade the older site$",
    )
    check_refusal(
        lambda: decode_telemetry(raw[:1] + b"\x09" + raw[2:]),
        "unknown_type",
        r"^binary message kind 9 is unknown \(1 = telemetry\)$",
    )
    assert decode_telemetry(raw[:HEAD_SIZE]).frame_id == 7  # the head alone is a whole frame


# ---- sections ----------------------------------------------------------------------------------------------


def test_section_length_is_the_whole_u16_not_its_low_byte() -> None:
    """A shape of 100 points is a 618-byte section (0x026A): a length kept to 8 bits (0x6A) would cut it."""
    shape = Shape(0.5, (1.0, 2.0, 3.0), np.arange(300, dtype=np.int16).reshape(100, 3))
    raw = encode_telemetry(tip_only(shape=shape))
    tag, n = struct.unpack_from("<BH", raw, HEAD_SIZE)
    assert (tag, n, raw[HEAD_SIZE + 1 : HEAD_SIZE + 3]) == (0x03, 618, b"\x6a\x02")
    assert len(raw) == HEAD_SIZE + 3 + 618
    out = decode_telemetry(raw)
    assert out.shape == shape
    for points in (39, 40, MAX_SHAPE_POINTS):  # payloads 252, 258 (past one byte) and 24594 (the most there is)
        s = Shape(1.0, (0.0, 0.0, 0.0), np.full((points, 3), -3, dtype=np.int16))
        back = decode_telemetry(encode_telemetry(tip_only(shape=s)))
        assert back.shape == s and back.shape is not None and back.shape.q.shape == (points, 3)


def test_every_section_length_field_is_its_payload_size() -> None:
    t = tip_only(
        force_n=0.5,
        tip_mm=(1.0, 2.0, 3.0),
        shape=Shape(1.0, (0.0, 0.0, 0.0), np.ones((2, 3), dtype=np.int16)),
        stages=Stages(9),
        velocity_px_s=(1.0, 2.0),
        speed_mm_s=3.0,
        manip=Manip(1.0, 2.0, 3, 4),
        relay=Relay(5, 6, 7, 8),
    )
    raw = encode_telemetry(t)
    seen = []
    off = HEAD_SIZE
    while off < len(raw):
        tag, n = struct.unpack_from("<BH", raw, off)
        seen.append((tag, n))
        off += 3 + n
    assert off == len(raw)
    assert seen == [(0x01, 4), (0x02, 12), (0x03, 30), (0x04, 8), (0x05, 12), (0x06, 20), (0x10, 32)]
    assert decode_telemetry(raw) == t


def test_velocity_and_speed_travel_without_each_other() -> None:
    only_speed = decode_telemetry(encode_telemetry(tip_only(speed_mm_s=2.5)))
    assert only_speed.speed_mm_s == 2.5 and only_speed.velocity_px_s is None
    only_velocity = decode_telemetry(encode_telemetry(tip_only(velocity_px_s=(1.0, -1.0))))
    assert only_velocity.velocity_px_s == (1.0, -1.0) and only_velocity.speed_mm_s is None
    assert decode_telemetry(encode_telemetry(tip_only())).velocity_px_s is None


def test_a_section_of_the_wrong_size_is_refused_with_its_tag_and_sizes() -> None:
    raw = encode_telemetry(tip_only())
    for tag, size in ((0x01, 4), (0x02, 12), (0x04, 8), (0x05, 12), (0x06, 20), (0x10, 32)):
        for wrong in (size - 1, size + 1):
            bad = raw + struct.pack("<BH", tag, wrong) + b"\x00" * wrong
            check_refusal(
                lambda bad=bad: decode_telemetry(bad),
                "bad_section",
                rf"^section 0x{tag:02x} must be {size} bytes, got {wrong}$",
            )
    head = struct.pack("<ffffH", 1.0, 0.0, 0.0, 0.0, 2)
    for payload in (head + b"\x00" * 11, head + b"\x00" * 13):
        bad = raw + struct.pack("<BH", 0x03, len(payload)) + payload
        check_refusal(
            lambda bad=bad: decode_telemetry(bad),
            "bad_section",
            rf"^section 0x03 must be 30 bytes, got {len(payload)}$",
        )
    short = raw + struct.pack("<BH", 0x03, 17) + b"\x00" * 17
    check_refusal(lambda: decode_telemetry(short), "truncated", r"^shape section truncated$")


def test_a_shape_section_without_points_is_an_empty_shape() -> None:
    raw = encode_telemetry(tip_only()) + struct.pack("<BH", 0x03, 18) + struct.pack("<ffffH", 0.5, 1.0, 2.0, 3.0, 0)
    shape = decode_telemetry(raw).shape
    assert shape is not None and shape.q.shape == (0, 3) and shape.origin_mm == (1.0, 2.0, 3.0)


def test_section_truncations_say_where() -> None:
    raw = encode_telemetry(tip_only())
    check_refusal(lambda: decode_telemetry(raw + b"\x01\x04"), "truncated", r"^section header truncated at byte 44$")
    check_refusal(
        lambda: decode_telemetry(raw + struct.pack("<BH", 0x01, 8) + b"\x00" * 4),
        "truncated",
        r"^section 0x01 at byte 44 claims 8 bytes, only 4 left$",
    )
    longer = encode_telemetry(tip_only(force_n=1.0))
    check_refusal(
        lambda: decode_telemetry(longer + struct.pack("<BH", 0x02, 12) + b"\x00" * 11),
        "truncated",
        r"^section 0x02 at byte 51 claims 12 bytes, only 11 left$",
    )


def test_an_empty_unknown_section_at_the_end_is_skipped() -> None:
    raw = encode_telemetry(tip_only(force_n=1.0)) + struct.pack("<BH", 0x7E, 0)
    out = decode_telemetry(raw)
    assert out.unknown_sections == (0x7E,) and out.force_n == 1.0


def test_encoder_refuses_shape_arrays_of_the_wrong_form() -> None:
    ok = Shape(1.0, (0.0, 0.0, 0.0), np.zeros((MAX_SHAPE_POINTS, 3), dtype=np.int16))
    assert decode_telemetry(encode_telemetry(tip_only(shape=ok))).shape == ok
    for q in (
        np.zeros((MAX_SHAPE_POINTS + 1, 3), dtype=np.int16),
        np.zeros((4, 2), dtype=np.int16),
        np.zeros(12, dtype=np.int16),
    ):
        check_refusal(
            lambda q=q: encode_telemetry(tip_only(shape=Shape(1.0, (0.0, 0.0, 0.0), q))),
            "bad_shape",
            rf"^shape\.q must be \(N<={MAX_SHAPE_POINTS}, 3\), got {re.escape(str(q.shape))}$",
        )


# ---- the operation site's in-place edits -------------------------------------------------------------------


def test_stamp_sent_rewrites_only_the_sent_time_and_checks_its_range() -> None:
    raw = encode_telemetry(tip_only(force_n=1.0))
    for t in (I64_MIN, 0, I64_MAX):
        out = stamp_sent(raw, t)
        assert decode_telemetry(out) == tip_only(force_n=1.0, t_sent_ns=t)
        assert out[:24] == raw[:24] and out[32:] == raw[32:]
    assert decode_telemetry(stamp_sent(raw[:HEAD_SIZE], 5)).t_sent_ns == 5  # a bare head can be stamped
    for bad in (I64_MIN - 1, I64_MAX + 1, 1.5):
        check_refusal(
            lambda bad=bad: stamp_sent(raw, bad),  # type: ignore[arg-type]
            "out_of_range",
            r"^t_sent_ns must be an integer in \[-9223372036854775808, 9223372036854775807\]",
        )
    check_refusal(
        lambda: stamp_sent(raw[:43], 5), "truncated", r"^telemetry frame truncated: 43 bytes, the head alone is 44$"
    )


def test_append_relay_adds_one_section_after_the_rest() -> None:
    raw = encode_telemetry(tip_only(force_n=1.0))
    out = append_relay(raw, Relay(-1, 2, I64_MIN, I64_MAX))
    assert out[: len(raw)] == raw and len(out) == len(raw) + 35
    assert decode_telemetry(out) == tip_only(force_n=1.0, relay=Relay(-1, 2, I64_MIN, I64_MAX))


# ---- quantised shapes --------------------------------------------------------------------------------------


def test_quantised_shape_survives_the_wire_unchanged() -> None:
    """The quantum and origin are float32 already, so what the encoder writes is what was quantised."""
    shape = quantise_shape([[0.1, 0.2, 0.3], [1.1, -2.2, 3.3]], 0.07)
    assert shape.q.dtype == np.int16 and shape.q.shape == (2, 3)
    assert decode_telemetry(encode_telemetry(tip_only(shape=shape))).shape == shape
    assert shape.quantum_mm == float(np.float32(0.07))
    assert shape.origin_mm == tuple(float(v) for v in np.float32([0.1, 0.2, 0.3]))


def test_the_default_quantum_is_a_twentieth_of_a_millimetre() -> None:
    shape = quantise_shape([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert shape.quantum_mm == float(np.float32(0.05)) and shape.q[1].tolist() == [20, 0, 0]


def test_quantise_range_ends_at_32767_quanta() -> None:
    ok = quantise_shape([[0.0, 0.0, 0.0], [32767.0, -32767.0, 0.0]], 1.0)
    assert ok.q[1].tolist() == [32767, -32767, 0]
    for far in (32768.0, -32768.0):
        check_refusal(
            lambda far=far: quantise_shape([[0.0, 0.0, 0.0], [far, 0.0, 0.0]], 1.0),
            "bad_shape",
            r"^shape spans more than 32767 x 1\.0 mm from its first point; use a coarser quantum$",
        )
    assert len(quantise_shape(np.zeros((MAX_SHAPE_POINTS, 3))).q) == MAX_SHAPE_POINTS


def test_quantise_refusals_name_the_problem() -> None:
    check_refusal(
        lambda: quantise_shape(np.zeros((MAX_SHAPE_POINTS + 1, 3))),
        "bad_shape",
        rf"^shape has {MAX_SHAPE_POINTS + 1} points, at most {MAX_SHAPE_POINTS}$",
    )
    for bad in (np.zeros((0, 3)), np.zeros((3, 2)), np.zeros(3)):
        check_refusal(
            lambda bad=bad: quantise_shape(bad),
            "bad_shape",
            rf"^shape must be a non-empty \(N, 3\) array of mm, got shape {re.escape(str(bad.shape))}$",
        )
    for value in (math.nan, math.inf):
        check_refusal(
            lambda value=value: quantise_shape([[0.0, 0.0, 0.0], [value, 0.0, 0.0]]),
            "bad_shape",
            r"^shape has non-finite coordinates$",
        )
    for quantum in (0.0, -0.05, math.inf, math.nan):
        check_refusal(
            lambda quantum=quantum: quantise_shape([[0.0, 0.0, 0.0]], quantum),
            "bad_shape",
            rf"^quantum_mm must be > 0, got {quantum}$",
        )


def test_shapes_are_equal_only_when_quantum_origin_and_points_all_are() -> None:
    q = np.array([[1, 2, 3]], dtype=np.int16)
    base = Shape(0.5, (1.0, 2.0, 3.0), q)
    assert base == Shape(0.5, (1.0, 2.0, 3.0), q.copy())
    assert base != Shape(0.25, (1.0, 2.0, 3.0), q)
    assert base != Shape(0.5, (1.0, 2.0, 4.0), q)
    assert base != Shape(0.5, (1.0, 2.0, 3.0), q + 1)
    assert base != "a shape"


def test_shape_points_are_int16_on_the_wire_and_after_decoding() -> None:
    wide = Shape(1.0, (0.0, 0.0, 0.0), np.array([[1, -2, 300]], dtype=np.int64))  # a caller's wider integers
    raw = encode_telemetry(tip_only(shape=wide))
    assert raw[HEAD_SIZE + 3 + 18 :] == struct.pack("<hhh", 1, -2, 300)
    back = decode_telemetry(raw).shape
    assert back is not None and back.q.dtype == np.int16 and back.q.tolist() == [[1, -2, 300]]
