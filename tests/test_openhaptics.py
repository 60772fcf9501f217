"""The OpenHaptics shim (hdapi + OpenHapticsTransport) against the stand-in libHD.

The stand-in is compiled from C into a temporary directory; the real shim
loads it through ctypes exactly as it would load the vendor's libHD.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import re
import statistics
import sys
import threading
import time

import pytest

from hapticbridge import kinematics as kin
from hapticbridge.errors import DeviceLost, TransportError, URLError
from hapticbridge.openhaptics import hdapi as hd
from hapticbridge.openhaptics.standin import SOURCE, StandIn
from hapticbridge.transports.base import parse_url
from hapticbridge.transports.openhaptics import JointSource, OpenHapticsTransport

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="the stand-in builds with a POSIX cc")

L1, L2, L3 = kin.OMNI.l1, kin.OMNI.l2, kin.OMNI.l3  # the stand-in's lengths (135 mm each)


@pytest.fixture
def libpath(standin_libpath):
    return standin_libpath


@pytest.fixture
def si(libpath):
    s = StandIn(libpath)
    s.reset()
    yield s
    s.reset()


@pytest.fixture
def open_t(libpath, si):
    """Factory: open a transport on the stand-in; all are closed afterwards."""
    made = []

    def factory(name: str = "", query: str = "", start: bool = True) -> OpenHapticsTransport:
        url = f"openhaptics:{name}?lib={libpath}" + (f"&{query}" if query else "")
        t = OpenHapticsTransport(parse_url(url))
        made.append(t)
        if start:
            t.open()
        return t

    yield factory
    for t in made:
        t.close()
    assert not si.scheduler_running()
    assert si.active_callbacks() == 0


def wait_until(pred, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


class Recorder:
    """A trivial tick: records what it saw and writes a fixed torque."""

    def __init__(self, torque=(0.0, 0.0, 0.0), enable=True, fail_at=None, lib=None):
        self.n = 0
        self.samples = []
        self.torque = torque
        self.enable = enable
        self.fail_at = fail_at
        self.lib = lib
        self.positions = []

    def __call__(self, sample, cmd):
        self.n += 1
        if self.fail_at is not None and self.n >= self.fail_at:
            raise RuntimeError("boom in the tick")
        self.samples.append(sample.copy())
        if self.lib is not None:  # inside the frame: the vendor's own position
            p = (ctypes.c_double * 3)()
            self.lib.hdGetDoublev(hd.HD_CURRENT_POSITION, p)
            self.positions.append(tuple(p))
        cmd.values[0], cmd.values[1], cmd.values[2] = self.torque
        cmd.enable = self.enable


def thread_states() -> int:
    """Python thread states of this interpreter (call with no scheduler running)."""
    api = ctypes.pythonapi
    api.PyInterpreterState_Get.restype = ctypes.c_void_p
    api.PyInterpreterState_ThreadHead.restype = ctypes.c_void_p
    api.PyInterpreterState_ThreadHead.argtypes = [ctypes.c_void_p]
    api.PyThreadState_Next.restype = ctypes.c_void_p
    api.PyThreadState_Next.argtypes = [ctypes.c_void_p]
    n, ts = 0, api.PyInterpreterState_ThreadHead(api.PyInterpreterState_Get())
    while ts:
        n += 1
        ts = api.PyThreadState_Next(ts)
    return n


# ---- the binding ---------------------------------------------------------------------------
def test_constants_match_the_stand_in_headers():
    """Every HD_* #define of the C stand-in has the same value in hdapi."""
    defines = re.findall(r"#define (HD_\w+) (0x[0-9A-Fa-f]+|\d+)u?\b", SOURCE.read_text())
    assert len(defines) > 60
    for name, value in defines:
        if name == "HD_LAST_OFFSET":
            continue
        assert getattr(hd, name) == int(value, 0), name
    assert hd.HD_INVALID_HANDLE == 0xFFFFFFFF and hd.HD_BAD_HANDLE == 0x0104
    assert hd.HD_DEFAULT_SCHEDULER_PRIORITY == 0xFFFF // 2
    assert hd.HD_LAST_JOINT_ANGLES == hd.HD_CURRENT_JOINT_ANGLES + 0x200


