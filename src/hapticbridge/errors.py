"""The exceptions hapticbridge raises. All derive from HapticBridgeError.

Most keep a built-in base too, so that ``except ValueError`` / ``OSError`` /
``RuntimeError`` still catches them. A few that belong to one part live beside
it and derive from these: ``protocol``'s frame errors, the OpenHaptics library's
``HDError`` family, ``teleop.link.TeleopSecurityError``. tests/test_errors.py
checks that every exception class of the package is a HapticBridgeError.
"""
from __future__ import annotations

__all__ = [
    "HapticBridgeError",
    "UnreachableError",
    "URLError",
    "TransportError",
    "DeviceLost",
    "DeviceFault",
    "FaultError",
    "CommandError",
    "RecordingError",
    "CalibrationError",
    "CalibrationNeeded",
    "PacketError",
    "NotSimulated",
    "NotLocal",
]


class HapticBridgeError(Exception):
    """Base class of every hapticbridge error."""


class UnreachableError(HapticBridgeError, ValueError):
    """A Cartesian target lies outside the device's reachable set."""


class URLError(HapticBridgeError, ValueError):
    """A device URL is malformed or names an unknown scheme."""


class TransportError(HapticBridgeError, OSError):
    """A transport failed to open, read or write."""


class DeviceLost(TransportError):
    """The device vanished or went silent (unplugged, link timeout)."""


class DeviceFault(TransportError):
    """The device's firmware reported a fault of its own (FAULT message or STATUS_FAULT):
    overcurrent, overtemperature, encoder… ``code`` and ``detail`` are the FAULT's
    (0 when only the status bit told)."""

    def __init__(self, message: str, code: int = 0, detail: int = 0) -> None:
        super().__init__(message)
        self.code = code
        self.detail = detail


class FaultError(HapticBridgeError, RuntimeError):
    """A command was refused because the device is in a latched fault."""


class CommandError(HapticBridgeError, ValueError):
    """A command is malformed: NaN/inf, wrong shape, unknown mode."""


class RecordingError(HapticBridgeError):
    """A recording could not be written or read (disk full, corrupt file…)."""


class CalibrationError(HapticBridgeError, ValueError):
    """A calibration file or parameter set is malformed (the message names the file and key),
    or the device itself needs calibrating (``CalibrationNeeded``)."""


class CalibrationNeeded(CalibrationError, TransportError):
    """The device needs calibrating before it can be used (e.g. the inkwell);
    ``status`` is the vendor's calibration status code (0 when unknown)."""

    def __init__(self, message: str, status: int = 0) -> None:
        self.status = int(status)
        super().__init__(message)


class PacketError(HapticBridgeError, ValueError):
    """A datagram is not a valid teleop packet; ``reason`` is the drop counter's name."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class NotSimulated(HapticBridgeError, RuntimeError):
    """A scripting call (hand, buttons, virtual time) on a device that is not simulated."""


class NotLocal(HapticBridgeError, RuntimeError):
    """A call that only the process owning the device can make (``on_tick``, ``serve``) on a
    device opened over the network (``hb.open("zenoh:...")``); the message says what to do."""
