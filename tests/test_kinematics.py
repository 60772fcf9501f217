"""Kinematics: FK, transform, Jacobian, IK, limits; OMNI and unequal link lengths."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import hapticbridge as hb
from hapticbridge import kinematics as kin
from hapticbridge.model import OMNI, TOUCH, DeviceModel

UNEQUAL = DeviceModel(name="UNEQUAL", l1=0.11, l2=0.15, l3=0.12)
MODELS = [OMNI, UNEQUAL]

settings.register_profile("kin", deadline=None, max_examples=150)
settings.load_profile("kin")

models = st.sampled_from(MODELS) | st.builds(
    lambda a, b, c: DeviceModel(name="random", l1=a, l2=b, l3=c),
    st.floats(0.05, 0.2), st.floats(0.08, 0.2), st.floats(0.08, 0.2))


@st.composite
def joint_configs(draw, model: DeviceModel = OMNI):
    """Angles over the whole joint range (relative elbow θ3 − θ2 in its range)."""
    q1 = draw(st.floats(*model.waist_range))
    q2 = draw(st.floats(*model.shoulder_range))
    rel = draw(st.floats(*model.elbow_rel_range))
    return (q1, q2, q2 + rel)


@st.composite
def free_configs(draw):
    """Any angles, not only the device's range."""
    return tuple(draw(st.floats(-math.pi, math.pi)) for _ in range(3))


def reachable_point(model: DeviceModel, u, v, w, s):
    """A point in the reachable shell from unit-cube samples (direction u, v, w; radius s)."""
    d = np.array([u, v, w])
    n = np.linalg.norm(d)
    assume(n > 1e-3)
    lo, hi = model.reach_min, model.reach_max
    R = lo + (hi - lo) * s
    return np.array([0.0, 0.0, model.l1]) + d / n * R


def dh(theta, alpha, d, a):
    """Standard Denavit-Hartenberg link transform (test oracle)."""
    ct, st_, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st_ * ca, st_ * sa, a * ct],
                     [st_, ct * ca, -ct * sa, a * st_],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def dh_chain(q, model):
    """The DH table of omni-model.md; joint 2 translates only (the parallelogram)."""
    q1, q2, q3 = q
    A1 = dh(q1, math.pi / 2, model.l1, 0.0)
    A2 = np.eye(4)
    A2[:3, 3] = (model.l2 * math.cos(q2), model.l2 * math.sin(q2), 0.0)
    A3 = dh(q3 - math.pi / 2, 0.0, 0.0, model.l3)
    return A1 @ A2 @ A3


# --------------------------------------------------------------------- FK
def test_home_pose_and_presets():
    assert np.allclose(kin.fk([0, 0, 0]), [OMNI.l2, 0.0, OMNI.l1 - OMNI.l3])
    assert kin.OMNI is hb.OMNI and (OMNI.l1, OMNI.l2, OMNI.l3) == (0.135, 0.135, 0.135)
    assert (TOUCH.l1, TOUCH.l2, TOUCH.l3) == (OMNI.l1, OMNI.l2, OMNI.l3)
    # upper arm straight up, forearm horizontal forward: tip at (l3, 0, l1 + l2)
    assert np.allclose(kin.fk([0, math.pi / 2, math.pi / 2], UNEQUAL), [0.12, 0.0, 0.11 + 0.15])


@given(free_configs(), models)
def test_fk_transform_matches_dh_chain_and_is_a_proper_rotation(q, model):
    T = kin.fk_transform(q, model)
    assert T.shape == (4, 4)
    assert np.allclose(T, dh_chain(q, model), atol=1e-12)
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert math.isclose(np.linalg.det(R), 1.0, abs_tol=1e-12)
    assert np.allclose(T[3], [0, 0, 0, 1])
    assert np.allclose(T[:3, 3], kin.fk(q, model), atol=1e-15)
    # x3 runs along the forearm, from the elbow to the tip
    q1, q2, _ = q
    elbow = np.array([math.cos(q1) * model.l2 * math.cos(q2), math.sin(q1) * model.l2 * math.cos(q2),
                      model.l1 + model.l2 * math.sin(q2)])
    assert np.allclose(elbow + model.l3 * R[:, 0], T[:3, 3], atol=1e-12)