def test_every_prototype_is_declared(libpath):
    lib = hd.load_library(libpath)
    for name, (restype, argtypes) in hd.PROTOTYPES.items():
        fn = getattr(lib, name)
        assert fn.restype is restype and fn.argtypes == argtypes, name
    assert ctypes.sizeof(lib.hdScheduleAsynchronous.restype) == ctypes.sizeof(ctypes.c_ulong)
    assert lib.hdGetError.restype is hd.HDErrorInfo
    assert hd.error_name(0x0302) == "HD_COMM_ERROR"
    assert hd.error_name(0x0999) == "HD_UNKNOWN_0x0999"


def test_check_drains_and_raises_the_root_cause(libpath, si):
    lib = hd.load_library(libpath)
    lib.drain()
    lib.hdGetDoublev(0x1234, (ctypes.c_double * 3)())      # no device: invalid operation
    with pytest.raises(hd.HDUsageError) as ei:
        lib.check("hdGetDoublev(0x1234)")
    assert ei.value.code == hd.HD_INVALID_OPERATION
    assert ei.value.name == "HD_INVALID_OPERATION"
    assert "hdGetDoublev(0x1234)" in str(ei.value)
    assert lib.drain() == []                                   # drained, not left behind
    h = lib.hdInitDevice(None)
    try:
        lib.hdGetDoublev(0x1234, (ctypes.c_double * 3)())    # a device now: invalid enum
        lib.hdBeginFrame(h)
        lib.hdBeginFrame(h)                                    # illegal begin
        lib.hdEndFrame(h)
        errs = lib.drain()
        assert [e[0] for e in errs] == [hd.HD_INVALID_ENUM, hd.HD_ILLEGAL_BEGIN]
        err = lib.make_error(errs, "x")
        assert err.code == hd.HD_INVALID_ENUM and len(err.errors) == 2
    finally:
        lib.hdDisableDevice(h)


# ---- library lookup --------------------------------------------------------------------------
def test_missing_library_says_what_was_tried_and_how_to_install(tmp_path, monkeypatch):
    missing = tmp_path / "nowhere" / "libHD.so"
    with pytest.raises(hd.LibraryNotFoundError) as ei:
        OpenHapticsTransport(parse_url(f"openhaptics:?lib={missing}")).open()
    msg = str(ei.value)
    assert str(missing) in msg and "Install" in msg and hd.ENV_VAR in msg
    assert isinstance(ei.value, TransportError)

    monkeypatch.setenv(hd.ENV_VAR, str(missing))
    with pytest.raises(hd.LibraryNotFoundError, match=hd.ENV_VAR):
        hd.load_library()

    monkeypatch.delenv(hd.ENV_VAR)
    monkeypatch.setattr(hd, "library_candidates", lambda: ["libHD_not_installed_here.so"])
    with pytest.raises(hd.LibraryNotFoundError) as ei:
        OpenHapticsTransport(parse_url("openhaptics:")).open()
    tried = [c for c, _ in ei.value.tried]
    assert "libHD_not_installed_here.so" in tried and f"${hd.ENV_VAR}" in tried


@pytest.mark.slow
def test_not_an_hd_library_is_refused():
    with pytest.raises(hd.LibraryNotFoundError, match="missing hdInitDevice"):
        hd.load_library(ctypes.util.find_library("m") or "libm.so.6")


def test_environment_variable_finds_the_library(libpath, si, monkeypatch):
    monkeypatch.setenv(hd.ENV_VAR, libpath)
    t = OpenHapticsTransport(parse_url("openhaptics:"))
    t.open()
    try:
        assert t.info().extra["library"] == libpath
    finally:
        t.close()


