"""Rigid-body model of the arm shared by the simulated device and gravity feed-forward.

Point-mass estimates from ``DeviceModel.dynamics`` (SI, base frame, z up):
the upper-arm mass m2 sits at c2·l2 along the upper arm, the forearm mass m3
(forearm, gimbal and stylus lumped) at c3·l3 along the forearm; each motor
adds a reflected rotor inertia on its own joint. With the absolute elbow angle
θ3 the upper arm (θ2) and forearm (θ3) decouple in gravity:

    V = g·[(m2·c2 + m3)·l2·sin θ2 − m3·c3·l3·cos θ3] − g·counterbalance·sin θ2

``gravity_torque`` is ∂V/∂q: the joint torque (N·m) gravity pulls with; a
motor holding a pose still must supply exactly this torque.

The equations of motion are ``M(q)·q̈ + C(q, q̇) + G(q) = τ`` with

    M11 = J1 + m2·(a·cos θ2)² + m3·r3²      r3 = l2·cos θ2 + b·sin θ3
    M22 = J2 + m2·a² + m3·l2²               a = c2·l2, b = c3·l3
    M33 = J3 + m3·b²
    M23 = m3·l2·b·sin(θ3 − θ2),   M12 = M13 = 0

and C from the Christoffel symbols of M (``coriolis``). Every function here is
plain floats (the simulated device calls the same formulas inline).
"""
from __future__ import annotations

from math import cos, sin

from .model import OMNI, DeviceModel

__all__ = ["gravity_torque", "potential_energy", "mass_matrix", "coriolis",
           "kinetic_energy", "forward_dynamics", "apparent_mass_matrix", "fit_gravity"]