# --------------------------------------------------------------- Jacobian
@given(free_configs(), models)
def test_jacobian_matches_central_differences(q, model):
    J = kin.jacobian(q, model)
    h = 1e-6
    num = np.empty((3, 3))
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        num[:, j] = (kin.fk(np.add(q, dq), model) - kin.fk(np.subtract(q, dq), model)) / (2 * h)
    assert np.allclose(J, num, atol=1e-9)


@given(free_configs(), models)
def test_det_jacobian_closed_form(q, model):
    _, q2, q3 = q
    r = model.l2 * math.cos(q2) + model.l3 * math.sin(q3)
    closed = model.l2 * model.l3 * r * math.cos(q3 - q2)
    assert math.isclose(kin.det_jacobian(q, model), closed, rel_tol=1e-12, abs_tol=1e-18)
    assert math.isclose(np.linalg.det(kin.jacobian(q, model)), closed, rel_tol=1e-9, abs_tol=1e-15)
    assert kin.manipulability(q, model) == abs(closed)


def test_det_jacobian_equal_lengths_source_form():
    """det J = l²·r·sin γ with γ = θ3 − θ2 + 90° (omni-model.md)."""
    rng = np.random.default_rng(1)
    Q = rng.uniform(-3, 3, (200, 3))
    l = OMNI.l2
    r = l * (np.sin(Q[:, 2]) + np.cos(Q[:, 1]))
    assert np.allclose(kin.det_jacobian(Q), l * l * r * np.sin(Q[:, 2] - Q[:, 1] + np.pi / 2), atol=1e-15)


@given(st.integers(0, 2**32 - 1), models)
@settings(max_examples=30)
def test_jacobian_times_qdot_is_the_time_derivative_of_fk(seed, model):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, 2001)
    a, w, phi = rng.uniform(0.1, 1.0, 3), rng.uniform(1.0, 10.0, 3), rng.uniform(0, 6.3, 3)
    q0 = rng.uniform(-1, 1, 3)
    Q = q0 + a * np.sin(np.outer(t, w) + phi)
    Qd = a * w * np.cos(np.outer(t, w) + phi)
    P = kin.fk(Q, model)
    dt = t[1] - t[0]
    v_num = (P[2:] - P[:-2]) / (2 * dt)
    v = kin.tip_velocity(Q, Qd, model)[1:-1]
    scale = np.abs(v).max()
    assert np.abs(v - v_num).max() < 1e-4 * scale + 1e-9
    assert np.allclose(kin.tip_velocity(Q, Qd, model), np.einsum("nij,nj->ni", kin.jacobian(Q, model), Qd),
                       rtol=0, atol=1e-15)
    # single-sample form agrees
    assert np.allclose(kin.tip_velocity(Q[7], Qd[7], model), kin.tip_velocity(Q, Qd, model)[7], atol=1e-15)


@given(free_configs(), st.tuples(*[st.floats(-5, 5)] * 3), models)
def test_fast_paths_agree_with_array_forms(q, F, model):
    J = kin.jacobian(q, model)
    assert np.allclose(np.reshape(kin.jacobian_fast(*q, model), (3, 3)), J, atol=0)
    fj = kin.fk_jacobian_fast(*q, model)
    assert np.allclose(fj[:3], kin.fk(q, model), atol=0)
    assert np.allclose(fj[3:], J.ravel(), atol=0)
    assert np.allclose(kin.jacobian_transpose_times(fj[3:], *F), J.T @ np.array(F), atol=1e-15)