def test_url_options_are_checked(libpath):
    t = OpenHapticsTransport(parse_url(f"openhaptics:Device2?lib={libpath}&rate=500&joints=encoders"))
    assert (t.device_name, t.lib_path, t.rate_hz, t.joint_source) == ("Device2", libpath, 500, "encoders")
    for bad in ("colour=red", "rate=abc", "rate=5", "joints=maybe", "calibrate=never"):
        with pytest.raises(URLError):
            OpenHapticsTransport(parse_url(f"openhaptics:?lib={libpath}&{bad}"))


# ---- open / close -------------------------------------------------------------------------------
def test_open_close_100_times_without_leaks(libpath, si):
    states_before, threads_before = thread_states(), threading.active_count()
    fds_before = len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else None
    url = parse_url(f"openhaptics:?lib={libpath}")
    for i in range(100):
        t = OpenHapticsTransport(url)
        t.open()
        assert t.handle == 0 and si.is_initialized(0) and si.scheduler_running()
        if i % 10 == 0:                        # a servo clock now and then
            rec = Recorder(torque=(1.0, 2.0, 3.0))
            t.start_clock(rec)
            assert wait_until(lambda: rec.n >= 3)
            t.stop_clock()
        t.close()
        t.close()                              # idempotent
        assert not si.is_initialized(0) and not si.scheduler_running()
        assert t.close_errors == []
    assert si.active_callbacks() == 0
    assert si.applied_torque(0) == (0.0, 0.0, 0.0)
    assert thread_states() == states_before    # the pinned scheduler thread state was released
    assert threading.active_count() == threads_before
    if fds_before is not None:
        assert len(os.listdir("/proc/self/fd")) == fds_before


def test_info_reports_identity_and_nominal_forces(open_t, libpath):
    t = open_t()
    info = t.info()
    assert (info.model, info.serial, info.firmware) == ("PHANTOM Omni", "STANDIN-00001", "192")
    assert info.clock == "callback" and info.transport == "openhaptics"
    assert info.extra["nominal_max_force"] == pytest.approx(3.3)
    assert info.extra["nominal_max_continuous_force"] == pytest.approx(0.88)
    assert info.extra["calibration"] == "HD_CALIBRATION_OK"
    assert info.extra["max_force_clamping"] is True
    assert info.extra["library"] == libpath


@pytest.mark.parametrize("code, cls", [
    (hd.HD_COMM_CONFIG_ERROR, hd.HDDeviceError),
    (hd.HD_TIMER_ERROR, hd.HDDeviceError),
    (hd.HD_INVALID_LICENSE, hd.HDLicenseError),
    (hd.HD_INVALID_VALUE, hd.HDUsageError),
    (hd.HD_WARM_MOTORS, hd.HDSafetyError),
])
def test_init_failures_map_to_exceptions(open_t, si, code, cls):
    si.fail_init(code, 4242)
    t = open_t(start=False)
    with pytest.raises(cls) as ei:
        t.open()
    e = ei.value
    assert (e.code, e.name, e.internal_code) == (code, hd.error_name(code), 4242)
    assert isinstance(e, hd.HDError) and isinstance(e, TransportError)
    assert isinstance(e, DeviceLost) == (cls is hd.HDDeviceError)
    assert f"0x{code:04X}" in str(e) and "hdInitDevice" in str(e)
    assert t.handle is None and not si.scheduler_running()
    t.open()                                   # one-shot failure: the next open works
    assert t.is_open


def test_unknown_and_busy_devices(open_t, si):
    with pytest.raises(hd.HDDeviceError) as ei:
        open_t("NoSuchDevice")
    assert ei.value.name == "HD_DEVICE_FAULT"
    open_t("Device2")
    with pytest.raises(hd.HDDeviceError) as ei:
        open_t("Device2")
    assert ei.value.name == "HD_DEVICE_ALREADY_INITIATED"


# ---- calibration ----------------------------------------------------------------------------------
def test_inkwell_needed_gives_a_clear_message(open_t, si):
    si.set_calibration(0, hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT)
    t = open_t(start=False)
    with pytest.raises(hd.CalibrationError, match="inkwell") as ei:
        t.open()
    assert ei.value.status == hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT
    assert not si.is_initialized(0) and not si.scheduler_running()


