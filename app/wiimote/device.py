"""The Wiimote driver: find/open over hidapi, initialise the IR camera, read in its own thread, retry.

:class:`WiimoteReader` owns one thread. It opens a transport (hidapi, or :class:`app.wiimote.simulated.SimulatedHid`
through the same three calls ``write``/``read``/``close``), reads the accelerometer calibration block
(EEPROM 0x0016, backup 0x0020), sets LED 1, runs the IR camera initialisation exactly as Linux
``wiimod_ir_change`` does (each step acknowledged), selects data reporting mode 0x33 (buttons + accelerometer +
extended IR, continuous), then reads reports at the device's rate (~100 Hz) and calls ``on_report(t_ns, report)``
in the reader thread. A status report (0x20) makes the Wiimote stop streaming until the host re-sends the
reporting mode, so the reader does that. Read/write failures and silence (no report for ``silence_s``) count
as a disconnect: it is reported through ``on_state`` and the reader re-opens after ``retry_s``.

The single hand-off into asyncio is in :class:`app.wiimote.stream.WiimotePoseStream`.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from app.errors import DeviceError, ProtocolError
from app.wiimote import reports as rp

__all__ = ["PRODUCT_IDS", "VENDOR_ID", "HidTransport", "WiimoteInfo", "WiimoteReader", "hid_opener", "list_wiimotes"]

log = logging.getLogger("telecath.wiimote")
VENDOR_ID = 0x057E
PRODUCT_IDS = (0x0306, 0x0330)  # RVL-CNT-01, RVL-CNT-01-TR (MotionPlus inside)
UDEV_HINT = (
    'add a udev rule (docs/wiimote.md): KERNEL=="hidraw*", ATTRS{idVendor}=="057e", MODE="0660", '
    'TAG+="uaccess" and re-plug, or unbind the hid-wiimote kernel driver'
)


class HidTransport(Protocol):
    """The part of hidapi the driver uses; reports are bytes with the report id first."""

    def write(self, data: bytes) -> int: ...

    def read(self, max_len: int, timeout_ms: int) -> bytes: ...

    def close(self) -> None: ...


@dataclass(frozen=True, slots=True)
class WiimoteInfo:
    path: bytes
    product_id: int
    product: str
    serial: str


def list_wiimotes() -> list[WiimoteInfo]:
    """Wiimotes hidapi can see (empty when none; hidapi itself missing is a :class:`DeviceError`)."""
    try:
        import hid
    except ImportError as exc:  # pragma: no cover - hidapi is a dependency
        raise DeviceError("the hidapi package is not installed: pip install hidapi") from exc
    out = []
    for pid in PRODUCT_IDS:
        for d in hid.enumerate(VENDOR_ID, pid):
            out.append(
                WiimoteInfo(d.get("path", b""), pid, d.get("product_string") or "", d.get("serial_number") or "")
            )
    return out


class _Hidapi:
    def __init__(self, dev: object) -> None:
        self._dev = dev

    def write(self, data: bytes) -> int:
        n = self._dev.write(list(data))  # type: ignore[attr-defined]
        if n < 0:
            raise OSError("hidapi write failed (Wiimote gone?)")
        return int(n)

    def read(self, max_len: int, timeout_ms: int) -> bytes:
        return bytes(self._dev.read(max_len, timeout_ms))  # type: ignore[attr-defined]

    def close(self) -> None:
        self._dev.close()  # type: ignore[attr-defined]


def hid_opener(path: bytes | None = None) -> Callable[[], HidTransport]:
    """A function that opens the Wiimote at ``path`` (default: the first found), raising :class:`DeviceError`."""

    def open_() -> HidTransport:
        import hid

        target = path
        if target is None:
            found = list_wiimotes()
            if not found:
                raise DeviceError(
                    "no Wiimote found (vendor 0x057e, product 0x0306/0x0330): pair it over Bluetooth first "
                    "(press 1+2 or the red SYNC button; see docs/wiimote.md), or use --sim"
                )
            target = found[0].path
        dev = hid.device()
        try:
            dev.open_path(target)
        except OSError as exc:
            if getattr(exc, "errno", None) in (errno.EACCES, errno.EPERM) or "open failed" in str(exc):
                raise DeviceError(f"cannot open Wiimote {target!r}: permission denied? {UDEV_HINT}") from exc
            raise DeviceError(f"cannot open Wiimote {target!r}: {exc}") from exc
        return _Hidapi(dev)

    return open_


def _is_ack_of(rid: int) -> Callable[[rp.InputReport], bool]:
    return lambda r: isinstance(r, rp.Ack) and r.acked_id == rid


class WiimoteReader:
    """Reader thread for one Wiimote. See the module docstring.

    ``on_report(t_ns, report)`` and ``on_state(state, detail)`` run in the reader thread; state is one of
    "connecting", "connected", "disconnected", "error". ``clock`` stamps reports (monotonic ns).
    """

    def __init__(
        self,
        opener: Callable[[], HidTransport],
        *,
        ir_mode: int = rp.IR_MODE_EXTENDED,
        report_mode: int = 0x33,
        retry_s: float = 1.0,
        silence_s: float = 2.0,
        ack_timeout_s: float = 1.0,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._opener = opener
        self.ir_mode = ir_mode
        self.report_mode = report_mode
        self.retry_s = retry_s
        self.silence_s = silence_s
        self.ack_timeout_s = ack_timeout_s
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.calibration: rp.AccelCalibration | None = None
        self.state = "idle"
        self.reports = 0
        self.bad_reports = 0
        self.connects = 0

    # --- lifecycle ------------------------------------------------------------------------------------------
    def start(
        self, on_report: Callable[[int, rp.InputReport], None], on_state: Callable[[str, str], None] | None = None
    ) -> None:
        if self._thread is not None:
            raise DeviceError("this WiimoteReader is already running; stop() it first")
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, args=(on_report, on_state), name="wiimote-reader", daemon=True
        )
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None:
            t.join(timeout_s)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # --- the thread -----------------------------------------------------------------------------------------
    def _set_state(self, on_state: Callable[[str, str], None] | None, state: str, detail: str) -> None:
        self.state = state
        log.info("state %s: %s", state, detail)
        if on_state is not None:
            on_state(state, detail)

    def _run(
        self, on_report: Callable[[int, rp.InputReport], None], on_state: Callable[[str, str], None] | None
    ) -> None:
        while not self._stop.is_set():
            self._set_state(on_state, "connecting", "opening the Wiimote")
            try:
                dev = self._opener()
            except DeviceError as exc:
                self._set_state(on_state, "error", f"{exc}; retrying in {self.retry_s:g} s")
                self._stop.wait(self.retry_s)
                continue
            try:
                self.initialise(dev, on_report)
                self.connects += 1
                self._set_state(on_state, "connected", f"IR mode {self.ir_mode}, report 0x{self.report_mode:02x}")
                self._stream(dev, on_report)
            except (OSError, DeviceError, ValueError) as exc:
                if not self._stop.is_set():
                    self._set_state(on_state, "disconnected", f"{exc}; retrying in {self.retry_s:g} s")
                    self._stop.wait(self.retry_s)
            finally:
                with contextlib.suppress(OSError):
                    dev.close()

    def _read(self, dev: HidTransport, timeout_ms: int) -> rp.InputReport | None:
        data = dev.read(22, timeout_ms)
        if not data:
            return None
        try:
            return rp.decode_input(data)
        except ProtocolError as exc:
            self.bad_reports += 1
            log.warning("dropped a bad report %s: %s", data.hex(" "), exc)
            return None

    def _await(
        self,
        dev: HidTransport,
        want: Callable[[rp.InputReport], bool],
        what: str,
        on_report: Callable[[int, rp.InputReport], None],
    ) -> rp.InputReport:
        deadline = time.monotonic() + self.ack_timeout_s
        while time.monotonic() < deadline and not self._stop.is_set():
            rep = self._read(dev, 50)
            if rep is None:
                continue
            if want(rep):
                return rep
            if isinstance(rep, rp.DataReport):
                on_report(self._clock(), rep)
        raise DeviceError(f"the Wiimote did not answer {what} within {self.ack_timeout_s:g} s")

    def initialise(self, dev: HidTransport, on_report: Callable[[int, rp.InputReport], None]) -> None:
        """LED 1, calibration read, IR camera init (Linux order, acknowledged), reporting mode."""
        dev.write(rp.encode_leds((True, False, False, False)))
        self.calibration = None
        for addr in (rp.ACCEL_CAL_ADDRESS, 0x0020):
            dev.write(rp.encode_read_memory(addr, 10))
            rep = self._await(dev, lambda r: isinstance(r, rp.ReadReply), "the calibration read", on_report)
            assert isinstance(rep, rp.ReadReply)
            try:
                if rep.error == 0:
                    self.calibration = rp.AccelCalibration.from_bytes(rep.data)
                    break
            except ProtocolError as exc:
                log.warning("calibration block at 0x%04x: %s", addr, exc)
        for out in rp.ir_init_sequence(self.ir_mode):
            dev.write(out)
            rid = out[0]
            rep = self._await(dev, _is_ack_of(rid), f"IR init step 0x{rid:02x}", on_report)
            assert isinstance(rep, rp.Ack)
            if rep.error:
                raise DeviceError(f"IR init step 0x{rid:02x} failed with error {rep.error}")
        dev.write(rp.encode_report_mode(self.report_mode, continuous=True))

    def _stream(self, dev: HidTransport, on_report: Callable[[int, rp.InputReport], None]) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            rep = self._read(dev, 100)
            now = time.monotonic()
            if rep is None:
                if now - last > self.silence_s:
                    raise DeviceError(f"no report for {self.silence_s:g} s")
                continue
            last = now
            if isinstance(rep, rp.StatusReport):
                dev.write(rp.encode_report_mode(self.report_mode, continuous=True))
            self.reports += 1
            on_report(self._clock(), rep)
