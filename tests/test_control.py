"""The controller: control laws, the approach to new targets, validation, atomic switches.

Closed-loop behaviour on the simulated OMNI is in test_control_closed_loop
(section at the end of this file); everything is lock-step, no wall clock.
"""
import dataclasses
import json
import math
import threading

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge.control import (MODE_CODES, MODE_NAMES, MODES, CartesianForce, CartesianPosition,
                                  Controller, Free, Hold, JointPosition, JointTorque, ServoMode,
                                  joint_limit_violation)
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


#: the mode codes of the state and of recordings (the file format): they never change
RECORDED_MODE_CODES = {"free": 0, "cf": 1, "cp": 2, "jp": 3, "jf": 4, "hold": 5}


def test_servo_modes_are_an_int_enum_of_the_recorded_codes():
    assert {m.label: m.value for m in ServoMode} == RECORDED_MODE_CODES
    assert dict(MODE_CODES) == RECORDED_MODE_CODES
    assert dict(MODE_NAMES) == {c: n for n, c in RECORDED_MODE_CODES.items()}
    with pytest.raises(TypeError):
        MODE_CODES["cp"] = 7                  # derived from the enum: read-only
    assert ServoMode.parse("jp") is ServoMode.JP and ServoMode.parse(ServoMode.CF) is ServoMode.CF
    with pytest.raises(CommandError, match="unknown mode 'fly'"):
        ServoMode.parse("fly")


def _every_mode(c):
    """(setter call, expected target type, mode) for each mode, in turn."""
    yield lambda: c.free(), Free, ServoMode.FREE
    yield lambda: c.set_cf(0.1, -0.2, 0.3), CartesianForce, ServoMode.CF
    yield lambda: c.set_cp(*fk_fast(*Q0), q_hint=Q0), CartesianPosition, ServoMode.CP
    yield lambda: c.set_jp(*Q0), JointPosition, ServoMode.JP
    yield lambda: c.set_jf(0.05, -0.02, 0.01), JointTorque, ServoMode.JF
    yield lambda: c.hold(Q0), Hold, ServoMode.HOLD


def test_each_mode_has_its_own_typed_target_with_named_fields():
    c = Controller()
    for call, cls, mode in _every_mode(c):
        call()
        t = c.command
        assert type(t) is cls and t.mode is mode and t.code == mode.value
        assert c.servo_mode is mode and c.mode == mode.label and c.mode_code == mode.value
        assert type(c.mode) is str and type(c.mode_code) is int
        names = [f.name for f in dataclasses.fields(t)]
        assert c.target == {"mode": mode.label, **{n: getattr(t, n) for n in names}}
        F, tau = tick(c, Q0)
        assert type(c.compute(list(Q0), [0.0] * 3, list(fk_fast(*Q0)), [0.0] * 3,
                              fk_jacobian_fast(*Q0)[3:], F, tau)) is int
    c.set_jf(0.05, -0.02, 0.01)               # a joint torque is a torque, not joint angles
    assert (c.command.t1, c.command.t2, c.command.t3) == (0.05, -0.02, 0.01)
    assert "q1" not in c.target and c.target["t2"] == -0.02
    c.set_cf(0.1, -0.2, 0.3)
    assert (c.command.fx, c.command.fy, c.command.fz) == (0.1, -0.2, 0.3) and "px" not in c.target
    p = c.set_cp(*fk_fast(*Q0), q_hint=Q0, stiffness=(100, 200, 300), velocity=(0.01, 0, 0))
    t = c.command
    assert (t.px, t.py, t.pz) == p and (t.q1, t.q2, t.q3) == pytest.approx(Q0, abs=1e-9)
    assert (t.kx, t.ky, t.kz) == (100.0, 200.0, 300.0) and (t.vx, t.vy, t.vz) == (0.01, 0.0, 0.0)
    assert t.speed == c.max_speed and t.accel == c.max_accel
    c.set_jp(*Q0, kp=(1.0, 2.0, 3.0))
    assert (c.command.k1, c.command.k2, c.command.k3) == (1.0, 2.0, 3.0)


