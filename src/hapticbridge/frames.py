"""Conversions between the base frame (SI) and the vendor's OpenHaptics frame and units.

Base frame: z up along the waist axis, x from the waist axis toward the
user (along the home arm), y to the user's right; metres, rad, N·m.
Vendor frame (HD API): x to the user's right, y up, z toward the user;
millimetres, mN·m, its origin at the home tip (l2, 0, l1 − l3) plus the
model's ``vendor_offset``. Both frames are right-handed, so the map is the
proper rotation (x, y, z)_base = (z_hd, x_hd, y_hd) plus the origin:

    p_base = vendor_origin + VENDOR_TO_BASE_ROTATION · p_hd / 1000
    θ1 = −j0,  θ2 = j1,  θ3 = j2 (absolute elbow in both)
    τ_vendor = (−τ1, τ2, τ3) · 1000   (N·m → mN·m)

The joint and torque maps are sign flips and scale factors; they take and
return the same kinds they are given (floats or numpy arrays) and do not
validate (they sit on the transport's hot path). The position and transform
functions validate their input (ValueError for NaN/inf, wrong shapes).
"""
from __future__ import annotations

from typing import Sequence, Union

import numpy as np

from .model import OMNI, DeviceModel

__all__ = ["VENDOR_TO_BASE_ROTATION", "vendor_joints_to_model", "model_joints_to_vendor",
           "model_torque_to_vendor_mNm", "vendor_torque_mNm_to_model",
           "vendor_position_mm_to_base", "base_to_vendor_position_mm",
           "vendor_position_mm_to_base_fast", "base_to_vendor_position_mm_fast",
           "vendor_transform_to_base", "vendor_force_to_base", "base_force_to_vendor",
           "vendor_velocity_mm_s_to_base", "base_velocity_to_vendor_mm_s"]

Number = Union[float, np.ndarray]

#: p_base = R · p_hd (rotation part): base x = hd z, base y = hd x, base z = hd y
VENDOR_TO_BASE_ROTATION = np.array([[0.0, 0.0, 1.0],
                                    [1.0, 0.0, 0.0],
                                    [0.0, 1.0, 0.0]])
VENDOR_TO_BASE_ROTATION.setflags(write=False)


def vendor_joints_to_model(j0: Number, j1: Number, j2: Number) -> tuple:
    """Vendor joint angles (rad, HD_CURRENT_JOINT_ANGLES) → model (θ1, θ2, θ3) = (−j0, j1, j2)."""
    return (-j0, j1, j2)


def model_joints_to_vendor(q1: Number, q2: Number, q3: Number) -> tuple:
    """Model joint angles (θ1, θ2, θ3) (rad) → vendor (j0, j1, j2) = (−θ1, θ2, θ3)."""
    return (-q1, q2, q3)


def model_torque_to_vendor_mNm(tau):
    """Model joint torques (N·m) → vendor joint torques (mN·m, vendor signs): (−τ1, τ2, τ3)·1000.

    A tuple or list gives a tuple of floats; an array of shape (3,) or (N, 3)
    gives an array of that shape.
    """
    if isinstance(tau, np.ndarray):
        out = np.array(tau, dtype=float) * 1000.0
        out[..., 0] *= -1.0
        return out
    t1, t2, t3 = tau
    return (-1000.0 * t1, 1000.0 * t2, 1000.0 * t3)


def vendor_torque_mNm_to_model(tau_mNm):
    """Vendor joint torques (mN·m, vendor signs) → model torques (N·m): (−t0, t1, t2)/1000."""
    if isinstance(tau_mNm, np.ndarray):
        out = np.array(tau_mNm, dtype=float) * 0.001
        out[..., 0] *= -1.0
        return out
    t0, t1, t2 = tau_mNm
    return (-0.001 * t0, 0.001 * t1, 0.001 * t2)


