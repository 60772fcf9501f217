"""The joint estimator: filterpy design, steady-state gain, agreement of the modes, figures."""
from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise

from hapticbridge.estimation import (DEFAULT_ACCEL_STD, JointEstimator, design_cv_filter,
                                     steady_state_covariance, steady_state_gain, white_noise_q)
from hapticbridge.model import OMNI

DT = 0.001
DELTA = OMNI.rad_per_count  # 15000 counts/rev


def quantise(x):
    """What an incremental encoder reports for true angle(s) x (rad)."""
    return np.floor(np.asarray(x) / DELTA) * DELTA


def run(est, z):
    """Feed the same measurement to all three joints; return q[0], qd[0] histories."""
    qs, vs = np.empty(len(z)), np.empty(len(z))
    for i, zi in enumerate(z):
        zi = float(zi)
        est.update(zi, zi, zi)
        qs[i], vs[i] = est.q[0], est.qd[0]
    return qs, vs


def test_design_uses_filterpy_q_and_quantisation_r():
    kf = design_cv_filter(DT, DELTA, accel_std=7.0)
    np.testing.assert_allclose(kf.F, [[1.0, DT], [0.0, 1.0]])
    np.testing.assert_allclose(kf.H, [[1.0, 0.0]])
    np.testing.assert_allclose(kf.Q, Q_discrete_white_noise(2, DT, 49.0))
    assert kf.R[0, 0] == pytest.approx(DELTA ** 2 / 12.0)


@pytest.mark.parametrize("dt", [DT, 0.0005, 0.017, 1.0])
@pytest.mark.parametrize("var", [1.0, 100.0, 900.0])
def test_white_noise_q_is_filterpys_bit_for_bit(dt, var):
    q = white_noise_q(dt, var)
    assert q.shape == (2, 2) and q.dtype == np.float64
    assert np.array_equal(q, Q_discrete_white_noise(dim=2, dt=dt, var=var))


def test_steady_gain_from_dt_equals_the_gain_of_the_designed_filter():
    # the dt form builds the matrices without filterpy: the same numbers exactly
    for a in (1.0, DEFAULT_ACCEL_STD, 30.0):
        assert steady_state_gain(DT, DELTA, a) == steady_state_gain(design_cv_filter(DT, DELTA, a))
        assert np.array_equal(steady_state_covariance(DT, DELTA, a),
                              steady_state_covariance(design_cv_filter(DT, DELTA, a)))


def test_steady_state_gain_is_the_riccati_fixed_point():
    kf = design_cv_filter(DT, DELTA)
    F, H, Q, R = kf.F, kf.H, kf.Q, kf.R
    P = steady_state_covariance(kf)
    # one full predict/update step from the fixed point returns it unchanged
    Pp = F @ P @ F.T + Q
    K = Pp @ H.T / (H @ Pp @ H.T + R)
    P_next = (np.eye(2) - K @ H) @ Pp
    np.testing.assert_allclose(P_next, P, rtol=1e-8, atol=0)
    kp, kv = steady_state_gain(kf)
    assert (kp, kv) == pytest.approx((K[0, 0], K[1, 0]), rel=1e-9)
    # the same gain from the dt form; a stable alpha-beta pair
    assert steady_state_gain(DT, DELTA, DEFAULT_ACCEL_STD) == pytest.approx((kp, kv), rel=1e-12)
    alpha, beta = kp, kv * DT
    assert 0 < alpha < 1 and 0 < beta < 4 - 2 * alpha   # Jury stability of the α-β filter


def test_filterpy_filter_converges_to_the_steady_gain():
    kf = design_cv_filter(DT, DELTA)
    for _ in range(3000):
        kf.predict()
        kf.update(0.0)
    assert (kf.K[0, 0], kf.K[1, 0]) == pytest.approx(steady_state_gain(kf), rel=1e-6)


def test_gain_grows_with_accel_std():
    small = steady_state_gain(DT, DELTA, accel_std=1.0)
    large = steady_state_gain(DT, DELTA, accel_std=100.0)
    assert small[0] < large[0] and small[1] < large[1]


def test_steady_and_filterpy_modes_agree_after_convergence():
    rng = np.random.default_rng(3)
    t = np.arange(4000) * DT
    truth = 0.4 + 0.3 * np.sin(2 * math.pi * 1.5 * t) + rng.normal(0, 0.2 * DELTA, t.size)
    z = quantise(truth)
    steady = JointEstimator(DT, mode="steady")
    full = JointEstimator(DT, mode="filterpy")
    q_s, v_s = run(steady, z)
    q_f, v_f = run(full, z)
    early = np.max(np.abs(v_s[:20] - v_f[:20]))
    late_q = np.max(np.abs(q_s[3000:] - q_f[3000:]))
    late_v = np.max(np.abs(v_s[3000:] - v_f[3000:]))
    print(f"\nmodes: early |Δqd| max {early:.3g} rad/s; after convergence |Δq| {late_q:.2g} rad, "
          f"|Δqd| {late_v:.2g} rad/s")
    assert early > 1e-3           # they really start apart (different initial covariance)
    assert late_q < 1e-9 and late_v < 1e-6
    # all three joints of the filterpy mode got the same treatment
    assert full.q[0] == full.q[1] == full.q[2]