def test_docking_the_stylus_while_waiting_calibrates(open_t, si):
    si.set_calibration(0, hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT, hd.HD_CALIBRATION_INKWELL)
    timer = threading.Timer(0.2, si.set_inkwell, (0, True))
    timer.start()
    try:
        t = open_t(query="calibration_timeout=10")
    finally:
        timer.cancel()
    assert t.calibration_status == "HD_CALIBRATION_OK"


def test_calibration_update_uses_the_supported_style(open_t, si):
    si.set_calibration(0, hd.HD_CALIBRATION_NEEDS_UPDATE, hd.HD_CALIBRATION_INKWELL)
    assert open_t().calibration_status == "HD_CALIBRATION_OK"
    si.set_calibration(1, hd.HD_CALIBRATION_NEEDS_UPDATE, hd.HD_CALIBRATION_ENCODER_RESET)
    with pytest.raises(hd.CalibrationError, match="calibrate=reset"):
        open_t("Device2")
    assert open_t("Device2", "calibrate=reset").calibration_status == "HD_CALIBRATION_OK"


# ---- the servo callback ----------------------------------------------------------------------------
def test_callback_runs_at_the_scheduler_rate_and_follows_the_arm(open_t, si, libpath):
    lib = hd.load_library(libpath)
    si.set_path(0, centre=(0.1, 0.5, 0.8), amp=(0.3, 0.2, 0.25), freq_hz=(1.0, 1.5, 0.7))
    si.set_gimbal(0, (0.4, -0.2, 1.1))
    si.set_buttons(0, hd.HD_DEVICE_BUTTON_1 | hd.HD_DEVICE_BUTTON_2)
    t = open_t()
    rec = Recorder(lib=lib)
    frames0 = si.frames(0)
    t.start_clock(rec)
    time.sleep(2.0)
    t.stop_clock()
    n = rec.n
    assert n > 500                                             # it ran for the 2 s
    assert si.frames(0) - frames0 == n + 1                     # every frame was a callback (+1: zeroing)
    seqs = [s.seq for s in rec.samples]
    assert seqs == list(range(seqs[0], seqs[0] + n))           # none dropped
    dts = [b.t - a.t for a, b in zip(rec.samples, rec.samples[1:])]
    assert statistics.median(dts) == pytest.approx(1e-3, rel=0.25)
    j0s = [s.joints[0] for s in rec.samples]
    assert max(j0s) - min(j0s) > 0.4                           # the scripted arm moved, we followed
    for s, p_hd in zip(rec.samples, rec.positions):
        q = (-s.joints[0], s.joints[1], s.joints[2])           # θ1 = −j0, θ2 = j1, θ3 = j2
        # p_base = (l2 + z_hd, x_hd, l1 − l3 + y_hd), hd in mm
        base = (L2 + p_hd[2] / 1000.0, p_hd[0] / 1000.0, L1 - L3 + p_hd[1] / 1000.0)
        assert base == pytest.approx(kin.fk_fast(*q), abs=1e-9)   # vendor mm ↔ base m
        assert s.gimbal == [0.4, -0.2, 1.1]
        assert s.buttons == 3
    assert all(s.fresh for s in rec.samples)


def test_scheduler_rate_follows_the_option(open_t, si):
    t = open_t(query="rate=500")
    rec = Recorder()
    t.start_clock(rec)
    assert wait_until(lambda: rec.n >= 200)
    t.stop_clock()
    assert si.dll.standin_scheduler_rate() == 500.0
    dts = [b.t - a.t for a, b in zip(rec.samples, rec.samples[1:])]
    assert statistics.median(dts) == pytest.approx(2e-3, rel=0.25)


