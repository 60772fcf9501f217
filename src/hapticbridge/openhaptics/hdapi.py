"""ctypes binding of the OpenHaptics HD API subset hapticbridge uses.

Constants and types are exactly the vendor's (HD/hdDefines.h, header version
3.00.66). Every function has ``argtypes`` and ``restype`` declared, so that
64-bit scheduler handles are not truncated and bad arguments fail in Python.
cdecl (``CDLL``/``CFUNCTYPE``) everywhere except 32-bit Windows, where the
vendor uses __stdcall (``WinDLL``/``WINFUNCTYPE``).

Errors: :meth:`HDLibrary.check` drains ``hdGetError()`` and raises
:class:`HDError` (or a subclass picked by the error's group) carrying the HD
error name, code and internal code. Library lookup: an explicit path, then
``$HAPTICBRIDGE_LIBHD``, then the platform's usual names (:func:`load_library`).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import struct
import sys
import threading
from ctypes import (POINTER, Structure, c_char_p, c_double, c_float, c_int, c_long,
                    c_ubyte, c_uint, c_ulong, c_ushort, c_void_p)
from typing import Any, Callable, Optional, Sequence

from ..errors import CalibrationError, CalibrationNeeded, DeviceLost, TransportError

__all__ = [
    "HDError", "HDUsageError", "HDSafetyError", "HDDeviceError", "HDLicenseError",
    "LibraryNotFoundError", "CalibrationError", "CalibrationNeeded", "HDErrorInfo", "HDLibrary", "CALLBACK",
    "load_library", "error_name", "error_class", "library_candidates", "ENV_VAR",
]

ENV_VAR = "HAPTICBRIDGE_LIBHD"

# ---- types ------------------------------------------------------------------
HHD = c_uint
HDenum = c_uint
HDerror = c_uint
HDboolean = c_ubyte
HDint = c_int
HDlong = c_long
HDulong = c_ulong
HDSchedulerHandle = c_ulong
HDushort = c_ushort
HDfloat = c_float
HDdouble = c_double
HDstring = c_char_p
HDCallbackCode = c_uint


class HDErrorInfo(Structure):
    """``struct { HDerror errorCode; int internalErrorCode; HHD hHD; }``, returned by value."""

    _fields_ = [("errorCode", HDerror), ("internalErrorCode", c_int), ("hHD", HHD)]


# sys.platform tested in the condition itself, so that type checkers skip the other branch
if sys.platform == "win32" and struct.calcsize("P") == 4:  # pragma: no cover - 32-bit Windows only
    IS_WIN32_STDCALL = True
    _FUNCTYPE = ctypes.WINFUNCTYPE
    _DLL: type[ctypes.CDLL] = ctypes.WinDLL
else:
    IS_WIN32_STDCALL = False
    _FUNCTYPE = ctypes.CFUNCTYPE
    _DLL = ctypes.CDLL

#: ``HDCallbackCode HDCALLBACK cb(void *pUserData)``
CALLBACK = _FUNCTYPE(HDCallbackCode, c_void_p)

# ---- constants ----------------------------------------------------------------
HD_DEFAULT_DEVICE = None
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_WAIT_CHECK_STATUS = 0
HD_WAIT_INFINITE = 1
HD_MAX_SCHEDULER_PRIORITY = 0xFFFF
HD_MIN_SCHEDULER_PRIORITY = 0
HD_DEFAULT_SCHEDULER_PRIORITY = (HD_MAX_SCHEDULER_PRIORITY + HD_MIN_SCHEDULER_PRIORITY) // 2

HD_SUCCESS = 0x0000
HD_INVALID_ENUM = 0x0100
HD_INVALID_VALUE = 0x0101
HD_INVALID_OPERATION = 0x0102
HD_INVALID_INPUT_TYPE = 0x0103
HD_BAD_HANDLE = 0x0104
HD_WARM_MOTORS = 0x0200
HD_EXCEEDED_MAX_FORCE = 0x0201
HD_EXCEEDED_MAX_FORCE_IMPULSE = 0x0202
HD_EXCEEDED_MAX_VELOCITY = 0x0203
HD_FORCE_ERROR = 0x0204
HD_DEVICE_FAULT = 0x0300
HD_DEVICE_ALREADY_INITIATED = 0x0301
HD_COMM_ERROR = 0x0302
HD_COMM_CONFIG_ERROR = 0x0303
HD_TIMER_ERROR = 0x0304
HD_ILLEGAL_BEGIN = 0x0400
HD_ILLEGAL_END = 0x0401
HD_FRAME_ERROR = 0x0402
HD_INVALID_PRIORITY = 0x0500
HD_SCHEDULER_FULL = 0x0501
HD_INVALID_LICENSE = 0x0600

HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_SAFETY_SWITCH = 0x2001
HD_CURRENT_INKWELL_SWITCH = 0x2002
HD_CURRENT_ENCODER_VALUES = 0x2010
HD_CURRENT_POSITION = 0x2050
HD_CURRENT_VELOCITY = 0x2051
HD_CURRENT_TRANSFORM = 0x2052
HD_CURRENT_ANGULAR_VELOCITY = 0x2053
HD_CURRENT_JACOBIAN = 0x2054
HD_CURRENT_JOINT_ANGLES = 0x2100
HD_CURRENT_GIMBAL_ANGLES = 0x2150
HD_LAST_BUTTONS = 0x2200
HD_LAST_SAFETY_SWITCH = 0x2201
HD_LAST_INKWELL_SWITCH = 0x2202
HD_LAST_ENCODER_VALUES = 0x2210
HD_LAST_POSITION = 0x2250
HD_LAST_VELOCITY = 0x2251
HD_LAST_TRANSFORM = 0x2252
HD_LAST_ANGULAR_VELOCITY = 0x2253
HD_LAST_JACOBIAN = 0x2254
HD_LAST_JOINT_ANGLES = 0x2300
HD_LAST_GIMBAL_ANGLES = 0x2350
HD_VERSION = 0x2500
HD_DEVICE_MODEL_TYPE = 0x2501
HD_DEVICE_DRIVER_VERSION = 0x2502
HD_DEVICE_VENDOR = 0x2503
HD_DEVICE_SERIAL_NUMBER = 0x2504
HD_DEVICE_FIRMWARE_VERSION = 0x2505
HD_MAX_WORKSPACE_DIMENSIONS = 0x2550
HD_USABLE_WORKSPACE_DIMENSIONS = 0x2551
HD_TABLETOP_OFFSET = 0x2552
HD_INPUT_DOF = 0x2553
HD_OUTPUT_DOF = 0x2554
HD_CALIBRATION_STYLE = 0x2555
HD_UPDATE_RATE = 0x2600
HD_INSTANTANEOUS_UPDATE_RATE = 0x2601
HD_NOMINAL_MAX_STIFFNESS = 0x2602
HD_NOMINAL_MAX_FORCE = 0x2603
HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2604
HD_MOTOR_TEMPERATURE = 0x2605
HD_SOFTWARE_VELOCITY_LIMIT = 0x2606
HD_SOFTWARE_FORCE_IMPULSE_LIMIT = 0x2607
HD_FORCE_RAMPING_RATE = 0x2608
HD_NOMINAL_MAX_DAMPING = 0x2609
HD_NOMINAL_MAX_TORQUE_STIFFNESS = 0x2620
HD_NOMINAL_MAX_TORQUE_DAMPING = 0x2621
HD_NOMINAL_MAX_TORQUE_FORCE = 0x2622
HD_NOMINAL_MAX_TORQUE_CONTINUOUS_FORCE = 0x2623

HD_CURRENT_FORCE = 0x2700
HD_CURRENT_TORQUE = 0x2701
HD_JOINT_ANGLE_REFERENCES = 0x2702
HD_CURRENT_JOINT_TORQUE = 0x2703
HD_CURRENT_GIMBAL_TORQUE = 0x2704
HD_CURRENT_MOTOR_DAC_VALUES = 0x2750
HD_LAST_FORCE = 0x2800
HD_LAST_TORQUE = 0x2801
HD_LAST_JOINT_TORQUE = 0x2803
HD_LAST_GIMBAL_TORQUE = 0x2804
HD_LAST_MOTOR_DAC_VALUES = 0x2850
HD_USER_STATUS_LIGHT = 0x2900

HD_FORCE_OUTPUT = 0x4000
HD_MAX_FORCE_CLAMPING = 0x4001
HD_FORCE_RAMPING = 0x4002
HD_SOFTWARE_FORCE_LIMIT = 0x4003
HD_ONE_FRAME_LIMIT = 0x4004

HD_CALIBRATION_OK = 0x5000
HD_CALIBRATION_NEEDS_UPDATE = 0x5001
HD_CALIBRATION_NEEDS_MANUAL_INPUT = 0x5002
HD_CALIBRATION_ENCODER_RESET = 1
HD_CALIBRATION_AUTO = 2
HD_CALIBRATION_INKWELL = 4

HD_DEVICE_BUTTON_1 = 1
HD_DEVICE_BUTTON_2 = 2
HD_DEVICE_BUTTON_3 = 4
HD_DEVICE_BUTTON_4 = 8

_ERROR_CODES = {
    "HD_SUCCESS": HD_SUCCESS, "HD_INVALID_ENUM": HD_INVALID_ENUM,
    "HD_INVALID_VALUE": HD_INVALID_VALUE, "HD_INVALID_OPERATION": HD_INVALID_OPERATION,
    "HD_INVALID_INPUT_TYPE": HD_INVALID_INPUT_TYPE, "HD_BAD_HANDLE": HD_BAD_HANDLE,
    "HD_WARM_MOTORS": HD_WARM_MOTORS, "HD_EXCEEDED_MAX_FORCE": HD_EXCEEDED_MAX_FORCE,
    "HD_EXCEEDED_MAX_FORCE_IMPULSE": HD_EXCEEDED_MAX_FORCE_IMPULSE,
    "HD_EXCEEDED_MAX_VELOCITY": HD_EXCEEDED_MAX_VELOCITY, "HD_FORCE_ERROR": HD_FORCE_ERROR,
    "HD_DEVICE_FAULT": HD_DEVICE_FAULT, "HD_DEVICE_ALREADY_INITIATED": HD_DEVICE_ALREADY_INITIATED,
    "HD_COMM_ERROR": HD_COMM_ERROR, "HD_COMM_CONFIG_ERROR": HD_COMM_CONFIG_ERROR,
    "HD_TIMER_ERROR": HD_TIMER_ERROR, "HD_ILLEGAL_BEGIN": HD_ILLEGAL_BEGIN,
    "HD_ILLEGAL_END": HD_ILLEGAL_END, "HD_FRAME_ERROR": HD_FRAME_ERROR,
    "HD_INVALID_PRIORITY": HD_INVALID_PRIORITY, "HD_SCHEDULER_FULL": HD_SCHEDULER_FULL,
    "HD_INVALID_LICENSE": HD_INVALID_LICENSE,
}
#: HDerror code → its name in the vendor headers
ERROR_NAMES = {code: name for name, code in _ERROR_CODES.items()}

CALIBRATION_NAMES = {HD_CALIBRATION_OK: "HD_CALIBRATION_OK",
                     HD_CALIBRATION_NEEDS_UPDATE: "HD_CALIBRATION_NEEDS_UPDATE",
                     HD_CALIBRATION_NEEDS_MANUAL_INPUT: "HD_CALIBRATION_NEEDS_MANUAL_INPUT"}


def error_name(code: int) -> str:
    """The vendor's name of an HDerror code (``"HD_UNKNOWN_0x…"`` for others)."""
    return ERROR_NAMES.get(int(code), f"HD_UNKNOWN_0x{int(code):04X}")


