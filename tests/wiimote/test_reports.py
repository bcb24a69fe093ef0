"""Report codec: published bytes, round trips with the simulator's encoders, clear errors."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.errors import ProtocolError
from app.wiimote import reports as rp

# xwiimote doc/eeprom.dump, EEPROM 0x0016..0x001f of a real Wiimote (the accelerometer calibration block).
XWIIMOTE_CAL = bytes.fromhex("84 82 86 30 9f 9d 9f 02 40 2e")


def test_published_calibration_block_decodes_and_checksums():
    cal = rp.AccelCalibration.from_bytes(XWIIMOTE_CAL)
    # x = 0x84 << 2 | (0x30 >> 4 & 3) = 531, y = 0x82 << 2 | (0x30 >> 2 & 3) = 520, z = 0x86 << 2 | 0 = 536
    assert cal.zero == (531, 520, 536)
    assert cal.one == (636, 628, 638)
    assert cal.volume == 0x40 and not cal.motor
    assert cal.to_bytes() == XWIIMOTE_CAL
    assert cal.calibrate(rp.Accel(531, 520, 638)) == pytest.approx((0.0, 0.0, 1.0))


def test_calibration_checksum_mismatch_is_a_clear_error():
    bad = XWIIMOTE_CAL[:9] + b"\x00"
    with pytest.raises(ProtocolError, match="checksum") as exc:
        rp.AccelCalibration.from_bytes(bad)
    assert exc.value.code == "bad_checksum"


def test_ir_init_sequence_matches_linux_wiimod_ir_change():
    # drivers/hid/hid-wiimote-modules.c: IR1 0x06, IR2 0x06, 0x01 -> 0xb00030, data_sens1 -> 0xb00000,
    # data_sens2 -> 0xb0001a, format -> 0xb00033, 0x08 -> 0xb00030
    seq = rp.ir_init_sequence(rp.IR_MODE_EXTENDED)
    assert seq[0] == bytes([0x13, 0x06]) and seq[1] == bytes([0x1A, 0x06])
    writes = [rp.decode_output(s) for s in seq[2:]]
    assert [(w.address, w.data) for w in writes] == [  # type: ignore[union-attr]
        (0xB00030, b"\x01"),
        (0xB00000, bytes([0x02, 0x00, 0x00, 0x71, 0x01, 0x00, 0xAA, 0x00, 0x64])),
        (0xB0001A, bytes([0x63, 0x03])),
        (0xB00033, b"\x03"),
        (0xB00030, b"\x08"),
    ]
    assert seq[2] == bytes([0x16, 0x04, 0xB0, 0x00, 0x30, 0x01, 0x01]) + bytes(15)  # id, space, addr, size, data


def test_published_extended_ir_and_accel_bytes():
    # Linux ir_to_input (not packed): x = ir[0] | (ir[2] & 0x30) << 4, y = ir[1] | (ir[2] & 0xc0) << 2;
    # wiimod_accel_in_accel: x = a[2] << 2 | (a[0] >> 5 & 3), y = a[3] << 2 | (a[1] >> 4 & 2), z likewise.
    data = bytes.fromhex("33 60 28 80 82 9a 9a 67 5f ff ff ff ff ff ff ff ff ff")
    rep = rp.decode_input(data)
    assert isinstance(rep, rp.DataReport)
    assert rep.buttons == frozenset({"a"})
    assert rep.accel == rp.Accel(0x80 << 2 | 3, 0x82 << 2 | 2, 0x9A << 2)
    assert rep.ir is not None and rep.ir[0] == rp.IRPoint(0x19A, 0x167, 0xF)
    assert rep.ir[1:] == (None, None, None)
    assert (rep.ir[0].u, rep.ir[0].v) == (1023 - 0x19A, 0x167)


def test_basic_ir_packing_follows_the_linux_driver():
    # X1 Y1 HI X2 Y2 with HI = y1hi<<6 | x1hi<<4 | y2hi<<2 | x2hi
    rep = rp.decode_input(bytes([0x36, 0, 0]) + bytes([0x10, 0x20, 0b01_10_11_01, 0x30, 0x40]) + b"\xff" * 5 + bytes(9))
    assert isinstance(rep, rp.DataReport) and rep.ir is not None
    assert rep.ir[0] == rp.IRPoint(0x210, 0x120) and rep.ir[1] == rp.IRPoint(0x130, 0x340)
    assert rep.ir[2] is None and rep.ir[3] is None


def test_buttons_by_name():
    assert rp.buttons_from_bytes(0x1F, 0x9F) == frozenset(rp.BUTTONS)
    assert rp.buttons_from_bytes(0x60, 0x60) == frozenset()  # accelerometer bits are not buttons
    with pytest.raises(ProtocolError, match="unknown Wiimote button"):
        rp.buttons_to_bytes(["z"])


@pytest.mark.parametrize(
    "data, code",
    [(b"", "short"), (b"\x99\x00\x00", "unknown_report"), (b"\x33\x00\x00\x80", "short"), (b"\x21\x00", "short")],
)
def test_malformed_reports_are_clear_errors(data, code):
    with pytest.raises(ProtocolError) as exc:
        rp.decode_input(data)
    assert exc.value.code == code
    assert "report" in str(exc.value)


buttons = st.frozensets(st.sampled_from(sorted(rp.BUTTONS)))
accel10 = st.builds(rp.Accel, st.integers(0, 1023), st.integers(0, 1023), st.integers(0, 1023))
ir_ext = st.none() | st.builds(rp.IRPoint, st.integers(0, 1022), st.integers(0, 767), st.integers(0, 15))
ir_basic = st.none() | st.builds(rp.IRPoint, st.integers(0, 1022), st.integers(0, 767))
ir_full = st.none() | st.builds(
    rp.IRPoint,
    st.integers(0, 1022),
    st.integers(0, 767),
    st.integers(0, 15),
    st.tuples(*[st.integers(0, 127)] * 4),
    st.integers(0, 255),
)


def _even_yz(a: rp.Accel) -> rp.Accel:
    return rp.Accel(a.x, a.y & ~1, a.z & ~1)  # y and z carry 9 bits (bit 0 is not sent)


@given(buttons, accel10, st.lists(ir_ext, min_size=4, max_size=4))
def test_round_trip_0x33(b, acc, ir):
    rep = rp.decode_input(rp.encode_data(0x33, b, acc, ir))
    assert isinstance(rep, rp.DataReport)
    assert (rep.buttons, rep.accel, list(rep.ir or ())) == (b, _even_yz(acc), ir)


@given(buttons, accel10, st.lists(ir_basic, min_size=4, max_size=4), st.sampled_from([0x36, 0x37]))
def test_round_trip_basic_ir(b, acc, ir, rid):
    rep = rp.decode_input(rp.encode_data(rid, b, acc, ir))
    assert isinstance(rep, rp.DataReport)
    assert rep.buttons == b and list(rep.ir or ()) == ir
    assert rep.accel == (_even_yz(acc) if rid == 0x37 else None)


@given(buttons, accel10, st.sampled_from([0x30, 0x31, 0x32, 0x34, 0x35]))
def test_round_trip_core(b, acc, rid):
    # 0x32/0x34/0x35 carry extension bytes after the core ones; buttons (and 0x35's accelerometer) decode
    rep = rp.decode_input(rp.encode_data(rid, b, acc))
    assert isinstance(rep, rp.DataReport) and rep.buttons == b and rep.ir is None
    assert rep.accel == (_even_yz(acc) if rid in (0x31, 0x35) else None)


@given(buttons, accel10, st.lists(ir_full, min_size=4, max_size=4))
def test_round_trip_full_interleaved(b, acc, ir):
    r1 = rp.decode_input(rp.encode_data(0x3E, b, acc, ir))
    r2 = rp.decode_input(rp.encode_data(0x3F, b, acc, ir))
    assert isinstance(r1, rp.DataReport) and isinstance(r2, rp.DataReport)
    assert r1.buttons == b == r2.buttons
    assert list((r1.ir or ())[:2]) + list((r2.ir or ())[2:]) == ir
    assert rp.combine_interleaved_accel(r1, r2) == rp.Accel(acc.x & ~3, acc.y & ~3, acc.z & ~3)


@given(buttons, st.integers(0, 255), st.booleans(), st.booleans(), st.tuples(*[st.booleans()] * 4))
def test_round_trip_status(b, battery, ir, ext, leds):
    rep = rp.decode_input(rp.encode_status(b, battery=battery, ir=ir, extension=ext, leds=leds))
    assert rep == rp.StatusReport(b, False, ext, False, ir, leds, battery)


@given(st.integers(0, 0xFFFF), st.binary(min_size=1, max_size=16), buttons)
def test_round_trip_read_reply(addr, data, b):
    rep = rp.decode_input(rp.encode_read_reply(addr, data, buttons=b))
    assert rep == rp.ReadReply(b, len(data), 0, addr, data)


@given(st.integers(0x10, 0x1F), st.integers(0, 255), buttons)
def test_round_trip_ack(rid, err, b):
    assert rp.decode_input(rp.encode_ack(rid, err, b)) == rp.Ack(b, rid, err)


@given(
    st.one_of(
        st.builds(rp.Leds, st.tuples(*[st.booleans()] * 4), st.booleans()),
        st.builds(rp.ReportMode, st.sampled_from(sorted(rp.DATA_REPORT_SIZES)), st.booleans(), st.booleans()),
        st.builds(rp.IrEnable, st.sampled_from([1, 2]), st.booleans(), st.booleans(), st.booleans()),
        st.builds(rp.StatusRequest, st.booleans()),
        st.builds(
            rp.WriteMemory, st.integers(0, 0xFFFFFF), st.binary(min_size=1, max_size=16), st.booleans(), st.booleans()
        ),
        st.builds(rp.ReadMemory, st.integers(0, 0xFFFFFF), st.integers(1, 0xFFFF), st.booleans(), st.booleans()),
    )
)
def test_round_trip_output_reports(out):
    assert rp.decode_output(rp.encode_output(out)) == out


def test_unknown_output_report_is_a_clear_error():
    with pytest.raises(ProtocolError, match="unsupported Wiimote output report 0x42"):
        rp.decode_output(b"\x42\x00")