# --------------------------------------------------------------------- IK
@given(st.data(), models)
def test_ik_of_fk_is_identity_over_the_joint_range(data, model):
    q = data.draw(joint_configs(model))
    assume(kin.singularity_distance(q, model) > 1e-4)
    qi = kin.ik(kin.fk(q, model), model)
    assert np.allclose(qi, q, atol=1e-9)
    assert kin.within_limits(qi, model, tol=1e-9)


@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 1), models,
       st.sampled_from(kin.BRANCHES))
def test_fk_of_ik_is_identity_over_the_reachable_set(u, v, w, s, model, branch):
    p = reachable_point(model, u, v, w, s)
    q = kin.ik(p, model, branch)
    assert np.allclose(kin.fk(q, model), p, atol=1e-10)


@given(free_configs(), models)
def test_branches_are_the_elbow_postures(q, model):
    assume(kin.singularity_distance(q, model) > 1e-4)
    p = kin.fk(q, model)
    up, down = kin.ik(p, model), kin.ik(p, model, "elbow_down")
    assert math.cos(up[2] - up[1]) > 0.0 > math.cos(down[2] - down[1])
    assert np.allclose(kin.fk(down, model), p, atol=1e-10)


def test_ik_fast_matches_ik_and_raises_unreachable():
    p = kin.fk([0.2, 0.5, 0.9])
    assert np.allclose(kin.ik_fast(*p), kin.ik(p), atol=0)
    assert np.allclose(kin.ik_fast(*p, branch="elbow_down"), kin.ik(p, branch="elbow_down"), atol=0)
    with pytest.raises(hb.UnreachableError):
        kin.ik_fast(0.5, 0.0, 0.135)
    with pytest.raises(ValueError, match="NaN"):
        kin.ik_fast(math.nan, 0.0, 0.1)
    with pytest.raises(ValueError, match="inf"):
        kin.ik_fast(0.1, math.inf, 0.1)


def test_on_the_waist_axis_theta1_comes_from_the_hint():
    p = [0.0, 0.0, 0.30]
    assert kin.ik(p)[0] == 0.0
    q = kin.ik(p, q_hint=[0.4, 1.0, 1.0])
    assert q[0] == 0.4
    assert np.allclose(kin.fk(q), p, atol=1e-12)
    P = np.array([[0.0, 0.0, 0.30], [0.1, 0.05, 0.1], [0.0, 0.0, 0.05]])
    hints = np.array([[-0.3, 0, 0], [0.2, 0, 0], [0.7, 0, 0]])
    Q = kin.ik(P, q_hint=hints)
    assert Q[0, 0] == -0.3 and Q[2, 0] == 0.7
    assert math.isclose(Q[1, 0], math.atan2(0.05, 0.1))  # off the axis the hint is ignored
    assert np.allclose(kin.fk(Q), P, atol=1e-12)
    assert np.isfinite(Q).all()


def test_targets_behind_the_waist_axis_keep_the_base_facing_forward():
    model = DeviceModel(name="long forearm", l1=0.12, l2=0.10, l3=0.18)
    q = (0.3, 0.1, -0.7)  # within the joint ranges, tip behind the waist axis
    assert model.l2 * math.cos(q[1]) + model.l3 * math.sin(q[2]) < 0
    p = kin.fk(q, model)
    assert np.allclose(kin.ik(p, model), q, atol=1e-12)
    assert np.allclose(kin.ik(np.array([p]), model)[0], q, atol=1e-12)
    # a hint pointing backwards selects the turned base instead
    back = kin.ik(p, model, q_hint=[0.3 - math.pi, 0, 0])
    assert math.isclose(back[0], 0.3 - math.pi) and np.allclose(kin.fk(back, model), p, atol=1e-12)
    assert np.allclose(kin.ik(np.array([p]), model, q_hint=[0.3 - math.pi, 0, 0])[0], back, atol=1e-12)