# ---- exceptions ---------------------------------------------------------------
class HDError(TransportError):
    """An error reported by the HD library (drained from ``hdGetError``).

    Attributes: ``code`` (HDerror), ``name`` (e.g. ``"HD_COMM_ERROR"``),
    ``internal_code`` (the driver's internal code), ``handle`` (the HHD it
    concerns, or None), ``call`` (what the shim was doing), ``description``
    (``hdGetErrorString``), ``errors`` (every drained error, oldest first).
    """

    def __init__(self, code: int, name: Optional[str] = None, internal_code: int = 0,
                 handle: Optional[int] = None, call: str = "", description: str = "",
                 errors: Sequence[tuple] = ()) -> None:
        self.code = int(code)
        self.name = name or error_name(code)
        self.internal_code = int(internal_code)
        self.handle = None if handle is None or handle == HD_INVALID_HANDLE else int(handle)
        self.call = call
        self.description = description
        self.errors = tuple(errors)
        where = f" in {call}" if call else ""
        desc = f" ({description})" if description else ""
        more = f"; {len(self.errors) - 1} more error(s) drained" if len(self.errors) > 1 else ""
        super().__init__(f"{self.name} (0x{self.code:04X}, internal {self.internal_code}){desc}"
                         f"{where}{more}")

    def __reduce__(self):
        return (type(self), (self.code, self.name, self.internal_code, self.handle,
                             self.call, self.description, self.errors))