def test_velocity_noise_still_and_lag_on_a_ramp():
    """Figures for damping: noise with the arm still on an encoder edge, lag onto a ramp."""
    rng = np.random.default_rng(7)
    # still: true angle sits on a count edge with 0.3-count tremor, so the reading flickers
    z_still = quantise(100 * DELTA + rng.normal(0, 0.3 * DELTA, 3000))
    assert len(np.unique(z_still)) >= 2
    _, v = run(JointEstimator(DT), z_still)
    noise = float(np.sqrt(np.mean(v[1000:] ** 2)))
    fd_noise = float(np.sqrt(np.mean((np.diff(z_still) / DT) ** 2)))
    # ramp: at rest, then 1 rad/s from t = 0.5 s
    t = np.arange(2000) * DT
    truth = 0.123 + np.where(t > 0.5, t - 0.5, 0.0)
    q, v = run(JointEstimator(DT), quantise(truth))
    rise = t[np.argmax((t > 0.5) & (v >= 0.9))] - 0.5
    ramp_noise = float(np.sqrt(np.mean((v[1500:] - 1.0) ** 2)))
    pos_err = float(np.max(np.abs(q[1500:] - truth[1500:])))
    print(f"\nvelocity estimate (accel_std={DEFAULT_ACCEL_STD} rad/s², {OMNI.counts_per_rev} counts/rev, "
          f"1 kHz): still-arm noise {noise * 1e3:.1f} mrad/s RMS (finite difference "
          f"{fd_noise * 1e3:.0f} mrad/s); ramp 90% rise {rise * 1e3:.1f} ms, noise on the ramp "
          f"{ramp_noise * 1e3:.1f} mrad/s, position error {pos_err / DELTA:.2f} counts")
    assert noise < 0.1 * fd_noise
    assert noise < 0.05                      # rad/s: × 0.135 m × 5 N·s/m ≈ 34 mN at most
    assert rise < 0.020                      # modest lag
    assert ramp_noise < 0.05
    assert pos_err < 1.5 * DELTA             # tracks a ramp without steady lag


def test_velocity_sign_and_magnitude_on_each_joint():
    est = JointEstimator(DT)
    for k in range(1500):
        t = k * DT
        est.update(*(float(quantise(s * t)) for s in (0.5, -2.0, 0.0)))
    assert est.qd[0] == pytest.approx(0.5, abs=0.03)
    assert est.qd[1] == pytest.approx(-2.0, abs=0.03)
    assert est.qd[2] == pytest.approx(0.0, abs=0.03)


def test_first_update_initialises_on_the_measurement():
    est = JointEstimator(DT)
    est.update(0.5, 1.0, -0.25)
    assert est.q == [0.5, 1.0, -0.25] and est.qd == [0.0, 0.0, 0.0]
    est.reset((0.1, 0.2, 0.3), qd=(1.0, 0.0, 0.0))
    est.update(0.1 + DT, 0.2, 0.3)
    assert est.q[0] == pytest.approx(0.1 + DT) and est.qd[0] == pytest.approx(1.0)


def test_update_writes_lists_in_place():
    est = JointEstimator(DT)
    q, qd = est.q, est.qd
    est.update(0.1, 0.2, 0.3)
    est.update(0.1002, 0.2, 0.3)
    assert est.q is q and est.qd is qd and qd[0] > 0


def test_explicit_dt_is_used_for_prediction():
    a, b = JointEstimator(DT), JointEstimator(DT)
    for est in (a, b):
        est.reset((0.0, 0.0, 0.0), qd=(1.0, 1.0, 1.0))
    a.update(0.002, 0.0, 0.0)             # nominal 1 ms: measurement ahead of the prediction
    b.update(0.002, 0.0, 0.0, dt=0.002)   # 2 ms: measurement exactly where predicted
    assert b.q[0] == pytest.approx(0.002) and b.qd[0] == pytest.approx(1.0)
    assert a.qd[0] > 1.0


def test_filterpy_mode_follows_a_dt_change():
    est = JointEstimator(DT, mode="filterpy")
    est.reset((0.0, 0.0, 0.0), qd=(1.0, 1.0, 1.0))
    est.update(0.002, 0.002, 0.002, dt=0.002)
    assert est.filters[0].F[0, 1] == 0.002
    assert est.q[0] == pytest.approx(0.002)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_measurement_is_refused_and_state_kept(bad):
    est = JointEstimator(DT)
    est.update(0.1, 0.2, 0.3)
    with pytest.raises(ValueError, match="finite"):
        est.update(0.1, bad, 0.3)
    assert est.q == [0.1, 0.2, 0.3]


