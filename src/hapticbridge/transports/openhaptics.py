"""``openhaptics:<device name>?lib=<libHD>``: the vendor's driver through the HD API.

The vendor's scheduler owns the clock (``Clock.CALLBACK``): one
asynchronous callback per device, at the scheduler rate, makes its device
current, frames it (hdBeginFrame/hdEndFrame), reads joint angles, gimbal
angles and buttons into a RawSample, runs the bridge's tick and writes the
joint torques. Units at this edge are the vendor's: joint and gimbal angles
in vendor radians (j0..j2, j2 absolute; θ1 = −j0, θ2 = j1, θ3 = j2), torques
in mN·m with vendor signs (calibration.py converts).

URL options: ``OpenHapticsTransport.options`` (``hapticbridge info --options
openhaptics:``). ``rate=`` is the scheduler's rate, which clocks the servo loop:
``hb.open`` runs the servo at it and refuses another ``rate_hz``; the driver
refuses rates the device does not support. The callback's joint source
(``joints=``) is a :class:`JointSource`.
"""
from __future__ import annotations

import collections
import contextlib
import locale
import math
import threading
import time
from ctypes import c_double, c_int, c_long
from enum import IntEnum
from typing import Any, Callable, NamedTuple, Optional
from urllib.parse import parse_qsl, unquote

from .. import cleanup
from ..errors import CommandError, TransportError, URLError
from ..model import DeviceModel, OMNI
from ..openhaptics import hdapi as hd
from ..openhaptics.hdapi import CalibrationNeeded, HDDeviceError, HDError, HDSafetyError
from ..types import (DeviceInfo, JOINT_VENDOR_RAD, MotorCommand, RawSample,
                     TORQUE_VENDOR_MNM)
from .base import Clock, DeviceURL, Transport
from .options import MODEL, Option

__all__ = ["OpenHapticsTransport", "JointSource"]


class JointSource(IntEnum):
    """Where a frame's joint angles come from (``?joints=``; the servo callback's cases)."""

    #: the driver's joint angles; encoder values on a frame whose angles are unusable, and
    #: from then on once the angles froze while the encoders moved
    AUTO = 0
    #: the joint angles only: a frame whose angles are unusable is invalid (no torque)
    ANGLES = 1
    #: the encoder values only (× 2π / cpr)
    ENCODERS = 2

    @classmethod
    def named(cls, name: str) -> "JointSource":
        """The source of a ``?joints=`` word (auto, angles, encoders)."""
        return cls[name.upper()]


#: joint angles outside ±this (rad), or NaN, are unusable (some USB units return garbage)
_ANGLE_SANE = 10.0
#: a torque command outside ±this (mN·m), or NaN, is never sent
_TORQUE_SANE = 1.0e5
#: callbacks the vendor's scheduler holds, kept alive here (never collected while scheduled)
_SCHEDULED: dict[int, object] = {}


class _ServoCalls(NamedTuple):
    """The libHD functions the servo callback calls, each bound with exact types."""

    make_current: hd._Fn
    begin: hd._Fn
    end: hd._Fn
    getd: hd._Fn
    setd: hd._Fn
    geti: hd._Fn
    getl: hd._Fn
    get_error: hd._Fn
    stamp: hd._Fn
    enable: hd._Fn
    disable: hd._Fn