class HDUsageError(HDError):
    """0x01xx, 0x04xx, 0x05xx: invalid enum/value/operation, frame or scheduler misuse."""


class HDSafetyError(HDError):
    """0x02xx: the vendor's force/velocity safety tripped (warm motors, max force…)."""


class HDDeviceError(HDError, DeviceLost):
    """0x03xx: device fault, already initiated, communication or timer error."""


class HDLicenseError(HDError):
    """0x06xx: the OpenHaptics licence is invalid."""


def error_class(code: int) -> type[HDError]:
    """The HDError subclass for an error code (by its group, the high byte)."""
    group = int(code) & 0xFF00
    if group == 0x0200:
        return HDSafetyError
    if group == 0x0300:
        return HDDeviceError
    if group == 0x0600:
        return HDLicenseError
    return HDUsageError


class LibraryNotFoundError(TransportError):
    """libHD could not be loaded; ``tried`` lists (candidate, reason) pairs."""

    def __init__(self, tried: Sequence[tuple[str, str]]) -> None:
        self.tried = list(tried)
        lines = "\n".join(f"  - {c}: {r}" for c, r in self.tried) or "  (nothing)"
        super().__init__(
            "the OpenHaptics HD library (libHD) could not be loaded. Tried:\n" + lines +
            "\nInstall the vendor's device driver and OpenHaptics (3D Systems: "
            "'Touch Device Driver' and 'OpenHaptics for Linux/Windows Developer Edition'), "
            "then point hapticbridge at the library with "
            "openhaptics:<device>?lib=/path/to/libHD.so or the environment variable "
            f"{ENV_VAR}=/path/to/libHD.so (hd.dll on Windows).")


