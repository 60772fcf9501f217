"""hapticbridge: a Python bridge to the OMNI PHANToM (Geomagic Touch).

    import hapticbridge as hb
    with hb.open("mock://") as dev:        # the simulated OMNI
        dev.run(1.0)                       # one second of device time
        print(dev.measured_cp())           # tip position, metres, base frame

SI units in the base frame everywhere (see the README, "Units and frames").
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, NoReturn, Optional, Union, overload

from .errors import (CommandError, DeviceLost, FaultError, HapticBridgeError, NotLocal, RecordingError,
                     TransportError, UnreachableError, URLError)
from .model import OMNI, TOUCH, DeviceModel
from .types import DeviceInfo, DeviceState, Limits

if TYPE_CHECKING:
    import os

    from .calibration import Calibration
    from .device import Device
    from .interface import DeviceInterface
    from .process_device import ProcessDevice
    from .view import ServoView, TickView

__version__ = "0.1.0"

__all__ = ["open", "emulate", "Device", "DeviceInterface", "ServoView", "TickView",
           "DeviceModel", "OMNI", "TOUCH", "DeviceState", "DeviceInfo", "Limits",
           "HapticBridgeError", "UnreachableError", "URLError", "TransportError",
           "DeviceLost", "FaultError", "CommandError", "RecordingError", "NotLocal", "__version__"]

# imported when first used (``hb.Device``), so that ``import hapticbridge`` stays light
_LAZY = {"Device": ".device", "DeviceInterface": ".interface", "ServoView": ".view",
         "TickView": ".view"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'hapticbridge' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


_Calibration = Union["Calibration", str, "os.PathLike[str]", None]


@overload
def open(url: str = ..., *, model: Optional[DeviceModel] = ..., calibration: _Calibration = ...,
         rate_hz: Optional[float] = ..., estimator: str = ..., rt: bool = ..., cpu: Optional[int] = ...,
         process: Literal[False] = ..., max_force: Optional[float] = ...,
         start_timeout: None = ...) -> "Device": ...
@overload
def open(url: str = ..., *, model: Optional[DeviceModel] = ..., calibration: _Calibration = ...,
         rate_hz: Optional[float] = ..., estimator: str = ..., rt: bool = ..., cpu: Optional[int] = ...,
         process: Literal[True], max_force: Optional[float] = ...,
         start_timeout: Optional[float] = ...) -> "ProcessDevice": ...
@overload
def open(url: str = ..., *, model: Optional[DeviceModel] = ..., calibration: _Calibration = ...,
         rate_hz: Optional[float] = ..., estimator: str = ..., rt: bool = ..., cpu: Optional[int] = ...,
         process: bool = ..., max_force: Optional[float] = ...,
         start_timeout: Optional[float] = ...) -> "DeviceInterface": ...


def open(url: str = "mock://", *, model: Optional[DeviceModel] = None,
         calibration: _Calibration = None, rate_hz: Optional[float] = None,
         estimator: str = "steady", rt: bool = False, cpu: Optional[int] = None,
         process: bool = False, max_force: Optional[float] = None,
         start_timeout: Optional[float] = None, **unknown: NoReturn) -> "DeviceInterface":
    """Open a device by URL and return a ``Device`` (a context manager; with
    ``process=True`` a ProcessDevice, the same DeviceInterface).

    ``mock://`` is the simulated OMNI; ``zenoh:/omni?connect=tcp/HOST:PORT`` a device served by
    another process (``hapticbridge serve``); see the README for every scheme and option,
    and ``hapticbridge.device.open_device`` for the keywords (an unknown one is a CommandError).
    """
    from .device import open_device
    return open_device(url, model=model, calibration=calibration, rate_hz=rate_hz,
                       estimator=estimator, rt=rt, cpu=cpu, process=process, max_force=max_force,
                       start_timeout=start_timeout, **unknown)


def emulate(url: str, **options):
    """Serve a simulated OMNI behind the firmware protocol on ``url`` (context manager)."""
    from .sim.emulator import emulate as _emulate
    return _emulate(url, **options)