def test_a_hold_without_a_pose_is_filled_in_by_the_first_tick_that_sees_it():
    c = Controller()
    c.hold()
    t = c.command
    assert type(t) is Hold and t.capture
    q = (Q0[0], Q0[1] + 0.02, Q0[2])
    tick(c, q)
    assert c.command is t and not t.capture
    assert (t.q1, t.q2, t.q3) == q and (t.px, t.py, t.pz) == pytest.approx(fk_fast(*q), abs=1e-15)


def test_the_state_shows_the_mode_as_a_plain_string():
    with hb.open("mock://?realtime=0&hand=none") as dev:
        dev.run(0.01)
        dev.hold()
        st = dev.run(0.01)
        assert type(st.mode) is str and st.mode == "hold"
        assert json.loads(json.dumps({"mode": st.mode})) == {"mode": "hold"}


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


def test_cp_far_target_is_approached_with_bounded_speed_and_acceleration_along_the_line():
    c = Controller(max_speed=0.1, max_accel=2.0, gravity_compensation=False)
    p0 = np.array(fk_fast(*Q0))
    goal = p0 + [0.0, 0.02, -0.01]
    c.set_cp(*goal, q_hint=Q0)
    positions = [p0]
    for _ in range(400):
        tick(c, Q0)
        positions.append(np.array(c.setpoint[0]))
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)     # m per tick
    dt = 0.001
    assert steps.max() == pytest.approx(0.1 * dt, rel=1e-9)         # cruises at 0.1 m/s
    accel = np.abs(np.diff(steps)) / dt ** 2
    assert accel.max() <= 1.25 * 2.0          # |a| ≤ 2 m/s², up to rounding the last tick
    assert np.median(accel[accel > 0]) == pytest.approx(2.0, rel=1e-6)
    assert steps[0] == pytest.approx(2.0 * dt * dt)                 # starts from rest
    assert np.allclose(positions[-1], goal, atol=1e-15)             # arrives exactly
    assert steps[-1] == 0.0
    length = np.linalg.norm(goal - p0)
    u = (goal - p0) / length
    off_line = [np.linalg.norm((x - p0) - np.dot(x - p0, u) * u) for x in positions]
    assert max(off_line) < 1e-12
    # the joint setpoint arrives at the IK solution of the goal with it
    assert np.allclose(fk_fast(*c.setpoint[1]), goal, atol=1e-12)


def test_cp_velocity_feed_forward_while_approaching():
    c = Controller(max_speed=0.2, max_accel=2.0, gravity_compensation=False)
    p0 = np.array(fk_fast(*Q0))
    c.set_cp(*(p0 + [0.03, 0.0, 0.0]), damping=3.0, stiffness=0.0, joint_stiffness=0.0,
             joint_damping=0.0, q_hint=Q0)
    for k in range(1, 51):                   # still arm, setpoint accelerating along x
        F, _ = tick(c, Q0)
        assert F == pytest.approx([3.0 * 2.0 * k * 0.001, 0.0, 0.0], abs=1e-12)


def test_cp_near_target_is_taken_at_once_with_its_velocity_fed_forward():
    c = Controller(gravity_compensation=False)
    p0 = np.array(fk_fast(*Q0))
    goal = p0 + [0.004, 0.0, 0.0]            # inside approach_distance (5 mm)
    c.set_cp(*goal, velocity=(0.0, 0.1, 0.0), stiffness=100.0, damping=2.0, joint_stiffness=0.0,
             joint_damping=0.0, q_hint=Q0)
    F, _ = tick(c, Q0)
    assert c.setpoint[0] == pytest.approx(tuple(goal), abs=1e-15)
    assert F == pytest.approx([100.0 * 0.004, 2.0 * 0.1, 0.0], abs=1e-12)