@pytest.mark.parametrize("kwargs, match", [
    ({"dt": 0.0}, "dt"), ({"dt": math.nan}, "dt"), ({"mode": "ekf"}, "mode"),
    ({"accel_std": -1.0}, "accel_std"), ({"rad_per_count": 0.0}, "rad_per_count"),
])
def test_bad_configuration_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        JointEstimator(**kwargs)


def test_bad_reset_and_dt_are_refused():
    est = JointEstimator(DT)
    with pytest.raises(ValueError, match="3 values"):
        est.reset((0.0, 1.0))
    with pytest.raises(ValueError, match="finite"):
        est.reset((0.0, math.nan, 1.0))
    est.update(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="dt"):
        est.update(0.0, 0.0, 0.0, dt=-0.001)
    with pytest.raises(ValueError, match="rad_per_count"):
        steady_state_gain(DT)


# -- pinned by a mutation audit (each of these one-line changes passed every test before) ----------
@pytest.mark.parametrize("mode", ["steady", "filterpy"])
def test_the_three_joints_are_the_same_linear_filter(mode):
    """Fed the same angles, the three joints give the same estimates, and negated angles give
    exactly negated ones (no joint has its own gain, none treats the sign of the error apart)."""
    rng = np.random.default_rng(7)
    z = quantise(np.cumsum(rng.normal(0.0, 0.002, 400)))
    a, b = JointEstimator(DT, mode=mode), JointEstimator(DT, mode=mode)
    for zi in z:
        zi = float(zi)
        a.update(zi, zi, zi)
        b.update(-zi, -zi, -zi)
        assert a.q[0] == a.q[1] == a.q[2] and a.qd[0] == a.qd[1] == a.qd[2]
        assert b.q == [-v for v in a.q] and b.qd == [-v for v in a.qd]


@pytest.mark.parametrize("mode", ["steady", "filterpy"])
def test_explicit_dt_is_used_for_every_joint(mode):
    est = JointEstimator(DT, mode=mode)
    est.reset((0.0, 0.1, 0.2), qd=(1.0, -2.0, 3.0))
    est.update(0.002, 0.1 - 0.004, 0.2 + 0.006, dt=0.002)   # exactly where a 2 ms prediction lands
    assert est.q == pytest.approx([0.002, 0.096, 0.206], abs=1e-12)
    assert est.qd == pytest.approx([1.0, -2.0, 3.0], abs=1e-9)


@pytest.mark.parametrize("where", [0, 1, 2])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_angle_of_any_joint_is_refused(where, bad):
    est = JointEstimator(DT)
    est.update(0.1, 0.2, 0.3)
    z = [0.1, 0.2, 0.3]
    z[where] = bad
    with pytest.raises(ValueError, match="finite"):
        est.update(*z)
    with pytest.raises(ValueError, match="finite"):
        est.reset(z)
    assert est.q == [0.1, 0.2, 0.3] and est.qd == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="dt"):
        est.update(0.1, 0.2, 0.3, dt=0.0)
    for n in (2, 4):
        with pytest.raises(ValueError, match="3 values"):
            est.update_vec([0.1] * n)


def test_reset_without_angles_zeroes_the_velocity_and_restarts_on_the_next_angle():
    est = JointEstimator(DT)
    for i in range(200):
        est.update(0.001 * i, -0.002 * i, 0.0)
    assert abs(est.qd[0]) > 0.5 and abs(est.qd[1]) > 1.0
    est.reset()
    assert est.qd == [0.0, 0.0, 0.0]
    est.update(0.5, 0.6, 0.7)
    assert est.q == [0.5, 0.6, 0.7] and est.qd == [0.0, 0.0, 0.0]


def test_filterpy_reset_restarts_the_covariance_too():
    """After a reset the filterpy mode behaves as a fresh filter started there (its converged
    covariance would make it trust the old motion model instead)."""
    used, fresh = JointEstimator(DT, mode="filterpy"), JointEstimator(DT, mode="filterpy")
    for i in range(300):
        used.update(0.001 * i, 0.0, 0.0)
    used.reset((0.2, 0.3, 0.4))
    fresh.reset((0.2, 0.3, 0.4))
    np.testing.assert_array_equal(used.filters[0].P, fresh.filters[0].P)
    for i in range(20):
        z = (0.2 + 0.002 * i, 0.3, 0.4 - 0.001 * i)
        used.update(*z)
        fresh.update(*z)
    assert used.q == pytest.approx(fresh.q, abs=1e-15) and used.qd == pytest.approx(fresh.qd, abs=1e-12)
