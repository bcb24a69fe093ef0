"""Wiimote HID report codec: pure, no I/O.

Every report is ``bytes`` whose first byte is the report id, exactly as hidapi reads and writes it (no
Bluetooth transaction byte 0xA1/0xA2; Dolphin ``IOhidapi.cpp``). Byte layouts follow the Linux driver
(``drivers/hid/hid-wiimote-core.c`` / ``hid-wiimote-modules.c``), Dolphin ``WiimoteCommon`` and wiibrew
"Wiimote"; see ``docs/wiimote.md``.

Output reports (host to Wiimote), byte 1 bit 0 is always the rumble flag:
  0x11 LEDs, 0x12 data reporting mode, 0x13 / 0x1A IR camera enable 1 / 2, 0x15 status request,
  0x16 write memory or registers, 0x17 read memory or registers.
Input reports (Wiimote to host):
  0x20 status, 0x21 read reply, 0x22 acknowledgement, 0x30-0x37 data reports, 0x3E/0x3F interleaved
  full-format IR (two halves).

IR points are kept in the sensor's raw integer coordinates (x 0..1023, y 0..767). The sensor's x is mirrored
relative to an OpenCV pinhole image: :attr:`IRPoint.u` = 1023 - x, :attr:`IRPoint.v` = y (Dolphin's emulator
generates x = (1 - ndc_x)·512; wiiuse reports 1023 - x).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

from app.errors import ProtocolError

__all__ = [
    "BUTTONS",
    "DATA_REPORT_SIZES",
    "IR_MODE_BASIC",
    "IR_MODE_EXTENDED",
    "IR_MODE_FULL",
    "IR_SENSITIVITY_LEVEL3",
    "Accel",
    "AccelCalibration",
    "Ack",
    "DataReport",
    "IRPoint",
    "InputReport",
    "IrEnable",
    "Leds",
    "OutputReport",
    "ReadMemory",
    "ReadReply",
    "ReportMode",
    "StatusReport",
    "StatusRequest",
    "WriteMemory",
    "buttons_from_bytes",
    "buttons_to_bytes",
    "combine_interleaved_accel",
    "decode_input",
    "decode_output",
    "encode_ack",
    "encode_data",
    "encode_ir_enable",
    "encode_leds",
    "encode_output",
    "encode_read_memory",
    "encode_read_reply",
    "encode_report_mode",
    "encode_status",
    "encode_status_request",
    "encode_write_memory",
    "ir_init_sequence",
]

# --- buttons (Linux wiimod_keys_in_keys: byte 0 = D-pad + plus, byte 1 = the rest) -------------------------
BUTTONS: dict[str, tuple[int, int]] = {
    "left": (0, 0x01),
    "right": (0, 0x02),
    "down": (0, 0x04),
    "up": (0, 0x08),
    "plus": (0, 0x10),
    "two": (1, 0x01),
    "one": (1, 0x02),
    "b": (1, 0x04),
    "a": (1, 0x08),
    "minus": (1, 0x10),
    "home": (1, 0x80),
}
_BUTTON_MASK = (0x1F, 0x9F)  # bits 0x60 of both bytes carry accelerometer low bits, not buttons

# --- IR camera registers (wiibrew "IR Camera"; Linux wiimod_ir_change) ------------------------------------
IR_MODE_BASIC = 1
IR_MODE_EXTENDED = 3
IR_MODE_FULL = 5
IR_REG_CONTROL = 0xB00030
IR_REG_SENS1 = 0xB00000
IR_REG_SENS2 = 0xB0001A
IR_REG_MODE = 0xB00033
# "Wii level 3", the sensitivity the Linux driver and wiiuse use by default.
IR_SENSITIVITY_LEVEL3 = (bytes([0x02, 0x00, 0x00, 0x71, 0x01, 0x00, 0xAA, 0x00, 0x64]), bytes([0x63, 0x03]))
ACCEL_CAL_ADDRESS = 0x0016  # EEPROM, backup copy at 0x0020 (Dolphin AccelCalibrationData)

# Total report length (id included) of every input report this codec decodes.
DATA_REPORT_SIZES: dict[int, int] = {
    0x30: 3,
    0x31: 6,
    0x32: 11,
    0x33: 18,
    0x34: 22,
    0x35: 22,
    0x36: 22,
    0x37: 22,
    0x3E: 22,
    0x3F: 22,
}
_SIZES = {0x20: 7, 0x21: 22, 0x22: 5, **DATA_REPORT_SIZES}
_HAS_ACCEL = {0x31, 0x33, 0x35, 0x37}
# report id -> (offset of IR bytes, format)
_IR_LAYOUT: dict[int, tuple[int, Literal["basic", "extended", "full"]]] = {
    0x33: (6, "extended"),
    0x36: (3, "basic"),
    0x37: (6, "basic"),
    0x3E: (4, "full"),
    0x3F: (4, "full"),
}


def buttons_from_bytes(b0: int, b1: int) -> frozenset[str]:
    """Names of the pressed buttons in the two core button bytes."""
    pair = (b0, b1)
    return frozenset(name for name, (i, mask) in BUTTONS.items() if pair[i] & mask)


def buttons_to_bytes(buttons: Iterable[str]) -> tuple[int, int]:
    """The two core button bytes (accelerometer bits clear) for a set of button names."""
    out = [0, 0]
    for name in buttons:
        try:
            i, mask = BUTTONS[name]
        except KeyError:
            raise ProtocolError(f"unknown Wiimote button {name!r}; known: {sorted(BUTTONS)}", "bad_button") from None
        out[i] |= mask
    return out[0], out[1]


# --- value types --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class IRPoint:
    """One IR blob in raw sensor coordinates (x mirrored, 0..1023; y 0..767).

    ``size`` is 0..15 in extended and full format (``None`` in basic). Full format adds the bounding box
    (``x_min, y_min, x_max, y_max``, 0..127 on the 128x96 sensor) and ``intensity`` (0..255).
    """

    x: int
    y: int
    size: int | None = None
    bbox: tuple[int, int, int, int] | None = None
    intensity: int | None = None

    @property
    def u(self) -> int:
        """Image column in the OpenCV convention (x right), i.e. the mirrored sensor x undone."""
        return 1023 - self.x

    @property
    def v(self) -> int:
        """Image row in the OpenCV convention (y down)."""
        return self.y


@dataclass(frozen=True, slots=True)
class Accel:
    """Raw accelerometer counts (10-bit, 0..1023; interleaved reports only carry 8 bits, shifted left by 2)."""

    x: int
    y: int
    z: int

    def as_tuple(self) -> tuple[int, int, int]:
        return (self.x, self.y, self.z)


@dataclass(frozen=True, slots=True)
class AccelCalibration:
    """The accelerometer calibration block (10 bytes at EEPROM 0x0016, Dolphin ``AccelCalibrationData``).

    Layout: x0 y0 z0 (high 8 bits of zero-g), low bits (x<<4 | y<<2 | z), the same for one-g, a byte with the
    rumble-motor flag (bit 7) and speaker volume (bits 0-6), and the checksum ``(sum(first 9) + 0x55) & 0xFF``.
    """

    zero: tuple[int, int, int]
    one: tuple[int, int, int]
    volume: int = 0x40
    motor: bool = False

    @staticmethod
    def from_bytes(block: bytes) -> AccelCalibration:
        """Parse the 10-byte block; :class:`ProtocolError` on short data or a bad checksum."""
        if len(block) < 10:
            raise ProtocolError(f"accelerometer calibration block has {len(block)} bytes, needs 10", "short")
        checksum = (sum(block[:9]) + 0x55) & 0xFF
        if checksum != block[9]:
            raise ProtocolError(
                f"accelerometer calibration checksum is 0x{block[9]:02x}, expected 0x{checksum:02x}; "
                "read the backup copy at 0x0020",
                "bad_checksum",
            )

        def point(b: bytes) -> tuple[int, int, int]:
            lo = b[3]
            return (b[0] << 2 | (lo >> 4) & 3, b[1] << 2 | (lo >> 2) & 3, b[2] << 2 | lo & 3)

        return AccelCalibration(point(block[0:4]), point(block[4:8]), block[8] & 0x7F, bool(block[8] & 0x80))

    def to_bytes(self) -> bytes:
        out = bytearray()
        for p in (self.zero, self.one):
            out += bytes([p[0] >> 2, p[1] >> 2, p[2] >> 2, (p[0] & 3) << 4 | (p[1] & 3) << 2 | (p[2] & 3)])
        out.append((0x80 if self.motor else 0) | (self.volume & 0x7F))
        out.append((sum(out) + 0x55) & 0xFF)
        return bytes(out)

    def calibrate(self, accel: Accel) -> tuple[float, float, float]:
        """Acceleration in g: (raw - zero) / (one - zero) per axis."""
        raw = accel.as_tuple()
        return tuple(  # type: ignore[return-value]
            (raw[i] - self.zero[i]) / (self.one[i] - self.zero[i]) if self.one[i] != self.zero[i] else 0.0
            for i in range(3)
        )


# --- input reports ------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class StatusReport:
    """0x20: sent on request, on extension changes, and whenever it likes; the host must then re-send 0x12."""

    buttons: frozenset[str]
    battery_low: bool
    extension: bool
    speaker: bool
    ir: bool
    leds: tuple[bool, bool, bool, bool]
    battery: int
    report_id: int = 0x20


@dataclass(frozen=True, slots=True)
class ReadReply:
    """0x21: up to 16 bytes of a memory read; ``error`` 0 ok, 7 write-only register, 8 no such address."""

    buttons: frozenset[str]
    size: int
    error: int
    address_low: int
    data: bytes
    report_id: int = 0x21


@dataclass(frozen=True, slots=True)
class Ack:
    """0x22: acknowledgement of output report ``acked_id`` with ``error`` (0 = success)."""

    buttons: frozenset[str]
    acked_id: int
    error: int
    report_id: int = 0x22


@dataclass(frozen=True, slots=True)
class DataReport:
    """0x30-0x37, 0x3E/0x3F: buttons, accelerometer (``None`` if the mode has none), IR slots.

    ``ir`` holds the four slots in sensor order (``None`` for an empty slot); interleaved reports 0x3E/0x3F carry
    slots 0-1 and 2-3 respectively (the others are ``None``) and their accelerometer in ``interleaved``
    (see :func:`combine_interleaved_accel`).
    """

    report_id: int
    buttons: frozenset[str]
    accel: Accel | None
    ir: tuple[IRPoint | None, ...] | None
    ir_format: Literal["basic", "extended", "full"] | None
    interleaved: tuple[int, int] | None = None

    @property
    def ir_points(self) -> tuple[IRPoint, ...]:
        """The non-empty IR slots."""
        return tuple(p for p in self.ir or () if p is not None)


InputReport = StatusReport | ReadReply | Ack | DataReport


def _check_len(data: bytes, need: int, what: str) -> None:
    if len(data) < need:
        raise ProtocolError(
            f"Wiimote report 0x{data[0]:02x} ({what}) has {len(data)} bytes, needs {need}; "
            "the read was truncated or the report is corrupt",
            "short",
        )


def _accel(b: bytes) -> Accel:
    # b = BB BB XX YY ZZ (Linux wiimod_accel_in_accel); low bits of x in b0 bits 5-6, of y/z in b1 bits 5 / 6.
    return Accel(b[2] << 2 | (b[0] >> 5) & 3, b[3] << 2 | (b[1] >> 4) & 2, b[4] << 2 | (b[1] >> 5) & 2)


def _empty(*bs: int) -> bool:
    return all(x == 0xFF for x in bs)


def _ir_extended(b: bytes) -> IRPoint | None:
    if _empty(b[0], b[1], b[2]):
        return None
    return IRPoint(b[0] | (b[2] & 0x30) << 4, b[1] | (b[2] & 0xC0) << 2, b[2] & 0x0F)


def _ir_basic_pair(b: bytes) -> tuple[IRPoint | None, IRPoint | None]:
    # X1 Y1 HI X2 Y2, HI = y1hi<<6 | x1hi<<4 | y2hi<<2 | x2hi (Linux ir_to_input, packed / not packed)
    x1, y1 = b[0] | (b[2] & 0x30) << 4, b[1] | (b[2] & 0xC0) << 2
    x2, y2 = b[3] | (b[2] & 0x03) << 8, b[4] | (b[2] & 0x0C) << 6
    p1 = None if (x1 == 0x3FF and y1 == 0x3FF) else IRPoint(x1, y1)
    p2 = None if (x2 == 0x3FF and y2 == 0x3FF) else IRPoint(x2, y2)
    return p1, p2


def _ir_full(b: bytes) -> IRPoint | None:
    if _empty(*b[0:3]):
        return None
    p = _ir_extended(b)
    assert p is not None
    return IRPoint(p.x, p.y, p.size, (b[3] & 0x7F, b[4] & 0x7F, b[5] & 0x7F, b[6] & 0x7F), b[8])


def decode_input(data: bytes | bytearray | Sequence[int]) -> InputReport:
    """Decode one input report (report id first). Raises :class:`ProtocolError` for unknown or short reports."""
    data = bytes(data)
    if not data:
        raise ProtocolError("empty Wiimote report: expected the report id as the first byte", "short")
    rid = data[0]
    if rid not in _SIZES:
        raise ProtocolError(
            f"unknown Wiimote input report 0x{rid:02x}; known: " + ", ".join(f"0x{k:02x}" for k in sorted(_SIZES)),
            "unknown_report",
        )
    if rid == 0x20:
        _check_len(data, 7, "status")
        flags = data[3]
        return StatusReport(
            buttons_from_bytes(data[1], data[2]),
            bool(flags & 0x01),
            bool(flags & 0x02),
            bool(flags & 0x04),
            bool(flags & 0x08),
            (bool(flags & 0x10), bool(flags & 0x20), bool(flags & 0x40), bool(flags & 0x80)),
            data[6],
        )
    if rid == 0x21:
        _check_len(data, 22, "read reply")
        size = (data[3] >> 4) + 1
        return ReadReply(
            buttons_from_bytes(data[1], data[2]),
            size,
            data[3] & 0x0F,
            data[4] << 8 | data[5],
            bytes(data[6 : 6 + size]),
        )
    if rid == 0x22:
        _check_len(data, 5, "acknowledgement")
        return Ack(buttons_from_bytes(data[1], data[2]), data[3], data[4])
    _check_len(data, _SIZES[rid], "data")
    payload = data[1:]
    buttons = buttons_from_bytes(payload[0], payload[1])
    accel = _accel(payload) if rid in _HAS_ACCEL else None
    ir: tuple[IRPoint | None, ...] | None = None
    fmt: Literal["basic", "extended", "full"] | None = None
    interleaved = None
    if rid in _IR_LAYOUT:
        off, fmt = _IR_LAYOUT[rid]
        if fmt == "extended":
            ir = tuple(_ir_extended(data[off + 3 * i : off + 3 * i + 3]) for i in range(4))
        elif fmt == "basic":
            ir = _ir_basic_pair(data[off : off + 5]) + _ir_basic_pair(data[off + 5 : off + 10])
        else:
            pts = (_ir_full(data[off : off + 9]), _ir_full(data[off + 9 : off + 18]))
            ir = (*pts, None, None) if rid == 0x3E else (None, None, *pts)
            b0, b1 = payload[0], payload[1]
            if rid == 0x3E:  # Linux handler_drm_SKAI1: X byte, Z bits 4-7
                interleaved = (payload[2], (b0 >> 1) & 0x30 | (b1 << 1) & 0xC0)
            else:  # handler_drm_SKAI2: Y byte, Z bits 0-3
                interleaved = (payload[2], (b0 >> 5) & 0x03 | (b1 >> 3) & 0x0C)
    return DataReport(rid, buttons, accel, ir, fmt, interleaved)


def combine_interleaved_accel(first: DataReport, second: DataReport) -> Accel:
    """Accelerometer of an interleaved pair 0x3E then 0x3F (8 bits per axis, returned on the 10-bit scale)."""
    if first.report_id != 0x3E or second.report_id != 0x3F or not first.interleaved or not second.interleaved:
        raise ProtocolError("interleaved accelerometer needs a 0x3e report followed by a 0x3f report", "bad_pair")
    x, zhi = first.interleaved
    y, zlo = second.interleaved
    return Accel(x << 2, y << 2, (zhi | zlo) << 2)


# --- input encoders (the simulator speaks through these) ----------------------------------------------------
def _bb(buttons: Iterable[str], accel: Accel | None = None) -> bytearray:
    b0, b1 = buttons_to_bytes(buttons)
    if accel is not None:
        b0 |= (accel.x & 3) << 5
        b1 |= (accel.y & 2) << 4 | (accel.z & 2) << 5
    return bytearray([b0, b1])


def encode_status(
    buttons: Iterable[str] = (),
    *,
    battery: int = 0xC0,
    ir: bool = False,
    extension: bool = False,
    speaker: bool = False,
    battery_low: bool = False,
    leds: tuple[bool, bool, bool, bool] = (True, False, False, False),
) -> bytes:
    flags = battery_low | extension << 1 | speaker << 2 | ir << 3
    flags |= sum(1 << (4 + i) for i, on in enumerate(leds) if on)
    return bytes([0x20, *_bb(buttons), flags, 0, 0, battery & 0xFF])


def encode_read_reply(address_low: int, data: bytes, *, error: int = 0, buttons: Iterable[str] = ()) -> bytes:
    if not 1 <= len(data) <= 16 and error == 0:
        raise ProtocolError(f"read reply carries 1..16 bytes, got {len(data)}", "bad_size")
    size = max(len(data), 1)
    body = bytes(data) + bytes(16 - len(data))
    return bytes(
        [0x21, *_bb(buttons), (size - 1) << 4 | (error & 0x0F), address_low >> 8 & 0xFF, address_low & 0xFF, *body]
    )


def encode_ack(acked_id: int, error: int = 0, buttons: Iterable[str] = ()) -> bytes:
    return bytes([0x22, *_bb(buttons), acked_id & 0xFF, error & 0xFF])


def _enc_ir_extended(p: IRPoint | None) -> bytes:
    if p is None:
        return b"\xff\xff\xff"
    return bytes([p.x & 0xFF, p.y & 0xFF, (p.y >> 8 & 3) << 6 | (p.x >> 8 & 3) << 4 | ((p.size or 0) & 0x0F)])


def _enc_ir_basic_pair(p1: IRPoint | None, p2: IRPoint | None) -> bytes:
    x1, y1 = (0x3FF, 0x3FF) if p1 is None else (p1.x, p1.y)
    x2, y2 = (0x3FF, 0x3FF) if p2 is None else (p2.x, p2.y)
    hi = (y1 >> 8 & 3) << 6 | (x1 >> 8 & 3) << 4 | (y2 >> 8 & 3) << 2 | (x2 >> 8 & 3)
    return bytes([x1 & 0xFF, y1 & 0xFF, hi, x2 & 0xFF, y2 & 0xFF])


def _enc_ir_full(p: IRPoint | None) -> bytes:
    if p is None:
        return b"\xff" * 9
    bbox = p.bbox or (0, 0, 0, 0)
    return _enc_ir_extended(p) + bytes([*(c & 0x7F for c in bbox), 0, (p.intensity or 0) & 0xFF])


def encode_data(
    report_id: int, buttons: Iterable[str] = (), accel: Accel | None = None, ir: Sequence[IRPoint | None] = ()
) -> bytes:
    """Encode a data report. ``ir`` lists up to four slots (``None`` = empty); for 0x3E/0x3F pass all four:
    0x3E sends slots 0-1 and the X / high Z accelerometer bits, 0x3F slots 2-3 and Y / low Z."""
    if report_id not in DATA_REPORT_SIZES:
        raise ProtocolError(f"cannot encode data report 0x{report_id:02x}", "unknown_report")
    slots = list(ir) + [None] * (4 - len(ir))
    acc = accel or Accel(512, 512, 512)
    if report_id in (0x3E, 0x3F):
        x8, y8, z8 = acc.x >> 2, acc.y >> 2, acc.z >> 2
        b0, b1 = buttons_to_bytes(buttons)
        if report_id == 0x3E:
            b0 |= (z8 & 0x30) << 1
            b1 |= (z8 & 0xC0) >> 1
            head, pts = x8, slots[0:2]
        else:
            b0 |= (z8 & 0x03) << 5
            b1 |= (z8 & 0x0C) << 3
            head, pts = y8, slots[2:4]
        return bytes([report_id, b0, b1, head, *_enc_ir_full(pts[0]), *_enc_ir_full(pts[1])])
    has_accel = report_id in _HAS_ACCEL
    out = bytearray([report_id]) + _bb(buttons, acc if has_accel else None)
    if has_accel:
        out += bytes([acc.x >> 2 & 0xFF, acc.y >> 2 & 0xFF, acc.z >> 2 & 0xFF])
    if report_id in _IR_LAYOUT:
        if _IR_LAYOUT[report_id][1] == "extended":
            for p in slots:
                out += _enc_ir_extended(p)
        else:
            out += _enc_ir_basic_pair(slots[0], slots[1]) + _enc_ir_basic_pair(slots[2], slots[3])
    out += bytes(DATA_REPORT_SIZES[report_id] - len(out))
    return bytes(out)


# --- output reports -----------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Leds:
    leds: tuple[bool, bool, bool, bool]
    rumble: bool = False
    report_id: int = 0x11


@dataclass(frozen=True, slots=True)
class ReportMode:
    mode: int
    continuous: bool = True
    rumble: bool = False
    report_id: int = 0x12


@dataclass(frozen=True, slots=True)
class IrEnable:
    """0x13 (``which`` = 1, pixel clock) or 0x1A (``which`` = 2, logic); ``ack`` asks for a 0x22 reply."""

    which: Literal[1, 2]
    enabled: bool
    ack: bool = True
    rumble: bool = False

    @property
    def report_id(self) -> int:
        return 0x13 if self.which == 1 else 0x1A


@dataclass(frozen=True, slots=True)
class StatusRequest:
    rumble: bool = False
    report_id: int = 0x15


@dataclass(frozen=True, slots=True)
class WriteMemory:
    """0x16: ``registers`` selects the register space (0x04) instead of EEPROM (0x00); 1..16 bytes."""

    address: int
    data: bytes
    registers: bool = True
    rumble: bool = False
    report_id: int = 0x16


@dataclass(frozen=True, slots=True)
class ReadMemory:
    address: int
    size: int
    registers: bool = False
    rumble: bool = False
    report_id: int = 0x17


OutputReport = Leds | ReportMode | IrEnable | StatusRequest | WriteMemory | ReadMemory


def encode_leds(leds: Sequence[bool], rumble: bool = False) -> bytes:
    return bytes([0x11, sum(0x10 << i for i, on in enumerate(leds[:4]) if on) | rumble])


def encode_report_mode(mode: int, continuous: bool = True, rumble: bool = False) -> bytes:
    if mode not in DATA_REPORT_SIZES:
        raise ProtocolError(f"0x{mode:02x} is not a data reporting mode", "bad_mode")
    return bytes([0x12, (0x04 if continuous else 0) | rumble, mode])


def encode_ir_enable(which: Literal[1, 2], enabled: bool = True, ack: bool = True, rumble: bool = False) -> bytes:
    return bytes([0x13 if which == 1 else 0x1A, (0x04 if enabled else 0) | (0x02 if ack else 0) | rumble])


def encode_status_request(rumble: bool = False) -> bytes:
    return bytes([0x15, int(rumble)])


def encode_write_memory(address: int, data: bytes, registers: bool = True, rumble: bool = False) -> bytes:
    if not 1 <= len(data) <= 16:
        raise ProtocolError(f"a memory write carries 1..16 bytes, got {len(data)}", "bad_size")
    return bytes(
        [
            0x16,
            (0x04 if registers else 0) | rumble,
            address >> 16 & 0xFF,
            address >> 8 & 0xFF,
            address & 0xFF,
            len(data),
            *data,
            *bytes(16 - len(data)),
        ]
    )


def encode_read_memory(address: int, size: int, registers: bool = False, rumble: bool = False) -> bytes:
    if not 1 <= size <= 0xFFFF:
        raise ProtocolError(f"a memory read asks for 1..65535 bytes, got {size}", "bad_size")
    return bytes(
        [
            0x17,
            (0x04 if registers else 0) | rumble,
            address >> 16 & 0xFF,
            address >> 8 & 0xFF,
            address & 0xFF,
            size >> 8,
            size & 0xFF,
        ]
    )


def encode_output(report: OutputReport) -> bytes:
    if isinstance(report, Leds):
        return encode_leds(report.leds, report.rumble)
    if isinstance(report, ReportMode):
        return encode_report_mode(report.mode, report.continuous, report.rumble)
    if isinstance(report, IrEnable):
        return encode_ir_enable(report.which, report.enabled, report.ack, report.rumble)
    if isinstance(report, StatusRequest):
        return encode_status_request(report.rumble)
    if isinstance(report, WriteMemory):
        return encode_write_memory(report.address, report.data, report.registers, report.rumble)
    return encode_read_memory(report.address, report.size, report.registers, report.rumble)


_OUT_SIZES = {0x11: 2, 0x12: 3, 0x13: 2, 0x15: 2, 0x16: 22, 0x17: 7, 0x1A: 2}


def decode_output(data: bytes | bytearray | Sequence[int]) -> OutputReport:
    """Decode an output report the host wrote (what the simulated Wiimote answers)."""
    data = bytes(data)
    if not data or data[0] not in _OUT_SIZES:
        shown = f"0x{data[0]:02x}" if data else "nothing"
        raise ProtocolError(f"unsupported Wiimote output report {shown}", "unknown_report")
    rid = data[0]
    if len(data) < _OUT_SIZES[rid]:
        raise ProtocolError(f"output report 0x{rid:02x} has {len(data)} bytes, needs {_OUT_SIZES[rid]}", "short")
    f = data[1]
    rumble = bool(f & 1)
    if rid == 0x11:
        return Leds((bool(f & 0x10), bool(f & 0x20), bool(f & 0x40), bool(f & 0x80)), rumble)
    if rid == 0x12:
        return ReportMode(data[2], bool(f & 0x04), rumble)
    if rid in (0x13, 0x1A):
        return IrEnable(1 if rid == 0x13 else 2, bool(f & 0x04), bool(f & 0x02), rumble)
    if rid == 0x15:
        return StatusRequest(rumble)
    address = data[2] << 16 | data[3] << 8 | data[4]
    if rid == 0x16:
        size = data[5]
        if not 1 <= size <= 16:
            raise ProtocolError(f"memory write size {size} is outside 1..16", "bad_size")
        return WriteMemory(address, bytes(data[6 : 6 + size]), bool(f & 0x04), rumble)
    return ReadMemory(address, data[5] << 8 | data[6], bool(f & 0x04), rumble)


def ir_init_sequence(
    ir_mode: int = IR_MODE_EXTENDED, sensitivity: tuple[bytes, bytes] = IR_SENSITIVITY_LEVEL3
) -> list[bytes]:
    """The IR camera start-up as the Linux driver's ``wiimod_ir_change`` sends it, one report per step.

    IR enable 1 and 2 (each acknowledged), 0x01 to 0xB00030, sensitivity block 1 to 0xB00000, block 2 to
    0xB0001A, the mode to 0xB00033, 0x08 to 0xB00030. Every write is acknowledged by a 0x22 report; the caller
    sets the data reporting mode afterwards.
    """
    if ir_mode not in (IR_MODE_BASIC, IR_MODE_EXTENDED, IR_MODE_FULL):
        raise ProtocolError(f"IR mode {ir_mode} is not 1 (basic), 3 (extended) or 5 (full)", "bad_mode")
    return [
        encode_ir_enable(1, True, ack=True),
        encode_ir_enable(2, True, ack=True),
        encode_write_memory(IR_REG_CONTROL, b"\x01"),
        encode_write_memory(IR_REG_SENS1, sensitivity[0]),
        encode_write_memory(IR_REG_SENS2, sensitivity[1]),
        encode_write_memory(IR_REG_MODE, bytes([ir_mode])),
        encode_write_memory(IR_REG_CONTROL, b"\x08"),
    ]