def test_cp_velocity_feed_forward_reaches_the_joint_part_through_the_inverse_jacobian():
    c = Controller(gravity_compensation=False)
    v = (0.02, -0.05, 0.03)
    c.set_cp(*fk_fast(*Q0), velocity=v, stiffness=0.0, damping=0.0, joint_stiffness=0.0,
             joint_damping=0.2, q_hint=Q0)
    _, tau = tick(c, Q0)
    J = np.array(fk_jacobian_fast(*Q0)[3:]).reshape(3, 3)
    np.testing.assert_allclose(J @ np.array(tau) / 0.2, v, rtol=1e-9)   # τ = Dq·q̇_s, J·q̇_s = v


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
    c = Controller(max_joint_speed=1.0, max_joint_accel=10.0, gravity_compensation=False)
    tick(c, Q0)
    goal = (Q0[0] + 0.1, Q0[1] - 0.05, Q0[2])
    c.set_jp(*goal)
    prev, fastest = np.array(Q0), 0.0
    for k in range(300):
        tick(c, Q0)
        sq = np.array(c.setpoint[1])
        step = np.max(np.abs(sq - prev))
        assert step <= 1.0 * 0.001 * (1 + 1e-9)
        fastest = max(fastest, step)
        prev = sq
    assert fastest == pytest.approx(0.001, rel=1e-9)
    assert np.allclose(prev, goal, atol=1e-15)
    F, tau = tick(c, Q0)
    assert tau == pytest.approx([c.jp_kp * 0.1, c.jp_kp * -0.05, 0.0], rel=1e-9)


def test_jp_small_step_is_taken_at_once():
    c = Controller(gravity_compensation=False)
    tick(c, Q0)
    c.set_jp(Q0[0] + 0.01, Q0[1], Q0[2], kp=2.0, kd=0.0)
    _, tau = tick(c, Q0)
    assert tau == pytest.approx([0.02, 0.0, 0.0], rel=1e-9)


def test_friction_compensation_ramps_on_the_joint_error_and_is_bounded_by_coulomb():
    c = Controller(gravity_compensation=False, friction_compensation=True, friction_gain=100.0)
    c.hold(Q0)
    stuck = (Q0[0] + 0.001, Q0[1] - 0.002, Q0[2])       # a hand holds the arm off the target
    tick(c, stuck)
    assert c.friction_torque == pytest.approx((100.0 * -0.001 * 0.001, 100.0 * 0.002 * 0.001, 0.0))
    for _ in range(2000):
        tick(c, stuck)
    lim = OMNI.dynamics.coulomb
    assert c.friction_torque == pytest.approx((-lim[0], lim[1], 0.0))   # saturated: no more than friction
    F, tau = tick(c, stuck)
    pd = np.array([c.cp_joint_stiffness * -0.001, c.cp_joint_stiffness * 0.002, 0.0])
    np.testing.assert_allclose(tau, pd + [-lim[0], lim[1], 0.0], atol=1e-12)
    c.set_jp(*Q0)                                       # a change of mode starts afresh
    tick(c, Q0)
    assert c.friction_torque == (0.0, 0.0, 0.0)


def test_friction_compensation_is_off_by_default():
    c = Controller()
    c.hold(Q0)
    for _ in range(100):
        tick(c, (Q0[0] + 0.01, Q0[1], Q0[2]))
    assert c.friction_torque == (0.0, 0.0, 0.0)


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


# -- closed loop on the simulated OMNI ---------------------------------------------
# The tick of the pipeline, written out: encoders → estimator → FK/J → guards →
# controller (+ user force) → clamps → Jᵀ·F + τ → the simulated motors.
from hapticbridge.estimation import JointEstimator  # noqa: E402
from hapticbridge.safety import Safety  # noqa: E402
from hapticbridge.sim.hand import StillHand, press  # noqa: E402
from hapticbridge.sim.omni import SimulatedOmni  # noqa: E402


