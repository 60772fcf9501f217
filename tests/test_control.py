"""The controller: control laws, the approach to new targets, validation, atomic switches.

Closed-loop behaviour on the simulated OMNI is in test_control_closed_loop
(section at the end of this file); everything is lock-step, no wall clock.
"""
import math
import threading

import numpy as np
import pytest

from hapticbridge.control import MODE_CODES, MODES, Controller, joint_limit_violation
from hapticbridge.dynamics import gravity_torque
from hapticbridge.errors import CommandError, UnreachableError
from hapticbridge.kinematics import fk_fast, fk_jacobian_fast
from hapticbridge.model import OMNI, TOUCH

Q0 = (0.2, 0.6, 0.5)  # a comfortable pose inside every joint range
ZERO = (0.0, 0.0, 0.0)


def tick(c, q, qd=ZERO):
    """One compute at joint state (q, qd); returns (F, τ)."""
    r = fk_jacobian_fast(*q, OMNI)
    J = r[3:]
    v = [sum(J[3 * i + j] * qd[j] for j in range(3)) for i in range(3)]
    F, tau = [9.9, 9.9, 9.9], [9.9, 9.9, 9.9]   # garbage in: compute must overwrite
    c.compute(list(q), list(qd), list(r[:3]), v, J, F, tau)
    return F, tau


def run_to_target(c, q, n=2000):
    for _ in range(n):
        F, tau = tick(c, q)
    return F, tau


# -- modes ---------------------------------------------------------------------
def test_mode_names_and_codes():
    assert MODES == ("free", "cf", "cp", "jp", "jf", "hold")
    c = Controller()
    assert (c.mode, c.mode_code) == ("free", 0)
    c.set_cf(0.1, 0, 0)
    assert (c.mode, c.mode_code) == ("cf", MODE_CODES["cf"])
    c.set_cp(*fk_fast(*Q0), q_hint=Q0)
    assert c.mode == "cp"
    c.set_jp(*Q0)
    assert c.mode == "jp"
    c.set_jf(0, 0, 0)
    assert c.mode == "jf"
    c.hold(Q0)
    assert c.mode == "hold"
    c.free()
    assert c.mode == "free"
    assert len(set(MODE_CODES.values())) == len(MODES)


def test_free_outputs_nothing():
    F, tau = tick(Controller(), Q0, (0.5, -0.3, 0.2))
    assert F == [0.0, 0.0, 0.0] and tau == [0.0, 0.0, 0.0]


def test_cf_outputs_the_force_and_no_torque_so_tau_is_JtF():
    c = Controller()
    c.set_cf(0.3, -0.4, 1.2)
    F, tau = tick(c, Q0, (0.1, 0.1, 0.1))
    assert F == [0.3, -0.4, 1.2]
    assert tau == [0.0, 0.0, 0.0]            # gravity feed-forward is off in cf by default
    J = np.array(fk_jacobian_fast(*Q0)[3:]).reshape(3, 3)
    total = J.T @ np.array(F) + np.array(tau)
    expected = [sum(J[i, j] * f for i, f in enumerate((0.3, -0.4, 1.2))) for j in range(3)]
    assert np.allclose(total, expected, rtol=1e-12)


def test_jf_outputs_the_torque():
    c = Controller()
    c.set_jf(0.05, -0.02, 0.01)
    F, tau = tick(c, Q0)
    assert F == [0.0, 0.0, 0.0] and tau == [0.05, -0.02, 0.01]


def test_gravity_feed_forward_defaults_per_mode():
    g = list(gravity_torque(*Q0, OMNI))
    assert g[1] > 0.01 and g[2] > 0.001      # the model has real weight
    c = Controller()
    c.hold(Q0)
    F, tau = tick(c, Q0)                     # at the held pose, still: only gravity
    assert F == pytest.approx([0, 0, 0], abs=1e-12)
    assert tau == pytest.approx(g, abs=1e-12)
    c.set_jp(*Q0)
    assert tick(c, Q0)[1] == pytest.approx(g, abs=1e-12)
    assert c.gravity_enabled("cp") and c.gravity_enabled("jp") and c.gravity_enabled("hold")
    assert not any(c.gravity_enabled(m) for m in ("free", "cf", "jf"))