# ---- prototypes ----------------------------------------------------------------
_P_DOUBLE, _P_FLOAT, _P_INT, _P_LONG, _P_BOOL = (POINTER(c_double), POINTER(c_float),
                                                 POINTER(c_int), POINTER(c_long), POINTER(c_ubyte))

#: name → (restype, argtypes) for every function bound
PROTOTYPES: dict[str, tuple] = {
    "hdInitDevice": (HHD, [HDstring]),
    "hdMakeCurrentDevice": (None, [HHD]),
    "hdGetCurrentDevice": (HHD, []),
    "hdDisableDevice": (None, [HHD]),
    "hdBeginFrame": (None, [HHD]),
    "hdEndFrame": (None, [HHD]),
    "hdGetError": (HDErrorInfo, []),
    "hdGetErrorString": (HDstring, [HDerror]),
    "hdEnable": (None, [HDenum]),
    "hdDisable": (None, [HDenum]),
    "hdIsEnabled": (HDboolean, [HDenum]),
    "hdGetBooleanv": (None, [HDenum, _P_BOOL]),
    "hdGetIntegerv": (None, [HDenum, _P_INT]),
    "hdGetFloatv": (None, [HDenum, _P_FLOAT]),
    "hdGetDoublev": (None, [HDenum, _P_DOUBLE]),
    "hdGetLongv": (None, [HDenum, _P_LONG]),
    "hdGetString": (HDstring, [HDenum]),
    "hdSetBooleanv": (None, [HDenum, _P_BOOL]),
    "hdSetIntegerv": (None, [HDenum, _P_INT]),
    "hdSetFloatv": (None, [HDenum, _P_FLOAT]),
    "hdSetDoublev": (None, [HDenum, _P_DOUBLE]),
    "hdSetLongv": (None, [HDenum, _P_LONG]),
    "hdCheckCalibration": (HDenum, []),
    "hdUpdateCalibration": (None, [HDenum]),
    "hdStartScheduler": (None, []),
    "hdStopScheduler": (None, []),
    "hdSetSchedulerRate": (None, [HDulong]),
    "hdScheduleAsynchronous": (HDSchedulerHandle, [CALLBACK, c_void_p, HDushort]),
    "hdScheduleSynchronous": (None, [CALLBACK, c_void_p, HDushort]),
    "hdUnschedule": (None, [HDSchedulerHandle]),
    "hdWaitForCompletion": (HDboolean, [HDSchedulerHandle, HDint]),
    "hdGetSchedulerTimeStamp": (HDdouble, []),
}