class Loop:
    def __init__(self, q0=None, model=OMNI, user=None, **controller_options):
        self.model, self.dt = model, 0.001
        self.sim = SimulatedOmni(model, seed=1, q0=q0)
        self.ctrl = Controller(model, self.dt, **controller_options)
        self.safety = Safety(model)
        self.est = JointEstimator(dt=self.dt, model=model)
        self.est.reset(self._measured())
        self.user = user
        self.F, self.tau = [0.0] * 3, [0.0] * 3
        self.position, self.velocity = [0.0] * 3, [0.0] * 3
        self.peak_speed = 0.0

    def _measured(self):
        r = self.model.rad_per_count
        return tuple(c * r for c in self.sim.encoder_counts())

    def run(self, seconds):
        for _ in range(int(round(seconds / self.dt))):
            self.est.update(*self._measured())
            q, qd = self.est.q, self.est.qd
            r = fk_jacobian_fast(q[0], q[1], q[2], self.model)
            J = r[3:]
            p, v, F, s = self.position, self.velocity, self.F, self.safety
            p[0], p[1], p[2] = r[0], r[1], r[2]
            for i in range(3):
                v[i] = J[3 * i] * qd[0] + J[3 * i + 1] * qd[1] + J[3 * i + 2] * qd[2]
            s.check_state(p, v)
            self.ctrl.compute(q, qd, p, v, J, F, self.tau)
            if self.user is not None:
                extra = s.guard_user(self.user, self)
                if extra is not None:
                    F[0], F[1], F[2] = F[0] + extra[0], F[1] + extra[1], F[2] + extra[2]
            fx, fy, fz = s.clamp_force(*F)
            t = s.clamp_torque(J[0] * fx + J[3] * fy + J[6] * fz + self.tau[0],
                               J[1] * fx + J[4] * fy + J[7] * fz + self.tau[1],
                               J[2] * fx + J[5] * fy + J[8] * fz + self.tau[2])
            self.sim.step(self.dt, t)
            self.peak_speed = max(self.peak_speed, math.sqrt(sum(x * x for x in self.sim.tip_velocity())))
        return np.array(self.sim.tip_position())


OFFSETS = [(0.03, 0.04, -0.02), (0.0, -0.05, 0.03), (-0.04, 0.0, 0.0), (0.02, 0.06, 0.04)]


@pytest.mark.parametrize("offset", OFFSETS)
def test_closed_loop_cp_settles_within_1mm_in_1s(offset):
    loop = Loop()
    goal = np.array(loop.sim.tip_position()) + offset
    loop.ctrl.set_cp(*goal, q_hint=loop.sim.q)
    tip = loop.run(1.0)
    assert np.linalg.norm(tip - goal) < 1e-3
    assert not loop.safety.faulted


def test_closed_loop_far_target_approaches_at_the_speed_limit_without_tripping_anything():
    loop = Loop(max_speed=0.2)
    start = np.array(loop.sim.tip_position())
    goal = start + (-0.05, 0.07, 0.03)
    loop.ctrl.set_cp(*goal, q_hint=loop.sim.q)
    half = loop.run(0.5 * np.linalg.norm(goal - start) / 0.2)   # half-way in time
    assert 0.25 < np.linalg.norm(half - start) / np.linalg.norm(goal - start) < 0.75
    tip = loop.run(1.0)
    assert np.linalg.norm(tip - goal) < 1e-3
    assert loop.peak_speed < 1.5 * 0.2
    assert not loop.safety.faulted and loop.safety.force_clamps == 0


@pytest.mark.parametrize("offset", OFFSETS[:2])
def test_closed_loop_friction_compensation_settles_to_the_encoder_resolution(offset):
    loop = Loop(friction_compensation=True)
    goal = np.array(loop.sim.tip_position()) + offset
    loop.ctrl.set_cp(*goal, q_hint=loop.sim.q)
    tip = loop.run(2.0)
    assert np.linalg.norm(tip - goal) < 0.15e-3        # vs ≈ 0.6 mm without it
    lim = np.array(OMNI.dynamics.coulomb)
    assert np.all(np.abs(loop.ctrl.friction_torque) <= lim)
    assert not loop.safety.faulted


