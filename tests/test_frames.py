"""Vendor (OpenHaptics) frame and units ↔ base frame (SI)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapticbridge import frames
from hapticbridge import kinematics as kin
from hapticbridge.model import OMNI

settings.register_profile("frames", deadline=None, max_examples=100)
settings.load_profile("frames")

angles = st.floats(-math.pi, math.pi)
mm = st.floats(-300.0, 300.0)


def vendor_fk_mm(j0, j1, j2, l_mm):
    """The vendor's FK as one public model writes it (omni-model.md), mm, vendor angles."""
    r = l_mm * math.cos(j1) + l_mm * math.sin(j2)
    return (-math.sin(j0) * r, l_mm - l_mm * math.cos(j2) + l_mm * math.sin(j1), math.cos(j0) * r - l_mm)


@given(angles, angles, angles)
def test_published_vendor_fk_agrees_with_the_mapping(j0, j1, j2):
    p_hd = vendor_fk_mm(j0, j1, j2, OMNI.l1 * 1000.0)
    q = kin.vendor_joints_to_model(j0, j1, j2)
    assert np.allclose(kin.vendor_position_mm_to_base(p_hd), kin.fk(q), atol=1e-12)
    assert np.allclose(kin.base_to_vendor_position_mm(kin.fk(q)), p_hd, atol=1e-9)


def test_rotation_is_proper_and_home_is_the_origin():
    R = frames.VENDOR_TO_BASE_ROTATION
    assert np.allclose(R @ R.T, np.eye(3)) and math.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(kin.base_to_vendor_position_mm(kin.fk([0, 0, 0])), 0.0, atol=1e-12)
    # vendor axes: x to the user's right (base −y), y up (base z), z toward the user (base x)
    o = np.array(OMNI.vendor_origin)
    assert np.allclose(kin.vendor_position_mm_to_base([1000, 0, 0]) - o, [0, 1, 0])
    assert np.allclose(kin.vendor_position_mm_to_base([0, 1000, 0]) - o, [0, 0, 1])
    assert np.allclose(kin.vendor_position_mm_to_base([0, 0, 1000]) - o, [1, 0, 0])


@given(mm, mm, mm, st.tuples(*[st.floats(-0.01, 0.01)] * 3))
def test_position_round_trips_and_offset(x, y, z, offset):
    model = OMNI.with_(vendor_offset=offset)
    p = kin.vendor_position_mm_to_base([x, y, z], model)
    assert np.allclose(p, np.array(OMNI.vendor_origin) + np.array(offset) + [z / 1000, x / 1000, y / 1000])
    assert np.allclose(kin.base_to_vendor_position_mm(p, model), [x, y, z], atol=1e-9)
    assert np.allclose(frames.vendor_position_mm_to_base_fast(x, y, z, model), p, atol=1e-15)
    assert np.allclose(frames.base_to_vendor_position_mm_fast(*p, model), [x, y, z], atol=1e-9)


def test_batch_positions_equal_single_ones():
    rng = np.random.default_rng(3)
    P = rng.uniform(-200, 200, (50, 3))
    B = kin.vendor_position_mm_to_base(P)
    assert B.shape == (50, 3)
    for i in range(50):
        assert np.allclose(B[i], kin.vendor_position_mm_to_base(P[i]), atol=0)
    assert np.allclose(kin.base_to_vendor_position_mm(B), P, atol=1e-9)


@given(angles, angles, angles)
def test_joint_maps_are_inverse_and_work_on_arrays(a, b, c):
    assert kin.model_joints_to_vendor(*kin.vendor_joints_to_model(a, b, c)) == (a, b, c)
    assert kin.vendor_joints_to_model(a, b, c) == (-a, b, c)
    J = np.array([[a, b, c], [c, a, b]])
    q = kin.vendor_joints_to_model(J[:, 0], J[:, 1], J[:, 2])
    assert np.array_equal(q[0], -J[:, 0]) and np.array_equal(q[2], J[:, 2])