def test_torques_arrive_in_mNm_with_vendor_signs_after_a_valid_frame(open_t, si):
    si.set_joint_angles(0, (0.0, 0.5, 0.8))
    t = open_t()
    enabled_seen = []
    rec = Recorder(torque=(40.0, -25.5, 3.25))
    orig = rec.__call__

    def tick(sample, cmd):
        enabled_seen.append(si.is_enabled(0, hd.HD_FORCE_OUTPUT))
        orig(sample, cmd)

    t.start_clock(tick)
    assert wait_until(lambda: rec.n >= 200)
    assert si.last_torque(0) == (40.0, -25.5, 3.25)
    assert si.applied_torque(0) == (40.0, -25.5, 3.25)
    assert enabled_seen[0] is False and enabled_seen[-1] is True      # only after a first valid frame
    assert si.is_enabled(0, hd.HD_MAX_FORCE_CLAMPING)                  # the vendor's clamping stays on
    jd = si.joint_velocities(0)
    assert jd[0] > 0 and jd[1] < 0 and jd[2] > 0                        # the arm moves under them
    t.stop_clock()
    assert si.applied_torque(0) == (0.0, 0.0, 0.0)


def test_disabled_command_sends_zero(open_t, si):
    t = open_t()
    rec = Recorder(torque=(40.0, 40.0, 40.0), enable=False)
    t.start_clock(rec)
    assert wait_until(lambda: rec.n >= 20)
    assert si.last_torque(0) == (0.0, 0.0, 0.0)


def test_exception_in_tick_zeroes_forces_and_stops_cleanly(open_t, si):
    t = open_t()
    rec = Recorder(torque=(30.0, 30.0, 30.0), fail_at=50)
    t.start_clock(rec)
    assert wait_until(t.stopped.is_set)
    assert isinstance(t.callback_error, RuntimeError) and "boom" in str(t.callback_error)
    assert si.active_callbacks() == 0
    assert si.last_torque(0) == (0.0, 0.0, 0.0)
    assert si.applied_torque(0) == (0.0, 0.0, 0.0)
    assert not si.is_enabled(0, hd.HD_FORCE_OUTPUT)
    with pytest.raises(RuntimeError, match="boom"):
        from hapticbridge.types import RawSample
        t.read(RawSample())
    t.close()
    assert not si.scheduler_running() and not si.is_initialized(0)


def test_tick_returning_false_stops(open_t, si):
    t = open_t()
    calls = []

    def tick(sample, cmd):
        calls.append(1)
        return len(calls) < 10

    t.start_clock(tick)
    assert wait_until(t.stopped.is_set)
    assert len(calls) == 10 and t.callback_error is None and si.active_callbacks() == 0


def test_comm_error_mid_stream_stops_and_surfaces(open_t, si):
    from hapticbridge.types import RawSample
    t = open_t()
    rec = Recorder(torque=(10.0, 0.0, 0.0))
    t.start_clock(rec)
    assert wait_until(lambda: rec.n >= 20)
    si.inject_error(0, hd.HD_COMM_ERROR, 99)
    assert wait_until(t.stopped.is_set)
    err = t.callback_error
    assert isinstance(err, hd.HDDeviceError) and isinstance(err, DeviceLost)
    assert (err.name, err.internal_code) == ("HD_COMM_ERROR", 99)
    assert si.applied_torque(0) == (0.0, 0.0, 0.0)
    with pytest.raises(DeviceLost):
        t.read(RawSample())


def test_exceeded_max_velocity_cuts_forces_until_re_enabled(open_t, si):
    t = open_t()
    rec = Recorder(torque=(5.0, 5.0, 5.0))
    t.start_clock(rec)
    assert wait_until(lambda: si.applied_torque(0) == (5.0, 5.0, 5.0))
    si.inject_error(0, hd.HD_EXCEEDED_MAX_VELOCITY, 7)
    assert wait_until(lambda: t.callback_error is not None)
    assert isinstance(t.callback_error, hd.HDSafetyError)
    assert t.callback_error.name == "HD_EXCEEDED_MAX_VELOCITY"
    n = rec.n
    assert wait_until(lambda: rec.n > n + 20)                   # still running
    assert not t.stopped.is_set()
    assert si.last_torque(0) == (0.0, 0.0, 0.0) and not t.forces_on
    t.enable_forces()
    assert wait_until(lambda: si.applied_torque(0) == (5.0, 5.0, 5.0))
    with pytest.raises(hd.HDSafetyError):
        t.raise_pending()
    t.raise_pending()                                           # reported once