def test_stretched_and_folded_arm():
    for model in MODELS:
        # stretched: θ3 − θ2 = 90°, the tip on the outer sphere
        q = [0.3, 0.4, 0.4 + math.pi / 2]
        p = kin.fk(q, model)
        assert math.isclose(np.linalg.norm(p - [0, 0, model.l1]), model.reach_max, rel_tol=1e-12)
        assert abs(kin.det_jacobian(q, model)) < 1e-15
        assert kin.singularity_distance(q, model) < 1e-12
        qi = kin.ik(p, model)
        assert np.allclose(kin.fk(qi, model), p, atol=1e-9) and np.isfinite(qi).all()
        assert np.allclose(qi, q, atol=1e-6)  # acos is flat here: angles to ~sqrt(eps)
    # folded, unequal links: tip on the inner sphere
    q = [0.2, 0.5, 0.5 - math.pi / 2]
    p = kin.fk(q, UNEQUAL)
    assert math.isclose(np.linalg.norm(p - [0, 0, UNEQUAL.l1]), UNEQUAL.reach_min, rel_tol=1e-9)
    qi = kin.ik(p, UNEQUAL)
    assert np.allclose(kin.fk(qi, UNEQUAL), p, atol=1e-9)
    # folded, equal links: the tip at the shoulder itself, θ2 free
    q = kin.ik([0.0, 0.0, OMNI.l1], q_hint=[0.1, 0.8, 0.0])
    assert np.allclose(q[:2], [0.1, 0.8]) and np.allclose(kin.fk(q), [0, 0, OMNI.l1], atol=1e-15)


@pytest.mark.parametrize("delta", [1e-3, 1e-4, 1e-5, 1e-6])
def test_ik_stays_accurate_next_to_the_stretched_arm(delta):
    """β comes from atan2 and Heron's product, not acos: no sqrt(eps) loss near β = 0."""
    for model in MODELS:
        q = [0.2, 0.4, 0.4 + math.pi / 2 - delta]
        p = kin.fk(q, model)
        assert np.allclose(kin.ik(p, model), q, atol=1e-10)
        assert np.allclose(kin.ik(np.array([p]), model)[0], q, atol=1e-10)


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_just_inside_and_just_outside_the_reach(model):
    c = np.array([0.0, 0.0, model.l1])
    d = np.array([0.6, -0.3, 0.2])
    d /= np.linalg.norm(d)
    inside = c + d * (model.reach_max - 1e-9)
    assert np.allclose(kin.fk(kin.ik(inside, model), model), inside, atol=1e-10)
    outside = c + d * (model.reach_max + 1e-6)
    with pytest.raises(hb.UnreachableError) as e:
        kin.ik(outside, model)
    msg = str(e.value)
    assert "beyond the outer limit" in msg and f"{model.reach_max:.6g}" in msg
    assert isinstance(e.value, ValueError)
    if model.reach_min > 0:
        near = c + d * (model.reach_min - 1e-6)
        with pytest.raises(hb.UnreachableError, match="inside the inner limit"):
            kin.ik(near, model)
        ok = c + d * (model.reach_min + 1e-9)
        assert np.allclose(kin.fk(kin.ik(ok, model), model), ok, atol=1e-10)


@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0.0, 3.0), models)
def test_clamp_projects_onto_the_nearest_reachable_point(u, v, w, s, model):
    c = np.array([0.0, 0.0, model.l1])
    d = np.array([u, v, w])
    assume(np.linalg.norm(d) > 1e-3)
    d /= np.linalg.norm(d)
    p = c + d * s * model.reach_max
    lo, hi = model.reach_min, model.reach_max
    got = kin.fk(kin.ik(p, model, clamp=True), model)
    dist = math.hypot(*(p - c))  # (p − c) as stored, after rounding; hypot: no underflow of tiny squares
    if dist < 1e-12:  # at (a picometre from) the shoulder every direction is as near, to 1e-12 m
        assert math.isclose(np.linalg.norm(got - c), lo, abs_tol=1e-12)
        return
    expected = c + (p - c) / dist * min(max(dist, lo), hi)
    assert np.allclose(got, expected, atol=1e-10)
    batch = kin.fk(kin.ik(np.array([p, c + d * 0.5 * (lo + hi)]), model, clamp=True), model)
    assert np.allclose(batch[0], expected, atol=1e-10)


