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

Gimbal units
------------
``HD_CURRENT_GIMBAL_ANGLES`` (g0, g1, g2, rad) map to model angles (the URDF
convention of ``hapticbridge.stylus``) as ``angle_i = sign_i·g_i + offset_i``
with ``DeviceModel.gimbal_signs`` / ``gimbal_offsets`` (defaults (+1, +1, +1)
and (2π, 0, 0)): the identity map sawSensablePhantom uses between the vendor's
angles and its own URDF, with yaw shifted by one turn so that it lands inside
the URDF's yaw range 3.92..8.83. With it every URDF range is centred near
vendor zero, and at the inkwell pose (0°, 15°, −36°) with vendor zero the pen
points straight down (7° from the vertical), into the inkwell. A ROS driver's
map (yaw = −g0 + π, pitch = −g1 − 3π/4, roll = −g2 − π) is offered as
``ROS_GIMBAL_SIGNS`` / ``ROS_GIMBAL_OFFSETS`` for comparison; for this URDF it
puts vendor zero outside the pitch range. Per-device zero offsets belong in
the calibration file; ``calibration.fit_gimbal_map`` identifies a unit's signs
and yaw/pitch offsets from the vendor's own stylus transform
(HD_CURRENT_TRANSFORM) recorded at a few dozen poses.

