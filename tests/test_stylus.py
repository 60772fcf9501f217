"""The stylus's full pose (hapticbridge.stylus): the gimbal chain against the URDF, batch and scalar
forms, gimbal ranges, the orientation reaching the device state; and the names stylus.py re-exports."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapticbridge import frames
from hapticbridge import kinematics as kin
from hapticbridge import quaternion as qt
from hapticbridge import stylus as sty
from hapticbridge.model import OMNI
from pose_helpers import rng_poses, rot_axis

# --------------------------------------------------------------------------
# An independent chain: sawSensablePhantom models/urdf/omni.urdf, as data.
# (joint, origin xyz (m), origin rpy (rad), axis); composed generically below.
# --------------------------------------------------------------------------
URDF_JOINTS = [
    ("waist", (0.0, 0.0, 0.09), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    ("shoulder", (-0.0075, 0.0, 0.035), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
    ("elbow", (0.0075, 0.134, 0.0), (-1.5, 0.0, 0.0), (1.0, 0.0, 0.0)),
    ("yaw", (0.0, 0.08, 0.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ("pitch", (0.0, 0.0525, 0.0), (0.5, 0.0, 0.0), (1.0, 0.0, 0.0)),
    ("roll", (0.0, -0.029, 0.0), (3.14159, 3.14159, 0.0), (0.0, 1.0, 0.0)),
]
TOL = 1e-5  # the URDF writes π as 3.14159 (2.7e-6 rad short)

# Documented fixed offsets between the URDF and the project's model:
# - URDF base has the home arm along +y; ours along +x: v_ours = Rz(−π/2)·v_urdf.
# - URDF lengths: l1 = 0.09 + 0.035, l2 = 0.134, l3 = 0.08 + 0.0525 (the ±7.5 mm x offsets cancel).
# - the URDF's elbow is relative with a −1.5 rad origin tilt; ours is absolute from the horizontal
#   with the forearm hanging at θ3 = 0, so urdf_elbow = θ3 − θ2 − (π/2 − 1.5).
# - the gimbal centre is the origin of the pitch joint's child ("tip"); the stylus frame is the
#   URDF stylus link's with x_s = zᵤ, y_s = −xᵤ, z_s = −yᵤ (z_s toward the pen point).
URDF_MODEL = OMNI.with_(l1=0.125, l2=0.134, l3=0.1325)
ELBOW_OFFSET = math.pi / 2 - 1.5
BASE_FROM_URDF = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # Rz(−π/2)
STYLUS_FROM_URDF_LINK = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _rpy(r, p, y):  # URDF: R = Rz(y)·Ry(p)·Rx(r)
    return rot_axis((0, 0, 1), y) @ rot_axis((0, 1, 0), p) @ rot_axis((1, 0, 0), r)


def _hom(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def urdf_chain(joint_values):
    """Each link's 4×4 in the URDF base, composed from the joint table."""
    T, frames = np.eye(4), {}
    for (name, xyz, rpy, axis), q in zip(URDF_JOINTS, joint_values):
        T = T @ _hom(_rpy(*rpy), xyz) @ _hom(rot_axis(axis, q), (0.0, 0.0, 0.0))
        frames[name] = T
    return frames


def urdf_joint_values(q, g):
    q1, q2, q3 = q
    return (q1, q2, q3 - q2 - ELBOW_OFFSET, g[0], g[1], g[2])


# --------------------------------------------------------------------------
# agreement with the URDF chain
# --------------------------------------------------------------------------
def test_agrees_with_urdf_chain_within_documented_offsets():
    Q, G = rng_poses(300, seed=1, model=URDF_MODEL)
    for q, g in zip(Q, G):
        frames = urdf_chain(urdf_joint_values(q, g))
        pose = sty.stylus_pose(q, g, URDF_MODEL)
        centre = BASE_FROM_URDF @ frames["pitch"][:3, 3]
        R_urdf = BASE_FROM_URDF @ frames["roll"][:3, :3]
        np.testing.assert_allclose(pose.position, centre, atol=TOL)
        np.testing.assert_allclose(pose.rotation, R_urdf @ STYLUS_FROM_URDF_LINK, atol=TOL)
        pen_urdf = centre + URDF_MODEL.stylus_length * (-R_urdf[:, 1])
        np.testing.assert_allclose(pose.pen, pen_urdf, atol=TOL)