#: a bound libHD function (a ctypes foreign function)
_Fn = Callable[..., Any]

#: bound when the library has them; the shim itself never calls them
OPTIONAL = frozenset({"hdGetCurrentDevice", "hdGetBooleanv", "hdGetFloatv", "hdSetBooleanv",
                      "hdSetIntegerv", "hdSetFloatv", "hdSetLongv", "hdWaitForCompletion"})


class HDLibrary:
    """One loaded libHD: bound prototypes, error draining, the shared scheduler.

    The vendor runs ONE scheduler for every device of the process, so starting
    and stopping it is reference-counted here (:meth:`acquire_scheduler`).
    Functions are attributes by their HD names (``lib.hdBeginFrame(h)``), one for
    every entry of ``PROTOTYPES`` (the ``OPTIONAL`` ones only when the library has them).
    """

    # the bound functions (ctypes foreign functions; set in __init__ from PROTOTYPES)
    hdInitDevice: _Fn
    hdMakeCurrentDevice: _Fn
    hdGetCurrentDevice: _Fn
    hdDisableDevice: _Fn
    hdBeginFrame: _Fn
    hdEndFrame: _Fn
    hdGetError: _Fn
    hdGetErrorString: _Fn
    hdEnable: _Fn
    hdDisable: _Fn
    hdIsEnabled: _Fn
    hdGetBooleanv: _Fn
    hdGetIntegerv: _Fn
    hdGetFloatv: _Fn
    hdGetDoublev: _Fn
    hdGetLongv: _Fn
    hdGetString: _Fn
    hdSetBooleanv: _Fn
    hdSetIntegerv: _Fn
    hdSetFloatv: _Fn
    hdSetDoublev: _Fn
    hdSetLongv: _Fn
    hdCheckCalibration: _Fn
    hdUpdateCalibration: _Fn
    hdStartScheduler: _Fn
    hdStopScheduler: _Fn
    hdSetSchedulerRate: _Fn
    hdScheduleAsynchronous: _Fn
    hdScheduleSynchronous: _Fn
    hdUnschedule: _Fn
    hdWaitForCompletion: _Fn
    hdGetSchedulerTimeStamp: _Fn

    def __init__(self, dll: ctypes.CDLL, path: str) -> None:
        self.dll = dll
        self.path = path
        missing: list[str] = []
        self.missing_optional: list[str] = []
        for name, (restype, argtypes) in PROTOTYPES.items():
            try:
                fn = getattr(dll, name)
            except AttributeError:
                (self.missing_optional if name in OPTIONAL else missing).append(name)
                continue
            fn.restype = restype
            fn.argtypes = argtypes
            setattr(self, name, fn)
        if missing:
            raise TransportError(f"{path}: not an HD library, missing {', '.join(missing)}")
        self.lock = threading.RLock()
        self.scheduler_users = 0
        self.scheduler_rate: Optional[int] = None
        self._pinned: dict[int, int] = {}   # scheduler thread id → PyGILState_Ensure's state
        self._pydll: Optional[ctypes.PyDLL] = None   # the same library, calls holding the GIL (exact())

    # -- the scheduler thread's Python thread state ---------------------------------
    def pin_thread_state(self) -> None:
        """Keep this (foreign) thread's Python thread state alive between callbacks.

        ctypes wraps each call from a thread Python did not create in
        PyGILState_Ensure/Release, which creates and destroys a thread state
        every time (≈ 40 µs a call here). One unbalanced Ensure, made from the
        scheduler thread with the GIL held, keeps it; :meth:`release_scheduler`
        balances it from the same thread before the scheduler stops.
        """
        ident = threading.get_ident()
        if ident not in self._pinned and ident != threading.main_thread().ident:
            self._pinned[ident] = _gilstate_ensure()

    def in_scheduler_thread(self) -> bool:
        """True in a scheduler thread that has run one of our servo callbacks."""
        return threading.get_ident() in self._pinned

    def _unpin_thread_states(self) -> None:
        if not self._pinned:
            return
        pinned = self._pinned

        def body(_data) -> int:
            state = pinned.pop(threading.get_ident(), None)
            if state is not None:
                _gilstate_release(state)
            return HD_CALLBACK_DONE

        cb = CALLBACK(body)
        self.hdScheduleSynchronous(cb, None, HD_MAX_SCHEDULER_PRIORITY)
        self.drain()

    def exact(self, name: str, restype: Any, *argtypes: Any) -> _Fn:
        """A second binding of ``name`` for the servo path: exact argument types
        (e.g. ``c_double * 3`` instead of ``POINTER(c_double)``, so ctypes checks
        the type instead of converting it) and, where the calling convention
        allows (cdecl: everywhere but 32-bit Windows), without releasing the GIL
        around the call: a frame's nine short, non-blocking calls then cost no
        GIL hand-over to other Python threads in mid-frame. Never use it for a
        call that can block (scheduling, stopping, waiting)."""
        if IS_WIN32_STDCALL:  # pragma: no cover - no GIL-holding stdcall loader
            return _FUNCTYPE(restype, *argtypes)((name, self.dll))
        if self._pydll is None:
            self._pydll = ctypes.PyDLL(self.path, handle=self.dll._handle)
        fn = getattr(self._pydll, name)
        fn = type(fn)((name, self._pydll))     # a fresh object: its own argtypes
        fn.restype = restype
        fn.argtypes = list(argtypes)
        return fn

    # -- errors ----------------------------------------------------------------
    def drain(self, limit: int = 64) -> list[tuple[int, int, int]]:
        """Pop every pending error (calling thread's); (code, internal, handle), oldest first."""
        out = []
        get = self.hdGetError
        for _ in range(limit):
            e = get()
            if e.errorCode == HD_SUCCESS:
                break
            out.append((int(e.errorCode), int(e.internalErrorCode), int(e.hHD)))
        out.reverse()
        return out

    def make_error(self, errors: Sequence[tuple[int, int, int]], call: str = "") -> HDError:
        """The exception for drained errors: the oldest (the root cause) leads."""
        code, internal, handle = errors[0]
        try:
            desc = (self.hdGetErrorString(code) or b"").decode("utf-8", "replace")
        except Exception:  # noqa: BLE001 - a description is a nicety
            desc = ""
        return error_class(code)(code, error_name(code), internal, handle, call, desc, errors)

    def check(self, call: str = "") -> None:
        """Drain the error stack; raise the HDError if there was any."""
        errors = self.drain()
        if errors:
            raise self.make_error(errors, call)

    # -- scheduler -------------------------------------------------------------
    def acquire_scheduler(self, rate_hz: int) -> None:
        """Start the shared scheduler at ``rate_hz`` (first user) or join it."""
        rate_hz = int(rate_hz)
        with self.lock:
            if self.scheduler_users == 0:
                self.check("before hdSetSchedulerRate")
                self.hdSetSchedulerRate(rate_hz)
                self.check(f"hdSetSchedulerRate({rate_hz})")
                self.hdStartScheduler()
                self.check("hdStartScheduler")
                self.scheduler_rate = rate_hz
            elif rate_hz != self.scheduler_rate:
                raise TransportError(
                    f"the HD scheduler already runs at {self.scheduler_rate} Hz for another "
                    f"device; every device of a process shares it, so open this one at "
                    f"?rate={self.scheduler_rate}")
            self.scheduler_users += 1

    def release_scheduler(self) -> list:
        """Leave the scheduler; the last user stops it. Returns any drained errors."""
        with self.lock:
            if self.scheduler_users <= 0:
                return []
            self.scheduler_users -= 1
            if self.scheduler_users == 0:
                self._unpin_thread_states()
                self.hdStopScheduler()
                self.scheduler_rate = None
                return self.drain()
            return []

    def __repr__(self) -> str:
        return f"<HDLibrary {self.path!r} scheduler_users={self.scheduler_users}>"


