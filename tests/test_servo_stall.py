"""A servo loop that stalls (the OS deschedules it for 10-50 ms on a loaded machine):
the estimate after the gap and the velocity guard on a host-clock mock://.

The host-clock runs use the real MockTransport, Pipeline, estimator and controller on a
virtual wall clock (``mock.perf_counter`` replaced by a counter the test advances), so
the stalls are exact and the runs are a pure function of the schedule: no wall-clock
timing is asserted.
"""
from __future__ import annotations

import math

import pytest

import hapticbridge as hb
from hapticbridge.estimation import JointEstimator
from hapticbridge.model import OMNI
from hapticbridge.transports import mock as mock_module

DT = 0.001


@pytest.mark.parametrize("gap", [0.005, 0.0125, 0.0175, 0.03, 0.05])
def test_velocity_after_a_gap_is_no_faster_than_the_motion(gap):
    """The arm was estimated at +1 rad/s and moved at a mean -1 rad/s over the gap: the
    new velocity lies between the two (the 1 ms gain gave -1.36 rad/s after 17.5 ms and
    -2.4 after 50 ms), and the position lands on the measurement, not a third of the way."""
    est = JointEstimator(DT)
    est.reset((0.0, 0.0, 0.0), qd=(1.0, 0.0, -1.0))
    est.update(-gap, 0.0, gap, dt=gap)                 # mean velocities -1, 0, +1 rad/s
    for v in (est.qd[0], -est.qd[2]):
        assert -1.0 - 1e-9 <= v <= 1.0 + 1e-9
    assert abs(est.qd[1]) < 1e-12
    if gap >= 0.0125:                                  # the measurement outweighs the prediction
        assert est.q[0] == pytest.approx(-gap, abs=0.03 * 2 * gap)


def test_a_constant_velocity_is_estimated_exactly_across_gaps():
    """A real fast motion stays fast for the guard: 3 rad/s sampled with gaps of 1-40 ms."""
    est = JointEstimator(DT)
    est.reset((0.0, 0.0, 0.0), qd=(3.0, -3.0, 0.5))
    t = 0.0
    for h in (0.001, 0.02, 0.001, 0.04, 0.0013, 0.007, 0.001):
        t += h
        est.update(3.0 * t, -3.0 * t, 0.5 * t, dt=h)
        assert est.qd == pytest.approx([3.0, -3.0, 0.5], abs=1e-9)
        assert est.q == pytest.approx([3.0 * t, -3.0 * t, 0.5 * t], abs=1e-12)


def test_the_nominal_interval_keeps_the_steady_gain():
    a, b = JointEstimator(DT), JointEstimator(DT)
    for est in (a, b):
        est.reset((0.0, 0.0, 0.0))
    a.update(0.001, 0.002, 0.003)
    b.update(0.001, 0.002, 0.003, dt=DT)
    assert a.q == b.q and a.qd == b.qd
    assert a.qd[0] == pytest.approx(a.k_vel * 0.001, rel=1e-12)


def _tracking_run(monkeypatch, stall: float, every: int, seconds: float = 2.0):
    """The follower's servo (cp, 700 N/m, 2 N·s/m) on a host-clock mock:// tracking a
    2 cm, 0.5 Hz circle; ticks 1 ms apart on the virtual wall clock, ``stall`` seconds
    more after every ``every``-th tick. Returns (max estimated, max true tip speed, fault)."""
    clock = [1000.0]
    monkeypatch.setattr(mock_module, "perf_counter", lambda: clock[0])
    dev = hb.open("mock://")
    try:
        tr, p = dev.transport, dev.pipeline
        x0, y0, z0 = tr.sim.tip_position()
        est_max = true_max = 0.0
        for i in range(int(seconds / DT)):
            t = i * DT
            dev.controller.set_cp(x0 + 0.02 * math.cos(math.pi * t) - 0.02, y0 + 0.02 * math.sin(math.pi * t),
                                  z0, stiffness=700.0, damping=2.0, joint_stiffness=0.0, joint_damping=0.0,
                                  q_hint=tr.sim.q, clamp=True)
            p.step()
            est_max = max(est_max, math.hypot(*p.v))
            true_max = max(true_max, math.hypot(*tr.sim.tip_velocity()))
            clock[0] += DT + (stall if i % every == every - 1 else 0.0)
            p.between_ticks()
        return est_max, true_max, dev.safety.fault
    finally:
        dev.close()