def test_each_gimbal_joint_turns_about_the_urdf_axis():
    """Moving one gimbal joint rotates the stylus about that URDF joint's axis, in base axes."""
    q, g = np.array([0.3, 0.6, 0.4]), np.array([6.0, 0.4, 0.7])
    for k, joint in enumerate(("yaw", "pitch", "roll")):
        dg = np.zeros(3)
        dg[k] = 0.2
        R0 = sty.stylus_pose(q, g, URDF_MODEL).rotation
        R1 = sty.stylus_pose(q, g + dg, URDF_MODEL).rotation
        T = urdf_chain(urdf_joint_values(q, g))[joint]
        axis = BASE_FROM_URDF @ T[:3, :3] @ np.asarray(URDF_JOINTS[3 + k][3])
        np.testing.assert_allclose(R1 @ R0.T, rot_axis(axis, 0.2), atol=TOL)


def test_stylus_axis_at_urdf_zero_pose_points_where_the_urdf_draws_the_pen():
    # At the URDF's zero pose the forearm is tilted −1.5 rad from the upper arm and the
    # pitch joint adds +0.5 rad: the stylus link's y is −(0, cos 1, −sin 1) in URDF axes and
    # the pen (drawn along −y of the stylus link) points (0, cos 1, −sin 1): in our base
    # frame (cos 1, 0, −sin 1), toward the user and down.
    pose = sty.stylus_pose([0.0, 0.0, ELBOW_OFFSET], [0.0, 0.0, 0.0], URDF_MODEL)
    np.testing.assert_allclose(pose.axis, [math.cos(1.0), 0.0, -math.sin(1.0)], atol=1e-12)
    chain = urdf_chain([0.0] * 6)
    np.testing.assert_allclose(pose.axis, BASE_FROM_URDF @ -chain["roll"][:3, 1], atol=TOL)
    # and y_s is the pitch axis at roll 0: the URDF elbow-parallel x axis, −y in our base
    np.testing.assert_allclose(pose.rotation[:, 1], [0.0, -1.0, 0.0], atol=1e-12)


def test_zero_pose_of_the_model_hand_derived():
    # q = 0: forearm down (x3 = −z), y3 = +x; vendor-zero gimbal (yaw 2π ≡ 0): the pen is the
    # forearm direction turned by the 0.5 rad tilt toward +x.
    pose = sty.stylus_pose([0.0, 0.0, 0.0], [2 * math.pi, 0.0, 0.0])
    np.testing.assert_allclose(pose.position, [OMNI.l2, 0.0, OMNI.l1 - OMNI.l3], atol=1e-15)
    np.testing.assert_allclose(pose.axis, [math.sin(0.5), 0.0, -math.cos(0.5)], atol=1e-12)
    np.testing.assert_allclose(pose.pen, pose.position + 0.039 * pose.axis, atol=1e-15)


# --------------------------------------------------------------------------
# rotation properties
# --------------------------------------------------------------------------
def test_rotation_orthonormal_det_plus_one_across_the_ranges_batch():
    Q, G = rng_poses(20000, seed=2)
    # and every corner of the joint and gimbal ranges
    m = OMNI
    corners = np.array(np.meshgrid(m.waist_range, m.shoulder_range, m.elbow_rel_range, m.gimbal_yaw_range,
                                   m.gimbal_pitch_range, m.gimbal_roll_range, indexing="ij")).reshape(6, -1).T
    corners[:, 2] += corners[:, 1]  # the elbow range is relative to the shoulder
    Q, G = np.concatenate([Q, corners[:, :3]]), np.concatenate([G, corners[:, 3:]])
    R = sty.stylus_pose(Q, G).rotation
    err = np.abs(np.einsum("nki,nkj->nij", R, R) - np.eye(3)).max()
    assert err < 1e-12
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