def test_schedule_handle_is_kept_whole(open_t, si):
    t = open_t()
    t.start_clock(Recorder())
    assert t._sched_handle > 2 ** 32                            # the stand-in's handles need 64 bits
    assert si.active_callbacks() == 1
    t.stop_clock()
    assert si.active_callbacks() == 0 and t.close_errors == []


def test_encoder_fallback_when_joint_angles_are_garbage(open_t, si):
    pose = (0.25, 0.6, 0.9)
    si.set_joint_angles(0, pose)
    si.set_garbage_joint_angles(0, True)
    t = open_t()
    rec = Recorder(torque=(1.0, 1.0, 1.0))
    t.start_clock(rec)
    assert wait_until(lambda: rec.n >= 20)
    t.stop_clock()
    step = 2 * math.pi / 15000
    assert rec.samples[-1].joints == pytest.approx(pose, abs=step)
    assert t.encoder_frames >= 20 and t.forces_on is False     # stopped: forces off again


def test_joints_angles_only_never_enables_forces_on_garbage(open_t, si):
    si.set_garbage_joint_angles(0, True)
    t = open_t(query="joints=angles")
    rec = Recorder(torque=(9.0, 9.0, 9.0))
    t.start_clock(rec)
    assert wait_until(lambda: rec.n >= 30)
    assert not any(s.fresh for s in rec.samples)
    assert not si.is_enabled(0, hd.HD_FORCE_OUTPUT)
    assert si.applied_torque(0) == (0.0, 0.0, 0.0)


def test_joints_encoders_reads_every_frame_from_the_encoders(open_t, si):
    pose = (0.25, 0.6, 0.9)
    si.set_joint_angles(0, pose)
    si.set_garbage_joint_angles(0, True)                        # never read in this mode
    t = open_t(query="joints=encoders")
    rec = Recorder()
    t.start_clock(rec)
    assert wait_until(lambda: rec.n >= 20)
    t.stop_clock()
    assert all(s.fresh for s in rec.samples)
    assert rec.samples[-1].joints == pytest.approx(pose, abs=2 * math.pi / 15000)
    assert t.encoder_frames == t.frames >= 20
    assert t._source is JointSource.ENCODERS and t.joint_source_active == "encoders"


def test_the_joint_sources_are_the_joints_options_words():
    opt = next(o for o in OpenHapticsTransport.options if o.name == "joints")
    assert opt.choices == tuple(s.name.lower() for s in JointSource)
    assert [JointSource.named(w) for w in opt.choices] == list(JointSource)


def test_two_devices_update_independently(open_t, si):
    si.set_joint_angles(0, (0.1, 0.2, 0.3))
    si.set_joint_angles(1, (-0.4, 0.9, 1.2))
    t0 = open_t("")
    with pytest.raises(TransportError, match="already runs at 1000 Hz"):
        open_t("Device2", "rate=500")                           # one scheduler for all
    assert not si.is_initialized(1) and si.scheduler_running()
    t1 = open_t("Device2")
    assert (t0.handle, t1.handle) == (0, 1)
    assert t1.info().model == "Touch" and t1.info().serial == "STANDIN-00002"
    # tiny torques (mN·m): they arrive, yet barely move the arms over the test
    r0, r1 = Recorder(torque=(0.001, 0.002, 0.003)), Recorder(torque=(-0.004, -0.005, -0.006))
    t0.start_clock(r0)
    t1.start_clock(r1)
    assert wait_until(lambda: r0.n >= 30 and r1.n >= 30)
    assert r0.samples[-1].joints == pytest.approx([0.1, 0.2, 0.3], abs=1e-4)
    assert r1.samples[-1].joints == pytest.approx([-0.4, 0.9, 1.2], abs=1e-4)
    assert si.last_torque(0) == (0.001, 0.002, 0.003)
    assert si.last_torque(1) == (-0.004, -0.005, -0.006)
    si.set_joint_angles(1, (0.5, 0.5, 0.5))
    n1 = r1.n
    assert wait_until(lambda: r1.n > n1 + 5)
    assert r1.samples[-1].joints == pytest.approx([0.5, 0.5, 0.5], abs=1e-4)
    assert r0.samples[-1].joints == pytest.approx([0.1, 0.2, 0.3], abs=1e-4)
    t0.close()                                                  # the other keeps running
    n1 = r1.n
    assert si.scheduler_running() and wait_until(lambda: r1.n > n1 + 5)