def gravity_torque(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple[float, float, float]:
    """Torque (N·m) needed at each joint to hold the pose against gravity; plain floats."""
    d = model.dynamics
    g = d.gravity
    t2 = g * ((d.m2 * d.c2 + d.m3) * model.l2 - d.counterbalance) * cos(q2)
    t3 = g * d.m3 * d.c3 * model.l3 * sin(q3)
    return (0.0, t2, t3)


def potential_energy(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> float:
    """Gravitational potential energy V(q) (J); zero with both links horizontal (θ2 = 0, θ3 = 90°)."""
    d = model.dynamics
    g = d.gravity
    return g * (((d.m2 * d.c2 + d.m3) * model.l2 - d.counterbalance) * sin(q2)
                - d.m3 * d.c3 * model.l3 * cos(q3))


def mass_matrix(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple:
    """Joint-space inertia M(q) (kg·m²) as a row-major 9-tuple; symmetric, positive definite."""
    d = model.dynamics
    l2 = model.l2
    a = d.c2 * l2
    b = d.c3 * model.l3
    j1, j2, j3 = d.rotor_inertia
    c2 = cos(q2)
    r3 = l2 * c2 + b * sin(q3)
    m11 = j1 + d.m2 * (a * c2) ** 2 + d.m3 * r3 * r3
    m22 = j2 + d.m2 * a * a + d.m3 * l2 * l2
    m33 = j3 + d.m3 * b * b
    m23 = d.m3 * l2 * b * sin(q3 - q2)
    return (m11, 0.0, 0.0,
            0.0, m22, m23,
            0.0, m23, m33)


def coriolis(q1: float, q2: float, q3: float, qd1: float, qd2: float, qd3: float,
             model: DeviceModel = OMNI) -> tuple[float, float, float]:
    """Coriolis and centrifugal torques C(q, q̇) (N·m), the term with M·q̈ + C + G = τ."""
    d = model.dynamics
    l2 = model.l2
    a = d.c2 * l2
    b = d.c3 * model.l3
    s2, c2, s3, c3 = sin(q2), cos(q2), sin(q3), cos(q3)
    r3 = l2 * c2 + b * s3
    d12 = -2.0 * s2 * (d.m2 * a * a * c2 + d.m3 * l2 * r3)    # ∂M11/∂θ2
    d13 = 2.0 * d.m3 * b * r3 * c3                             # ∂M11/∂θ3
    k = d.m3 * l2 * b * cos(q3 - q2)                           # ∂M23/∂θ3 = −∂M23/∂θ2
    return ((d12 * qd2 + d13 * qd3) * qd1,
            k * qd3 * qd3 - 0.5 * d12 * qd1 * qd1,
            -k * qd2 * qd2 - 0.5 * d13 * qd1 * qd1)


def kinetic_energy(q1: float, q2: float, q3: float, qd1: float, qd2: float, qd3: float,
                   model: DeviceModel = OMNI) -> float:
    """½·q̇ᵀ·M(q)·q̇ (J)."""
    m = mass_matrix(q1, q2, q3, model)
    return 0.5 * (m[0] * qd1 * qd1 + m[4] * qd2 * qd2 + m[8] * qd3 * qd3) + m[5] * qd2 * qd3


def forward_dynamics(q1: float, q2: float, q3: float, qd1: float, qd2: float, qd3: float,
                     tau1: float, tau2: float, tau3: float, model: DeviceModel = OMNI,
                     gravity: bool = True) -> tuple[float, float, float]:
    """Joint accelerations q̈ = M⁻¹·(τ − C − G) (rad/s²), friction-free."""
    m = mass_matrix(q1, q2, q3, model)
    c = coriolis(q1, q2, q3, qd1, qd2, qd3, model)
    g = gravity_torque(q1, q2, q3, model) if gravity else (0.0, 0.0, 0.0)
    f1, f2, f3 = tau1 - c[0] - g[0], tau2 - c[1] - g[1], tau3 - c[2] - g[2]
    m22, m23, m33 = m[4], m[5], m[8]
    det = m22 * m33 - m23 * m23
    return (f1 / m[0], (m33 * f2 - m23 * f3) / det, (m22 * f3 - m23 * f2) / det)


def apparent_mass_matrix(q1: float, q2: float, q3: float, model: DeviceModel = OMNI):
    """Cartesian inertia Λ = (J·M⁻¹·Jᵀ)⁻¹ at the tip (kg), a (3, 3) numpy array.

    What a hand feels when it pushes the stylus; singular poses raise
    numpy.linalg.LinAlgError. Not for the servo tick (numpy)."""
    import numpy as np

    from .kinematics import jacobian_fast
    J = np.array(jacobian_fast(q1, q2, q3, model)).reshape(3, 3)
    M = np.array(mass_matrix(q1, q2, q3, model)).reshape(3, 3)
    return np.linalg.inv(J @ np.linalg.solve(M, J.T))


def fit_gravity(q, tau, model: DeviceModel = OMNI):
    """Identify the gravity model from torques that held the arm still.

    ``q``: (N, 3) poses (rad); ``tau``: (N, 3) joint torques (N·m) that held
    each pose (e.g. the integral of a stiff joint PD at rest). Gravity is
    linear in two numbers, τ2 = A·cos θ2 and τ3 = B·sin θ3; least squares
    gives A and B (stiction adds ± the Coulomb torque to each sample: use
    many poses, approached from both sides). Returns ``(model, info)``: a copy
    of ``model`` whose ``counterbalance`` and ``c3`` reproduce A and B (masses
    kept), and ``info`` = {"A": N·m, "B": N·m, "rms_residual": N·m, "n": N}.
    Raises ValueError for NaN/inf, wrong shapes or poses that cannot separate A
    and B (every cos θ2 or every sin θ3 zero).
    """
    from dataclasses import replace

    import numpy as np

    qa = np.asarray(q, dtype=float)
    ta = np.asarray(tau, dtype=float)
    if qa.ndim != 2 or qa.shape[1] != 3 or ta.shape != qa.shape or len(qa) < 1:
        raise ValueError(f"q and tau must both have shape (N, 3), got {qa.shape} and {ta.shape}")
    if not (np.all(np.isfinite(qa)) and np.all(np.isfinite(ta))):
        raise ValueError("q and tau must be finite (NaN/inf found)")
    c2 = np.cos(qa[:, 1])
    s3 = np.sin(qa[:, 2])
    if float(c2 @ c2) < 1e-9 or float(s3 @ s3) < 1e-9:
        raise ValueError("the poses cannot identify gravity: vary the shoulder below vertical "
                         "and the forearm away from hanging straight down")
    A = float(c2 @ ta[:, 1] / (c2 @ c2))
    B = float(s3 @ ta[:, 2] / (s3 @ s3))
    res = np.concatenate([ta[:, 1] - A * c2, ta[:, 2] - B * s3])
    d = model.dynamics
    g = d.gravity
    if g <= 0.0 or d.m3 <= 0.0:
        raise ValueError("fit_gravity needs a model with gravity > 0 and a forearm mass m3 > 0")
    fitted = replace(d, counterbalance=(d.m2 * d.c2 + d.m3) * model.l2 - A / g,
                     c3=B / (g * d.m3 * model.l3))
    info = {"A": A, "B": B, "rms_residual": float(np.sqrt(np.mean(res * res))), "n": int(len(qa))}
    return model.with_(dynamics=fitted), info