angle = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(angle, angle, angle, angle, angle, angle)
def test_rotation_orthonormal_det_plus_one_scalar(q1, q2, q3, yaw, pitch, roll):
    R = np.array(sty.stylus_rotation_fast(q1, q2, q3, yaw, pitch, roll)).reshape(3, 3)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    qx, qy, qz, qw = sty.stylus_quaternion_fast(q1, q2, q3, yaw, pitch, roll)
    assert abs(qx * qx + qy * qy + qz * qz + qw * qw - 1.0) < 1e-12 and qw >= 0.0


def test_position_is_the_arm_fk_and_pen_is_stylus_length_away():
    Q, G = rng_poses(500, seed=3)
    pose = sty.stylus_pose(Q, G)
    np.testing.assert_allclose(pose.position, np.array([kin.fk_fast(*q) for q in Q]), atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(pose.pen - pose.position, axis=1), OMNI.stylus_length,
                               atol=1e-15)


def test_shoulder_does_not_change_the_orientation():
    g = [6.0, 0.5, -1.0]
    R_a = sty.stylus_pose([0.2, 0.1, 0.5], g).rotation
    R_b = sty.stylus_pose([0.2, 1.4, 0.5], g).rotation
    np.testing.assert_array_equal(R_a, R_b)


# --------------------------------------------------------------------------
# the pose's quaternion (the quaternion library itself: test_quaternion.py)
# --------------------------------------------------------------------------
def test_pose_quaternion_matches_its_rotation():
    Q, G = rng_poses(1000, seed=5)
    pose = sty.stylus_pose(Q, G)
    np.testing.assert_allclose(qt.matrix_from_quat(pose.quaternion), pose.rotation, atol=1e-12)


# --------------------------------------------------------------------------
# batch == scalar
# --------------------------------------------------------------------------
def test_batch_equals_scalar():
    Q, G = rng_poses(300, seed=6)
    batch = sty.stylus_pose(Q, G)
    for i, (q, g) in enumerate(zip(Q, G)):
        one = sty.stylus_pose(q, g)
        fast = sty.stylus_pose_fast(*q, *g)
        np.testing.assert_allclose(batch.position[i], one.position, rtol=0, atol=1e-15)
        np.testing.assert_allclose(batch.rotation[i], one.rotation, rtol=0, atol=2e-15)  # a few ulp
        np.testing.assert_allclose(batch.quaternion[i], one.quaternion, rtol=0, atol=1e-14)
        np.testing.assert_allclose(batch.pen[i], one.pen, rtol=0, atol=1e-15)
        np.testing.assert_allclose(fast, np.concatenate([one.position, one.quaternion, one.pen]),
                                   rtol=0, atol=1e-15)
        np.testing.assert_allclose(sty.stylus_quaternion_fast(*q, *g), one.quaternion, atol=1e-15)


def test_batch_broadcasts_a_single_pose_and_builds_transforms():
    Q, G = rng_poses(5, seed=7)
    a = sty.stylus_pose(Q[0], G)
    b = sty.stylus_pose(np.repeat(Q[:1], 5, axis=0), G)
    np.testing.assert_array_equal(a.rotation, b.rotation)
    c = sty.stylus_pose(Q, G[0])
    np.testing.assert_allclose(c.rotation[3], sty.stylus_pose(Q[3], G[0]).rotation, atol=1e-15)
    T = a.transform()
    assert T.shape == (5, 4, 4)
    np.testing.assert_array_equal(T[:, :3, 3], a.position)
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (5, 1)))
    assert sty.stylus_pose(Q[0], G[0]).transform().shape == (4, 4)


