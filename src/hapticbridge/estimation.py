"""Joint position and velocity from quantised encoder angles (filterpy design).

Each actuated joint gets a constant-velocity Kalman filter: state
``[θ (rad), θ̇ (rad/s)]``, transition ``[[1, dt], [0, 1]]``, measurement
``θ`` only. Process noise ``Q`` is filterpy's ``Q_discrete_white_noise`` for
a white acceleration of standard deviation ``accel_std`` (rad/s²);
``white_noise_q`` computes the same matrix without importing filterpy (and
scipy beneath it), which loads only for ``design_cv_filter`` and the
"filterpy" mode; measurement noise ``R`` is the variance of the encoder's quantisation,
``Δ²/12`` with ``Δ`` the resolution in rad/count.

In the servo loop the filter runs in one of two modes:

- ``"steady"`` (default): the filter's converged steady-state gain
  ``(k_pos, k_vel)`` applied in plain floats, about half a microsecond for
  three joints, allocation-free;
- ``"filterpy"``: three full ``filterpy.kalman.KalmanFilter`` objects, with a
  covariance that converges from the reset uncertainty (tens of µs a tick).

After convergence both modes give the same estimates (see the tests).

Timing: ``update(..., dt=None)`` advances by the nominal ``dt``. A device
clock with jitter, or a servo loop that stalled, may pass the measured
interval ``h`` instead. The prediction then uses that interval, and in
"steady" mode so does the gain: the steady-state posterior covariance is
predicted over ``h`` (``F(h)·P·F(h)ᵀ + Q(h)``) and the Kalman gain taken from
that, a handful of float operations (at ``h = dt`` it is the steady gain
exactly; ±10 % jitter changes it by a few %). Keeping the 1 ms gain across a
gap is wrong: after a 17 ms gap it takes a third of the innovation into the
position, so the estimate lags the arm by two thirds of what it moved, and the
next 1 ms updates turn that lag into velocity (67.5 /s per rad of lag): a tip
really at 1.25 m/s was estimated at 2.44 m/s and latched the velocity guard.
With the gap's gain the position lands on the measurement (k_pos 0.994 at
17 ms). The velocity gain is capped at ``k_vel·h ≤ k_pos``: the new velocity
is then a blend of the prior one and the mean velocity over the interval, no
faster than either (the uncapped gain, k_vel·h → 2 for long gaps, extrapolates
a constant acceleration, up to twice any speed the arm had, and rings on
repeated gaps). The cap binds from h ≈ 5 ms; at the nominal dt
k_vel·dt = 0.07 against k_pos = 0.33. The filterpy mode rebuilds ``F`` and
``Q`` for the given interval (the full filter, no cap).

The default ``accel_std`` (see ``DEFAULT_ACCEL_STD``) is chosen for a
15000 counts/rev encoder at 1 kHz so that the velocity estimate can feed
damping: with the arm still on an encoder edge (the reading flickering
between two counts) the velocity noise is about 0.02 rad/s RMS, where a
finite difference gives 0.3 rad/s; from rest onto a 1 rad/s ramp the
velocity estimate reaches 90 % in about 9 ms and the position tracks the
ramp within a count. Larger ``accel_std`` trades noise for lag (30 rad/s²:
0.045 rad/s, 5 ms). The tests print these figures.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, List, Optional, Sequence, Tuple, Union

import numpy as np

from .model import OMNI, DeviceModel

if TYPE_CHECKING:   # filterpy (and scipy beneath it, ~1 s) loads only where it is used
    from filterpy.kalman import KalmanFilter

__all__ = ["DEFAULT_ACCEL_STD", "MODES", "design_cv_filter", "steady_state_gain",
           "steady_state_covariance", "white_noise_q", "JointEstimator"]

#: white-acceleration standard deviation of the motion model (rad/s²)
DEFAULT_ACCEL_STD = 10.0
MODES = ("steady", "filterpy")
#: initial velocity uncertainty after a reset (rad/s, one sigma), filterpy mode
RESET_VEL_STD = 1.0


def _check_positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def white_noise_q(dt: float, var: float) -> np.ndarray:
    """Process noise of a constant-velocity model (2×2; rad², rad²/s, rad²/s²).

    ``dt`` interval (s), ``var`` white-acceleration variance (rad²/s⁴): the
    matrix filterpy's ``Q_discrete_white_noise(dim=2, dt=dt, var=var)``
    returns, bit for bit, without importing filterpy.
    """
    return np.array([[.25 * dt ** 4, .5 * dt ** 3],
                     [.5 * dt ** 3, dt ** 2]]) * var


def _cv_matrices(dt: float, rad_per_count: float,
                 accel_std: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(F, H, Q, R)`` of the constant-velocity model, as ``design_cv_filter`` sets them."""
    dt = _check_positive("dt", dt)
    delta = _check_positive("rad_per_count", rad_per_count)
    accel_std = _check_positive("accel_std", accel_std)
    return (np.array([[1.0, dt], [0.0, 1.0]]), np.array([[1.0, 0.0]]),
            white_noise_q(dt, accel_std ** 2), np.array([[delta * delta / 12.0]]))


