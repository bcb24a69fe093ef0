"""The hidapi driver against a scripted fake HID device: init sequence, bad reports, status, disconnect/retry."""

from __future__ import annotations

import threading

import pytest

from app.errors import DeviceError
from app.wiimote import reports as rp
from app.wiimote.device import WiimoteReader
from app.wiimote.simulated import SIM_CALIBRATION


class ScriptedHid:
    """A fake Wiimote on the hidapi calls: acknowledges like the device, serves the calibration block, then plays
    ``script`` once streaming was switched on, then fails like a device that went out of range."""

    def __init__(self, script: list[bytes], fail_at_end: bool = True) -> None:
        self.script = list(script)
        self.fail_at_end = fail_at_end
        self.writes: list[bytes] = []
        self.pending: list[bytes] = []
        self.streaming = False
        self.closed = False
        self._cv = threading.Condition()

    def write(self, data: bytes) -> int:
        self.writes.append(bytes(data))
        out = rp.decode_output(data)
        with self._cv:
            if isinstance(out, rp.WriteMemory):
                self.pending.append(rp.encode_ack(0x16))
            elif isinstance(out, rp.IrEnable) and out.ack:
                self.pending.append(rp.encode_ack(out.report_id))
            elif isinstance(out, rp.ReadMemory):
                self.pending.append(rp.encode_read_reply(out.address, SIM_CALIBRATION))
            elif isinstance(out, rp.ReportMode):
                self.streaming = True
            self._cv.notify_all()
        return len(data)

    def read(self, max_len: int, timeout_ms: int) -> bytes:
        with self._cv:
            if self.pending:
                return self.pending.pop(0)
            if self.streaming and self.script:
                return self.script.pop(0)
            if self.streaming and self.fail_at_end:
                raise OSError("read error: device disconnected")
            self._cv.wait(timeout_ms / 1000)
            return b""

    def close(self) -> None:
        self.closed = True


def _data(buttons: tuple[str, ...] = (), x: int = 100) -> bytes:
    return rp.encode_data(0x33, buttons, rp.Accel(531, 520, 638), [rp.IRPoint(x, 200, 3), None, None, None])


def _collect():
    got: list[rp.InputReport] = []
    states: list[str] = []
    return got, states, (lambda t, r: got.append(r)), (lambda s, d: states.append(s))


def test_initialisation_sequence_is_the_linux_one_then_mode_0x33(wait):
    fake = ScriptedHid([_data(("a",)), bytes([0x99, 0, 0]), b"\x33\x00", _data(("b",))], fail_at_end=False)
    reader = WiimoteReader(lambda: fake, retry_s=0.01)
    got, states, on_report, on_state = _collect()
    reader.start(on_report, on_state)
    try:
        wait(lambda: len(got) >= 2, 5, "two good data reports")
    finally:
        reader.stop()
    assert fake.writes[0] == rp.encode_leds((True, False, False, False))
    assert fake.writes[1] == rp.encode_read_memory(0x0016, 10)
    assert fake.writes[2:9] == rp.ir_init_sequence(rp.IR_MODE_EXTENDED)
    assert fake.writes[9] == bytes([0x12, 0x04, 0x33])
    assert reader.calibration == rp.AccelCalibration.from_bytes(SIM_CALIBRATION)
    # the unknown (0x99) and the short (0x33 00) report were dropped with a count; the stream went on
    assert [r.buttons for r in got] == [{"a"}, {"b"}]
    assert reader.bad_reports == 2
    assert "connected" in states and fake.closed


def test_status_report_makes_the_driver_re_send_the_reporting_mode(wait):
    fake = ScriptedHid([rp.encode_status(), _data()], fail_at_end=False)
    reader = WiimoteReader(lambda: fake, retry_s=0.01)
    got, _, on_report, _ = _collect()
    reader.start(on_report)
    try:
        wait(lambda: any(isinstance(r, rp.DataReport) for r in got), 5, "a data report after the status")
    finally:
        reader.stop()
    assert fake.writes.count(bytes([0x12, 0x04, 0x33])) == 2


def test_disconnect_is_reported_and_the_reader_reopens(wait):
    fakes = [ScriptedHid([_data(x=10)] * 3), ScriptedHid([_data(x=20)] * 3, fail_at_end=False)]
    opened: list[ScriptedHid] = []

    def opener() -> ScriptedHid:
        if not fakes:
            raise DeviceError("no Wiimote found")
        opened.append(fakes.pop(0))
        return opened[-1]

    reader = WiimoteReader(opener, retry_s=0.01)
    got, states, on_report, on_state = _collect()
    reader.start(on_report, on_state)
    try:
        wait(lambda: len(got) >= 6, 5, "reports from both connections")
    finally:
        reader.stop()
    assert [r.ir_points[0].x for r in got[:6]] == [10, 10, 10, 20, 20, 20]  # type: ignore[union-attr]
    assert states.count("connected") == 2 and "disconnected" in states
    assert opened[0].closed and reader.connects == 2


def test_no_device_is_a_clear_error_and_retried(wait):
    calls = []

    def opener():
        calls.append(1)
        if len(calls) < 3:
            raise DeviceError("no Wiimote found (vendor 0x057e): pair it first")
        return ScriptedHid([_data()], fail_at_end=False)

    reader = WiimoteReader(opener, retry_s=0.01)
    got, states, on_report, on_state = _collect()
    reader.start(on_report, on_state)
    try:
        wait(lambda: got, 5, "a report after two failed opens")
    finally:
        reader.stop()
    assert states[:4] == ["connecting", "error", "connecting", "error"]
    with pytest.raises(DeviceError, match="already running"):
        reader.start(on_report)
        reader.start(on_report)
    reader.stop()


def test_hid_opener_without_a_wiimote_says_what_to_do():
    from app.wiimote.device import hid_opener, list_wiimotes

    if list_wiimotes():
        pytest.skip("a real Wiimote is attached")
    with pytest.raises(DeviceError, match="pair it over Bluetooth"):
        hid_opener()()
