"""One error hierarchy: every exception class hapticbridge defines derives from HapticBridgeError,
and the errors that used to live elsewhere keep their old import paths and base classes."""
from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

import hapticbridge
from hapticbridge import errors

#: not imported by the walk: running it is running the command line
_SKIP = {"hapticbridge.__main__"}


def _all_modules() -> list:
    mods, missing = [], []
    for info in pkgutil.walk_packages(hapticbridge.__path__, "hapticbridge."):
        if info.name in _SKIP:
            continue
        try:
            mods.append(importlib.import_module(info.name))
        except ModuleNotFoundError as exc:   # an optional third-party dependency not installed
            if (exc.name or "").startswith("hapticbridge"):
                raise
            missing.append((info.name, exc.name))
    return mods


def _defined_exceptions() -> dict:
    found = {}
    for mod in _all_modules():
        for _, obj in inspect.getmembers(mod, inspect.isclass):
            if (issubclass(obj, Exception) and not issubclass(obj, Warning)
                    and obj.__module__.startswith("hapticbridge")):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


def test_every_exception_class_of_the_package_derives_from_hapticbridge_error():
    found = _defined_exceptions()
    assert len(found) > 10          # the walk found the package's modules
    outside = sorted(name for name, cls in found.items() if not issubclass(cls, errors.HapticBridgeError))
    assert not outside, f"exception classes outside HapticBridgeError: {outside}"


def test_one_calibration_error():
    from hapticbridge import calibration, openhaptics
    from hapticbridge.openhaptics import hdapi
    assert calibration.CalibrationError is errors.CalibrationError
    assert hdapi.CalibrationError is errors.CalibrationError
    assert openhaptics.CalibrationError is errors.CalibrationError
    assert hdapi.CalibrationNeeded is errors.CalibrationNeeded
    # a device that needs calibrating is a calibration error and, as before, a transport error
    e = errors.CalibrationNeeded("put the stylus in the inkwell", 4)
    assert isinstance(e, errors.CalibrationError) and isinstance(e, errors.TransportError)
    assert isinstance(e, OSError) and e.status == 4 and str(e) == "put the stylus in the inkwell"


@pytest.mark.parametrize("module, name, old_base", [
    ("hapticbridge.teleop.packet", "PacketError", ValueError),
    ("hapticbridge.teleop", "PacketError", ValueError),
    ("hapticbridge.testing", "NotSimulated", RuntimeError),
    ("hapticbridge.calibration", "CalibrationError", ValueError),
])
def test_moved_errors_keep_their_old_paths_and_bases(module, name, old_base):
    cls = getattr(importlib.import_module(module), name)
    assert cls is getattr(errors, name)
    assert issubclass(cls, errors.HapticBridgeError) and issubclass(cls, old_base)


def test_packet_error_keeps_its_reason():
    from hapticbridge.teleop.packet import PacketCodec, PacketError
    codec = PacketCodec(b"k" * 32)
    with pytest.raises(ValueError) as ei:        # an old `except ValueError` still catches it
        codec.decode(b"\x00" * 3)
    assert isinstance(ei.value, PacketError) and ei.value.reason

