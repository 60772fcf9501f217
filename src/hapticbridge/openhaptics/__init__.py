"""OpenHaptics (the vendor's HD API) for hapticbridge.

- :mod:`.hdapi`: the ctypes binding (constants, types, prototypes, library
  lookup, error draining into :class:`HDError`).
- :mod:`.standin`: a stand-in libHD in C with test hooks, for CI.
- The transport itself is ``hapticbridge.transports.openhaptics``
  (URL ``openhaptics:<device name>?lib=<path to libHD>``).
"""
from .hdapi import (CalibrationError, CalibrationNeeded, HDDeviceError, HDError, HDLibrary, HDLicenseError,
                    HDSafetyError, HDUsageError, LibraryNotFoundError, error_name, load_library)

__all__ = ["HDError", "HDUsageError", "HDSafetyError", "HDDeviceError", "HDLicenseError",
           "LibraryNotFoundError", "CalibrationError", "CalibrationNeeded", "HDLibrary", "load_library", "error_name"]