def design_cv_filter(dt: float, rad_per_count: float, accel_std: float = DEFAULT_ACCEL_STD,
                     q0: float = 0.0, vel_std: float = RESET_VEL_STD) -> "KalmanFilter":
    """A constant-velocity filterpy KalmanFilter for one joint.

    ``dt`` sample interval (s); ``rad_per_count`` encoder resolution (rad);
    ``accel_std`` white-acceleration sigma (rad/s²). Q from
    ``Q_discrete_white_noise(2, dt, accel_std²)``, R = Δ²/12. The state starts
    at ``[q0, 0]`` with covariance ``diag(R, vel_std²)``.
    """
    dt = _check_positive("dt", dt)
    delta = _check_positive("rad_per_count", rad_per_count)
    accel_std = _check_positive("accel_std", accel_std)
    if not math.isfinite(q0):
        raise ValueError(f"q0 must be finite, got {q0!r}")
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=accel_std ** 2)
    kf.R = np.array([[delta * delta / 12.0]])
    kf.x = np.array([[float(q0)], [0.0]])
    kf.P = np.diag([delta * delta / 12.0, vel_std * vel_std])
    return kf


def _riccati(F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray,
             tol: float = 1e-14,
             max_iter: int = 200_000) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Iterate the filter's Riccati recursion to its fixed point.

    Returns ``(K, P_prior, P_post)`` where K is the converged Kalman gain.
    Raises RuntimeError if it does not converge.
    """
    P = np.array(Q, dtype=float) + np.eye(F.shape[0])  # any positive start converges
    K_old: Optional[np.ndarray] = None
    for _ in range(max_iter):
        P_prior = F @ P @ F.T + Q
        S = H @ P_prior @ H.T + R
        K = P_prior @ H.T @ np.linalg.inv(S)
        IKH = np.eye(F.shape[0]) - K @ H
        P = IKH @ P_prior @ IKH.T + K @ R @ K.T   # Joseph form: stays symmetric
        if K_old is not None and np.max(np.abs(K - K_old)) <= tol * max(1.0, float(np.max(np.abs(K)))):
            return K, P_prior, P
        K_old = K
    raise RuntimeError("the Riccati recursion did not converge; check dt, R and Q")


def _matrices(kf_or_dt: Union["KalmanFilter", float], rad_per_count: Optional[float],
              accel_std: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if hasattr(kf_or_dt, "dim_x"):   # a KalmanFilter (told apart without importing filterpy)
        kf: Any = kf_or_dt
        if kf.dim_x != 2 or kf.dim_z != 1:
            raise ValueError("steady_state_gain expects a 2-state, 1-measurement filter")
        return np.asarray(kf.F, float), np.asarray(kf.H, float), np.asarray(kf.Q, float), \
            np.asarray(kf.R, float).reshape(1, 1)
    if rad_per_count is None:
        raise ValueError("steady_state_gain(dt, …) needs rad_per_count")
    return _cv_matrices(kf_or_dt, rad_per_count, accel_std)


def steady_state_gain(kf_or_dt: Union["KalmanFilter", float], rad_per_count: Optional[float] = None,
                      accel_std: float = DEFAULT_ACCEL_STD) -> tuple[float, float]:
    """The converged Kalman gain ``(k_pos, k_vel)`` of a constant-velocity filter.

    Pass a KalmanFilter from ``design_cv_filter`` (its F, H, Q, R are used),
    or ``dt`` (s) with ``rad_per_count`` (rad) and ``accel_std`` (rad/s²).
    ``k_pos`` is dimensionless, ``k_vel`` in 1/s. Obtained by iterating the
    Riccati recursion to its fixed point (the discrete algebraic Riccati
    equation's stabilising solution).
    """
    K, _, _ = _riccati(*_matrices(kf_or_dt, rad_per_count, accel_std))
    return float(K[0, 0]), float(K[1, 0])


def steady_state_covariance(kf_or_dt: Union["KalmanFilter", float], rad_per_count: Optional[float] = None,
                            accel_std: float = DEFAULT_ACCEL_STD) -> np.ndarray:
    """The converged posterior covariance (2×2; rad², rad²/s, rad²/s²)."""
    _, _, P = _riccati(*_matrices(kf_or_dt, rad_per_count, accel_std))
    return P


class JointEstimator:
    """Position and velocity of the three actuated joints from measured angles.

    ``dt`` nominal sample interval (s); ``model`` gives the encoder
    resolution (``model.rad_per_count``) unless ``rad_per_count`` is passed;
    ``mode`` "steady" (plain-float steady-state gain, the default) or
    "filterpy" (full filters); ``accel_std`` the motion model's acceleration
    sigma (rad/s²). After ``update`` the attributes ``q`` (rad) and ``qd``
    (rad/s) hold the estimates as lists of three floats, updated in place.
    The first ``update`` after construction or ``reset()`` without angles
    initialises the state on the measurement (velocity 0).
    """

    __slots__ = ("dt", "mode", "accel_std", "rad_per_count", "k_pos", "k_vel",
                 "q", "qd", "_primed", "_filters", "_filter_dt", "_gap")

    def __init__(self, dt: float = 0.001, model: DeviceModel = OMNI, mode: str = "steady",
                 accel_std: float = DEFAULT_ACCEL_STD, rad_per_count: Optional[float] = None) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown estimator mode {mode!r}; choose one of {', '.join(MODES)}")
        self.dt = _check_positive("dt", dt)
        self.accel_std = _check_positive("accel_std", accel_std)
        self.rad_per_count = _check_positive(
            "rad_per_count", model.rad_per_count if rad_per_count is None else rad_per_count)
        self.mode = mode
        self.k_pos, self.k_vel = steady_state_gain(self.dt, self.rad_per_count, self.accel_std)
        # for an interval h other than dt: the steady posterior covariance (p00, p01, p11),
        # the white-acceleration variance and R, to predict the covariance over h
        P = steady_state_covariance(self.dt, self.rad_per_count, self.accel_std)
        self._gap = (float(P[0, 0]), float(P[0, 1]), float(P[1, 1]), self.accel_std ** 2,
                     self.rad_per_count ** 2 / 12.0)
        self.q = [0.0, 0.0, 0.0]
        self.qd = [0.0, 0.0, 0.0]
        self._primed = False
        self._filter_dt = self.dt
        self._filters: Optional[List[Any]] = None   # KalmanFilter, "filterpy" mode
        if mode == "filterpy":
            self._filters = [design_cv_filter(self.dt, self.rad_per_count, self.accel_std)
                             for _ in range(3)]

    def reset(self, q: Optional[Sequence[float]] = None, qd: Optional[Sequence[float]] = None) -> None:
        """Restart the estimate at joint angles ``q`` (rad) and velocities ``qd``
        (rad/s, default 0). Without ``q`` the next ``update`` initialises it."""
        if q is None:
            self._primed = False
            self.qd[0] = self.qd[1] = self.qd[2] = 0.0
            return
        qv = self._three("q", q)
        qdv = (0.0, 0.0, 0.0) if qd is None else self._three("qd", qd)
        for i in range(3):
            self.q[i] = qv[i]
            self.qd[i] = qdv[i]
        if self._filters is not None:
            r = self.rad_per_count ** 2 / 12.0
            for i, kf in enumerate(self._filters):
                kf.x = np.array([[qv[i]], [qdv[i]]])
                kf.P = np.diag([r, RESET_VEL_STD ** 2])
        self._primed = True

    @staticmethod
    def _three(name: str, values: Sequence[float]) -> tuple[float, float, float]:
        try:
            vals = tuple(float(v) for v in values)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be three numbers, got {values!r}") from None
        if len(vals) != 3:
            raise ValueError(f"{name} must have 3 values, got {len(vals)}")
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"{name} must be finite, got {vals}")
        return vals

    def update(self, q1: float, q2: float, q3: float, dt: Optional[float] = None) -> None:
        """Fold in one measurement of the three joint angles (rad).

        ``dt`` is the interval since the previous measurement (s); None uses
        the nominal ``dt``. Hot path: plain floats, nothing allocated in
        "steady" mode. A NaN or infinite angle raises ValueError and leaves
        the state untouched.
        """
        if not (abs(q1) + abs(q2) + abs(q3) < math.inf):
            raise ValueError(f"joint measurement must be finite, got ({q1}, {q2}, {q3})")
        if not self._primed:
            self.reset((q1, q2, q3))
            return
        h = self.dt if dt is None else dt
        if not (0.0 < h < math.inf):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        if self._filters is not None:
            self._update_filterpy(q1, q2, q3, h)
            return
        if h == self.dt:
            kp = self.k_pos
            kv = self.k_vel
        else:   # the gain for this interval: the steady covariance predicted over h
            p00, p01, p11, var, r = self._gap
            h2 = h * h
            a00 = p00 + 2.0 * h * p01 + h2 * p11 + 0.25 * h2 * h2 * var
            a01 = p01 + h * p11 + 0.5 * h2 * h * var
            s = a00 + r
            kp = a00 / s
            kv = a01 / s
            if kv * h > kp:   # no more than the mean velocity over the interval (see the doc)
                kv = kp / h
        q = self.q
        qd = self.qd
        v = qd[0]
        p = q[0] + h * v
        e = q1 - p
        q[0] = p + kp * e
        qd[0] = v + kv * e
        v = qd[1]
        p = q[1] + h * v
        e = q2 - p
        q[1] = p + kp * e
        qd[1] = v + kv * e
        v = qd[2]
        p = q[2] + h * v
        e = q3 - p
        q[2] = p + kp * e
        qd[2] = v + kv * e

    def update_vec(self, q_meas: Sequence[float], dt: Optional[float] = None) -> None:
        """``update`` for a sequence of three angles (rad)."""
        if len(q_meas) != 3:
            raise ValueError(f"q_meas must have 3 values, got {len(q_meas)}")
        self.update(q_meas[0], q_meas[1], q_meas[2], dt)

    def _update_filterpy(self, q1: float, q2: float, q3: float, h: float) -> None:
        filters = self._filters
        assert filters is not None
        if h != self._filter_dt:
            from filterpy.common import Q_discrete_white_noise   # loaded by design_cv_filter
            F = np.array([[1.0, h], [0.0, 1.0]])
            Q = Q_discrete_white_noise(dim=2, dt=h, var=self.accel_std ** 2)
            for kf in filters:
                kf.F = F
                kf.Q = Q
            self._filter_dt = h
        for i, z in enumerate((q1, q2, q3)):
            kf = filters[i]
            kf.predict()
            kf.update(z)
            self.q[i] = float(kf.x[0, 0])
            self.qd[i] = float(kf.x[1, 0])

    @property
    def filters(self) -> Optional[List[Any]]:
        """The per-joint filterpy filters ("filterpy" mode), else None."""
        return self._filters

    def __repr__(self) -> str:
        return (f"JointEstimator(dt={self.dt}, mode={self.mode!r}, accel_std={self.accel_std}, "
                f"k_pos={self.k_pos:.5g}, k_vel={self.k_vel:.5g})")