def test_gravity_feed_forward_override():
    g = list(gravity_torque(*Q0, OMNI))
    on = Controller(gravity_compensation=True)
    assert tick(on, Q0)[1] == pytest.approx(g)           # free, but weightless
    on.set_cf(0, 0, 0)
    assert tick(on, Q0)[1] == pytest.approx(g)
    off = Controller(gravity_compensation=False)
    off.hold(Q0)
    assert tick(off, Q0)[1] == pytest.approx([0, 0, 0], abs=1e-12)
    with pytest.raises(CommandError):
        off.gravity_enabled("fly")


# -- the cp law ------------------------------------------------------------------
def test_cp_spring_and_damper_at_the_target():
    c = Controller(gravity_compensation=False)
    p_star = fk_fast(*Q0)
    c.set_cp(*p_star, stiffness=(300.0, 400.0, 500.0), damping=2.0,
             joint_stiffness=0.0, joint_damping=0.0, q_hint=Q0)
    run_to_target(c, Q0)                     # the approach is instantaneous: already there
    # displaced by δq: F = K·(p* − p); moving: F = −D·v
    q = (Q0[0] + 0.01, Q0[1] - 0.02, Q0[2] + 0.015)
    p = fk_fast(*q)
    F, tau = tick(c, q)
    assert F == pytest.approx([300 * (p_star[0] - p[0]), 400 * (p_star[1] - p[1]),
                               500 * (p_star[2] - p[2])], rel=1e-12)
    assert tau == pytest.approx([0, 0, 0], abs=1e-15)
    qd = (0.3, -0.2, 0.1)
    F, _ = tick(c, Q0, qd)
    v = np.array(fk_jacobian_fast(*Q0)[3:]).reshape(3, 3) @ qd
    assert F == pytest.approx(list(-2.0 * v), rel=1e-9)


def test_cp_joint_part_pulls_toward_the_ik_solution():
    c = Controller(gravity_compensation=False)
    c.set_cp(*fk_fast(*Q0), stiffness=0.0, damping=0.0, joint_stiffness=5.0, joint_damping=0.1, q_hint=Q0)
    run_to_target(c, Q0, 5)
    F, tau = tick(c, (0.25, 0.58, 0.5), (0.0, 1.0, 0.0))
    assert F == pytest.approx([0, 0, 0], abs=1e-15)
    assert tau == pytest.approx([5.0 * -0.05, 5.0 * 0.02 - 0.1, 0.0], abs=1e-9)


def test_cp_defaults_are_within_the_nominal_rendering_limits():
    for model in (OMNI, TOUCH):
        c = Controller(model)
        l2 = (0.5 * (model.l2 + model.l3)) ** 2
        assert c.cp_stiffness + c.cp_joint_stiffness / l2 == pytest.approx(model.nominal_stiffness)
        assert c.cp_damping + c.cp_joint_damping / l2 == pytest.approx(model.nominal_damping)
        assert c.jp_kp / l2 == pytest.approx(model.nominal_stiffness)


def test_cp_approach_moves_the_setpoint_at_max_speed_along_the_line():
    c = Controller(max_speed=0.1, gravity_compensation=False)
    p0 = np.array(fk_fast(*Q0))
    goal = p0 + [0.0, 0.02, -0.01]
    c.set_cp(*goal, q_hint=Q0)
    length = np.linalg.norm(goal - p0)
    positions = []
    for _ in range(400):
        tick(c, Q0)
        positions.append(np.array(c.setpoint[0]))
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    n_moving = int(length / (0.1 * 0.001))
    assert np.allclose(steps[:n_moving - 2], 0.1 * 0.001, rtol=1e-9)   # 0.1 m/s
    assert np.allclose(positions[-1], goal, atol=1e-15)                # arrives exactly
    assert n_moving < 400
    # every setpoint lies on the segment p0 → goal
    u = (goal - p0) / length
    off_line = [np.linalg.norm((x - p0) - np.dot(x - p0, u) * u) for x in positions]
    assert max(off_line) < 1e-12
    # and the joint setpoint arrives at the IK solution of the goal
    assert np.allclose(fk_fast(*c.setpoint[1]), goal, atol=1e-12)


