"""Binary telemetry: property round-trips with every section, wire sizes, and rejection of malformed frames."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.errors import ProtocolError
from app.protocol.telemetry import (
    HEAD_SIZE,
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

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
i64 = st.integers(-(2**63), 2**63 - 1)
u32 = st.integers(0, 2**32 - 1)


@st.composite
def shapes(draw: st.DrawFn) -> Shape:
    n = draw(st.integers(1, 40))
    q = np.array(draw(st.lists(st.integers(-32768, 32767), min_size=3 * n, max_size=3 * n)), dtype=np.int16)
    quantum = draw(st.floats(0.0009765625, 8.0, width=32))  # powers of two: exact in float32
    return Shape(quantum_mm=quantum, origin_mm=(draw(f32), draw(f32), draw(f32)), q=q.reshape(n, 3))


telemetry = st.builds(
    Telemetry,
    frame_id=u32,
    t_capture_ns=i64,
    t_processed_ns=i64,
    t_sent_ns=i64,
    tip_px=st.none() | st.tuples(f32, f32),
    speed_px_s=f32,
    moving=st.booleans(),
    velocity_px_s=st.none() | st.tuples(f32, f32),
    speed_mm_s=st.none() | f32,
    force_n=st.none() | f32,
    tip_mm=st.none() | st.tuples(f32, f32, f32),
    shape=st.none() | shapes(),
    stages=st.none() | st.builds(Stages, t_3d_done_ns=i64),
    manip=st.none()
    | st.builds(Manip, depth_mm=f32, rotation_deg=f32, last_command_seq=u32, t_last_command_applied_ns=i64),
    relay=st.none() | st.builds(Relay, t_received_ns=i64, t_relayed_ns=i64, offset_ns=i64, offset_error_ns=i64),
)


@given(telemetry)
def test_round_trip_every_section(t: Telemetry) -> None:
    assert decode_telemetry(encode_telemetry(t)) == t


@given(telemetry, st.builds(Relay, t_received_ns=i64, t_relayed_ns=i64, offset_ns=i64, offset_error_ns=i64), i64)
def test_append_relay_and_stamp_sent_match_full_encoding(t: Telemetry, relay: Relay, sent: int) -> None:
    base = Telemetry(**{**{f: getattr(t, f) for f in t.__dataclass_fields__}, "relay": None})
    raw = append_relay(stamp_sent(encode_telemetry(base), sent), relay)
    out = decode_telemetry(raw)
    assert out.relay == relay and out.t_sent_ns == sent and out.frame_id == t.frame_id


def _tip_only(**kw: object) -> Telemetry:
    return Telemetry(frame_id=1, t_capture_ns=1, t_processed_ns=2, t_sent_ns=3, tip_px=(1.0, 2.0), speed_px_s=0.0,
                     moving=False, **kw)  # type: ignore[arg-type]  # fmt: skip


def test_frame_sizes() -> None:
    assert HEAD_SIZE == 44
    assert len(encode_telemetry(_tip_only())) == 44  # the target: a tip-only frame <= 48 bytes
    assert len(encode_telemetry(_tip_only(force_n=0.1))) == 44 + 7
    assert len(encode_telemetry(_tip_only(tip_mm=(1.0, 2.0, 3.0)))) == 44 + 15
    assert len(encode_telemetry(_tip_only(stages=Stages(5)))) == 44 + 11
    assert len(encode_telemetry(_tip_only(velocity_px_s=(1.0, 1.0)))) == 44 + 15
    assert len(encode_telemetry(_tip_only(manip=Manip(1.0, 2.0, 3, 4)))) == 44 + 23
    assert len(encode_telemetry(_tip_only(relay=Relay(1, 2, 3, 4)))) == 44 + 35
    shape = quantise_shape(np.zeros((200, 3)))
    assert len(encode_telemetry(_tip_only(shape=shape))) == 44 + 3 + 18 + 6 * 200
    # What the demo's surgery site sends (VELOCITY, FORCE, MANIP, STAGES) and what browsers get (+ RELAY).
    demo = _tip_only(velocity_px_s=(1.0, 0.0), speed_mm_s=1.0, force_n=0.1, manip=Manip(1, 2, 3, 4), stages=Stages(5))
    assert len(encode_telemetry(demo)) == 100
    assert len(append_relay(encode_telemetry(demo), Relay(1, 2, 3, 4))) == 135


def test_lost_tip_is_nan_on_the_wire_and_none_decoded() -> None:
    raw = encode_telemetry(Telemetry(1, 1, 1, 1, None, 0.0, False))
    x, y = struct.unpack_from("<ff", raw, 32)
    assert math.isnan(x) and math.isnan(y)
    assert decode_telemetry(raw).tip_px is None


def test_unknown_sections_are_skipped() -> None:
    raw = encode_telemetry(_tip_only(force_n=0.5)) + struct.pack("<BH", 0x7F, 3) + b"abc"
    out = decode_telemetry(raw + struct.pack("<BH", 0x01, 4) + struct.pack("<f", 0.25))
    assert out.unknown_sections == (0x7F,) and out.force_n == 0.25


FULL = _tip_only(
    velocity_px_s=(1.0, 2.0),
    speed_mm_s=0.5,
    force_n=0.1,
    tip_mm=(1.0, 2.0, 3.0),
    shape=quantise_shape(np.ones((5, 3))),
    stages=Stages(13),
    manip=Manip(1.0, 2.0, 3, 4),
    relay=Relay(1, 2, 3, 4),
)


def test_every_truncation_is_refused() -> None:
    raw = encode_telemetry(FULL)
    boundaries = {44}
    off = 44
    while off < len(raw):
        off += 3 + struct.unpack_from("<H", raw, off + 1)[0]
        boundaries.add(off)
    for n in range(len(raw)):
        if n in boundaries:
            decode_telemetry(raw[:n])  # a shorter but whole frame is valid
            continue
        with pytest.raises(ProtocolError) as info:
            decode_telemetry(raw[:n])
        assert info.value.code == "truncated", (n, info.value)


@pytest.mark.parametrize(
    ("mutate", "code"),
    [
        (lambda b: b"\x02" + b[1:], "bad_version"),
        (lambda b: b[:1] + b"\x07" + b[2:], "unknown_type"),
        (lambda b: b + struct.pack("<BH", 0x01, 8) + b"\x00" * 8, "bad_section"),  # FORCE must be 4 bytes
        (lambda b: b[:2] + struct.pack("<H", 2) + b[4:32] + struct.pack("<ff", math.nan, 1.0) + b[40:], "out_of_range"),
    ],
)
def test_malformed_frames_are_refused(mutate: object, code: str) -> None:
    raw = encode_telemetry(_tip_only())
    with pytest.raises(ProtocolError) as info:
        decode_telemetry(mutate(raw))  # type: ignore[operator]
    assert info.value.code == code


@pytest.mark.parametrize(
    "bad",
    [
        {"frame_id": -1},
        {"frame_id": 2**32},
        {"t_capture_ns": 2**63},
        {"tip_px": (math.inf, 0.0)},
        {"frame_id": True},
        {"manip": Manip(1.0, 2.0, -1, 0)},
    ],
)
def test_encoder_refuses_values_that_do_not_fit(bad: dict[str, object]) -> None:
    fields = {f: getattr(_tip_only(), f) for f in Telemetry.__dataclass_fields__}
    with pytest.raises(ProtocolError):
        encode_telemetry(Telemetry(**{**fields, **bad}))  # type: ignore[arg-type]


@given(st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500), st.floats(-500, 500)), min_size=1, max_size=50))
def test_quantised_shape_error_is_half_a_quantum(points: list[tuple[float, float, float]]) -> None:
    pts = np.array(points)
    shape = quantise_shape(pts, 0.05)
    back = decode_telemetry(encode_telemetry(_tip_only(shape=shape))).shape
    assert back is not None
    assert np.max(np.abs(back.points_mm - pts)) <= 0.025 + 1e-4  # + float32 rounding of the origin


def test_quantise_refuses_bad_shapes() -> None:
    for bad in (np.zeros((0, 3)), np.zeros((3, 2)), np.full((2, 3), np.nan), np.array([[0, 0, 0], [1e4, 0, 0]])):
        with pytest.raises(ProtocolError):
            quantise_shape(bad, 0.05)


def test_protocol_doc_example_frame_is_what_the_encoder_writes() -> None:
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    block = doc.split("### 3.4 Example", 1)[1].split("## 4.", 1)[0]
    hex_lines = [ln.strip() for ln in block.splitlines() if ln.startswith("    ")]
    raw = bytes.fromhex("".join(hex_lines).replace(" ", ""))
    assert raw == encode_telemetry(Telemetry(1, 10, 20, 30, (320.5, 240.25), 12.5, True))