def test_closed_loop_pure_cartesian_impedance_with_gravity_ff_still_settles():
    """Coulomb friction stalls a soft spring early; gravity ff plus the nominal
    stiffness keep the stall error far below 1 mm even without the joint part."""
    loop = Loop()
    goal = np.array(loop.sim.tip_position()) + (0.03, 0.03, 0.02)
    loop.ctrl.set_cp(*goal, stiffness=OMNI.nominal_stiffness, damping=OMNI.nominal_damping,
                     joint_stiffness=0.0, joint_damping=0.0, q_hint=loop.sim.q)
    assert np.linalg.norm(loop.run(1.0) - goal) < 1e-3


def test_closed_loop_jp_settles():
    loop = Loop()
    goal = np.array(loop.sim.q) + (0.2, 0.15, -0.1)
    loop.ctrl.set_jp(*goal)
    loop.run(1.0)
    stall = np.array(OMNI.dynamics.coulomb) / loop.ctrl.jp_kp    # friction / stiffness (rad)
    assert np.all(np.abs(np.array(loop.sim.q) - goal) < 1.2 * stall)


def test_closed_loop_gravity_feed_forward_holds_a_released_pose():
    for q0 in [(0.0, 0.35, 0.35), (0.5, 1.0, 0.4), (-0.6, 0.2, 1.2)]:
        held = Loop(q0=q0, gravity_compensation=True)       # free mode, weightless
        start = np.array(held.sim.tip_position())
        assert np.linalg.norm(held.run(2.0) - start) < 3e-4
        dropped = Loop(q0=q0)                                # free mode, plain
        assert np.linalg.norm(dropped.run(2.0) - start) > 5e-3


#: backdrive friction at the tip the simulated arm is built to (≈ 0.26 N), with margin (N)
TIP_FRICTION = 0.35


def test_closed_loop_hold_resists_a_push_by_its_stiffness():
    """Default hold stiffness is the nominal one: a 1 N push deflects it F / K, ± friction / K."""
    loop = Loop()
    loop.ctrl.hold(loop.sim.q)
    start = np.array(loop.sim.tip_position())
    loop.sim.set_hand(press(1.0, (1.0, 0.0, 0.0)))
    dx = loop.run(1.0)[0] - start[0]
    k = OMNI.nominal_stiffness
    assert (1.0 - TIP_FRICTION) / k < dx < (1.0 + TIP_FRICTION) / k


def test_closed_loop_wall_from_a_user_tick_keeps_the_stylus_out():
    """A 700 N/m floor under the resting tip; a hand leans on it with 1 N. The
    tip sinks F / k (± friction / k), never more than the 2·F / k of an
    undamped step, and comes to rest there."""
    k_wall, b_wall, push = 700.0, 2.0, 1.0
    z_wall = Loop().sim.tip_position()[2]
    depth = []

    def wall(state):
        pen = z_wall - state.position[2]
        depth.append(pen)
        if pen <= 0.0:
            return None
        return (0.0, 0.0, k_wall * pen - b_wall * state.velocity[2])

    loop = Loop(user=wall, gravity_compensation=True)    # the hand's push is the only load
    loop.sim.set_hand(press(push, (0.0, 0.0, -1.0)))
    tip = loop.run(1.5)
    expected, friction = push / k_wall, TIP_FRICTION / k_wall
    assert max(depth) < 2.0 * expected
    assert expected - friction < z_wall - tip[2] < expected + friction
    assert not loop.safety.faulted


def test_closed_loop_exception_in_user_tick_zeroes_the_motors():
    calls = []

    def flaky(state):
        calls.append(1)
        if len(calls) == 50:
            raise ValueError("bad wall")
        return (0.0, 0.0, 0.5)

    loop = Loop(user=flaky)
    loop.ctrl.hold(loop.sim.q)
    loop.run(0.2)
    assert loop.safety.fault == "on_tick raised ValueError: bad wall"
    assert len(calls) == 50
    assert loop.sim.applied_torque == (0.0, 0.0, 0.0)
