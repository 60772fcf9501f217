"""Control and safety end to end: hb.open("mock://?realtime=0") on the simulated OMNI.

Lock-step (virtual device time), deterministic for the seed; the simulated
arm has pose-dependent inertia, gravity, Coulomb friction, encoder
quantisation and motor saturation, and the pipeline runs its real estimator.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge.dynamics import gravity_torque
from hapticbridge.kinematics import fk_fast, jacobian_fast
from hapticbridge.sim.hand import StillHand, press

URL = "mock://?realtime=0&seed=7&hand=none"


def jt_times(q, f):
    J = np.array(jacobian_fast(*q)).reshape(3, 3)
    return J.T @ np.asarray(f, dtype=float)


def sim_of(dev):
    return dev.transport.sim


# -- control ----------------------------------------------------------------------
@pytest.mark.parametrize("offset", [(0.03, 0.04, -0.02), (-0.04, 0.0, 0.03), (0.0, -0.05, 0.0)])
def test_servo_cp_settles_within_1mm_in_1s(offset):
    with hb.open(URL) as dev:
        st = dev.run(0.05)
        goal = np.asarray(st.position) + offset
        dev.servo_cp(goal)
        st = dev.run(1.0)
        true_tip = np.array(sim_of(dev).tip_position())
        assert np.linalg.norm(true_tip - goal) < 1e-3
        assert np.linalg.norm(np.asarray(st.position) - goal) < 1e-3
        assert np.linalg.norm(st.velocity) < 0.01
        assert st.fault is None and st.mode == "cp"


def test_servo_cp_holds_against_a_hand_with_the_expected_stiffness():
    """A hand pressing 0.5 N sideways deflects the cp hold by about F / K_total."""
    with hb.open(URL) as dev:
        st = dev.run(0.05)
        goal = np.asarray(st.position)
        dev.servo_cp(goal)
        dev.run(0.3)
        sim_of(dev).set_hand(press(0.5, (0.0, 1.0, 0.0)))
        st = dev.run(1.0)
        dy = st.position[1] - goal[1]
        k_nominal = dev.model.nominal_stiffness    # the default cp total stiffness, about
        assert 0.3 / k_nominal < dy < 0.8 / k_nominal  # 0.5 N ± friction and pose effects
        assert st.fault is None


def test_servo_cf_on_a_stiff_hold_sends_exactly_jt_f():
    with hb.open(URL) as dev:
        st = dev.run(0.05)
        sim = sim_of(dev)
        sim.set_hand(StillHand(st.position, stiffness=5000.0, damping=20.0))
        force = (0.4, -0.3, 0.6)
        dev.servo_cf(force)
        for _ in range(5):
            st = dev.run(0.1)
            expected = jt_times(st.q, force)
            np.testing.assert_allclose(st.torque, expected, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(st.force, force, rtol=1e-12)
            # and that torque went to the (simulated) motors, in N·m at the model joints
            np.testing.assert_allclose(dev.transport.last_command_values, expected, rtol=1e-12, atol=1e-15)
        assert np.linalg.norm(np.asarray(st.position) - sim.hand.p) < 2e-4   # the hand held it


def test_gravity_feed_forward_holds_a_released_pose():
    with hb.open(URL) as dev:
        sim = sim_of(dev)
        assert sim.hand is None                      # released from the start
        start = np.array(sim.tip_position())
        dev.controller.gravity_compensation = True   # in free mode too: the arm is weightless
        st = dev.run(2.0)
        np.testing.assert_allclose(st.torque, gravity_torque(*st.q, dev.model), atol=1e-12)
        assert np.linalg.norm(np.array(sim.tip_position()) - start) < 3e-4
    with hb.open(URL) as dev:                        # the same without it: the arm falls
        start = np.array(sim_of(dev).tip_position())
        dev.run(2.0)
        assert np.linalg.norm(np.array(sim_of(dev).tip_position()) - start) > 5e-3


def test_hold_keeps_the_pose_where_the_hand_let_go():
    with hb.open("mock://?realtime=0&seed=7&hand=still") as dev:
        dev.run(0.2)
        dev.hold()
        st0 = dev.run(0.01)
        sim_of(dev).set_hand(None)
        st = dev.run(1.5)
        assert st.mode == "hold"
        assert np.linalg.norm(np.asarray(st.position) - st0.position) < 1e-3


def test_servo_jp_reaches_the_joint_target():
    with hb.open(URL) as dev:
        st = dev.run(0.05)
        goal = np.asarray(st.q) + (0.15, 0.1, -0.1)
        dev.servo_jp(goal)
        st = dev.run(1.0)
        stall = np.array(dev.model.dynamics.coulomb) / dev.controller.jp_kp   # friction / stiffness
        assert np.all(np.abs(np.array(sim_of(dev).q) - goal) < 1.2 * stall)
        assert st.fault is None and st.mode == "jp"


def test_wall_rendered_by_on_tick_keeps_the_stylus_out():
    """A 700 N/m floor rendered by on_tick right under the resting tip; a hand
    leans on it with 1 N. The tip sinks F / k (± friction / k: the simulated
    arm's backdrive friction is ≈ 0.26 N), never beyond the 2·F / k of an
    undamped step, and no fault."""
    k_wall, b_wall, push = 700.0, 2.0, 1.0
    with hb.open(URL) as dev:
        dev.controller.gravity_compensation = True   # so the only load is the hand's push
        sim = sim_of(dev)
        z_wall = sim.tip_position()[2]
        depth = []

        def wall(view):
            pen = z_wall - view.position[2]
            depth.append(pen)
            if pen <= 0.0:
                return None
            return (0.0, 0.0, k_wall * pen - b_wall * view.velocity[2])

        dev.on_tick(wall)
        sim.set_hand(press(push, (0.0, 0.0, -1.0)))
        st = dev.run(1.5)
        assert st.fault is None
        expected, friction = push / k_wall, 0.35 / k_wall
        assert max(depth) < 2.0 * expected
        final = z_wall - sim.tip_position()[2]
        assert expected - friction < final < expected + friction
        assert st.force[2] == pytest.approx(k_wall * (z_wall - st.position[2]), abs=0.05)


# -- safety -------------------------------------------------------------------------
def test_over_limit_cartesian_force_is_clamped_to_max_force():
    with hb.open(URL, max_force=1.5) as dev:
        dev.run(0.02)
        sim_of(dev).set_hand(StillHand(dev.measured_cp(), stiffness=5000.0, damping=20.0))
        dev.servo_cf((0.0, 30.0, -40.0))
        st = dev.run(0.05)
        assert np.linalg.norm(st.force) == pytest.approx(1.5, rel=1e-12)
        np.testing.assert_allclose(np.asarray(st.force) / 1.5, (0.0, 0.6, -0.8), atol=1e-12)
        assert dev.safety.force_clamps > 0


def test_over_limit_joint_torque_is_clamped_per_joint():
    with hb.open(URL) as dev:
        dev.run(0.02)
        sim_of(dev).set_hand(StillHand(dev.measured_cp(), stiffness=5000.0, damping=20.0))
        lim = dev.model.torque_limits
        dev.servo_jf((5.0, -5.0, 0.1))
        st = dev.run(0.02)
        np.testing.assert_allclose(st.torque, (lim[0], -lim[1], 0.1), atol=1e-12)


@pytest.mark.parametrize("bad", [(float("nan"), 0.0, 0.0), (0.0, float("inf"), 0.0), (1.0, 2.0),
                                 np.zeros((3, 3)), "up", (1.0, None, 0.0)])
def test_bad_commands_raise_and_keep_the_previous_command(bad):
    with hb.open(URL) as dev:
        dev.servo_cf((0.1, 0.0, 0.0))
        for cmd in (dev.servo_cf, dev.servo_cp, dev.servo_jp, dev.servo_jf):
            with pytest.raises(hb.CommandError):
                cmd(bad)
        assert dev.controller.mode == "cf"
        assert dev.controller.target["fx"] == 0.1


def test_unreachable_servo_cp_raises_with_the_reach_limits():
    with hb.open(URL) as dev:
        with pytest.raises(hb.UnreachableError, match="clamp=True"):
            dev.servo_cp((0.4, 0.0, 0.2))
        dev.servo_cp((0.4, 0.0, 0.2), clamp=True)
        st = dev.run(1.0)
        assert st.fault is None
        reach = math.dist(st.position, (0.0, 0.0, dev.model.l1))
        assert reach < dev.model.reach_max


def test_exception_in_on_tick_zeroes_torque_latches_and_clears():
    with hb.open(URL) as dev:
        st = dev.run(0.05)
        dev.servo_cp(st.position)
        calls = []

        def bad(view):
            calls.append(view.tick)
            if len(calls) == 100:
                raise RuntimeError("user bug")
            return (0.0, 0.0, 0.1)

        dev.on_tick(bad)
        st = dev.run(0.3)
        assert len(calls) == 100                    # never called again once latched
        assert st.fault == "on_tick raised RuntimeError: user bug"
        assert st.torque.tolist() == [0.0, 0.0, 0.0] and st.force.tolist() == [0.0, 0.0, 0.0]
        assert dev.transport.last_command_values == (0.0, 0.0, 0.0)
        assert sim_of(dev).applied_torque == (0.0, 0.0, 0.0)
        with pytest.raises(hb.FaultError):
            dev.servo_cf((0.1, 0.0, 0.0))
        dev.on_tick(None)
        dev.clear_fault()
        dev.servo_cf((0.0, 0.0, 0.2))
        st = dev.run(0.02)
        assert st.fault is None
        np.testing.assert_allclose(st.torque, jt_times(st.q, (0.0, 0.0, 0.2)), atol=1e-12)


def test_velocity_guard_latches_when_the_stylus_is_flung():
    with hb.open(URL) as dev:
        dev.run(0.02)
        dev.safety.max_velocity = 0.3            # a deliberately low guard
        dev.servo_jf((0.0, 0.5, 0.0))           # shoulder at full torque, nothing to stop it
        st = dev.run(0.5)
        assert st.fault is not None and "velocity guard" in st.fault
        assert st.torque.tolist() == [0.0, 0.0, 0.0]


def test_workspace_guard_latches_when_the_hand_carries_the_stylus_out():
    from hapticbridge.safety import SphereWorkspace
    with hb.open("mock://?realtime=0&seed=7&hand=circle") as dev:   # 2 cm circle about the start
        start = dev.run(0.01).position
        dev.safety.workspace = SphereWorkspace(start, 0.01)
        st = dev.run(2.0)
        assert st.fault is not None and st.fault.startswith("workspace guard: tip")
        assert dev.safety.fault_name == "workspace"
        assert st.torque.tolist() == [0.0, 0.0, 0.0]


def spy_on_writes(dev):
    """Record every motor command the device sends (the real write still runs)."""
    written = []
    real_write = dev.transport.write

    def write(cmd):
        written.append((tuple(cmd.values), cmd.enable))
        real_write(cmd)

    dev.transport.write = write
    return written


def test_leaving_the_context_always_leaves_zero_torque():
    dev = hb.open(URL)
    written = spy_on_writes(dev)
    with dev:
        st = dev.run(0.05)
        dev.servo_cp(np.asarray(st.position) + (0.02, 0.0, 0.0))
        dev.run(0.1)
        assert any(abs(t) > 1e-3 for t in written[-1][0]) and written[-1][1]
    assert written[-1] == ((0.0, 0.0, 0.0), False)
    assert list(dev.pipeline.torque) == [0.0, 0.0, 0.0]
    with pytest.raises(ZeroDivisionError):
        with hb.open(URL) as dev2:
            written = spy_on_writes(dev2)
            dev2.servo_jf((0.1, 0.1, 0.1))
            dev2.run(0.05)
            assert written[-1] == ((0.1, 0.1, 0.1), True)
            1 / 0
    assert written[-1] == ((0.0, 0.0, 0.0), False)
