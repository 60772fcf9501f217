"""End to end: ``hb.open("openhaptics:?lib=…")`` through the whole pipeline, on the stand-in libHD."""
from __future__ import annotations

import sys

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import kinematics as kin
from hapticbridge.openhaptics import hdapi as hd
from hapticbridge.openhaptics.standin import StandIn

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="the stand-in builds with a POSIX cc")


@pytest.fixture
def libpath(standin_libpath):
    return standin_libpath


@pytest.fixture
def si(libpath):
    s = StandIn(libpath)
    s.reset()
    yield s
    s.reset()
    assert not s.scheduler_running() and s.active_callbacks() == 0


def hold_pose(si, dev, pose):
    """A scripted path of zero amplitude: the arm stays at ``pose`` whatever the torques."""
    si.set_path(dev, centre=pose, amp=(0.0, 0.0, 0.0), freq_hz=(0.0, 0.0, 0.0))


def test_state_follows_the_arm_in_si_units(libpath, si):
    pose = (0.3, 0.45, 0.85)                      # vendor j0..j2 (rad)
    hold_pose(si, 0, pose)
    with hb.open(f"openhaptics:?lib={libpath}") as dev:
        assert dev.clock == "callback"
        st = dev.run(0.3)
        for _ in range(50):                      # a loaded machine may tick less: let the
            if st.tick >= 300:                   # estimator see enough frames to settle
                break
            st = dev.run(0.1)
        q = (-pose[0], pose[1], pose[2])          # θ1 = −j0, θ2 = j1, θ3 = j2
        assert st.q == pytest.approx(q, abs=1e-6)
        assert st.position == pytest.approx(kin.fk_fast(*q), abs=1e-6)   # metres, base frame
        assert np.linalg.norm(st.position) < 0.5
        assert st.raw == pytest.approx(pose)
        info = dev.info()
        assert info.model == "PHANTOM Omni" and info.extra["nominal_max_force"] == pytest.approx(3.3)
        assert dev.stats()["ticks"] >= 300
    assert not si.is_initialized(0)


def test_servo_jf_arrives_in_vendor_mNm(libpath, si):
    hold_pose(si, 0, (0.0, 0.5, 0.8))
    with hb.open(f"openhaptics:?lib={libpath}") as dev:
        dev.run(0.05)
        dev.servo_jf((0.012, -0.02, 0.031))       # N·m at the model joints
        dev.run(0.1)
        assert si.last_torque(0) == pytest.approx((-12.0, -20.0, 31.0))   # (−τ1, τ2, τ3)·1000
        assert si.is_enabled(0, hd.HD_MAX_FORCE_CLAMPING)
    assert si.applied_torque(0) == (0.0, 0.0, 0.0)


def test_comm_error_surfaces_as_device_lost(libpath, si):
    hold_pose(si, 0, (0.0, 0.5, 0.8))
    with hb.open(f"openhaptics:?lib={libpath}") as dev:
        dev.run(0.05)
        si.inject_error(0, hd.HD_COMM_ERROR, 5)
        with pytest.raises(hb.DeviceLost) as ei:
            dev.run(3.0)
        err = dev.transport.callback_error
        assert isinstance(err, hd.HDDeviceError) and err.name == "HD_COMM_ERROR"
        assert ei.value.__cause__ is err                         # the root cause travels with it
    assert not si.is_initialized(0) and si.applied_torque(0) == (0.0, 0.0, 0.0)


def test_two_devices_through_open(libpath, si):
    hold_pose(si, 0, (0.1, 0.3, 0.6))
    hold_pose(si, 1, (-0.2, 0.7, 1.0))
    with hb.open(f"openhaptics:?lib={libpath}") as a, hb.open(f"openhaptics:Device2?lib={libpath}") as b:
        a.start()
        b.start()
        sa, sb = a.run(0.2), b.run(0.2)
        assert sa.q == pytest.approx((-0.1, 0.3, 0.6), abs=1e-6)
        assert sb.q == pytest.approx((0.2, 0.7, 1.0), abs=1e-6)
        assert b.info().model == "Touch"


def test_the_url_rate_runs_the_scheduler_and_the_servo_at_it(libpath, si):
    with hb.open(f"openhaptics:?lib={libpath}&rate=500") as dev:   # what the README's rate= says
        assert dev.rate_hz == 500.0 and dev.period == 0.002            # the pipeline's dt too
        dev.run(0.05)
        assert si.dll.standin_scheduler_rate() == 500.0
        assert dev.info().extra["rate_hz"] == 500
    with hb.open(f"openhaptics:?lib={libpath}", rate_hz=500) as dev:  # the same from open()
        dev.run(0.05)
        assert si.dll.standin_scheduler_rate() == 500.0
    with pytest.raises(hb.URLError, match="differs from the servo rate 1000 Hz"):
        hb.open(f"openhaptics:?lib={libpath}&rate=500", rate_hz=1000)  # two rates: which one?
    assert not si.is_initialized(0)


def test_a_rate_the_driver_refuses_is_one_clear_error(libpath, si):
    with pytest.raises(hb.HapticBridgeError, match=r"hdSetSchedulerRate\(5000\)") as ei:
        hb.open(f"openhaptics:?lib={libpath}&rate=5000")     # the stand-in, like a device, refuses it
    assert "HD_INVALID_VALUE" in str(ei.value)
    assert not si.is_initialized(0) and not si.scheduler_running()