def test_cp_velocity_feed_forward_while_approaching():
    c = Controller(max_speed=0.2, gravity_compensation=False)
    p0 = np.array(fk_fast(*Q0))
    goal = p0 + [0.03, 0.0, 0.0]
    c.set_cp(*goal, damping=3.0, stiffness=0.0, joint_stiffness=0.0, joint_damping=0.0, q_hint=Q0)
    F, _ = tick(c, Q0)                        # still arm, setpoint moving at 0.2 m/s along x
    assert F == pytest.approx([3.0 * 0.2, 0.0, 0.0], abs=1e-12)


def test_streamed_cp_targets_continue_from_the_setpoint():
    """Teleoperation sends a new target every tick: no restart from the measured pose."""
    c = Controller(gravity_compensation=False)
    p0 = np.array(fk_fast(*Q0))
    for k in range(1, 101):                  # 0.05 m/s stream: 50 µm a tick
        c.set_cp(*(p0 + [0.0, 50e-6 * k, 0.0]), q_hint=Q0)
        tick(c, Q0)                          # the measured arm does not move at all
        assert c.setpoint[0][1] == pytest.approx(p0[1] + 50e-6 * k, abs=1e-12)


def test_hold_captures_the_pose_at_the_next_tick():
    c = Controller(gravity_compensation=False)
    c.hold()
    F, tau = tick(c, Q0)
    assert F == pytest.approx([0, 0, 0], abs=1e-15) and tau == pytest.approx([0, 0, 0], abs=1e-15)
    F, tau = tick(c, (Q0[0], Q0[1] + 0.01, Q0[2]))   # pushed away: pulled back
    assert tau[1] < 0.0
    assert c.setpoint[1] == pytest.approx(Q0)


def test_jp_approach_limits_the_fastest_joint():
    c = Controller(max_joint_speed=1.0, gravity_compensation=False)
    tick(c, Q0)
    goal = (Q0[0] + 0.1, Q0[1] - 0.05, Q0[2])
    c.set_jp(*goal)
    prev = np.array(Q0)
    for k in range(150):
        tick(c, Q0)
        sq = np.array(c.setpoint[1])
        assert np.max(np.abs(sq - prev)) <= 1.0 * 0.001 + 1e-12
        prev = sq
    assert np.allclose(prev, goal, atol=1e-15)
    F, tau = tick(c, Q0)
    assert tau == pytest.approx([c.jp_kp * 0.1, c.jp_kp * -0.05, 0.0], rel=1e-9)


# -- validation --------------------------------------------------------------------
@pytest.mark.parametrize("call", [
    lambda c: c.set_cf(float("nan"), 0, 0),
    lambda c: c.set_cf(0, float("inf"), 0),
    lambda c: c.set_jf(0, 0, "x"),
    lambda c: c.set_jp(0, float("nan"), 0.5),
    lambda c: c.set_cp(0.15, 0.0, float("nan")),
    lambda c: c.hold((0.0, 0.1)),
    lambda c: c.set_cp(*fk_fast(*Q0), stiffness=-1.0),
    lambda c: c.set_cp(*fk_fast(*Q0), stiffness=1e6),
    lambda c: c.set_cp(*fk_fast(*Q0), stiffness=(100.0, 200.0)),
    lambda c: c.set_cp(*fk_fast(*Q0), damping=float("nan")),
    lambda c: c.set_cp(*fk_fast(*Q0), damping=500.0),
    lambda c: c.set_cp(*fk_fast(*Q0), q_hint=(0.0, float("inf"), 0.0)),
    lambda c: c.set_cp(*fk_fast(*Q0), speed=0.0),
    lambda c: c.set_jp(*Q0, kp=-2.0),
    lambda c: c.set_jp(*Q0, kd=True),
])
def test_bad_commands_raise_command_error_and_keep_the_mode(call):
    c = Controller()
    c.set_cf(0.1, 0.0, 0.0)
    with pytest.raises(CommandError):
        call(c)
    assert c.mode == "cf"