def test_batch_unreachable_reports_rows():
    P = np.array([[0.2, 0.0, 0.1], [0.9, 0.0, 0.1], [0.1, 0.0, 0.1], [0.0, 0.7, 0.1]])
    with pytest.raises(hb.UnreachableError, match=r"2 of 4 targets.*row 1"):
        kin.ik(P)


# ---------------------------------------------------------------- batches
@given(st.integers(0, 2**32 - 1), models)
@settings(max_examples=25)
def test_batch_results_equal_scalar_results(seed, model):
    rng = np.random.default_rng(seed)
    Q = rng.uniform(-math.pi, math.pi, (40, 3))
    P = kin.fk(Q, model)
    J = kin.jacobian(Q, model)
    T = kin.fk_transform(Q, model)
    D = kin.det_jacobian(Q, model)
    S = kin.singularity_distance(Q, model)
    L = kin.within_limits(Q, model)
    C = kin.clamp_joints(Q, model)
    targets = P.copy()
    IK = kin.ik(targets, model)
    IKd = kin.ik(targets, model, "elbow_down")
    assert P.shape == (40, 3) and J.shape == (40, 3, 3) and T.shape == (40, 4, 4)
    assert D.shape == S.shape == L.shape == (40,) and L.dtype == bool
    for i in range(40):
        q = Q[i]
        assert np.allclose(P[i], kin.fk(q, model), rtol=0, atol=1e-15)
        assert np.allclose(J[i], kin.jacobian(tuple(q), model), rtol=0, atol=1e-15)
        assert np.allclose(T[i], kin.fk_transform(list(q), model), rtol=0, atol=1e-15)
        # near a singularity det J is a difference of terms ~l³: its rounding is absolute (~1e-18)
        assert math.isclose(D[i], kin.det_jacobian(q, model), rel_tol=1e-12, abs_tol=1e-16)
        assert math.isclose(S[i], kin.singularity_distance(q, model), rel_tol=1e-12, abs_tol=1e-13)
        assert L[i] == kin.within_limits(q, model)
        assert np.allclose(C[i], kin.clamp_joints(q, model), rtol=0, atol=0)
        # at a stretched arm (singularity distance ~1e-11, seed 387) the elbow angle goes as
        # the square root of the rounding, so there the two must reach the same tip instead
        tol = 1e-12 if S[i] > 1e-6 else 1e-5
        for mine, conf in ((IK[i], "elbow_up"), (IKd[i], "elbow_down")):
            scalar = kin.ik(targets[i], model, conf)
            assert np.allclose(mine, scalar, rtol=0, atol=tol)
            assert np.allclose(kin.fk(mine, model), kin.fk(scalar, model), rtol=0, atol=1e-12)


def test_array_inputs_of_every_kind():
    q = [0.1, 0.2, 0.3]
    expected = kin.fk(q)
    for form in (tuple(q), np.array(q), np.array(q, dtype=np.float32).astype(float), [np.float64(v) for v in q]):
        assert np.allclose(kin.fk(form), expected)
    assert kin.fk([q]).shape == (1, 3)
    assert kin.fk(np.empty((0, 3))).shape == (0, 3)
    # a 3×3 batch is three configurations, not one
    three = [q, q, q]
    assert kin.fk(three).shape == (3, 3)