def _split_url(url: DeviceURL) -> tuple[str, dict[str, str]]:
    """Device name and query. A ``?lib=`` path holding a '?' is left in the path by the
    generic parser (it splits at the last '?'), so split at the first '?' here."""
    path, params = url.path, dict(url.params)
    if "?" in path:
        path, _, query = path.partition("?")
        try:
            params.update(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
        except ValueError:
            raise URLError(f"malformed query {query!r} in {url.text!r}: expected key=value&…") from None
    return unquote(path.lstrip("/")) if path.startswith("//") else unquote(path), params


class OpenHapticsTransport(Transport):
    """One OpenHaptics device, driven by the vendor's servo scheduler.

    After an error in the servo callback: ``callback_error`` holds the first
    unreported one (an HDError, or the exception that escaped the tick),
    ``error_log`` the recent ones; ``read()`` and :meth:`raise_pending` raise
    it in the caller's thread. Device errors (0x03xx) and exceptions from the
    tick stop the callback with the motors at zero; safety errors (0x02xx)
    keep it running with forces off until :meth:`enable_forces`.
    """

    scheme = "openhaptics"
    clock = Clock.CALLBACK
    rate_clock = "the vendor's scheduler"
    joint_units = JOINT_VENDOR_RAD
    gimbal_units = "vendor_rad"
    torque_units = TORQUE_VENDOR_MNM
    options = (
        Option("lib", str, None, "path to libHD (hd.dll on Windows)",
               default_text=f"${hd.ENV_VAR}, else the usual names"),
        Option("rate", int, None, "the vendor scheduler's rate (Hz), which clocks the servo loop",
               low=100, high=10000, default_text="the servo rate"),
        Option("joints", str, "auto", "joint angles, or encoder values (auto: on a frame whose "
                                      "angles are unusable)", choices=("auto", "angles", "encoders")),
        Option("cpr", float, None, "encoder counts per revolution, for encoder values", low=1.0,
               high=1e9, default_text="the model's"),
        Option("calibration_timeout", float, 0.0, "seconds to wait for the stylus in the inkwell "
                                                  "when the device needs it", low=0.0, high=3600.0),
        Option("calibrate", str, "auto", "reset: allow the encoder-reset style (the arm held in its "
                                         "reset pose)", choices=("auto", "reset")),
        Option("priority", int, hd.HD_MAX_SCHEDULER_PRIORITY, "the servo callback's scheduler priority",
               low=hd.HD_MIN_SCHEDULER_PRIORITY, high=hd.HD_MAX_SCHEDULER_PRIORITY),
        MODEL,
    )

    def __init__(self, url: DeviceURL, model: DeviceModel = OMNI) -> None:
        super().__init__(url, model)
        self.device_name = _split_url(url)[0]
        o = self.opts
        self.lib_path: Optional[str] = o["lib"] or None
        self._rate_opt: Optional[int] = o["rate"]
        self.url_rate_hz = None if self._rate_opt is None else float(self._rate_opt)
        self.joint_source: str = o["joints"]
        self.joint_source_active = "encoders" if self.joint_source == "encoders" else "angles"
        self.encoder_rad_per_count = 2.0 * math.pi / (o["cpr"] or float(model.counts_per_rev))
        self.calibration_timeout: float = o["calibration_timeout"]
        self.calibrate: str = o["calibrate"]
        self.priority: int = o["priority"]

        self.lib: Optional[hd.HDLibrary] = None
        self.handle: Optional[int] = None
        self.identity: dict = {}
        self.calibration_status: Optional[str] = None
        self._scheduler_held = False
        # servo state (preallocated once; the callback allocates nothing lasting)
        self._ja, self._ga = (c_double * 3)(), (c_double * 3)()
        self._enc = (c_long * 6)()
        self._btn = (c_int * 1)()
        self._tq, self._zero = (c_double * 3)(), (c_double * 3)()
        self._sample = RawSample()
        self._cmd = MotorCommand()
        self._servo_cb: Optional[Any] = None      # the scheduled CALLBACK object
        self._sched_handle: Optional[int] = None
        self._retired: list = []        # callback objects the scheduler may still hold
        self._running = False
        self.forces_on = False
        self._safety_tripped = False
        self.callback_error: Optional[BaseException] = None
        self.error_log: collections.deque = collections.deque(maxlen=64)
        self.callback_errors = 0
        self.encoder_frames = 0
        self.frames = 0
        self.close_errors: list = []
        self.stopped = threading.Event()
        self._last_read_seq = -1
        self._t0 = 0.0
        # the servo callback's joint source (``joints=auto`` may switch it to ENCODERS) and
        # its reader, and the frozen-angle watch's last sample and hits (``_watch_frozen``)
        self._source = JointSource.named(self.joint_source)
        self._read_joints: Callable[[], bool] = _no_reader
        self._frozen_ref: Optional[tuple[float, float, float, int, int, int]] = None
        self._frozen_hits = 0

    @classmethod
    def query(cls, url: DeviceURL) -> dict[str, str]:
        """The query, split at the first '?' (see ``_split_url``)."""
        return _split_url(url)[1]

    def _lib(self) -> hd.HDLibrary:
        """The loaded library; TransportError before ``open`` loaded it."""
        lib = self.lib
        if lib is None:
            raise TransportError(f"{self.url.text!r} is not open")
        return lib

    def _hd(self) -> tuple[hd.HDLibrary, int]:
        """The loaded library and the device handle; TransportError when not open."""
        lib, h = self.lib, self.handle
        if lib is None or h is None:
            raise TransportError(f"{self.url.text!r} is not open")
        return lib, h

    @property
    def rate_hz(self) -> int:
        """The scheduler rate requested (Hz): ``?rate=``, else the servo rate."""
        return self._rate_opt or int(round(1.0 / self.period))

    # -- open / close -----------------------------------------------------------------------
    def open(self) -> None:
        """Load libHD, init the device, start (or join) the scheduler, check calibration."""
        if self.is_open:
            return
        lib = self.lib = hd.load_library(self.lib_path)
        lib.drain()  # stale errors of this thread belong to nobody
        name = self.device_name.encode("utf-8") if self.device_name else hd.HD_DEFAULT_DEVICE
        label = f"hdInitDevice({self.device_name or 'HD_DEFAULT_DEVICE'!r})"
        with _c_numeric_locale():
            h = int(lib.hdInitDevice(name))
        errors = lib.drain()
        if errors:
            raise lib.make_error(errors, label)
        if h == hd.HD_INVALID_HANDLE:
            raise HDDeviceError(hd.HD_DEVICE_FAULT, call=label,
                                description="HD_INVALID_HANDLE returned without an error")
        self.handle = h
        try:
            self._read_identity()
            lib.acquire_scheduler(self.rate_hz)
            self._scheduler_held = True
            self._check_calibration()
            self.is_open = True
            # closed at interpreter exit (forces off, scheduler stopped, device disabled)
            cleanup.track(self, "transport", OpenHapticsTransport.close)
            self._t0 = time.perf_counter()
            self.read(RawSample())      # one frame, or a clear error now rather than later
        except BaseException:
            self._shutdown()
            raise

    def close(self) -> None:
        """Unschedule, zero the forces, stop the scheduler (last user), disable the device."""
        if self.handle is None:
            return
        self._not_in_scheduler("close()")
        try:
            self.stop_clock()
        except Exception as exc:  # noqa: BLE001 - closing goes on whatever happened
            self.close_errors.append(exc)
        self._shutdown()

    def _shutdown(self) -> None:
        lib, h = self.lib, self.handle
        if lib is None or h is None:
            return
        try:
            if self._scheduler_held:
                try:
                    self._sync(self._zero_frame, "zeroing the forces")
                except Exception as exc:  # noqa: BLE001
                    self.close_errors.append(exc)
            lib.hdMakeCurrentDevice(h)
            lib.hdDisable(hd.HD_FORCE_OUTPUT)
            self.forces_on = False
            self._collect(lib.drain(), "hdDisable(HD_FORCE_OUTPUT)")
        finally:
            try:
                if self._scheduler_held:
                    self._scheduler_held = False
                    self._collect(lib.release_scheduler(), "hdStopScheduler")
            finally:
                lib.hdDisableDevice(h)
                self._collect(lib.drain(), "hdDisableDevice")
                self.handle = None
                self.is_open = False
                cleanup.untrack(self)

    def _collect(self, errors: list, call: str) -> None:
        if errors and self.lib is not None:
            self.close_errors.append(self.lib.make_error(errors, call))

    # -- identity and calibration -------------------------------------------------------------
    def _read_identity(self) -> None:
        lib, h = self._hd()
        lib.hdMakeCurrentDevice(h)
        lib.check("hdMakeCurrentDevice")
        ident = {}
        for key, param in (("model", hd.HD_DEVICE_MODEL_TYPE), ("serial", hd.HD_DEVICE_SERIAL_NUMBER),
                           ("vendor", hd.HD_DEVICE_VENDOR), ("driver_version", hd.HD_DEVICE_DRIVER_VERSION),
                           ("hd_version", hd.HD_VERSION)):
            raw = lib.hdGetString(param)
            ident[key] = raw.decode("utf-8", "replace") if raw else ""
            if lib.drain():      # optional: older drivers lack some strings
                ident[key] = ""
        d = c_double(0.0)
        for key, param in (("firmware", hd.HD_DEVICE_FIRMWARE_VERSION),
                           ("nominal_max_force", hd.HD_NOMINAL_MAX_FORCE),
                           ("nominal_max_continuous_force", hd.HD_NOMINAL_MAX_CONTINUOUS_FORCE)):
            d.value = math.nan
            lib.hdGetDoublev(param, d)
            ident[key] = None if lib.drain() or not math.isfinite(d.value) else float(d.value)
        i = c_int(0)
        lib.hdGetIntegerv(hd.HD_CALIBRATION_STYLE, i)
        ident["calibration_styles"] = 0 if lib.drain() else int(i.value)
        lib.hdGetIntegerv(hd.HD_INPUT_DOF, i)
        ident["input_dof"] = None if lib.drain() else int(i.value)
        # the vendor's max-force clamping is left as the driver set it (on by default)
        ident["max_force_clamping"] = bool(lib.hdIsEnabled(hd.HD_MAX_FORCE_CLAMPING))
        lib.drain()
        self.identity = ident

    def _calibration_step(self, update_style: int) -> Callable[[], int]:
        lib, h = self._hd()

        def step() -> int:
            lib.hdMakeCurrentDevice(h)
            lib.hdBeginFrame(h)
            status = int(lib.hdCheckCalibration())
            lib.hdEndFrame(h)
            if status == hd.HD_CALIBRATION_NEEDS_UPDATE and update_style:
                lib.hdUpdateCalibration(update_style)
                lib.hdBeginFrame(h)
                status = int(lib.hdCheckCalibration())
                lib.hdEndFrame(h)
            return status
        return step

    def _check_calibration(self) -> None:
        """hdCheckCalibration; update it in the style the device supports; explain the inkwell."""
        styles = self.identity.get("calibration_styles", 0)
        style = 0
        for candidate in (hd.HD_CALIBRATION_AUTO, hd.HD_CALIBRATION_INKWELL):
            if styles & candidate:
                style = candidate
                break
        if not style and styles & hd.HD_CALIBRATION_ENCODER_RESET and self.calibrate == "reset":
            style = hd.HD_CALIBRATION_ENCODER_RESET
        step = self._calibration_step(style)
        deadline = time.monotonic() + self.calibration_timeout
        while True:
            status = self._sync(step, "hdCheckCalibration")
            if status == hd.HD_CALIBRATION_OK:
                self.calibration_status = hd.CALIBRATION_NAMES[status]
                return
            if time.monotonic() >= deadline:
                break
            time.sleep(0.05)
        self.calibration_status = hd.CALIBRATION_NAMES.get(status, f"0x{status:04X}")
        dev = self.device_name or "the default device"
        if status == hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT:
            raise CalibrationNeeded(
                f"{dev} needs calibrating: put the stylus in the inkwell (its holder on the base) "
                f"and open it again, or open with ?calibration_timeout=30 to wait while you dock it",
                status)
        if status == hd.HD_CALIBRATION_NEEDS_UPDATE and not style:
            raise CalibrationNeeded(
                f"{dev} needs a calibration update in the encoder-reset style: hold the arm in its "
                f"reset position (see the vendor's manual) and open with ?calibrate=reset", status)
        raise CalibrationNeeded(f"{dev}: calibration did not complete "
                                f"(status {self.calibration_status}, styles 0x{styles:X})", status)

    def info(self) -> DeviceInfo:
        """Model, serial, firmware, vendor, and in ``extra`` the nominal forces (N),
        driver/HD versions, calibration, library path and scheduler rate."""
        ident = self.identity
        fw = ident.get("firmware")
        extra = {k: ident.get(k) for k in ("nominal_max_force", "nominal_max_continuous_force",
                                           "driver_version", "hd_version", "calibration_styles",
                                           "input_dof", "max_force_clamping")}
        extra.update(device_name=self.device_name or "HD_DEFAULT_DEVICE",
                     calibration=self.calibration_status, library=self.lib.path if self.lib else None,
                     rate_hz=self.rate_hz, joint_source=self.joint_source,
                     joint_source_active=self.joint_source_active)
        return DeviceInfo(url=self.url.text, transport=self.scheme,
                          model=ident.get("model") or self.model.name, serial=ident.get("serial", ""),
                          firmware="" if fw is None else f"{fw:g}", vendor=ident.get("vendor", ""),
                          clock=self.clock, extra=extra)

    # -- synchronous one-off calls --------------------------------------------------------------
    def _sync(self, fn: Callable[[], object], call: str):
        """Run ``fn`` once in the scheduler thread (hdScheduleSynchronous); its HD
        errors are drained there and raised here, as is any exception."""
        lib = self._lib()
        self._not_in_scheduler(call)
        box: list = [None, None, ()]

        def body(_data) -> int:
            try:
                box[0] = fn()
            except BaseException as exc:  # noqa: BLE001 - never into C
                box[1] = exc
            box[2] = lib.drain()
            return hd.HD_CALLBACK_DONE

        cb = hd.CALLBACK(body)
        lib.hdScheduleSynchronous(cb, None, hd.HD_MAX_SCHEDULER_PRIORITY)
        errors = lib.drain()
        if box[1] is not None:
            raise box[1]
        if box[2]:
            raise lib.make_error(box[2], call)
        if errors:
            raise lib.make_error(errors, f"hdScheduleSynchronous ({call})")
        return box[0]

    def _zero_frame(self) -> None:
        lib, h = self._hd()
        lib.hdMakeCurrentDevice(h)
        lib.hdBeginFrame(h)
        lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, self._zero)
        lib.hdEndFrame(h)

    def _read_frame(self, sample: RawSample, cmd: Optional[MotorCommand] = None) -> bool:
        """One frame outside the servo callback: read, optionally write; True if valid."""
        lib, h = self._hd()
        ja, ga, btn = (c_double * 3)(), (c_double * 3)(), c_int(0)
        lib.hdMakeCurrentDevice(h)
        lib.hdBeginFrame(h)
        valid = self._fill(sample, ja, ga, btn, (c_long * 6)())
        if cmd is not None:
            tq = (c_double * 3)()
            if cmd.enable and valid and not self._safety_tripped:
                if not lib.hdIsEnabled(hd.HD_FORCE_OUTPUT):
                    lib.hdEnable(hd.HD_FORCE_OUTPUT)
                self.forces_on = True
                for k in range(3):
                    tq[k] = _sane_torque(cmd.values[k])
            lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, tq)
        lib.hdEndFrame(h)
        return valid

    def _fill(self, sample: RawSample, ja, ga, btn, enc) -> bool:
        """Read the latched frame into ``sample`` (off the hot path)."""
        lib = self._lib()
        lib.hdGetDoublev(hd.HD_CURRENT_GIMBAL_ANGLES, ga)
        lib.hdGetIntegerv(hd.HD_CURRENT_BUTTONS, btn)
        valid = True
        src = self.joint_source
        if src != "encoders":
            lib.hdGetDoublev(hd.HD_CURRENT_JOINT_ANGLES, ja)
            j = list(ja)
        if src == "encoders" or not all(-_ANGLE_SANE < v < _ANGLE_SANE for v in j):
            if src == "angles":
                valid = False
            else:
                lib.hdGetLongv(hd.HD_CURRENT_ENCODER_VALUES, enc)
                j = [enc[k] * self.encoder_rad_per_count for k in range(3)]
        sample.joints[:] = j
        sample.gimbal[:] = list(ga)
        sample.buttons = int(btn.value)
        sample.t = time.perf_counter() - float(lib.hdGetSchedulerTimeStamp()) - self._t0
        sample.seq += 1
        sample.fresh = valid
        return valid

    # -- Transport I/O ------------------------------------------------------------------------
    def read(self, sample: RawSample, timeout: Optional[float] = None) -> bool:
        """The latest frame: the servo callback's when the clock runs, else one
        read through hdScheduleSynchronous. Raises a pending callback error."""
        self._require_open()
        self.raise_pending()
        if self._running:
            src = self._sample
            sample.t, sample.seq, sample.buttons, sample.status = src.t, src.seq, src.buttons, src.status
            sample.joints[:] = src.joints
            sample.gimbal[:] = src.gimbal
            fresh = src.seq != self._last_read_seq
            self._last_read_seq = src.seq
            sample.fresh = fresh
            return fresh
        return bool(self._sync(lambda: self._read_frame(sample), "reading a frame"))

    def write(self, cmd: MotorCommand) -> None:
        """Outside the callback clock: apply ``cmd`` for ONE frame (the vendor
        zeroes forces that are not renewed every frame). While the clock runs
        the tick writes every frame's command; ``cmd`` only seeds the command
        object the tick receives next."""
        self._require_open()
        if self._running:
            c = self._cmd
            c.values[:] = cmd.values
            c.enable = cmd.enable
            return
        self._sync(lambda: self._read_frame(RawSample(), cmd), "writing a frame")

    def _require_open(self) -> None:
        if not self.is_open:
            raise TransportError(f"{self.url.text!r} is not open")

    def enable_forces(self) -> None:
        """Allow forces again after the vendor's safety cut them (0x02xx errors)."""
        self._safety_tripped = False

    def clear_fault(self) -> None:
        """The device's fault was cleared: forces may come back (after the next valid frame)."""
        self.enable_forces()

    def raise_pending(self) -> None:
        """Raise the recorded servo-callback error (once) in the calling thread."""
        err = self.callback_error
        if err is not None:
            self.callback_error = None
            raise err

    # -- the callback clock ---------------------------------------------------------------------
    def start_clock(self, tick: Callable[[RawSample, MotorCommand], object]) -> None:
        """Schedule the servo callback: ``tick(sample, cmd)`` once per frame in the
        vendor's scheduler thread. ``tick`` returning False stops the clock."""
        self._require_open()
        if self._running:
            raise TransportError("the callback clock is already running")
        lib = self._lib()
        self.stopped.clear()
        self.callback_error = None
        self._cmd.zero()
        self._cmd.enable = False
        cb = hd.CALLBACK(self._make_servo(tick))
        self._servo_cb = cb            # referenced for as long as the scheduler may call it
        self._retired.append(cb)
        _SCHEDULED[id(cb)] = cb
        lib.hdMakeCurrentDevice(self.handle)
        handle = int(lib.hdScheduleAsynchronous(cb, None, self.priority))
        lib.check("hdScheduleAsynchronous")
        self._sched_handle = handle
        self._running = True

    def stop_clock(self) -> None:
        """Unschedule the servo callback and zero the forces. Idempotent. From
        inside the tick, return False instead (that stops the clock cleanly)."""
        if self._sched_handle is not None:
            self._not_in_scheduler("stop_clock()")
        handle, self._sched_handle = self._sched_handle, None
        was_running, self._running = self._running, False
        if handle is None:
            return
        lib = self._lib()
        if was_running and not self.stopped.is_set():
            lib.hdUnschedule(handle)
            errors = lib.drain()
            # the callback may have returned DONE in the meantime: not an error then
            if errors and not self.stopped.is_set():
                self.close_errors.append(lib.make_error(errors, "hdUnschedule"))
        self.stopped.set()
        if self._servo_cb is not None:
            _SCHEDULED.pop(id(self._servo_cb), None)
        self._servo_cb = None
        if self.handle is not None and self._scheduler_held:
            # a lost device cannot be zeroed: record it, never raise on the way out
            try:
                self._sync(self._zero_frame, "zeroing the forces")
            except HDError as exc:
                self.close_errors.append(exc)
            lib.hdMakeCurrentDevice(self.handle)
            lib.hdDisable(hd.HD_FORCE_OUTPUT)      # re-enabled after the next valid frame
            self.forces_on = False
            self._collect(lib.drain(), "hdDisable(HD_FORCE_OUTPUT)")

    def _servo_finished(self, exc: Optional[BaseException]) -> None:
        """The callback returned DONE (from the scheduler thread)."""
        if exc is not None:
            self._record(exc)
        self._running = False
        self.stopped.set()

    def _record(self, exc: BaseException) -> None:
        self.callback_errors += 1
        self.error_log.append(exc)
        if self.callback_error is None:
            self.callback_error = exc
        self.report_fault(exc)

    def _on_hd_errors(self, first) -> int:
        """HD errors drained after a frame (scheduler thread). Returns the callback code."""
        lib = self._lib()
        errors = lib.drain()
        errors.append((int(first.errorCode), int(first.internalErrorCode), int(first.hHD)))
        err = lib.make_error(errors, "servo callback")
        if isinstance(err, HDSafetyError):
            self._safety_tripped = True
            self.forces_on = False
            self._record(err)
            return hd.HD_CALLBACK_CONTINUE
        if isinstance(err, (HDDeviceError, hd.HDLicenseError)):
            self.forces_on = False
            lib.hdDisable(hd.HD_FORCE_OUTPUT)
            lib.drain()
            self._servo_finished(err)
            return hd.HD_CALLBACK_DONE
        self._record(err)                 # usage errors: keep going, it is logged
        return hd.HD_CALLBACK_CONTINUE

    def _watch_frozen(self, j0: float, j1: float, j2: float, getl: hd._Fn) -> bool:
        """Every 64th frame in ``joints=auto``: joint angles bit-identical while the
        encoders moved ≥ 3 counts, twice running, means the driver froze them
        (reported under decimal-comma locales): switch to encoder values. True when
        it switched (this frame on)."""
        enc = self._enc
        getl(hd.HD_CURRENT_ENCODER_VALUES, enc)
        ref, now = self._frozen_ref, (j0, j1, j2, enc[0], enc[1], enc[2])
        self._frozen_ref = now
        if ref is None:
            return False
        moved = max(abs(now[3] - ref[3]), abs(now[4] - ref[4]), abs(now[5] - ref[5])) >= 3
        if moved and now[:3] == ref[:3]:
            self._frozen_hits += 1
            if self._frozen_hits >= 2:
                self._source = JointSource.ENCODERS
                self.joint_source_active = "encoders"
                self.error_log.append(TransportError(
                    "joint angles froze while the encoders moved: switched to encoder values "
                    "(check the locale and the driver; force joints=encoders to skip this check)"))
                return True
        else:
            self._frozen_hits = 0
        return False

    def _joint_readers(self, getd: hd._Fn, getl: hd._Fn) -> dict[JointSource, Callable[[], bool]]:
        """The servo callback's joint reader of each JointSource: it reads the current
        frame's joints into the servo sample and returns False when the frame has no
        usable ones (then the sample keeps the last joints and no torque is sent)."""
        me, ja, enc, joints = self, self._ja, self._enc, self._sample.joints
        scale, A = self.encoder_rad_per_count, _ANGLE_SANE
        JA, EN = hd.HD_CURRENT_JOINT_ANGLES, hd.HD_CURRENT_ENCODER_VALUES

        def read_encoders() -> bool:
            getl(EN, enc)
            joints[0] = enc[0] * scale
            joints[1] = enc[1] * scale
            joints[2] = enc[2] * scale
            me.encoder_frames += 1
            return True

        def read_angles() -> bool:
            getd(JA, ja)
            j0, j1, j2 = ja[0], ja[1], ja[2]
            if -A < j0 < A and -A < j1 < A and -A < j2 < A:
                joints[0] = j0
                joints[1] = j1
                joints[2] = j2
                return True
            return False                 # garbage or NaN: this frame has no joints

        def read_auto() -> bool:
            getd(JA, ja)
            j0, j1, j2 = ja[0], ja[1], ja[2]
            if not (me.frames & 63) and me._watch_frozen(j0, j1, j2, getl):
                me._read_joints = read_encoders      # the angles froze: encoders from now on
                return read_encoders()
            if -A < j0 < A and -A < j1 < A and -A < j2 < A:
                joints[0] = j0
                joints[1] = j1
                joints[2] = j2
                return True
            return read_encoders()       # this frame's angles are unusable: its encoders

        return {JointSource.AUTO: read_auto, JointSource.ANGLES: read_angles,
                JointSource.ENCODERS: read_encoders}

    def _servo_calls(self, lib: hd.HDLibrary) -> _ServoCalls:
        """The servo callback's libHD functions, bound with exact types (``HDLibrary.exact``)."""
        d3, l6, i1 = type(self._ja), type(self._enc), type(self._btn)
        x = lib.exact
        return _ServoCalls(
            make_current=x("hdMakeCurrentDevice", None, hd.HHD), begin=x("hdBeginFrame", None, hd.HHD),
            end=x("hdEndFrame", None, hd.HHD), getd=x("hdGetDoublev", None, hd.HDenum, d3),
            setd=x("hdSetDoublev", None, hd.HDenum, d3), geti=x("hdGetIntegerv", None, hd.HDenum, i1),
            getl=x("hdGetLongv", None, hd.HDenum, l6), get_error=x("hdGetError", hd.HDErrorInfo),
            stamp=x("hdGetSchedulerTimeStamp", hd.HDdouble), enable=x("hdEnable", None, hd.HDenum),
            disable=x("hdDisable", None, hd.HDenum))

    def _make_servo(self, tick: Callable[[RawSample, MotorCommand], object]) -> Callable[[Any], int]:
        """The per-frame callback, run in the vendor's scheduler thread at its rate: read
        the frame into the servo sample (the joints by the JointSource's reader), run
        ``tick``, send its torque. Everything it touches is bound to a local here:
        plain floats, preallocated ctypes buffers, one hdGetError per frame on the
        fast path, no allocation that outlives the frame."""
        lib, h = self._hd()
        make_current, begin, end, getd, setd, geti, getl, get_error, stamp, enable, disable = \
            self._servo_calls(lib)
        me = self
        ga, btn, tq, zero = self._ga, self._btn, self._tq, self._zero
        sample, cmd = self._sample, self._cmd
        gimbal, values = sample.gimbal, cmd.values
        perf, t0 = time.perf_counter, self._t0
        self._source = JointSource.named(self.joint_source)
        self._frozen_ref = None
        self._frozen_hits = 0
        self._read_joints = self._joint_readers(getd, getl)[self._source]
        GA, BT = hd.HD_CURRENT_GIMBAL_ANGLES, hd.HD_CURRENT_BUTTONS
        JT, FO = hd.HD_CURRENT_JOINT_TORQUE, hd.HD_FORCE_OUTPUT
        CONTINUE, DONE = hd.HD_CALLBACK_CONTINUE, hd.HD_CALLBACK_DONE
        T = _TORQUE_SANE

        def absurd_torque() -> None:
            setd(JT, zero)
            me._record(CommandError(f"non-finite or absurd torque {list(values)} mN·m not sent"))

        def stop() -> int:
            """The tick returned False: forces off, the clock stops."""
            make_current(h)
            disable(FO)
            me.forces_on = False
            me._servo_finished(None)
            return DONE

        def arm_forces() -> int:
            """Forces on, once a first valid frame was read (and after a safety trip's reset)."""
            enable(FO)
            e = get_error()
            if e.errorCode:
                return me._on_hd_errors(e)
            me.forces_on = True
            return CONTINUE

        def abort(exc: BaseException, in_frame: bool) -> int:
            """An exception in the frame (nothing may escape into C): torque zero, forces
            off, the clock stops with the exception recorded."""
            try:
                if in_frame:
                    setd(JT, zero)
                    end(h)
                make_current(h)
                disable(FO)
                me.forces_on = False
                lib.drain()
            except BaseException:  # noqa: BLE001
                pass
            me._servo_finished(exc)
            return DONE

        pinned = [False]

        def servo(_data: Any) -> int:
            in_frame = False
            try:
                if not pinned[0]:
                    lib.pin_thread_state()
                    pinned[0] = True
                make_current(h)
                begin(h)
                in_frame = True
                valid = me._read_joints()
                getd(GA, ga)
                gimbal[0] = ga[0]
                gimbal[1] = ga[1]
                gimbal[2] = ga[2]
                geti(BT, btn)
                sample.buttons = btn[0]
                sample.t = perf() - stamp() - t0
                sample.seq += 1
                sample.fresh = valid
                go_on = tick(sample, cmd)
                if valid and cmd.enable and me.forces_on:   # never drive torque from a stale pose
                    v0, v1, v2 = values[0], values[1], values[2]
                    if -T < v0 < T and -T < v1 < T and -T < v2 < T:
                        tq[0] = v0
                        tq[1] = v1
                        tq[2] = v2
                        setd(JT, tq)
                    else:
                        absurd_torque()
                else:
                    setd(JT, zero)
                end(h)
                in_frame = False
                me.frames += 1
                e = get_error()
                if e.errorCode:
                    return me._on_hd_errors(e)
                if go_on is False:
                    return stop()
                if not me.forces_on and valid and not me._safety_tripped:
                    return arm_forces()
                return CONTINUE
            except BaseException as exc:  # noqa: BLE001 - nothing may escape into C
                return abort(exc, in_frame)

        return servo

    def _not_in_scheduler(self, what: str) -> None:
        lib = self.lib
        if lib is not None and lib.in_scheduler_thread():
            raise TransportError(f"{what} cannot run inside the servo callback (the vendor's "
                                 f"scheduler thread would wait for itself)")

    def __del__(self) -> None:  # a forgotten close() must not leave forces on
        try:
            if self.handle is not None and not (self.lib and self.lib.in_scheduler_thread()):
                self.close()
        except Exception:  # noqa: BLE001
            pass


@contextlib.contextmanager
def _c_numeric_locale():
    """LC_NUMERIC = "C" while the driver initialises: a decimal-comma locale has
    been reported to make the vendor driver return constant arm positions."""
    try:
        previous = locale.setlocale(locale.LC_NUMERIC)
    except locale.Error:
        previous = None
    if previous in (None, "C", "POSIX"):
        yield
        return
    locale.setlocale(locale.LC_NUMERIC, "C")
    try:
        yield
    finally:
        locale.setlocale(locale.LC_NUMERIC, previous)


def _no_reader() -> bool:
    """The joint reader before the servo callback is made (never called by it)."""
    return False


def _sane_torque(v: float) -> float:
    return v if -_TORQUE_SANE < v < _TORQUE_SANE else 0.0