# --------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------
@pytest.mark.parametrize("q, g, match", [
    ([0, 0, float("nan")], [0, 0, 0], "NaN"),
    ([0, 0, 0], [0, float("inf"), 0], "inf"),
    ([0, 0], [0, 0, 0], "shape"),
    ([0, 0, 0], np.zeros((2, 2)), "shape"),
    (np.zeros((2, 3)), np.zeros((3, 3)), "rows"),
    (np.zeros((1, 1, 3)), [0, 0, 0], "shape"),
    ("abc", [0, 0, 0], "numbers"),
])
def test_stylus_pose_rejects_bad_input(q, g, match):
    with pytest.raises(ValueError, match=match):
        sty.stylus_pose(q, g)


# --------------------------------------------------------------------------
# the default gimbal map and the gimbal ranges (the unit conversions: test_frames.py)
# --------------------------------------------------------------------------
def test_default_vendor_map_justification():
    """The documented reasons for the default map: vendor zero is mid-range in every URDF range,
    and at the inkwell pose (0°, 15°, −36°) the pen then points (nearly) straight down."""
    zero = frames.vendor_gimbal_to_model(0.0, 0.0, 0.0)
    assert sty.gimbal_within_limits(zero)
    ros_zero = frames.vendor_gimbal_to_model(0.0, 0.0, 0.0, signs=frames.ROS_GIMBAL_SIGNS,
                                          offsets=frames.ROS_GIMBAL_OFFSETS)
    assert not sty.gimbal_within_limits(ros_zero)
    inkwell = np.radians([0.0, 15.0, -36.0])
    axis = sty.stylus_pose(inkwell, zero).axis
    assert math.degrees(math.acos(-axis[2])) < 10.0


def test_gimbal_limits_and_clamp():
    assert sty.gimbal_within_limits([6.0, 0.0, 0.0])
    assert sty.gimbal_within_limits([6.0 - 2 * math.pi, 0.0, 0.0])  # yaw modulo a turn
    assert not sty.gimbal_within_limits([3.5, 0.0, 0.0])
    assert not sty.gimbal_within_limits([6.0, 2.0, 0.0])
    assert not sty.gimbal_within_limits([6.0, 0.0, -3.0])
    np.testing.assert_array_equal(sty.gimbal_within_limits([[6.0, 0, 0], [6.0, -1.0, 0]]), [True, False])
    c = sty.clamp_gimbal([[3.5, 2.0, -3.0], [3.0, -1.0, 3.0], [0.3, 0.1, 0.2]])
    np.testing.assert_allclose(c, [[3.92, 1.75, -2.58], [8.83, -0.5, 2.58], [0.3 + 2 * math.pi, 0.1, 0.2]])
    assert sty.gimbal_within_limits(c).all()
    with pytest.raises(ValueError, match="NaN"):
        sty.clamp_gimbal([float("nan"), 0, 0])