def test_read_and_write_outside_the_callback_clock(open_t, si):
    from hapticbridge.types import MotorCommand, RawSample
    si.set_joint_angles(0, (0.3, 0.4, 0.5))
    si.set_buttons(0, hd.HD_DEVICE_BUTTON_2)
    t = open_t()
    s = RawSample()
    assert t.read(s) is True
    assert s.joints == [0.3, 0.4, 0.5] and s.buttons == 2
    cmd = MotorCommand()
    cmd.values[:] = [7.0, -8.0, 9.0]
    cmd.enable = True
    t.write(cmd)
    assert si.last_torque(0) == (7.0, -8.0, 9.0)


def test_a_dropped_transport_keeps_its_scheduled_callback_alive(open_t, si):
    import gc
    import weakref
    t = open_t()
    rec = Recorder()
    t.start_clock(rec)
    ref = weakref.ref(t)
    del t
    gc.collect()                                  # the vendor holds a raw pointer only
    n = rec.n
    assert wait_until(lambda: rec.n > n + 20)     # still called, no crash
    assert ref() is not None
    ref().close()
    assert not si.scheduler_running()


def test_blocking_calls_from_inside_the_tick_are_refused(open_t, si):
    from hapticbridge.types import RawSample
    t = open_t()

    def tick(sample, cmd):
        t.read(RawSample())                       # fine: the latest frame, no waiting
        t.close()                                 # would make the scheduler wait for itself

    t.start_clock(tick)
    assert wait_until(t.stopped.is_set)
    assert isinstance(t.callback_error, TransportError)
    assert "inside the servo callback" in str(t.callback_error)