@pytest.mark.parametrize("stall, every", [(0.020, 25), (0.020, 5), (0.045, 40)])
def test_stalls_of_the_servo_loop_do_not_trip_the_velocity_guard(monkeypatch, stall, every):
    """20-45 ms stalls, the held torque acting through them as on a device without a
    watchdog: the arm (true speed) and its estimate stay slow. With the 1 ms gain kept
    across the gaps the estimate reached 2.19 m/s while the arm moved at 0.77 (20 ms every
    25 ticks), diverged (1e185 m/s) with 20 ms every 5, and reached 0.42 m/s with 45 ms every 40."""
    est_max, true_max, fault = _tracking_run(monkeypatch, stall, every)
    assert fault is None
    assert est_max < 0.25 and true_max < 0.25          # the circle itself: 0.063 m/s
    assert est_max < 0.125 * OMNI.max_velocity


def _settled_unheld(monkeypatch):
    """A host-clock mock:// nobody holds (motors off), its clock virtual and 20 ticks run so the
    estimator is primed: (device, the clock list to advance, its transport, its pipeline)."""
    clock = [1000.0]
    monkeypatch.setattr(mock_module, "perf_counter", lambda: clock[0])
    dev = hb.open("mock://?hand=none&tremor=0")
    p = dev.pipeline
    for _ in range(20):
        p.step()
        clock[0] += DT
        p.between_ticks()
    return dev, clock, dev.transport, p


def test_a_real_runaway_across_a_stall_still_trips_the_guard(monkeypatch):
    """The arm thrown at ~3 m/s (motors off) while the loop stalls 20 ms: the guard latches."""
    dev, clock, tr, p = _settled_unheld(monkeypatch)
    try:
        assert dev.safety.fault is None
        tr.sim.reset(tr.sim.q, qd=(16.0, 0.0, 0.0))         # the waist spun: the tip at ~2.8 m/s
        speed = math.hypot(*tr.sim.tip_velocity())
        assert speed > 2.2
        clock[0] += 0.020                                   # the stall
        for _ in range(5):
            p.step()
            clock[0] += DT
            p.between_ticks()
        assert dev.safety.fault is not None and "velocity guard" in dev.safety.fault
    finally:
        dev.close()



def test_a_long_gap_in_device_time_restarts_the_estimate(monkeypatch):
    """A device-clocked link served its next frame 250 ms of device time later (a loaded CI
    machine, the firmware at 500 Hz) and the unheld arm had fallen meanwhile: the jump was
    folded in as if it happened in one nominal period (gaps of 0.1 s and more went in with
    dt=None: the position estimate stayed 0.15 rad behind the arm, the next frames' innovations
    were taken for motion), and the velocity guard latched at 3.3 m/s. The estimate now restarts
    on the sample after such a gap, at rest, as after a discontinuity."""
    from hapticbridge.types import MotorCommand, RawSample
    dev, clock, tr, p = _settled_unheld(monkeypatch)
    try:
        q = tuple(tr.sim.q)
        tr.sim.reset((q[0], q[1] - 0.15, q[2]))             # where the arm fell to during the gap
        clock[0] += DT
        p.between_ticks()
        s = RawSample()
        assert tr.read(s, 0.05)
        s.t = p.t + 0.250                                   # the next frame: 250 ms of device time on
        p.process(s, MotorCommand())
        assert dev.safety.fault is None
        assert max(abs(v) for v in p.qd) < 1.0              # rad/s: not 0.15 rad over one period
        assert p.q[1] == pytest.approx(q[1] - 0.15, abs=0.01)
    finally:
        dev.close()