@given(st.tuples(*[st.floats(-1, 1)] * 3), st.tuples(*[st.floats(-10, 10)] * 3))
def test_torque_map_units_signs_and_power(tau, qdot_model):
    tv = kin.model_torque_to_vendor_mNm(tau)
    assert isinstance(tv, tuple)
    assert np.allclose(tv, [-1000 * tau[0], 1000 * tau[1], 1000 * tau[2]])
    assert np.allclose(kin.vendor_torque_mNm_to_model(tv), tau, atol=1e-15)
    # the same mechanical power in both conventions (mN·m → N·m): signs consistent with the joints
    qdot_vendor = kin.model_joints_to_vendor(*qdot_model)
    p_model = float(np.dot(tau, qdot_model))
    p_vendor = float(np.dot(tv, qdot_vendor)) / 1000.0
    assert math.isclose(p_model, p_vendor, rel_tol=1e-12, abs_tol=1e-12)


def test_torque_map_arrays_keep_shape_and_do_not_mutate():
    T = np.array([[0.1, 0.2, 0.3], [-0.4, 0.5, -0.6]])
    before = T.copy()
    V = kin.model_torque_to_vendor_mNm(T)
    assert V.shape == (2, 3) and np.allclose(V, [[-100, 200, 300], [400, 500, -600]])
    assert np.array_equal(T, before)
    assert np.allclose(kin.vendor_torque_mNm_to_model(V), T)