@pytest.mark.slow
def test_an_exception_at_top_level_still_closes_the_device(libpath):
    """Interpreter exit (here: an uncaught exception) zeroes forces, stops the
    scheduler and disables the device."""
    import subprocess
    import textwrap
    script = textwrap.dedent(f"""
        import atexit
        from hapticbridge.openhaptics.standin import StandIn
        si = StandIn({libpath!r})
        atexit.register(lambda: print("AFTER", si.scheduler_running(), si.is_initialized(0),
                                      si.applied_torque(0), flush=True))
        import time
        from hapticbridge.transports.base import parse_url
        from hapticbridge.transports.openhaptics import OpenHapticsTransport
        t = OpenHapticsTransport(parse_url("openhaptics:?lib={libpath}"))
        t.open()
        def tick(s, c):
            c.values[0] = 5.0
            c.enable = True
        t.start_clock(tick)
        while si.applied_torque(0)[0] != 5.0:
            time.sleep(0.01)
        print("RUNNING", flush=True)
        raise RuntimeError("the user's script died")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "the user's script died" in proc.stderr
    assert "RUNNING" in proc.stdout
    assert "AFTER False False (0.0, 0.0, 0.0)" in proc.stdout


def test_stand_in_follows_the_vendor_conventions(libpath, si):
    """The stand-in itself: vendor frame in mm, column-major transform, encoder
    counts, frames latch state, and state access only inside a frame."""
    lib = hd.load_library(libpath)
    lib.drain()
    j = (0.3, 0.7, 0.4)
    si.set_joint_angles(0, j)
    si.set_gimbal(0, (0.1, -0.2, 0.3))
    h = lib.hdInitDevice(None)
    try:
        d3, d16, l6 = (ctypes.c_double * 3)(), (ctypes.c_double * 16)(), (ctypes.c_long * 6)()
        lib.hdGetDoublev(hd.HD_CURRENT_POSITION, d3)             # outside a frame
        assert [e[0] for e in lib.drain()] == [hd.HD_INVALID_OPERATION]
        lib.hdBeginFrame(h)
        lib.hdGetDoublev(hd.HD_CURRENT_POSITION, d3)
        x_hd, y_hd, z_hd = d3
        lib.hdGetDoublev(hd.HD_CURRENT_TRANSFORM, d16)
        lib.hdGetLongv(hd.HD_CURRENT_ENCODER_VALUES, l6)
        last = (ctypes.c_double * 3)()
        lib.hdGetDoublev(hd.HD_LAST_JOINT_ANGLES, last)
        si.set_joint_angles(0, (0.0, 0.5, 0.5))                  # not seen until the next frame
        lib.hdGetDoublev(hd.HD_CURRENT_JOINT_ANGLES, d3)
        assert tuple(d3) == j and tuple(last) == j
        lib.hdEndFrame(h)
        lib.check("frame")
        x, y, z = kin.fk_fast(-j[0], j[1], j[2])                 # θ1 = −j0
        assert (x_hd, y_hd, z_hd) == pytest.approx((y * 1e3, (z - L1 + L3) * 1e3, (x - L2) * 1e3))
        assert tuple(d16[12:15]) == pytest.approx((x_hd, y_hd, z_hd)) and d16[15] == 1.0
        assert list(l6[:3]) == [round(v * 15000 / (2 * math.pi)) for v in j]
        assert l6[4] == round(2048 - 0.2 / math.radians(0.0735))
        lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, d3)         # outside a frame
        assert [e[0] for e in lib.drain()] == [hd.HD_INVALID_OPERATION]
    finally:
        lib.hdDisableDevice(h)


def test_driver_initialises_under_the_c_numeric_locale(open_t, si):
    import locale
    previous = locale.setlocale(locale.LC_NUMERIC)
    # a numeric locale other than "C" to switch away from; glibc always has C.UTF-8,
    # and without any, the application's own "C" must still be the one restored
    app_locale = "C"
    for name in ("C.UTF-8", "C.utf8", "en_US.UTF-8", "de_DE.UTF-8"):
        try:
            app_locale = locale.setlocale(locale.LC_NUMERIC, name)
            break
        except locale.Error:
            continue
    try:
        open_t()
        assert si.init_locale() == "C"                               # the driver saw "C"
        assert locale.setlocale(locale.LC_NUMERIC) == app_locale     # restored after init
    finally:
        locale.setlocale(locale.LC_NUMERIC, previous)


def test_frozen_joint_angles_switch_to_encoders(open_t, si):
    si.set_path(0, centre=(0.0, 0.6, 0.9), amp=(0.3, 0.2, 0.2), freq_hz=(2.0, 2.0, 2.0))
    t = open_t()
    seen = []

    def tick(sample, cmd):                       # what we read and the arm's true angles
        seen.append((list(sample.joints), si.joint_angles(0)))

    t.start_clock(tick)
    assert wait_until(lambda: len(seen) >= 100)
    assert t.joint_source_active == "angles"
    si.set_frozen_joint_angles(0, True)
    assert wait_until(lambda: t.joint_source_active == "encoders")
    n = len(seen)
    assert wait_until(lambda: len(seen) > n + 50)
    t.stop_clock()
    step = 2 * math.pi / 15000
    for got, truth in seen[n + 1:]:
        assert got == pytest.approx(truth, abs=step)            # following the arm again
    assert max(g[0] for g, _ in seen[n:]) - min(g[0] for g, _ in seen[n:]) > 0.01
    assert t.info().extra["joint_source_active"] == "encoders"
    assert any("froze" in str(e) for e in t.error_log)
    assert t.callback_error is None                              # a notice, not a failure