# ------------------------------------------------------------ bad input
BAD_CALLS = [
    lambda v: kin.fk(v), lambda v: kin.fk_transform(v), lambda v: kin.jacobian(v),
    lambda v: kin.ik(v), lambda v: kin.det_jacobian(v), lambda v: kin.manipulability(v),
    lambda v: kin.singularity_distance(v), lambda v: kin.within_limits(v),
    lambda v: kin.clamp_joints(v), lambda v: kin.tip_velocity(v, [0, 0, 0]),
]


@pytest.mark.parametrize("call", BAD_CALLS)
@pytest.mark.parametrize("bad,word", [(math.nan, "NaN"), (math.inf, "inf"), (-math.inf, "inf")])
def test_non_finite_input_is_a_clear_value_error(call, bad, word):
    with pytest.raises(ValueError, match=word):
        call([0.1, bad, 0.2])
    with pytest.raises(ValueError, match=word + r".*row 2"):
        _batch_call(call, bad)


def _batch_call(call, bad):
    rows = np.array([[0.1, 0.2, 0.1]] * 2 + [[0.1, 0.2, bad]])
    if call is BAD_CALLS[-1]:
        return kin.tip_velocity(rows, np.zeros((3, 3)))
    return call(rows)


@pytest.mark.parametrize("shape", [(2,), (4,), (5, 2), (2, 3, 3)])
def test_wrong_shapes_are_rejected(shape):
    with pytest.raises(ValueError, match="shape"):
        kin.fk(np.zeros(shape))
    with pytest.raises(ValueError, match="shape"):
        kin.ik(np.full(shape, 0.1))