def test_joint_torques_from_a_tip_force_agree_in_both_frames():
    """τ = Jᵀ·F in the base frame gives the vendor torques the vendor FK's Jacobian would."""
    j = (0.3, 0.4, 0.2)
    F_hd = np.array([0.5, -0.2, 0.8])  # N, vendor axes
    F_base = frames.VENDOR_TO_BASE_ROTATION @ F_hd
    q = kin.vendor_joints_to_model(*j)
    tau_model = kin.jacobian(q).T @ F_base
    h = 1e-6
    Jv = np.empty((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        Jv[:, k] = (np.array(vendor_fk_mm(*(np.add(j, d)), 135.0)) -
                    np.array(vendor_fk_mm(*(np.subtract(j, d)), 135.0))) / (2 * h) / 1000.0
    tau_vendor_mNm = Jv.T @ F_hd * 1000.0
    assert np.allclose(kin.model_torque_to_vendor_mNm(tau_model), tau_vendor_mNm, atol=1e-5)


def test_vendor_transform_column_major():
    R_hd = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R_hd
    T[:3, 3] = (10.0, 20.0, 30.0)
    m16 = T.T.ravel().tolist()  # column-major, translation at [12..14]
    assert m16[12:15] == [10.0, 20.0, 30.0]
    B = kin.vendor_transform_to_base(m16)
    assert np.allclose(B, kin.vendor_transform_to_base(T))
    assert np.allclose(B[:3, 3], kin.vendor_position_mm_to_base([10, 20, 30]))
    assert np.allclose(B[:3, :3], frames.VENDOR_TO_BASE_ROTATION @ R_hd)
    assert math.isclose(np.linalg.det(B[:3, :3]), 1.0)


@pytest.mark.parametrize("bad,word", [(math.nan, "NaN"), (math.inf, "inf")])
def test_bad_input(bad, word):
    with pytest.raises(ValueError, match=word):
        kin.vendor_position_mm_to_base([0.0, bad, 0.0])
    with pytest.raises(ValueError, match=word):
        kin.base_to_vendor_position_mm([[0.0, 0.0, 0.0], [bad, 0.0, 0.0]])
    with pytest.raises(ValueError, match=word):
        kin.vendor_transform_to_base([bad] * 16)
    with pytest.raises(ValueError, match="shape"):
        kin.vendor_position_mm_to_base([1.0, 2.0])
    with pytest.raises(ValueError, match="shape"):
        kin.vendor_transform_to_base(np.eye(3))


@given(st.tuples(*[st.floats(-3, 3)] * 3), st.tuples(*[angles] * 3), st.tuples(*[st.floats(-5, 5)] * 3))
def test_force_and_velocity_maps_agree_with_positions_and_power(f_hd, j, jdot):
    """Velocities are derivatives of the position map; forces do the same work in both frames."""
    F = kin.vendor_force_to_base(f_hd)
    assert np.allclose(kin.base_force_to_vendor(F), f_hd, atol=1e-15)
    q = np.array(kin.vendor_joints_to_model(*j))
    qd = np.array(kin.vendor_joints_to_model(*jdot))
    v = kin.tip_velocity(q, qd)                     # m/s, base
    h = 1e-6
    p_hd = [kin.base_to_vendor_position_mm(kin.fk(q + s * h * qd)) for s in (1, -1)]
    v_hd = (p_hd[0] - p_hd[1]) / (2 * h)            # mm/s, vendor
    assert np.allclose(kin.vendor_velocity_mm_s_to_base(v_hd), v, atol=1e-6)
    assert np.allclose(kin.base_velocity_to_vendor_mm_s(v), v_hd, atol=1e-3)
    # power: F·v (W) is frame-independent (mm/s → m/s)
    assert math.isclose(float(np.dot(f_hd, v_hd)) / 1000.0, float(np.dot(F, v)), rel_tol=1e-6, abs_tol=1e-9)


def test_force_map_batches_and_rejects_nan():
    Fs = np.array([[1.0, 2.0, 3.0], [0.0, -1.0, 0.5]])
    assert np.allclose(kin.vendor_force_to_base(Fs), [[3.0, 1.0, 2.0], [0.5, 0.0, -1.0]])
    with pytest.raises(ValueError, match="NaN"):
        kin.vendor_force_to_base([0.0, math.nan, 0.0])


# -- gimbal units (moved here from stylus.py with the conversions) ------------------------
def test_counts_vendor_model_round_trip():
    k = OMNI.gimbal_rad_per_count
    assert frames.gimbal_counts_to_vendor(2048, 2048, 2048) == (0.0, 0.0, 0.0)
    g = frames.gimbal_counts_to_vendor(2048 + 100, 2048 - 50, 2048)
    np.testing.assert_allclose(g, (100 * k, -50 * k, 0.0))
    assert frames.vendor_gimbal_to_counts(*g) == (2148, 1998, 2048)
    # counts → model → counts is exact; model angles from vendor zero are the offsets
    for counts in [(2048, 2048, 2048), (100, 4000, 1234), (0, 4095, 2047)]:
        m = frames.gimbal_counts_to_model(*counts)
        assert frames.model_gimbal_to_counts(*m) == counts
    np.testing.assert_allclose(frames.gimbal_counts_to_model(2048, 2048, 2048), OMNI.gimbal_offsets)


def test_vendor_counts_saturate_and_arrays_work():
    assert frames.vendor_gimbal_to_counts(10.0, -10.0, 0.0) == (frames.GIMBAL_COUNT_MAX, 0, 2048)
    assert all(type(v) is int for v in frames.vendor_gimbal_to_counts(0.1, 0, np.float64(0.2)))
    half = 0.5 * OMNI.gimbal_rad_per_count  # half a count rounds up, in both forms
    assert frames.vendor_gimbal_to_counts(half * 1.000001, 0.0, 0.0)[0] == 2049
    assert frames.vendor_gimbal_to_counts(np.array([half * 1.000001]), np.zeros(1), np.zeros(1))[0][0] == 2049
    c = frames.vendor_gimbal_to_counts(np.array([0.0, 0.1]), np.array([0.0, -0.1]), np.zeros(2))
    assert c[0].dtype == np.int64 and c[0].tolist() == [2048, 2048 + round(0.1 / OMNI.gimbal_rad_per_count)]
    m = frames.vendor_gimbal_to_model(np.array([0.0, 0.5]), np.array([0.1, 0.2]), np.zeros(2))
    np.testing.assert_allclose(m[0], [2 * math.pi, 2 * math.pi + 0.5])


def test_model_to_vendor_inverts_up_to_whole_turns_and_wraps():
    rng = np.random.default_rng(8)
    g = rng.uniform(-math.pi, math.pi, size=(3, 200))
    m = frames.vendor_gimbal_to_model(*g)
    back = frames.model_gimbal_to_vendor(*m)
    np.testing.assert_allclose(back, g, atol=1e-12)
    # a model yaw written without the extra turn reads the same on the potentiometer
    np.testing.assert_allclose(frames.model_gimbal_to_vendor(0.3, 0.0, 0.0),
                               frames.model_gimbal_to_vendor(0.3 + 2 * math.pi, 0.0, 0.0), atol=1e-12)
    y, p, r = frames.model_gimbal_to_vendor(7.0 * math.pi, 0.0, 0.0)
    assert -math.pi <= y < math.pi


def test_ros_preset_is_the_ros_driver_formula():
    g0, g1, g2 = 0.4, -0.3, 1.1
    got = frames.vendor_gimbal_to_model(g0, g1, g2, signs=frames.ROS_GIMBAL_SIGNS,
                                     offsets=frames.ROS_GIMBAL_OFFSETS)
    np.testing.assert_allclose(got, (-g0 + math.pi, -g1 - 3 * math.pi / 4, -g2 - math.pi))