def vendor_position_mm_to_base_fast(x_hd: float, y_hd: float, z_hd: float,
                                    model: DeviceModel = OMNI) -> tuple[float, float, float]:
    """Vendor position (mm) → base position (m); plain floats, no validation."""
    ox, oy, oz = model.vendor_origin
    return (ox + 0.001 * z_hd, oy + 0.001 * x_hd, oz + 0.001 * y_hd)


def base_to_vendor_position_mm_fast(x: float, y: float, z: float,
                                    model: DeviceModel = OMNI) -> tuple[float, float, float]:
    """Base position (m) → vendor position (mm); plain floats, no validation."""
    ox, oy, oz = model.vendor_origin
    return (1000.0 * (y - oy), 1000.0 * (z - oz), 1000.0 * (x - ox))


def _points(p, name: str) -> np.ndarray:
    try:
        a = np.array(p, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers of shape (3,) or (N, 3)") from None
    if a.shape[-1:] != (3,) or a.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape (3,) or (N, 3), got shape {a.shape}")
    if not np.isfinite(a).all():
        kind = "NaN" if np.isnan(a).any() else "inf"
        raise ValueError(f"{name} must be finite: contains {kind}")
    return a


def vendor_position_mm_to_base(p_hd: Sequence[float], model: DeviceModel = OMNI) -> np.ndarray:
    """Vendor position(s) (mm, HD frame) → base position(s) (m): (3,) → (3,), (N, 3) → (N, 3)."""
    a = _points(p_hd, "p_hd")
    return np.asarray(model.vendor_origin) + 0.001 * a[..., [2, 0, 1]]


def base_to_vendor_position_mm(p: Sequence[float], model: DeviceModel = OMNI) -> np.ndarray:
    """Base position(s) (m) → vendor position(s) (mm, HD frame): (3,) → (3,), (N, 3) → (N, 3)."""
    a = _points(p, "p") - np.asarray(model.vendor_origin)
    return 1000.0 * a[..., [1, 2, 0]]


def vendor_force_to_base(f_hd: Sequence[float]) -> np.ndarray:
    """A force (N) in vendor axes (HD_CURRENT_FORCE) → base axes: (3,) → (3,), (N, 3) → (N, 3)."""
    return _points(f_hd, "f_hd")[..., [2, 0, 1]]


def base_force_to_vendor(f: Sequence[float]) -> np.ndarray:
    """A force (N) in base axes → vendor axes (for HD_CURRENT_FORCE): (3,) or (N, 3)."""
    return _points(f, "f")[..., [1, 2, 0]]


def vendor_velocity_mm_s_to_base(v_hd: Sequence[float]) -> np.ndarray:
    """A tip velocity in vendor axes, mm/s (HD_CURRENT_VELOCITY) → base axes, m/s."""
    return 0.001 * _points(v_hd, "v_hd")[..., [2, 0, 1]]


def base_velocity_to_vendor_mm_s(v: Sequence[float]) -> np.ndarray:
    """A tip velocity in base axes, m/s → vendor axes, mm/s."""
    return 1000.0 * _points(v, "v")[..., [1, 2, 0]]


def vendor_transform_to_base(m, model: DeviceModel = OMNI) -> np.ndarray:
    """HD_CURRENT_TRANSFORM (16 doubles column-major, or a 4×4, mm) → 4×4 in the base frame (m).

    The rotation is re-expressed in base axes (R_base = VENDOR_TO_BASE_ROTATION · R_hd);
    the body axes of the vendor's stylus frame are kept as they are.
    """
    a = np.array(m, dtype=float)
    if a.shape == (16,):
        a = a.reshape(4, 4).T  # column-major: translation at [12..14]
    if a.shape != (4, 4):
        raise ValueError(f"vendor transform must be 16 doubles or 4×4, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("vendor transform must be finite: contains " +
                         ("NaN" if np.isnan(a).any() else "inf"))
    T = np.eye(4)
    T[:3, :3] = VENDOR_TO_BASE_ROTATION @ a[:3, :3]
    T[:3, 3] = vendor_position_mm_to_base(a[:3, 3], model)
    return T

