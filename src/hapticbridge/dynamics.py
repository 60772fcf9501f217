"""Rigid-body model of the arm shared by the simulated device and gravity feed-forward.

Point-mass estimates from ``DeviceModel.dynamics`` (SI). With the absolute
elbow angle θ3 the upper arm (θ2) and forearm (θ3) decouple in gravity:

    V = g·[(m2·c2 + m3)·l2·sin θ2 − m3·c3·l3·cos θ3] − g·counterbalance·sin θ2

``gravity_torque`` is ∂V/∂q: the joint torque (N·m) gravity pulls with; a
motor holding a pose still must supply exactly this torque.
"""
from __future__ import annotations

from math import cos, sin

from .model import OMNI, DeviceModel

__all__ = ["gravity_torque"]


def gravity_torque(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple[float, float, float]:
    """Torque (N·m) needed at each joint to hold the pose against gravity; plain floats."""
    d = model.dynamics
    g = d.gravity
    t2 = g * ((d.m2 * d.c2 + d.m3) * model.l2 - d.counterbalance) * cos(q2)
    t3 = g * d.m3 * d.c3 * model.l3 * sin(q3)
    return (0.0, t2, t3)
