"""Calibration maps (hapticbridge.calibration.maps): raw units ↔ model units, joint by joint
(the files: test_calibration_files.py, test_calibration_fuzz.py; the gimbal fit: test_calibration_gimbal_fit.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapticbridge import frames
from hapticbridge.calibration import Calibration, CalibrationError
from hapticbridge.model import OMNI
from hapticbridge.transports.base import Transport, parse_url
from hapticbridge.transports.mock import MockTransport

CPR = OMNI.counts_per_rev
RES = 2 * math.pi / CPR


class UnitsOnly(Transport):
    """A transport that only declares its units and defaults (no I/O needed here)."""

    def __init__(self, joint_units, gimbal_units, torque_units, defaults=None):
        super().__init__(parse_url("mock://"))
        self.joint_units, self.gimbal_units, self.torque_units = joint_units, gimbal_units, torque_units
        self._defaults = defaults or {}

    def calibration_defaults(self):
        return self._defaults

    def open(self):
        pass

    def close(self):
        pass

    def read(self, sample, timeout=None):
        return False

    def write(self, cmd):
        pass


def random_q(n=20, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q2 = rng.uniform(0.0, 1.75)
        yield (rng.uniform(-0.98, 0.98), q2, q2 + rng.uniform(-0.81, 1.25))


# -- joints -----------------------------------------------------------------------------
def test_counts_follow_the_documented_formula_with_offsets_and_signs():
    cal = Calibration("counts", "counts", "model_Nm", params={
        "joints": {"offsets": [100, -250, 7], "signs": [1, -1, 1], "angle_offsets": [0.0, 0.5, -0.25]}})
    q = cal.joints_to_q([1100, 750, 7])
    assert q == pytest.approx((1000 * RES, -(750 + 250) * RES + 0.5, -0.25), abs=1e-15)
    assert isinstance(q, tuple)


def test_counts_round_trip():
    cal = Calibration("counts", "counts", "model_Nm", params={
        "joints": {"offsets": [12, -7, 3], "signs": [1, 1, -1], "counts_per_rev": [15000, 20000, 4096]}})
    for q in random_q():
        raw = cal.q_to_joints(*q)
        np.testing.assert_allclose(cal.joints_to_q(raw), q, atol=1e-12)
        counts = [round(c) for c in raw]              # an encoder reads whole counts
        err = np.abs(np.array(cal.joints_to_q(counts)) - q)
        assert np.all(err <= 0.5 * 2 * math.pi / np.array([15000, 20000, 4096]) + 1e-12)


def test_vendor_joint_angles_map_as_theta1_minus_j0():
    cal = Calibration("vendor_rad", "vendor_rad", "vendor_mNm")
    for q in random_q(seed=1):
        j = frames.model_joints_to_vendor(*q)        # engineer A's convention helpers agree
        assert cal.q_to_joints(*q) == pytest.approx(j, abs=1e-15)
        assert cal.joints_to_q(j) == pytest.approx(frames.vendor_joints_to_model(*j), abs=1e-15)
        assert cal.joints_to_q(j) == pytest.approx(q, abs=1e-15)
    assert cal.joints_to_q([0.3, 0.2, 0.1]) == pytest.approx((-0.3, 0.2, 0.1))


def test_model_units_are_the_identity():
    cal = Calibration("model_rad", "model_rad", "model_Nm")
    assert cal.joints_to_q([0.1, 0.2, 0.3]) == (0.1, 0.2, 0.3)
    assert cal.gimbal_to_angles([1.0, 2.0, 3.0]) == (1.0, 2.0, 3.0)
    out = [0.0, 0.0, 0.0]
    cal.torque_to_motor(0.1, -0.2, 0.3, out)
    assert out == [0.1, -0.2, 0.3]


# -- torques ----------------------------------------------------------------------------
def test_vendor_torque_is_minus_tau1_in_millinewton_metres():
    cal = Calibration("vendor_rad", "vendor_rad", "vendor_mNm")
    out = [0.0, 0.0, 0.0]
    cal.torque_to_motor(0.1, -0.2, 0.05, out)
    assert out == pytest.approx([-100.0, -200.0, 50.0])
    assert tuple(out) == pytest.approx(frames.model_torque_to_vendor_mNm((0.1, -0.2, 0.05)))
    assert cal.motor_to_torque(out) == pytest.approx((0.1, -0.2, 0.05))


def test_motor_counts_are_integers_with_a_scale_and_limits():
    cal = Calibration("counts", "counts", "counts", params={
        "torque": {"scales": [1000.0, 2000.0, 500.0], "signs": [1, -1, 1], "limits": [400, 400, 400]}})
    out = [0, 0, 0]
    cal.torque_to_motor(0.1234, 0.1, 2.0, out)
    assert out == [123, -200, 400] and all(isinstance(v, int) for v in out)
    t = cal.motor_to_torque(out)
    assert t == pytest.approx((0.123, 0.1, 0.8))
    for tau in [(0.01, -0.02, 0.03), (-0.15, 0.05, 0.0)]:
        cal.torque_to_motor(*tau, out)
        np.testing.assert_allclose(cal.motor_to_torque(out), tau, atol=0.5 / 500)


def test_motor_counts_without_a_scale_is_a_clear_error():
    with pytest.raises(CalibrationError, match="torque.scales"):
        Calibration("counts", "counts", "counts")


def test_transport_defaults_set_the_motor_scale():
    tr = UnitsOnly("counts", "counts", "counts", {"torque": {"scales": [4000, 4000, 4000]}})
    cal = Calibration.for_transport(tr)
    out = [0, 0, 0]
    cal.torque_to_motor(0.01, 0.02, -0.03, out)
    assert out == [40, 80, -120]


# -- gimbal -----------------------------------------------------------------------------
def test_gimbal_counts_and_vendor_radians():
    cal = Calibration("counts", "counts", "model_Nm")
    c = OMNI.gimbal_center_count
    zero = tuple(OMNI.gimbal_offsets)                       # the centre count reads vendor zero
    assert cal.gimbal_to_angles([c, c, c]) == pytest.approx(zero)
    step = OMNI.gimbal_signs[0] * 100 * OMNI.gimbal_rad_per_count
    assert cal.gimbal_to_angles([c + 100, c, c])[0] == pytest.approx(zero[0] + step)
    for g in [(4.5, 0.2, -1.0), (8.0, 1.5, 2.0)]:
        assert cal.gimbal_to_angles(cal.angles_to_gimbal(*g)) == pytest.approx(g, abs=1e-12)
        # the gimbal unit conversions (frames) agree with the calibration's map
        assert cal.angles_to_gimbal(*g) == pytest.approx(frames.model_gimbal_to_counts(*g), abs=0.5)
    vend = Calibration("vendor_rad", "vendor_rad", "vendor_mNm")
    g = (0.4, -0.5, -2.0)
    assert vend.gimbal_to_angles(g) == pytest.approx(frames.vendor_gimbal_to_model(*g))


def test_simulated_potentiometers_encode_with_the_calibration_map():
    from hapticbridge.sim import SimulatedOmni
    sim = SimulatedOmni(gimbal_noise=0.0)
    cal = Calibration("counts", "counts", "model_Nm")
    for g in [(4.0, -0.4, -2.5), (6.3, 0.6, 0.0), (8.8, 1.7, 2.5)]:
        sim.gimbal = g
        counts = sim.gimbal_counts()
        assert counts == frames.model_gimbal_to_counts(*g)
        assert cal.gimbal_to_angles(counts) == pytest.approx(g, abs=0.5 * OMNI.gimbal_rad_per_count + 1e-12)


def test_the_mock_transport_calibration_matches_its_simulator():
    tr = MockTransport(parse_url("mock://?realtime=0&hand=none"))
    cal = Calibration.for_transport(tr)
    sim = tr.sim
    for q in random_q(seed=3):
        sim.reset(q)
        assert np.all(np.abs(np.array(cal.joints_to_q(sim.encoder_counts())) - q) <= 0.5 * RES + 1e-12)


def test_mock_calibration_follows_the_simulators_encoder_offsets_and_signs():
    from hapticbridge.sim import SimulatedOmni
    tr = MockTransport(parse_url("mock://?realtime=0&hand=none"))
    tr.sim = SimulatedOmni(encoder_offsets=(1000, -500, 77), encoder_signs=(-1, 1, -1))
    cal = Calibration.for_transport(tr)
    for q in random_q(seed=4):
        tr.sim.reset(q)
        counts = tr.sim.encoder_counts()
        assert np.all(np.abs(np.array(cal.joints_to_q(counts)) - q) <= 0.5 * RES + 1e-12)
    tr.sim.reset((0.0, 0.5, 0.5))
    assert tr.sim.encoder_counts()[0] == 1000


@settings(max_examples=200, deadline=None)
@given(signs=st.lists(st.sampled_from([1, -1]), min_size=3, max_size=3),
       offsets=st.lists(st.integers(-100000, 100000), min_size=3, max_size=3),
       cpr=st.lists(st.integers(1000, 1 << 20), min_size=3, max_size=3),
       angle_offsets=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
       q=st.lists(st.floats(-4, 4), min_size=3, max_size=3))
def test_any_valid_counts_calibration_round_trips(signs, offsets, cpr, angle_offsets, q):
    cal = Calibration("counts", "counts", "model_Nm", params={"joints": {
        "signs": signs, "offsets": offsets, "counts_per_rev": cpr, "angle_offsets": angle_offsets}})
    back = cal.joints_to_q(cal.q_to_joints(*q))
    np.testing.assert_allclose(back, q, atol=1e-9)


def test_unknown_units_are_clear_errors():
    with pytest.raises(CalibrationError, match="joint units"):
        Calibration("degrees", "counts", "model_Nm")
    with pytest.raises(CalibrationError, match="torque units"):
        Calibration("counts", "counts", "amps")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-40000, 40000), min_size=3, max_size=3),
       st.lists(st.integers(0, 4095), min_size=3, max_size=3))
def test_read_sample_is_joints_to_q_and_gimbal_to_angles_in_one_call(joints, gimbal):
    from hapticbridge.types import RawSample
    cal = Calibration("counts", "counts", "model_Nm", params={
        "joints": {"offsets": [100, -250, 7], "signs": [1, -1, 1], "angle_offsets": [0.0, 0.5, -0.25]}})
    s = RawSample()
    s.joints[:] = joints
    s.gimbal[:] = gimbal
    raw, g = [0.0] * 3, [9.0] * 3
    q = cal.read_sample(s, raw, g)
    assert q == cal.joints_to_q(joints)
    assert tuple(g) == cal.gimbal_to_angles(gimbal)
    assert raw == joints


def test_calibration_defaults_use_the_documented_gimbal_map():
    """The pipeline's calibration (counts and vendor radians) agrees with this module's maps."""
    from hapticbridge.calibration import Calibration

    for counts in [(2048, 2048, 2048), (300, 3000, 1500)]:
        cal = Calibration("counts", "counts", "model_Nm")
        np.testing.assert_allclose(cal.gimbal_to_angles(counts), frames.gimbal_counts_to_model(*counts),
                                   atol=1e-12)
    g = (0.3, -0.2, 1.0)
    cal = Calibration("vendor_rad", "vendor_rad", "vendor_mNm")
    np.testing.assert_allclose(cal.gimbal_to_angles(g), frames.vendor_gimbal_to_model(*g), atol=1e-12)
    # a model with other signs/offsets (another unit) is honoured by both
    m = OMNI.with_(gimbal_signs=(-1.0, 1.0, -1.0), gimbal_offsets=(math.pi, 0.1, 0.0))
    cal = Calibration("vendor_rad", "vendor_rad", "vendor_mNm", m)
    np.testing.assert_allclose(cal.gimbal_to_angles(g), frames.vendor_gimbal_to_model(*g, m), atol=1e-12)
