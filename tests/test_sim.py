"""The simulated OMNI: physics sanity, stops, friction, encoders, gimbal, hands, determinism."""
from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from hapticbridge.dynamics import (apparent_mass_matrix, coriolis, fit_gravity, forward_dynamics,
                                   gravity_torque, kinetic_energy, mass_matrix, potential_energy)
from hapticbridge.kinematics import fk_fast, jacobian_fast
from hapticbridge.model import OMNI
from hapticbridge.sim import (CircleHand, FigureEightHand, Hand, NoHand, PressHand, RecordedHand,
                              SimulatedOmni, StillHand, press)

DT = 0.001
CENTRAL = (0.0, 0.35, 0.35)


def model_with(**dyn):
    return OMNI.with_(dynamics=replace(OMNI.dynamics, **dyn))


FRICTIONLESS = model_with(viscous=(0.0, 0.0, 0.0), coulomb=(0.0, 0.0, 0.0))
FREE_SPACE = model_with(viscous=(0.0, 0.0, 0.0), coulomb=(0.0, 0.0, 0.0), gravity=0.0)


def run(sim, seconds, tau=(0.0, 0.0, 0.0)):
    for _ in range(round(seconds / DT)):
        sim.step(DT, tau)


def energy(sim):
    return kinetic_energy(*sim.q, *sim.qd, sim.model) + potential_energy(*sim.q, sim.model)


# -- the rigid-body model ------------------------------------------------------------
def test_mass_matrix_is_symmetric_positive_definite_and_pose_dependent():
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(50):
        q = (rng.uniform(-0.9, 0.9), rng.uniform(0.05, 1.7), 0.0)
        q = (q[0], q[1], q[1] + rng.uniform(-0.8, 1.2))
        M = np.array(mass_matrix(*q)).reshape(3, 3)
        np.testing.assert_array_equal(M, M.T)
        assert np.all(np.linalg.eigvalsh(M) > 0)
        seen.append(M[0, 0])
    assert max(seen) > 1.5 * min(seen)          # the waist inertia depends on the reach


def test_coriolis_matches_the_christoffel_symbols_of_the_mass_matrix():
    rng = np.random.default_rng(1)
    eps = 1e-6
    for _ in range(20):
        q = np.array([rng.uniform(-0.9, 0.9), rng.uniform(0.1, 1.6), 0.0])
        q[2] = q[1] + rng.uniform(-0.7, 1.1)
        qd = rng.normal(0.0, 2.0, 3)
        dM = np.empty((3, 3, 3))                # dM[k] = ∂M/∂q_k
        for k in range(3):
            e = np.zeros(3)
            e[k] = eps
            dM[k] = (np.array(mass_matrix(*(q + e))) - np.array(mass_matrix(*(q - e)))).reshape(3, 3) / (2 * eps)
        c_ref = np.array([sum(0.5 * (dM[k][i, j] + dM[j][i, k] - dM[i][j, k]) * qd[j] * qd[k]
                              for j in range(3) for k in range(3)) for i in range(3)])
        np.testing.assert_allclose(coriolis(*q, *qd), c_ref, atol=1e-9)


def test_default_parameters_meet_the_datasheet_targets():
    lam = apparent_mass_matrix(*CENTRAL)
    eig = np.linalg.eigvalsh(lam)
    assert 0.030 < eig.min() and eig.max() < 0.060              # ≈ 45 g apparent mass
    assert abs(float(np.mean(eig)) - 0.045) < 0.005
    # backdrive friction: the tip force that breaks each joint's stiction, from its lever
    J = np.array(jacobian_fast(*CENTRAL)).reshape(3, 3)
    levers = np.linalg.norm(J, axis=0)
    tip_friction = np.array(OMNI.dynamics.coulomb) / levers
    assert np.all(np.abs(tip_friction - 0.26) < 0.03)