_gilstate_ensure = ctypes.pythonapi.PyGILState_Ensure
_gilstate_ensure.restype, _gilstate_ensure.argtypes = c_int, []
_gilstate_release = ctypes.pythonapi.PyGILState_Release
_gilstate_release.restype, _gilstate_release.argtypes = None, [c_int]

_LIBRARIES: dict[str, HDLibrary] = {}
_LOAD_LOCK = threading.Lock()


def library_candidates() -> list[str]:
    """The platform's usual names (and found paths) for libHD, in lookup order."""
    if sys.platform == "win32":
        names = ["hd.dll", "HD.dll"]
        base = os.environ.get("OH_SDK_BASE")
        if base:
            sub = "Win32" if struct.calcsize("P") == 4 else "x64"
            names += [os.path.join(base, "lib", sub, "Release", "hd.dll"),
                      os.path.join(base, "bin", sub, "hd.dll")]
    elif sys.platform == "darwin":
        names = ["libHD.dylib"]
    else:
        names = ["libHD.so", "libHD.so.3.4", "libHD.so.3.4.0", "libHD.so.3"]
    found = ctypes.util.find_library("HD")
    if found and found not in names:
        names.append(found)
    return names


def _open(candidate: str, tried: list) -> Optional[HDLibrary]:
    key = os.path.realpath(candidate) if os.sep in candidate or os.path.exists(candidate) else candidate
    if key in _LIBRARIES:
        return _LIBRARIES[key]
    try:
        dll = _DLL(candidate)
    except OSError as exc:
        tried.append((candidate, str(exc) or "could not be loaded"))
        return None
    try:
        lib = HDLibrary(dll, candidate)
    except TransportError as exc:
        tried.append((candidate, str(exc)))
        return None
    _LIBRARIES[key] = lib
    return lib


def load_library(path: Optional[str] = None) -> HDLibrary:
    """Load libHD once per process and bind its prototypes.

    Lookup: ``path`` (the URL's ``?lib=``) if given, else ``$HAPTICBRIDGE_LIBHD``,
    else :func:`library_candidates`. An explicit path or variable that fails is
    an error, not a reason to try something else. Raises LibraryNotFoundError
    naming everything tried and how to install the vendor driver.
    """
    tried: list[tuple[str, str]] = []
    with _LOAD_LOCK:
        if path:
            lib = _open(os.path.expanduser(path), tried)
            if lib is None:
                tried[-1] = (f"?lib={path}", tried[-1][1])
        elif os.environ.get(ENV_VAR):
            value = os.environ[ENV_VAR]
            lib = _open(os.path.expanduser(value), tried)
            if lib is None:
                tried[-1] = (f"{ENV_VAR}={value}", tried[-1][1])
        else:
            tried.append((f"?lib=", "not given"))
            tried.append((f"${ENV_VAR}", "not set"))
            lib = None
            for cand in library_candidates():
                lib = _open(cand, tried)
                if lib is not None:
                    break
    if lib is None:
        raise LibraryNotFoundError(tried)
    return lib