def test_unreachable_cp_target_names_the_reach_limits():
    c = Controller()
    with pytest.raises(UnreachableError) as info:
        c.set_cp(0.5, 0.0, OMNI.l1)
    msg = str(info.value)
    assert "0.27" in msg and "clamp=True" in msg
    assert c.mode == "free"


def test_cp_target_outside_the_joint_ranges_is_unreachable():
    c = Controller()
    q_bad = (1.3, 0.5, 0.6)                  # waist beyond ±0.98 rad
    with pytest.raises(UnreachableError, match="waist"):
        c.set_cp(*fk_fast(*q_bad))


def test_clamp_projects_the_target_into_the_reachable_set():
    c = Controller()
    p = c.set_cp(0.5, 0.0, OMNI.l1 + 0.05, clamp=True)
    q_target = (c.target["q1"], c.target["q2"], c.target["q3"])
    assert np.allclose(fk_fast(*q_target), p, atol=1e-9)
    assert joint_limit_violation(q_target, OMNI) == ""
    # the stretched arm is past the elbow's range, so the point lands a little inside the shell,
    # in the direction asked for
    R = math.dist(p, (0.0, 0.0, OMNI.l1))
    assert 0.9 * OMNI.reach_max < R < OMNI.reach_max
    assert p[1] == pytest.approx(0.0, abs=1e-12) and p[0] > 0.2
    p2 = c.set_cp(*fk_fast(1.3, 0.5, 0.6), clamp=True)
    q2 = (c.target["q1"], c.target["q2"], c.target["q3"])
    assert q2[0] == pytest.approx(OMNI.waist_range[1])
    assert np.allclose(fk_fast(*q2), p2, atol=1e-12)


def test_jp_outside_the_joint_ranges():
    c = Controller()
    with pytest.raises(UnreachableError, match="shoulder"):
        c.set_jp(0.0, -0.3, 0.0)
    with pytest.raises(UnreachableError, match="elbow"):
        c.set_jp(0.0, 0.2, 2.0)
    q = c.set_jp(0.0, 0.2, 2.0, clamp=True)
    assert q == pytest.approx((0.0, 0.2, 0.2 + OMNI.elbow_rel_range[1]))


def test_constructor_validates():
    with pytest.raises(CommandError):
        Controller(dt=0.0)
    with pytest.raises(CommandError):
        Controller(max_speed=float("nan"))


# -- atomic switches ---------------------------------------------------------------
def test_mode_switches_are_atomic_under_a_concurrent_servo_thread():
    """A setter thread flips between cf and jf as fast as it can; every tick
    sees one complete command, never a mix of the two."""
    c = Controller()
    stop = threading.Event()

    def flipper():
        while not stop.is_set():
            c.set_cf(1.0, 2.0, 3.0)
            c.set_jf(0.01, 0.02, 0.03)

    th = threading.Thread(target=flipper)
    th.start()
    seen = set()
    try:
        for _ in range(20000):
            F, tau = tick(c, Q0)
            seen.add((tuple(F), tuple(tau)))
    finally:
        stop.set()
        th.join()
    allowed = {((1.0, 2.0, 3.0), (0.0, 0.0, 0.0)), ((0.0, 0.0, 0.0), (0.01, 0.02, 0.03))}
    assert seen <= allowed