Firmware and simulated potentiometers report counts:
``g = (counts − model.gimbal_center_count) · model.gimbal_rad_per_count``.
The gimbal maps take floats or numpy arrays and do not validate.
"""
from __future__ import annotations

from math import floor, pi
from typing import Optional, Sequence, Union

import numpy as np

from ._arrays import as_vectors
from .model import OMNI, DeviceModel

__all__ = ["VENDOR_TO_BASE_ROTATION", "vendor_joints_to_model", "model_joints_to_vendor",
           "model_torque_to_vendor_mNm", "vendor_torque_mNm_to_model",
           "vendor_position_mm_to_base", "base_to_vendor_position_mm",
           "vendor_position_mm_to_base_fast", "base_to_vendor_position_mm_fast",
           "vendor_transform_to_base", "vendor_force_to_base", "base_force_to_vendor",
           "vendor_velocity_mm_s_to_base", "base_velocity_to_vendor_mm_s",
           # gimbal units
           "GIMBAL_COUNT_MAX", "ROS_GIMBAL_SIGNS", "ROS_GIMBAL_OFFSETS",
           "gimbal_counts_to_vendor", "vendor_gimbal_to_counts",
           "vendor_gimbal_to_model", "model_gimbal_to_vendor",
           "gimbal_counts_to_model", "model_gimbal_to_counts"]

Number = Union[float, np.ndarray]
#: three floats or three arrays (the unit maps return what they are given)
Triple = tuple[Number, Number, Number]
#: a point or vector (3,), or N of them (N, 3)
Points = Union[Sequence[float], Sequence[Sequence[float]], np.ndarray]

#: p_base = R · p_hd (rotation part): base x = hd z, base y = hd x, base z = hd y
VENDOR_TO_BASE_ROTATION = np.array([[0.0, 0.0, 1.0],
                                    [1.0, 0.0, 0.0],
                                    [0.0, 1.0, 0.0]])
VENDOR_TO_BASE_ROTATION.setflags(write=False)
#: largest potentiometer count (12-bit converter, about 11 useful bits)
GIMBAL_COUNT_MAX = 4095
#: a public ROS driver's vendor → URDF map (yaw = −g0 + π, pitch = −g1 − 3π/4, roll = −g2 − π)
ROS_GIMBAL_SIGNS = (-1.0, -1.0, -1.0)
ROS_GIMBAL_OFFSETS = (pi, -0.75 * pi, -pi)

_TWO_PI = 2.0 * pi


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
    return as_vectors(p, name, 3)


def vendor_position_mm_to_base(p_hd: Points, model: DeviceModel = OMNI) -> np.ndarray:
    """Vendor position(s) (mm, HD frame) → base position(s) (m): (3,) → (3,), (N, 3) → (N, 3)."""
    a = _points(p_hd, "p_hd")
    return np.asarray(model.vendor_origin) + 0.001 * a[..., [2, 0, 1]]


def base_to_vendor_position_mm(p: Points, model: DeviceModel = OMNI) -> np.ndarray:
    """Base position(s) (m) → vendor position(s) (mm, HD frame): (3,) → (3,), (N, 3) → (N, 3)."""
    a = _points(p, "p") - np.asarray(model.vendor_origin)
    return 1000.0 * a[..., [1, 2, 0]]


def vendor_force_to_base(f_hd: Points) -> np.ndarray:
    """A force (N) in vendor axes (HD_CURRENT_FORCE) → base axes: (3,) → (3,), (N, 3) → (N, 3)."""
    return _points(f_hd, "f_hd")[..., [2, 0, 1]]


def base_force_to_vendor(f: Points) -> np.ndarray:
    """A force (N) in base axes → vendor axes (for HD_CURRENT_FORCE): (3,) or (N, 3)."""
    return _points(f, "f")[..., [1, 2, 0]]


def vendor_velocity_mm_s_to_base(v_hd: Points) -> np.ndarray:
    """A tip velocity in vendor axes, mm/s (HD_CURRENT_VELOCITY) → base axes, m/s."""
    return 0.001 * _points(v_hd, "v_hd")[..., [2, 0, 1]]


def base_velocity_to_vendor_mm_s(v: Points) -> np.ndarray:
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


# -- gimbal units (transport edge; floats or numpy arrays) --------------------
def _wrap(a):
    """Angle(s) into [−π, π)."""
    return (a + pi) % _TWO_PI - pi


def gimbal_counts_to_vendor(c0, c1, c2, model: DeviceModel = OMNI) -> Triple:
    """Potentiometer counts → vendor gimbal angles (rad): (c − centre) · rad_per_count."""
    k, c = model.gimbal_rad_per_count, model.gimbal_center_count
    return ((c0 - c) * k, (c1 - c) * k, (c2 - c) * k)


def vendor_gimbal_to_counts(g0, g1, g2, model: DeviceModel = OMNI) -> Triple:
    """Vendor gimbal angles (rad) → potentiometer counts (ints, saturated to 0..GIMBAL_COUNT_MAX).

    Rounds half up. Floats give Python ints (plain math, for emulators' ticks);
    numpy arrays give int64 arrays.
    """
    k, c = 1.0 / model.gimbal_rad_per_count, model.gimbal_center_count + 0.5
    if type(g0) is float and type(g1) is float and type(g2) is float or \
            np.ndim(g0) == np.ndim(g1) == np.ndim(g2) == 0:
        g0, g1, g2, top = float(g0), float(g1), float(g2), GIMBAL_COUNT_MAX
        return (min(max(floor(g0 * k + c), 0), top), min(max(floor(g1 * k + c), 0), top),
                min(max(floor(g2 * k + c), 0), top))
    a0, a1, a2 = (np.clip(np.floor(np.asarray(g, dtype=float) * k + c), 0, GIMBAL_COUNT_MAX)
                  .astype(np.int64) for g in (g0, g1, g2))
    return (a0, a1, a2)


def vendor_gimbal_to_model(g0, g1, g2, model: DeviceModel = OMNI,
                           signs: Optional[Sequence[float]] = None,
                           offsets: Optional[Sequence[float]] = None) -> Triple:
    """Vendor gimbal angles (rad, HD_CURRENT_GIMBAL_ANGLES) → model (yaw, pitch, roll) (rad).

    ``angle_i = sign_i · g_i + offset_i``; signs and offsets default to the
    model's ``gimbal_signs`` / ``gimbal_offsets`` (a calibration may pass its own).
    """
    s0, s1, s2 = model.gimbal_signs if signs is None else signs
    o0, o1, o2 = model.gimbal_offsets if offsets is None else offsets
    return (s0 * g0 + o0, s1 * g1 + o1, s2 * g2 + o2)


def model_gimbal_to_vendor(yaw, pitch, roll, model: DeviceModel = OMNI,
                           signs: Optional[Sequence[float]] = None,
                           offsets: Optional[Sequence[float]] = None) -> Triple:
    """Model (yaw, pitch, roll) (rad) → vendor gimbal angles (rad), wrapped into [−π, π).

    The inverse of ``vendor_gimbal_to_model`` up to whole turns (a
    potentiometer reads an angle, not a turn count).
    """
    s0, s1, s2 = model.gimbal_signs if signs is None else signs
    o0, o1, o2 = model.gimbal_offsets if offsets is None else offsets
    return (_wrap((yaw - o0) / s0), _wrap((pitch - o1) / s1), _wrap((roll - o2) / s2))


def gimbal_counts_to_model(c0, c1, c2, model: DeviceModel = OMNI,
                           signs: Optional[Sequence[float]] = None,
                           offsets: Optional[Sequence[float]] = None) -> Triple:
    """Potentiometer counts → model (yaw, pitch, roll) (rad)."""
    return vendor_gimbal_to_model(*gimbal_counts_to_vendor(c0, c1, c2, model), model,
                                  signs, offsets)


def model_gimbal_to_counts(yaw, pitch, roll, model: DeviceModel = OMNI,
                           signs: Optional[Sequence[float]] = None,
                           offsets: Optional[Sequence[float]] = None) -> Triple:
    """Model (yaw, pitch, roll) (rad) → potentiometer counts (what a simulated pot reports)."""
    return vendor_gimbal_to_counts(*model_gimbal_to_vendor(yaw, pitch, roll, model, signs, offsets),
                                   model)