def test_fit_gravity_recovers_the_gravity_model_from_holding_torques():
    truth = model_with(counterbalance=0.002, c3=0.7)
    rng = np.random.default_rng(2)
    q = np.column_stack([rng.uniform(-0.9, 0.9, 40), rng.uniform(0.0, 1.6, 40), np.zeros(40)])
    q[:, 2] = q[:, 1] + rng.uniform(-0.8, 1.2, 40)
    tau = np.array([gravity_torque(*qi, truth) for qi in q])
    stiction = rng.uniform(-1, 1, tau.shape) * 0.3 * np.array(OMNI.dynamics.coulomb)
    fitted, info = fit_gravity(q, tau + stiction, OMNI)
    probe = [(0.1, 0.3, 0.9), (0.0, 1.2, 1.5)]
    for p in probe:
        np.testing.assert_allclose(gravity_torque(*p, fitted), gravity_torque(*p, truth), atol=3e-3)
    assert info["n"] == 40 and info["rms_residual"] < 0.3 * max(OMNI.dynamics.coulomb)
    exact, _ = fit_gravity(q, tau, OMNI)
    assert exact.dynamics.c3 == pytest.approx(0.7) and exact.dynamics.counterbalance == pytest.approx(0.002)
    with pytest.raises(ValueError):
        fit_gravity(q[:, :2], tau[:, :2])
    with pytest.raises(ValueError):
        fit_gravity(np.full((3, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="cannot identify"):
        fit_gravity([[0.0, 0.5, 0.0]] * 3, [[0.0, 0.1, 0.0]] * 3)


# -- physics sanity -------------------------------------------------------------------
def test_kinetic_energy_is_conserved_without_friction_gravity_or_torque():
    sim = SimulatedOmni(FREE_SPACE, q0=CENTRAL)
    sim.reset(CENTRAL, qd=(0.3, 0.15, -0.12))
    e0 = energy(sim)
    es = []
    for _ in range(20):
        run(sim, 0.1)
        es.append(energy(sim))
        assert sim.within_limits(sim.q)
    assert max(abs(e - e0) for e in es) < 2e-3 * e0
    assert abs(sim.q[0] - CENTRAL[0]) > 0.3     # it did move a long way (Coriolis coupling active)


def test_total_energy_is_conserved_with_gravity_and_no_friction():
    # shoulder balanced by its counterweight, forearm a pendulum; no stop is reached
    d = OMNI.dynamics
    balanced = model_with(viscous=(0.0, 0.0, 0.0), coulomb=(0.0, 0.0, 0.0),
                          counterbalance=(d.m2 * d.c2 + d.m3) * OMNI.l2)
    sim = SimulatedOmni(balanced)
    sim.reset((0.2, 0.5, 0.25), qd=(0.1, 0.3, 0.0))
    e0 = energy(sim)
    swing = []
    for _ in range(20):
        run(sim, 0.1)
        swing.append(sim.q[2])
        assert abs(energy(sim) - e0) < 1e-4 * abs(e0)
        assert sim.q[1] > 0.01 and sim.q[2] - sim.q[1] > OMNI.elbow_rel_range[0] + 0.01   # clear of stops
    assert min(swing) < 0.0 < max(swing)         # the forearm swung through the vertical


def test_viscous_and_coulomb_friction_dissipate_and_stop_the_arm():
    sim = SimulatedOmni(model_with(gravity=0.0), q0=CENTRAL)
    sim.reset(CENTRAL, qd=(0.5, 0.4, -0.4))
    e = [energy(sim)]
    for _ in range(500):
        sim.step(DT)
        e.append(energy(sim))
    assert all(b <= a + 1e-15 for a, b in zip(e, e[1:]))
    assert sim.qd == (0.0, 0.0, 0.0)             # Coulomb friction stops it dead
    q = sim.q
    run(sim, 0.2)
    assert sim.q == q                            # no creep


def test_gravity_makes_a_released_arm_fall_and_settle_on_its_stop():
    sim = SimulatedOmni(q0=(0.3, 1.0, 1.25))
    run(sim, 2.0)
    q, qd = sim.q, sim.qd
    assert q[1] == OMNI.shoulder_range[0]        # on the shoulder's lower stop
    assert q[2] < 1.25 - 0.2                     # the forearm swung down ...
    assert qd == (0.0, 0.0, 0.0)                 # ... and everything came to rest
    g = gravity_torque(*q)
    assert abs(g[2]) <= OMNI.dynamics.coulomb[2]  # held by stiction, not by a bug
    assert q[0] == 0.3                           # gravity does not turn the waist


@pytest.mark.parametrize("q", [CENTRAL, (0.5, 1.0, 0.4), (-0.6, 0.2, 1.2)])
def test_holding_torque_is_exactly_dynamics_gravity_torque(q):
    sim = SimulatedOmni(FRICTIONLESS, q0=q)
    tau = gravity_torque(*q, FRICTIONLESS)
    run(sim, 1.0, tau)
    assert np.allclose(sim.q, q, atol=1e-12) and np.allclose(sim.qd, 0.0, atol=1e-12)
    free = SimulatedOmni(FRICTIONLESS, q0=q)
    run(free, 0.05)
    assert abs(free.q[1] - q[1]) > 1e-3          # without it, it falls


def test_constant_torque_gives_the_initial_acceleration_m_inverse_tau():
    q = (0.2, 0.6, 0.9)
    tau = np.array([0.02, -0.03, 0.04])
    for model in (FREE_SPACE, FRICTIONLESS):
        sim = SimulatedOmni(model, q0=q)
        h = 1e-5
        sim.step(h, tuple(tau))
        M = np.array(mass_matrix(*q, model)).reshape(3, 3)
        expected = np.linalg.solve(M, tau - np.array(gravity_torque(*q, model)))
        np.testing.assert_allclose(np.array(sim.qd) / h, expected, rtol=1e-3)
        np.testing.assert_allclose(forward_dynamics(*q, 0, 0, 0, *tau, model), expected, rtol=1e-9)


def test_stiction_holds_a_released_pose_where_gravity_is_weaker_than_friction():
    q = (0.3, 1.2, 0.5)                          # upper arm steep, forearm near hanging
    g = gravity_torque(*q)
    assert 0.0 < g[1] < OMNI.dynamics.coulomb[1] and 0.0 < g[2] < OMNI.dynamics.coulomb[2]
    sim = SimulatedOmni(q0=q)
    run(sim, 1.0)
    assert sim.q == q and sim.qd == (0.0, 0.0, 0.0)


def test_torque_below_static_friction_does_not_move_the_arm():
    sim = SimulatedOmni(model_with(gravity=0.0), q0=CENTRAL)
    run(sim, 0.3, (0.9 * OMNI.dynamics.coulomb[0], 0.0, -0.9 * OMNI.dynamics.coulomb[2]))
    assert sim.q == CENTRAL and sim.qd == (0.0, 0.0, 0.0)
    run(sim, 0.05, (1.5 * OMNI.dynamics.coulomb[0], 0.0, 0.0))
    assert sim.q[0] > CENTRAL[0] + 1e-4


def test_motor_torque_saturates_at_the_limits():
    sim = SimulatedOmni()
    sim.step(DT, (5.0, -5.0, 0.1))
    lim = OMNI.torque_limits
    assert sim.applied_torque == (lim[0], -lim[1], 0.1)


@pytest.mark.parametrize("tau, joint, limit", [
    ((0.6, 0.0, 0.0), "waist", OMNI.waist_range[1]),
    ((-0.6, 0.0, 0.0), "waist", OMNI.waist_range[0]),
    ((0.0, 0.6, 0.6), "shoulder", OMNI.shoulder_range[1]),
    ((0.0, -0.6, 0.0), "shoulder", OMNI.shoulder_range[0]),
    ((0.0, 0.0, 0.6), "elbow", OMNI.elbow_rel_range[1]),
    ((0.0, 0.0, -0.6), "elbow", OMNI.elbow_rel_range[0]),
])
def test_hard_stops_hold_against_full_torque(tau, joint, limit):
    sim = SimulatedOmni(q0=(0.0, 0.6, 0.7))
    for _ in range(10):
        run(sim, 0.1, tau)
        q = sim.q
        assert sim.within_limits(q)
    value = {"waist": q[0], "shoulder": q[1], "elbow": q[2] - q[1]}[joint]
    assert value == pytest.approx(limit, abs=1e-9)
    qd = sim.qd
    assert max(abs(v) for v in qd) < 1e-9


def test_stops_and_corners_hold_under_every_full_torque_combination():
    """Full motor torque, each joint −, 0 or + (27 cases): the arm never leaves its
    ranges (beyond rounding) and ends at rest on its stops or held by stiction."""
    lim = OMNI.torque_limits[0]
    for tau in itertools.product((-lim, 0.0, lim), repeat=3):
        sim = SimulatedOmni(q0=(0.0, 0.6, 0.7))
        worst = 0.0
        for _ in range(800):
            sim.step(DT, tau)
            q1, q2, q3 = sim.q
            worst = max(worst, abs(q1) - OMNI.waist_range[1], OMNI.shoulder_range[0] - q2,
                        q2 - OMNI.shoulder_range[1], OMNI.elbow_rel_range[0] - (q3 - q2),
                        (q3 - q2) - OMNI.elbow_rel_range[1])
        assert worst < 1e-12, tau
        assert max(abs(v) for v in sim.qd) < 1e-9, tau


def test_a_700_N_per_m_wall_at_1kHz_is_stable_on_the_simulated_arm():
    """The servo samples the encoders, renders k·penetration, holds it for 1 ms."""
    k_wall, push = 700.0, 1.0
    sim = SimulatedOmni(q0=CENTRAL, seed=3)
    z_wall = sim.tip_position()[2] - 0.002
    sim.set_hand(press(push, (0.0, 0.0, -1.0)))
    res = OMNI.rad_per_count
    pens = []
    for i in range(2000):
        q = tuple(c * res for c in sim.encoder_counts())
        z = fk_fast(*q)[2]
        pen = z_wall - z
        f = k_wall * pen if pen > 0 else 0.0
        J = jacobian_fast(*q)
        g = gravity_torque(*q)                    # gravity feed-forward: only the push loads the wall
        sim.step(DT, (J[6] * f + g[0], J[7] * f + g[1], J[8] * f + g[2]))
        pens.append(z_wall - sim.tip_position()[2])
    late = np.array(pens[-500:])
    friction = 0.3 / k_wall
    assert late.max() - late.min() < 2e-4                          # settled: no growing oscillation
    assert abs(late.mean() - push / k_wall) < friction + 1e-4      # at F / k (± friction)
    assert max(abs(v) for v in sim.qd) < 1e-3


# -- encoders, gimbal, buttons ------------------------------------------------------------
def test_encoders_quantise_at_15000_counts_per_rev():
    res = 2 * math.pi / 15000
    sim = SimulatedOmni()
    for q in [(0.1234567, 0.456789, 0.98765), (-0.5, 0.01, -0.3), (0.0, 1.7, 2.0)]:
        sim.reset(q)
        c = sim.encoder_counts()
        assert all(isinstance(x, int) for x in c)
        assert all(abs(ci * res - qi) <= 0.5 * res + 1e-15 for ci, qi in zip(c, q))
    sim.reset((100 * res, 200 * res + 0.4 * res, 300 * res - 0.4 * res))
    assert sim.encoder_counts() == (100, 200, 300)
    sim.reset((100 * res, 200 * res + 0.6 * res, 300 * res - 0.6 * res))
    assert sim.encoder_counts() == (100, 201, 299)


def test_encoder_noise_is_seeded():
    def reads(seed):
        sim = SimulatedOmni(seed=seed, encoder_noise=1.0)
        return [sim.encoder_counts() for _ in range(50)]
    a, b, c = reads(4), reads(4), reads(5)
    assert a == b and a != c
    exact = SimulatedOmni().encoder_counts()
    assert all(max(abs(x - e) for x, e in zip(r, exact)) <= 6 for r in a)
    assert len(set(a)) > 1


def test_gimbal_counts_follow_the_angles_and_the_hand_twists_the_pen():
    sim = SimulatedOmni(seed=1, gimbal_noise=0.0)
    gm = sim.gimbal_map
    yaw, pitch, roll = 6.0, 0.3, -1.0
    sim.set_hand(StillHand(sim.tip_position(), gimbal_path=lambda t: (yaw, pitch, roll + t)))
    run(sim, 0.5)
    assert sim.gimbal == pytest.approx((yaw, pitch, roll + 0.499), abs=1e-9)
    counts = sim.gimbal_counts()
    for i, a in enumerate(sim.gimbal):
        back = gm["signs"][i] * (counts[i] - gm["offsets"][i]) * gm["scales"][i] + gm["angle_offsets"][i]
        assert abs(back - a) <= 0.5 * OMNI.gimbal_rad_per_count + 1e-12
    sim.gimbal = (100.0, -100.0, 0.0)             # clamped to the mechanical ranges
    assert sim.gimbal == (OMNI.gimbal_yaw_range[1], OMNI.gimbal_pitch_range[0], 0.0)


def test_buttons_settable_and_scripted():
    sim = SimulatedOmni()
    sim.buttons = 1
    run(sim, 0.01)
    assert sim.buttons == 1
    hand = StillHand(sim.tip_position()).script_buttons([(0.1, 0.2, 1), (0.15, 0.3, 2)])
    sim.set_hand(hand)
    seen = {}
    for i in range(350):
        sim.step(DT)
        seen[i + 1] = sim.buttons
    assert seen[50] == 0 and seen[120] == 1 and seen[170] == 3 and seen[250] == 2 and seen[340] == 0


# -- hands ------------------------------------------------------------------------------
def test_still_hand_pulls_the_tip_to_its_target():
    sim = SimulatedOmni(q0=CENTRAL)
    target = np.array(sim.tip_position()) + (0.02, -0.015, 0.01)
    sim.set_hand(StillHand(target))
    run(sim, 2.0)
    err = np.linalg.norm(np.array(sim.tip_position()) - target)
    assert err < 5e-3                     # gravity sag + stiction deadband ≈ (0.5 + 0.26 N) / 200 N/m
    exact = SimulatedOmni(FREE_SPACE, q0=CENTRAL)
    exact.set_hand(StillHand(target))
    run(exact, 2.0)
    assert np.linalg.norm(np.array(exact.tip_position()) - target) < 1e-5


def test_circle_hand_moves_the_tip_around_the_circle():
    sim = SimulatedOmni(FREE_SPACE, q0=CENTRAL)
    c = np.array(sim.tip_position())
    sim.set_hand(CircleHand(c, radius=0.02, freq=0.5, plane="xy", ramp=0.5))
    run(sim, 1.0)
    angles, radii = [], []
    for _ in range(20):
        run(sim, 0.1)
        d = np.array(sim.tip_position()) - c
        radii.append(math.hypot(d[0], d[1]))
        angles.append(math.atan2(d[1], d[0]))
        assert abs(d[2]) < 1e-3           # stays in the plane
    assert np.allclose(radii, 0.02, atol=2e-3)
    turns = np.unwrap(angles)
    assert turns[-1] - turns[0] == pytest.approx(2 * math.pi * 0.5 * 1.9, rel=0.05)


def test_figure_eight_and_recorded_paths():
    f8 = FigureEightHand((0.1, 0.0, 0.05), size=0.03, freq=0.25, plane="yz", ramp=0.0)
    assert f8.target(0.0) == pytest.approx((0.1, 0.0, 0.05))
    assert f8.target(1.0) == pytest.approx((0.1, 0.03, 0.05))           # quarter period: far lobe
    assert f8.target(0.5)[2] == pytest.approx(0.05 + 0.015)             # eighth period: top
    eps = 1e-6
    num = (np.array(f8.target(0.3 + eps)) - np.array(f8.target(0.3 - eps))) / (2 * eps)
    np.testing.assert_allclose(f8.target_velocity(0.3), num, atol=1e-6)
    rec = RecordedHand([0.0, 1.0, 3.0], [(0, 0, 0), (0.1, 0, 0), (0.1, 0.2, 0)])
    assert rec.target(-1.0) == (0, 0, 0)
    assert rec.target(0.5) == pytest.approx((0.05, 0, 0))
    assert rec.target(2.0) == pytest.approx((0.1, 0.1, 0))
    assert rec.target(10.0) == (0.1, 0.2, 0)
    assert rec.target_velocity(2.0) == pytest.approx((0.0, 0.1, 0.0))
    loop = RecordedHand([0.0, 1.0, 3.0], [(0, 0, 0), (0.1, 0, 0), (0.1, 0.2, 0)], loop=True)
    assert loop.target(3.5) == pytest.approx((0.05, 0, 0))


def test_recorded_hand_drives_the_simulation():
    sim = SimulatedOmni(FREE_SPACE, q0=CENTRAL)
    p0 = np.array(sim.tip_position())
    times = np.linspace(0.0, 1.0, 11)
    path = [p0 + (0.0, 0.03 * t, 0.0) for t in times]
    sim.set_hand(RecordedHand(times, path))
    run(sim, 2.0)
    np.testing.assert_allclose(sim.tip_position(), path[-1], atol=1e-4)


@pytest.mark.slow
def test_a_recorded_session_replays_on_the_simulator(tmp_path):
    """Record a session on mock:// (circle, pen twist, a button press), replay it as a hand."""
    import hapticbridge as hb
    path = tmp_path / "session.mcap"
    with hb.open("mock://?realtime=0&seed=2&hand=circle") as dev, dev.record(str(path)):
        dev.transport.sim.hand.set_gimbal_path(lambda t: (6.0, 0.3, -0.5 + t))
        dev.run(0.4)
        dev.transport.sim.buttons = 1
        dev.run(0.4)
    from hapticbridge import record
    rec = record.load(path)
    hand = RecordedHand.from_recording(path, start=0.1)
    assert hand.times[0] == pytest.approx(0.0, abs=2e-3) and hand.duration == pytest.approx(0.7, abs=2e-3)
    i_start = int(np.searchsorted(rec.t, rec.t[0] + 0.1))
    sim = SimulatedOmni(q0=tuple(rec.q[i_start]), gimbal_noise=0.0)
    sim.set_hand(hand)
    errs, pressed = [], []
    for k in range(700):
        sim.step(DT)
        j = min(i_start + k + 1, len(rec.t) - 1)
        errs.append(np.linalg.norm(np.array(sim.tip_position()) - rec.position[j]))
        pressed.append(sim.buttons)
    assert max(errs) < 5e-3                       # follows the recorded path (spring + friction lag)
    assert pressed[100] == 0 and pressed[-1] == 1
    assert sim.gimbal[2] == pytest.approx(rec.gimbal[-1][2], abs=5e-3)
    with pytest.raises(ValueError):
        RecordedHand.from_recording(rec, start=5.0)


def test_press_and_external_force_act_through_the_jacobian_transpose():
    f = (0.2, -0.1, 0.3)
    assert press(2.0, (0.0, 3.0, 4.0)).push == pytest.approx((0.0, 1.2, 1.6))
    assert PressHand(f, None).force(0.0, (0, 0, 0), (1, 1, 1)) == f
    J = np.array(jacobian_fast(*CENTRAL, FREE_SPACE)).reshape(3, 3)
    expected = np.linalg.solve(np.array(mass_matrix(*CENTRAL, FREE_SPACE)).reshape(3, 3), J.T @ f)
    for how in ("hand", "external"):
        sim = SimulatedOmni(FREE_SPACE, q0=CENTRAL)
        if how == "hand":
            sim.set_hand(press(f, None))
        else:
            sim.external_force = f
        sim.step(1e-5)
        np.testing.assert_allclose(np.array(sim.qd) / 1e-5, expected, rtol=1e-3)


def test_no_hand_and_none_release_the_stylus():
    sim = SimulatedOmni()
    sim.set_hand(NoHand())
    assert sim.hand is None
    assert NoHand().force(0.0, (0, 0, 0), (1, 2, 3)) == (0.0, 0.0, 0.0)


def test_tremor_is_seeded_and_small():
    def trace(seed):
        sim = SimulatedOmni(FREE_SPACE, seed=seed, q0=CENTRAL)
        sim.set_hand(StillHand(sim.tip_position(), tremor=0.05))
        out = []
        for _ in range(300):
            sim.step(DT)
            out.append(sim.tip_position())
        return np.array(out)
    a, b, c = trace(1), trace(1), trace(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.abs(a - a[0]).max() < 2e-3          # tremor of 0.05 N on a 200 N/m grip: sub-mm


# -- stepping and bad input ------------------------------------------------------------------
def test_a_long_step_equals_the_same_ticks_one_by_one():
    a, b = SimulatedOmni(q0=CENTRAL), SimulatedOmni(q0=CENTRAL)
    for s in (a, b):
        s.set_hand(CircleHand(s.tip_position(), radius=0.02, ramp=0.0))
    a.step(0.004, (0.0, 0.05, 0.0))
    for _ in range(4):
        b.step(0.001, (0.0, 0.05, 0.0))
    np.testing.assert_allclose(a.q, b.q, atol=1e-12)
    assert a.t == pytest.approx(0.004) and b.t == pytest.approx(0.004)


@pytest.mark.parametrize("dt, tau", [(0.0, (0, 0, 0)), (-1e-3, (0, 0, 0)), (math.nan, (0, 0, 0)),
                                     (DT, (math.nan, 0, 0)), (DT, (0, math.inf, 0))])
def test_bad_step_input_is_a_clear_error_and_changes_nothing(dt, tau):
    sim = SimulatedOmni()
    q = sim.q
    with pytest.raises(ValueError):
        sim.step(dt, tau)
    assert sim.q == q and sim.t == 0.0


def test_bad_construction_is_a_clear_error():
    with pytest.raises(ValueError, match="outside the joint ranges"):
        SimulatedOmni(q0=(0.0, -0.5, 0.0))
    with pytest.raises(ValueError):
        SimulatedOmni(q0=(0.0, math.nan, 0.0))
    with pytest.raises(ValueError):
        SimulatedOmni(substeps=0)
    with pytest.raises(ValueError):
        StillHand((0.0, 1.0))
    with pytest.raises(ValueError):
        CircleHand((0, 0, 0), radius=-1.0)
    with pytest.raises(ValueError):
        CircleHand((0, 0, 0), plane="xq")
    with pytest.raises(ValueError):
        RecordedHand([0.0, 0.0], [(0, 0, 0), (1, 1, 1)])
    with pytest.raises(ValueError):
        press(1.0, (0.0, 0.0, 0.0))
    with pytest.raises(TypeError):
        SimulatedOmni().set_hand("circle")
    with pytest.raises(ValueError):
        Hand().script_buttons([(0.2, 0.1, 1)])
