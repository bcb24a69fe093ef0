"""The one exception hierarchy of telecath.

    TelecathError
    ├── ProtocolError        a message on the wire is malformed or not allowed
    ├── ConfigError          a setting, CLI flag or environment variable is wrong
    ├── CalibrationError     a calibration file or calibration data is unusable
    ├── PhantomError         a phantom (vessel tree / mesh) file is unusable
    ├── DeviceError          a camera, HID device or other hardware is missing or failed
    ├── TrackingError        a vision stage got input it cannot work on
    ├── InputFileError       an input file or folder (video, images, JSON lines) is unreadable
    └── SafetyError          a command was refused by a safety rule

Messages say what was wrong and what to do. Adapters catch these at the boundary, answer or log, and keep
serving; the cores raise them with ``raise ... from exc``.
"""

from __future__ import annotations

__all__ = [
    "CalibrationError",
    "ConfigError",
    "DeviceError",
    "InputFileError",
    "PhantomError",
    "ProtocolError",
    "SafetyError",
    "TelecathError",
    "TrackingError",
]


class TelecathError(Exception):
    """Base of every error telecath raises on purpose."""


class ProtocolError(TelecathError):
    """A message is malformed, of an unknown type or version, or carries out-of-range values.

    ``code`` is a short machine-readable tag sent back in the error message (see docs/protocol.md).
    """

    def __init__(self, message: str, code: str = "malformed") -> None:
        super().__init__(message)
        self.code = code


class ConfigError(TelecathError):
    """A setting is wrong; the message names the flag or variable and the accepted values."""


class CalibrationError(TelecathError):
    """A calibration file or calibration input is missing, corrupt or inconsistent."""


class PhantomError(TelecathError):
    """A phantom description (centerlines + radii, or a mesh) is unusable."""


class DeviceError(TelecathError):
    """A device (camera, Wiimote, manipulator) is missing, not permitted, or failed."""


class TrackingError(TelecathError):
    """A vision stage received input it cannot process (wrong size, wrong type)."""


class InputFileError(TelecathError):
    """An input file or folder cannot be read or parsed."""


class SafetyError(TelecathError):
    """A command was refused by a safety rule (limits, dead-man, watchdog, not armed).

    ``code`` is the error code sent back in an ErrorMsg; subclasses refine it."""

    code = "refused"