def test_other_bad_arguments():
    with pytest.raises(ValueError, match="branch"):
        kin.ik([0.2, 0, 0.1], branch="sideways")
    with pytest.raises(ValueError, match="branch"):
        kin.ik([[0.2, 0, 0.1]], branch="up")
    with pytest.raises(ValueError, match="three numbers"):
        kin.fk(["a", "b", "c"])
    with pytest.raises(ValueError, match="three numbers"):
        kin.ik(["0.1", "0", "0.1"])
    with pytest.raises(ValueError, match="shape"):
        kin.fk(0.5)
    with pytest.raises(ValueError, match="q_hint"):
        kin.ik([0.0, 0.0, 0.3], q_hint=[[0, 0, 0], [0, 0, 0]])
    with pytest.raises(ValueError, match="NaN"):
        kin.ik([[0.0, 0.0, 0.3]], q_hint=[math.nan, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        kin.tip_velocity(np.zeros((2, 3)), np.zeros((3, 3)))


# ------------------------------------------------------------- limits
def test_within_limits_uses_the_relative_elbow():
    (w0, w1), (s0, s1), (e0, e1) = OMNI.waist_range, OMNI.shoulder_range, OMNI.elbow_rel_range
    assert kin.within_limits([0.0, 1.0, 1.0 + e1 - 1e-6])
    assert not kin.within_limits([0.0, 1.0, 1.0 + e1 + 1e-6])
    assert kin.within_limits([0.0, 1.0, 1.0 + e1 + 1e-6], tol=1e-5)
    # the same absolute θ3 is fine or not depending on θ2
    assert kin.within_limits([0.0, 0.2, 0.0]) and not kin.within_limits([0.0, 1.5, 0.0])
    assert not kin.within_limits([w1 + 0.01, 0.5, 0.5])
    assert not kin.within_limits([0.0, s0 - 0.01, 0.0])
    assert not kin.within_limits([0.0, s1 + 0.01, s1])


@given(free_configs())
def test_clamp_joints_lands_inside_and_keeps_inside_points(q):
    c = kin.clamp_joints(q)
    assert kin.within_limits(c, tol=1e-12)
    assert np.allclose(kin.clamp_joints(c), c, atol=1e-15)
    if kin.within_limits(q):
        assert np.allclose(c, q, atol=1e-15)


@given(free_configs(), models)
def test_singularity_distance_is_a_tip_distance(q, model):
    p = kin.fk(q, model)
    rho = np.linalg.norm(p - [0.0, 0.0, model.l1])
    expected = min(math.hypot(p[0], p[1]), model.reach_max - rho, rho - model.reach_min)
    assert math.isclose(kin.singularity_distance(q, model), expected, abs_tol=1e-9)
    assert kin.singularity_distance(q, model) >= -1e-12


def test_batches_across_chunk_boundaries_and_at_special_angles():
    """The batch kernels work in chunks and take sin/cos from tan(q/2): check both."""
    n = 2 * kin._CHUNK + 7
    rng = np.random.default_rng(5)
    Q = rng.uniform(-4.0, 4.0, (n, 3))
    special = np.array([k * math.pi / 4 for k in range(-12, 13)] + [1e-300, -0.0, 1e3, -7e2])
    Q[:special.size * 3].flat = np.resize(special, special.size * 3)
    Q_before = Q.copy()
    s, c = np.sin(Q), np.cos(Q)
    r = OMNI.l2 * c[:, 1] + OMNI.l3 * s[:, 2]
    ref = np.column_stack([c[:, 0] * r, s[:, 0] * r, OMNI.l1 + OMNI.l2 * s[:, 1] - OMNI.l3 * c[:, 2]])
    assert np.abs(kin.fk(Q) - ref).max() < 1e-15
    J = kin.jacobian(Q)
    assert np.abs(J[:, 2, 1] - OMNI.l2 * c[:, 1]).max() < 1e-15
    assert np.abs(J[:, 0, 0] + r * s[:, 0]).max() < 1e-15
    T = kin.fk_transform(Q)
    assert np.abs(T[:, :3, 3] - ref).max() < 1e-15 and np.all(T[:, 3, 3] == 1.0)
    assert np.abs(kin.det_jacobian(Q) - OMNI.l2 * OMNI.l3 * r * np.cos(Q[:, 2] - Q[:, 1])).max() < 1e-16
    assert np.array_equal(Q, Q_before)  # inputs are never written
    P = kin.fk(Q[:, :])
    P_before = P.copy()
    IK = kin.ik(P, clamp=True)
    assert np.array_equal(P, P_before)
    assert np.abs(kin.fk(IK) - P).max() < 1e-12
    for k in (0, kin._CHUNK - 1, kin._CHUNK, n - 1):
        assert np.allclose(IK[k], kin.ik(P[k], clamp=True), atol=1e-12)


# ------------------------------------------------------------- the model
@pytest.mark.parametrize("change,field", [
    (dict(l2=0.0), "l2"), (dict(l3=-0.1), "l3"), (dict(l1=math.nan), "l1"),
    (dict(waist_range=(1.0, -1.0)), "waist_range"), (dict(elbow_rel_range=(0.0, math.inf)), "elbow_rel_range"),
    (dict(counts_per_rev=0), "counts_per_rev"), (dict(counts_per_rev=1.5), "counts_per_rev"),
    (dict(torque_limits=(0.6, 0.6)), "torque_limits"), (dict(torque_limits=(0.6, 0.0, 0.6)), "torque_limits"),
    (dict(vendor_offset=(0.0, "x", 0.0)), "vendor_offset"), (dict(max_force=-1.0), "max_force"),
])
def test_device_model_rejects_impossible_values(change, field):
    with pytest.raises(ValueError, match=f"DeviceModel.{field}"):
        OMNI.with_(**change)


def test_device_model_derived_figures():
    m = OMNI.with_(l2=0.15, l3=0.12, vendor_offset=[0.001, -0.002, 0.003])
    assert m.vendor_offset == (0.001, -0.002, 0.003)  # a list (e.g. from JSON) becomes a tuple
    assert math.isclose(m.reach_max, 0.27) and math.isclose(m.reach_min, 0.03)
    assert np.allclose(m.vendor_origin, (0.151, -0.002, 0.135 - 0.12 + 0.003))
    assert math.isclose(OMNI.rad_per_count, 2 * math.pi / 15000)
    assert hash(m) == hash(OMNI.with_(l2=0.15, l3=0.12, vendor_offset=(0.001, -0.002, 0.003)))


def test_ik_with_limits_rejects_solutions_outside_the_joint_ranges():
    inside = kin.fk([0.2, 0.5, 0.9])
    assert np.allclose(kin.ik(inside, limits=True), [0.2, 0.5, 0.9])
    wide = kin.fk([1.3, 0.5, 0.9])          # waist beyond 0.98 rad, geometrically reachable
    assert np.allclose(kin.ik(wide), [1.3, 0.5, 0.9])
    with pytest.raises(hb.UnreachableError, match=r"θ1 \(waist\) = 1.3000 rad outside \[-0.9800, 0.9800\]"):
        kin.ik(wide, limits=True)
    folded = kin.fk([0.0, 1.0, 1.0 - 1.2])  # relative elbow −1.2 < −0.81
    with pytest.raises(hb.UnreachableError, match="relative elbow"):
        kin.ik(folded, limits=True)
    with pytest.raises(hb.UnreachableError, match=r"1 of 3 targets; first, row 2"):
        kin.ik(np.array([inside, inside, wide]), limits=True)
    assert kin.ik(np.array([inside, inside]), limits=True).shape == (2, 3)


@pytest.mark.parametrize("s", [2e-154, 1e-200, 1e-13, 0.0])
def test_batch_ik_next_to_the_shoulder_of_an_equal_link_arm_stays_finite(s):
    """Found by hypothesis: R² underflowed for a target 1e-154 m from the shoulder
    (l2 == l3: reachable, the arm folded) and the batch path returned NaN."""
    from hapticbridge.model import DeviceModel
    m = DeviceModel(name="equal", l1=0.125, l2=0.125, l3=0.125)
    p = np.array([0.0, s, m.l1])
    q = kin.ik(np.array([p, [0.0, 0.1, m.l1]]), m, clamp=True)
    assert np.isfinite(q).all()
    np.testing.assert_allclose(kin.fk(q, m)[0], p, atol=1e-12)
    np.testing.assert_allclose(kin.fk(kin.ik(p, m, clamp=True), m), p, atol=1e-12)


def test_the_devices_tip_velocity_is_j_times_qdot_of_the_moving_arm():
    """The servo tick's v is J·q̇ (not Jᵀ·q̇): checked on an arm moved by a simulated hand, where
    J is far from symmetric and |q̇| is large, against an independent J and against the motion
    itself (v integrated over 0.1 s is the displacement of the tip)."""
    rows = []
    with hb.open("mock://?realtime=0&hand=circle") as dev:
        dev.pipeline.add_tap(lambda p: rows.append((p.t, *p.q, *p.qd, *p.p, *p.v)))
        st_ = dev.run(2.0)
    a = np.array(rows)
    t, q, qd, p, v = a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7:10], a[:, 10:13]
    np.testing.assert_array_equal(st_.velocity, v[-1])
    moving = slice(500, None)
    assert np.median(np.linalg.norm(qd[moving], axis=1)) > 0.1               # rad/s: it moves
    J = kin.jacobian(q)
    assert np.min(np.abs(J - np.swapaxes(J, 1, 2)).max(axis=(1, 2))[moving]) > 0.05   # m/rad
    np.testing.assert_allclose(v, np.einsum("nij,nj->ni", J, qd), rtol=0, atol=1e-12)
    for w0 in range(500, len(t) - 100, 100):
        w = slice(w0, w0 + 100)
        disp = p[w0 + 99] - p[w0]
        moved = np.sum(0.5 * (v[w][1:] + v[w][:-1]) * np.diff(t[w])[:, None], axis=0)
        assert np.linalg.norm(disp) > 0.002                                  # m in 0.1 s
        assert np.linalg.norm(moved - disp) < 0.15 * np.linalg.norm(disp), w0
