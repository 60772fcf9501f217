"""Kinematics of the OMNI arm: FK, Jacobian (and more to come), SI units, base frame.

Scalar fast paths (plain floats, for the servo tick) take three joint angles
and return tuples; the public array functions are built on the same formulas.
θ3 is the ABSOLUTE elbow angle (from the horizontal); see the README.
"""
from __future__ import annotations

from math import cos, sin

from .model import OMNI, DeviceModel

__all__ = ["OMNI", "fk_fast", "jacobian_fast", "fk_jacobian_fast"]


def fk_fast(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple[float, float, float]:
    """Tip (gimbal centre) position (m, base frame) from joint angles (rad); plain floats."""
    r = model.l2 * cos(q2) + model.l3 * sin(q3)
    return (cos(q1) * r, sin(q1) * r, model.l1 + model.l2 * sin(q2) - model.l3 * cos(q3))


def jacobian_fast(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple:
    """∂(x, y, z)/∂(θ1, θ2, θ3) as a row-major 9-tuple (m/rad); plain floats."""
    l2, l3 = model.l2, model.l3
    s1, c1, s2, c2, s3, c3 = sin(q1), cos(q1), sin(q2), cos(q2), sin(q3), cos(q3)
    r = l2 * c2 + l3 * s3
    return (-r * s1, -l2 * c1 * s2, l3 * c1 * c3,
            r * c1, -l2 * s1 * s2, l3 * s1 * c3,
            0.0, l2 * c2, l3 * s3)


def fk_jacobian_fast(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple:
    """(x, y, z, J00, J01, …, J22): position and row-major Jacobian in one pass."""
    l2, l3 = model.l2, model.l3
    s1, c1, s2, c2, s3, c3 = sin(q1), cos(q1), sin(q2), cos(q2), sin(q3), cos(q3)
    r = l2 * c2 + l3 * s3
    return (c1 * r, s1 * r, model.l1 + l2 * s2 - l3 * c3,
            -r * s1, -l2 * c1 * s2, l3 * c1 * c3,
            r * c1, -l2 * s1 * s2, l3 * s1 * c3,
            0.0, l2 * c2, l3 * s3)
