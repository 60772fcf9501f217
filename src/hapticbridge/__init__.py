"""hapticbridge: a Python bridge to the OMNI PHANToM (Geomagic Touch).

    import hapticbridge as hb
    with hb.open("mock://") as dev:        # the simulated OMNI
        dev.run(1.0)                       # one second of device time
        print(dev.measured_cp())           # tip position, metres, base frame

SI units in the base frame everywhere (see the README, "Units and frames").
"""
from __future__ import annotations

from .errors import (CommandError, DeviceLost, FaultError, HapticBridgeError, RecordingError,
                     TransportError, UnreachableError, URLError)
from .model import OMNI, TOUCH, DeviceModel
from .types import DeviceInfo, DeviceState

__version__ = "0.1.0"

__all__ = ["open", "emulate", "DeviceModel", "OMNI", "TOUCH", "DeviceState", "DeviceInfo",
           "HapticBridgeError", "UnreachableError", "URLError", "TransportError",
           "DeviceLost", "FaultError", "CommandError", "RecordingError", "__version__"]


def open(url: str = "mock://", **options):
    """Open a device by URL and return a ``Device`` (a context manager).

    ``mock://`` is the simulated OMNI; see the README for every scheme and option.
    """
    from .device import open_device
    return open_device(url, **options)


def emulate(url: str, **options):
    """Serve a simulated OMNI behind the firmware protocol on ``url`` (context manager)."""
    from .sim.emulator import emulate as _emulate
    return _emulate(url, **options)