def _assert_same_rotation(a, b, atol=1e-12):
    """a and b are the same rotation (q and −q are): equal up to the sign."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    np.testing.assert_allclose(a * (1.0 if a @ b >= 0 else -1.0), b, atol=atol)


def test_device_state_carries_the_stylus_orientation_end_to_end():
    """Simulated pots → counts → calibration → model angles → quaternion in DeviceState."""
    import hapticbridge as hb

    with hb.open("mock://?realtime=0&seed=5") as dev:
        sim = dev.transport.sim
        twist = (6.6, 1.2, -1.5)
        sim.gimbal = twist
        st = dev.run(0.05)
        # the pots quantise at 0.0735° with ~0.5 count of noise
        np.testing.assert_allclose(st.gimbal, twist, atol=4 * OMNI.gimbal_rad_per_count)
        expected = sty.stylus_pose(st.q, st.gimbal).quaternion
        _assert_same_rotation(st.orientation, expected)
        true = sty.stylus_pose(sim.q, sim.gimbal).rotation
        got = qt.matrix_from_quat(st.orientation)
        angle = math.acos(min(1.0, (np.trace(got.T @ true) - 1.0) / 2.0))
        assert angle < math.radians(1.0)
        pos, quat = dev.measured_pose()
        np.testing.assert_allclose(quat, st.orientation)


def test_kinematics_reexports_stylus_pose():
    assert kin.stylus_pose is sty.stylus_pose


def test_cli_fk_prints_the_full_pose_with_gimbal(capsys):
    import json

    from hapticbridge.cli import main

    assert main(["fk", "0.1", "0.5", "0.3", "--gimbal", "6.0", "0.4", "0.2", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    pose = sty.stylus_pose([0.1, 0.5, 0.3], [6.0, 0.4, 0.2])
    np.testing.assert_allclose(rep["quaternion_xyzw"], pose.quaternion, atol=1e-15)
    np.testing.assert_allclose(rep["pen_m"], pose.pen, atol=1e-15)
    np.testing.assert_allclose(rep["position_m"], pose.position, atol=1e-15)
    assert rep["gimbal_within_limits"] is True
    # degrees, human output
    assert main(["fk", "0", "15", "-36", "--deg", "--gimbal", "360", "0", "0"]) == 0
    out = capsys.readouterr().out
    assert "stylus     q = (x, y, z, w)" in out and "pen " in out
    # without --gimbal: no stylus lines; bad gimbal input: exit code 2
    assert main(["fk", "0", "0", "0"]) == 0
    assert "stylus" not in capsys.readouterr().out
    assert main(["fk", "0", "0", "0", "--gimbal", "nan", "0", "0"]) == 2
    assert "gimbal angles must be finite" in capsys.readouterr().err


def test_cli_fk_vendor_gimbal_readings(capsys):
    import json

    from hapticbridge.cli import main

    assert main(["fk", "--vendor", "0", "0.2618", "-0.6283", "--gimbal", "0.1", "0.2", "0.3", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    g = frames.vendor_gimbal_to_model(0.1, 0.2, 0.3)
    np.testing.assert_allclose(rep["gimbal_rad"], g)
    np.testing.assert_allclose(rep["quaternion_xyzw"],
                               sty.stylus_pose([0.0, 0.2618, -0.6283], g).quaternion, atol=1e-15)


def _angular_velocity_fd(q, g, qd, gd, h=1e-6):
    """ω from finite differences of the orientation: [ω]× ≈ (R(x + h·ẋ) − R(x − h·ẋ))/(2h) · Rᵀ."""
    Rp = sty.stylus_pose(q + h * qd, g + h * gd).rotation
    Rm = sty.stylus_pose(q - h * qd, g - h * gd).rotation
    R = sty.stylus_pose(q, g).rotation
    W = (Rp - Rm) / (2 * h) @ R.T
    return np.array([W[2, 1], W[0, 2], W[1, 0]])


def test_stylus_angular_velocity_matches_finite_differences():
    Q, G = rng_poses(50, seed=30)
    rng = np.random.default_rng(31)
    QD, GD = rng.normal(size=(2, 50, 3))
    batch = sty.stylus_angular_velocity(Q, QD, G, GD)
    for i in range(50):
        w = sty.stylus_angular_velocity(Q[i], QD[i], G[i], GD[i])
        np.testing.assert_allclose(w, _angular_velocity_fd(Q[i], G[i], QD[i], GD[i]), atol=1e-7)
        np.testing.assert_allclose(batch[i], w, atol=1e-14)
    J = sty.stylus_angular_jacobian(Q[0], G[0])
    assert J.shape == (3, 6) and np.all(J[:, 1] == 0.0)       # the shoulder never turns the stylus
    np.testing.assert_allclose(np.linalg.norm(J, axis=0)[[0, 2, 3, 4, 5]], 1.0, atol=1e-12)  # unit axes
    assert sty.stylus_angular_jacobian(Q, G).shape == (50, 3, 6)
    with pytest.raises(ValueError, match="NaN"):
        sty.stylus_angular_velocity(Q[0], [0, float("nan"), 0], G[0], GD[0])


@pytest.mark.skipif(__import__("sys").platform == "win32", reason="the stand-in builds with a POSIX cc")
def test_vendor_gimbal_angles_from_the_standin_libhd_reach_the_state(standin_libpath):
    """Stand-in libHD reports HD_CURRENT_GIMBAL_ANGLES in vendor radians; the state carries model
    angles and the matching orientation."""
    import hapticbridge as hb
    from hapticbridge.openhaptics.standin import StandIn

    lib = standin_libpath
    si = StandIn(lib)
    si.reset()
    try:
        si.set_path(0, centre=(0.1, 0.4, 0.6), amp=(0.0, 0.0, 0.0), freq_hz=(0.0, 0.0, 0.0))
        g_vendor = (0.4, -0.2, 1.1)
        si.set_gimbal(0, g_vendor)
        with hb.open(f"openhaptics:?lib={lib}") as dev:
            st = dev.run(0.1)
            for _ in range(50):  # a loaded machine may tick less
                if st.tick >= 20:
                    break
                st = dev.run(0.1)
            np.testing.assert_allclose(st.gimbal, frames.vendor_gimbal_to_model(*g_vendor), atol=1e-12)
            _assert_same_rotation(st.orientation, sty.stylus_pose(st.q, st.gimbal).quaternion)
    finally:
        si.reset()


def test_firmware_emulator_gimbal_counts_reach_the_state():
    """The emulated firmware reports potentiometer counts; the state carries the model angles."""
    import hapticbridge as hb

    with hb.emulate("can:virtual:stylus_e2e?node=1", process=False) as emu:
        twist = (6.6, 1.2, -1.5)
        emu.core.sim.gimbal = twist
        with hb.open(emu.url) as dev:
            st = dev.run(0.1)
            np.testing.assert_allclose(st.gimbal, twist, atol=4 * OMNI.gimbal_rad_per_count)
            _assert_same_rotation(st.orientation, sty.stylus_pose(st.q, st.gimbal).quaternion)


def test_device_orientation_stream_is_continuous_through_w_zero():
    """The held pen points down, a half turn from the base frame (w ≈ 0): canonical w ≥ 0
    quaternions flip sign there; the state's stream keeps the sign from tick to tick."""
    import hapticbridge as hb

    stream, canon = [], []
    with hb.open("mock://?realtime=0&seed=2") as dev:
        for roll in np.linspace(-2.5, 2.5, 60):
            dev.transport.sim.gimbal = (2 * math.pi, 0.0, float(roll))
            st = dev.run(0.003)
            stream.append(st.orientation)
            canon.append(sty.stylus_pose(st.q, st.gimbal).quaternion)
            _assert_same_rotation(st.orientation, canon[-1])
    stream, canon = np.array(stream), np.array(canon)
    assert (np.sum(canon[1:] * canon[:-1], axis=1) < 0).any()       # w ≥ 0 form jumps
    assert (np.sum(stream[1:] * stream[:-1], axis=1) > 0).all()     # the state does not


# the old import paths: stylus.py re-exports what moved to quaternion.py, frames.py and calibration
def test_stylus_still_exports_every_name_it_had():
    from hapticbridge import calibration
    from hapticbridge.calibration import gimbal_fit
    moved = {qt: ["QUATERNION_ORDER", "ROTATION_TOLERANCE", "quat_from_rotation_fast", "quat_from_matrix",
                  "matrix_from_quat", "quat_multiply", "quat_conjugate", "quat_angle",
                  "quat_make_continuous"],
             frames: ["GIMBAL_COUNT_MAX", "ROS_GIMBAL_SIGNS", "ROS_GIMBAL_OFFSETS", "gimbal_counts_to_vendor",
                      "vendor_gimbal_to_counts", "vendor_gimbal_to_model", "model_gimbal_to_vendor",
                      "gimbal_counts_to_model", "model_gimbal_to_counts"],
             gimbal_fit: ["GimbalFit", "fit_gimbal_map"]}
    for module, names in moved.items():
        for name in names:
            assert getattr(sty, name) is getattr(module, name), name
            assert name in sty.__all__ and name in module.__all__
    assert calibration.fit_gimbal_map is gimbal_fit.fit_gimbal_map
    ns: dict = {}
    exec("from hapticbridge.stylus import *", ns)
    assert set(sty.__all__) <= set(ns)
