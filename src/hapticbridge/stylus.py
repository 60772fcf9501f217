"""The stylus's full pose: the gimbal chain on top of the arm, its angular velocity, gimbal ranges.

The OMNI senses six degrees of freedom: the three actuated joints place the
gimbal centre (the point ``kinematics.fk`` computes) and three potentiometers
measure the stylus's yaw, pitch and roll about axes that meet at that point
(docs/device.md gives the device facts this module relies on).

Conventions (used everywhere in hapticbridge)
---------------------------------------------
- Quaternions are ``(x, y, z, w)``, **w last**, unit norm, with ``w ≥ 0``
  (the quaternion library is ``hapticbridge.quaternion``).
- Model gimbal angles ``(yaw, pitch, roll)`` (rad) are the joint values of the
  public URDF (sawSensablePhantom ``omni.urdf``), whose ranges are
  ``DeviceModel.gimbal_*_range``.
- The chain, in DH frame 3 of the arm (x3 along the forearm, elbow → gimbal;
  z3 the elbow axis; R_03 depends on θ1 and θ3 only)::

      R_stylus = R_03(θ1, θ3) · Rx(yaw) · Rz(pitch + tilt) · Rx(−roll) · E

  yaw turns about the forearm, pitch about the (yawed) elbow-parallel axis,
  tilted by the fixed ``model.gimbal_pitch_tilt`` (0.5 rad in the URDF), and
  roll about the stylus axis. ``E`` relabels the axes of the stylus frame:
- Stylus frame: **z_s points along the stylus from the gimbal centre to the
  pen point**; y_s is the pitch axis at roll 0; x_s = y_s × z_s. Positive roll
  turns the pen about −z_s (the URDF's roll axis points from the pen point
  back to the gimbal). Relative to the URDF's ``stylus`` link frame (xᵤ, yᵤ,
  zᵤ): z_s = −yᵤ (the direction in which the URDF draws the pen), y_s = −xᵤ,
  x_s = zᵤ.
- Pen point = gimbal centre + ``model.stylus_length`` · z_s (39 mm, the tool
  tip offset sawSensablePhantom applies).

The vendor's and the potentiometers' gimbal units are converted at the
transport edge by ``hapticbridge.frames`` (beside the arm's conversions); a
unit's own gimbal map is identified by ``hapticbridge.calibration.fit_gimbal_map``.
Those names, and the quaternion functions, are re-exported here.

Two layers, as in ``kinematics``: scalar fast paths (plain floats in, tuples
out, no validation, nothing allocated beyond the result) for the servo tick,
and validating array functions with a batch form.
"""
from __future__ import annotations

from math import cos, pi, sin
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from ._arrays import as_vectors
from .frames import (GIMBAL_COUNT_MAX, ROS_GIMBAL_OFFSETS, ROS_GIMBAL_SIGNS, gimbal_counts_to_model,
                     gimbal_counts_to_vendor, model_gimbal_to_counts, model_gimbal_to_vendor,
                     vendor_gimbal_to_counts, vendor_gimbal_to_model)
from .model import OMNI, DeviceModel
from .quaternion import (QUATERNION_ORDER, ROTATION_TOLERANCE, _quat_from_rows, matrix_from_quat,
                         quat_angle, quat_conjugate, quat_from_matrix, quat_from_rotation_fast,
                         quat_make_continuous, quat_multiply)

if TYPE_CHECKING:
    from .calibration.gimbal_fit import GimbalFit, fit_gimbal_map

__all__ = [
    "stylus_quaternion_continuous",
    # scalar fast paths
    "stylus_rotation_fast", "stylus_quaternion_fast", "stylus_pose_fast",
    # array API
    "StylusPose", "stylus_pose", "stylus_angular_jacobian", "stylus_angular_velocity",
    "gimbal_within_limits", "clamp_gimbal",
    # re-exported from .quaternion
    "QUATERNION_ORDER", "ROTATION_TOLERANCE", "quat_from_rotation_fast", "quat_from_matrix",
    "matrix_from_quat", "quat_multiply", "quat_conjugate", "quat_angle", "quat_make_continuous",
    # re-exported from .frames (gimbal units)
    "GIMBAL_COUNT_MAX", "ROS_GIMBAL_SIGNS", "ROS_GIMBAL_OFFSETS",
    "gimbal_counts_to_vendor", "vendor_gimbal_to_counts",
    "vendor_gimbal_to_model", "model_gimbal_to_vendor",
    "gimbal_counts_to_model", "model_gimbal_to_counts",
    # re-exported from .calibration.gimbal_fit (identification of a unit's map)
    "GimbalFit", "fit_gimbal_map",
]

_TWO_PI = 2.0 * pi


# --------------------------------------------------------------------------
# scalar fast paths (servo tick): plain floats, no validation
# --------------------------------------------------------------------------
def stylus_rotation_fast(q1: float, q2: float, q3: float, yaw: float, pitch: float, roll: float,
                         model: DeviceModel = OMNI) -> tuple:
    """Stylus orientation in the base frame as a row-major 9-tuple; plain floats.

    Joint angles (rad, θ3 absolute; θ2 does not enter: the parallelogram keeps
    the forearm's frame independent of it) and model gimbal angles (rad).
    Columns are the stylus axes x_s, y_s, z_s (z_s toward the pen point).
    """
    s1, c1, s3, c3 = sin(q1), cos(q1), sin(q3), cos(q3)
    sy, cy = sin(yaw), cos(yaw)
    t = pitch + model.gimbal_pitch_tilt
    st, ct = sin(t), cos(t)
    sr, cr = sin(roll), cos(roll)
    # A = Rx(yaw)·Rz(t)·Rx(−roll)·E in frame 3; its columns a (x_s), b (y_s), c (z_s)
    ctcr, ctsr = ct * cr, ct * sr
    ax, ay, az = -st * cr, cy * ctcr + sy * sr, sy * ctcr - cy * sr
    bx, by, bz = -st * sr, cy * ctsr - sy * cr, sy * ctsr + cy * cr
    cx, cyy, cz = ct, cy * st, sy * st
    # R_03 · v = (c1·u + s1·v3, s1·u − c1·v3, −c3·v1 + s3·v2) with u = s3·v1 + c3·v2
    ua, ub, uc = s3 * ax + c3 * ay, s3 * bx + c3 * by, s3 * cx + c3 * cyy
    return (c1 * ua + s1 * az, c1 * ub + s1 * bz, c1 * uc + s1 * cz,
            s1 * ua - c1 * az, s1 * ub - c1 * bz, s1 * uc - c1 * cz,
            s3 * ay - c3 * ax, s3 * by - c3 * bx, s3 * cyy - c3 * cx)


def stylus_quaternion_fast(q1: float, q2: float, q3: float, yaw: float, pitch: float, roll: float,
                           model: DeviceModel = OMNI) -> tuple[float, float, float, float]:
    """Stylus orientation (x, y, z, w) in the base frame; plain floats (the pipeline's call)."""
    return quat_from_rotation_fast(*stylus_rotation_fast(q1, q2, q3, yaw, pitch, roll, model))


def stylus_quaternion_continuous(out: list, q1: float, q2: float, q3: float, yaw: float,
                                 pitch: float, roll: float, model: DeviceModel = OMNI) -> list:
    """``stylus_quaternion_fast`` written into ``out`` (x, y, z, w), its sign chosen to
    lie in the hemisphere of the quaternion already in ``out`` (q ≡ −q), so that
    successive readings form a continuous stream. Returns ``out``."""
    x, y, z, w = quat_from_rotation_fast(*stylus_rotation_fast(q1, q2, q3, yaw, pitch, roll, model))
    if x * out[0] + y * out[1] + z * out[2] + w * out[3] < 0.0:
        x, y, z, w = -x, -y, -z, -w
    out[0], out[1], out[2], out[3] = x, y, z, w
    return out


def stylus_pose_fast(q1: float, q2: float, q3: float, yaw: float, pitch: float, roll: float,
                     model: DeviceModel = OMNI) -> tuple:
    """(x, y, z, qx, qy, qz, qw, px, py, pz): gimbal centre (m), orientation, pen point (m).

    Base frame, SI; plain floats in and out, no validation (servo tick).
    """
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = stylus_rotation_fast(q1, q2, q3, yaw, pitch,
                                                                      roll, model)
    l3 = model.l3
    r = model.l2 * cos(q2) + l3 * sin(q3)
    x, y, z = cos(q1) * r, sin(q1) * r, model.l1 + model.l2 * sin(q2) - l3 * cos(q3)
    qx, qy, qz, qw = quat_from_rotation_fast(r00, r01, r02, r10, r11, r12, r20, r21, r22)
    L = model.stylus_length
    return (x, y, z, qx, qy, qz, qw, x + L * r02, y + L * r12, z + L * r22)


# --------------------------------------------------------------------------
# array API (validating; (3,) or (N, 3))
# --------------------------------------------------------------------------
class StylusPose(NamedTuple):
    """The stylus's pose in the base frame (SI); leading axis N in the batch form.

    position: gimbal centre (m), (3,) or (N, 3); rotation: stylus axes as
    columns, (3, 3) or (N, 3, 3); quaternion: (x, y, z, w), (4,) or (N, 4);
    pen: pen point (m), (3,) or (N, 3).
    """

    position: np.ndarray
    rotation: np.ndarray
    quaternion: np.ndarray
    pen: np.ndarray

    @property
    def axis(self) -> np.ndarray:
        """Unit stylus axis z_s (gimbal centre → pen point), (3,) or (N, 3)."""
        return self.rotation[..., :, 2]

    def transform(self) -> np.ndarray:
        """Homogeneous transform(s) of the stylus frame at the gimbal centre, (4, 4) or (N, 4, 4)."""
        lead = self.position.shape[:-1]
        T = np.zeros(lead + (4, 4))
        T[..., :3, :3] = self.rotation
        T[..., :3, 3] = self.position
        T[..., 3, 3] = 1.0
        return T


def stylus_pose(q, gimbal, model: DeviceModel = OMNI) -> StylusPose:
    """Full stylus pose from joint angles and model gimbal angles (both rad, base frame).

    ``q`` (θ1, θ2, θ3 absolute) and ``gimbal`` (yaw, pitch, roll) each of shape
    (3,) or (N, 3); a (3,) one is broadcast against an (N, 3) other. Returns a
    ``StylusPose`` (position, rotation, quaternion (x, y, z, w), pen point).
    Non-finite input or wrong shapes raise ``ValueError``.
    """
    qa = as_vectors(q, "q", 3)
    ga = as_vectors(gimbal, "gimbal", 3)
    if qa.ndim == 1 and ga.ndim == 1:
        q1, q2, q3 = qa.tolist()
        yaw, pitch, roll = ga.tolist()
        rot = stylus_rotation_fast(q1, q2, q3, yaw, pitch, roll, model)
        R = np.array(rot).reshape(3, 3)
        r = model.l2 * cos(q2) + model.l3 * sin(q3)
        p = np.array((cos(q1) * r, sin(q1) * r, model.l1 + model.l2 * sin(q2) - model.l3 * cos(q3)))
        return StylusPose(p, R, np.array(quat_from_rotation_fast(*rot)), p + model.stylus_length * R[:, 2])
    if qa.ndim == 2 and ga.ndim == 2 and qa.shape[0] != ga.shape[0]:
        raise ValueError(f"q and gimbal must have the same number of rows, got {qa.shape[0]} "
                         f"and {ga.shape[0]}")
    n = qa.shape[0] if qa.ndim == 2 else ga.shape[0]
    qa = np.broadcast_to(qa, (n, 3))
    ga = np.broadcast_to(ga, (n, 3))
    R = np.empty((n, 3, 3))
    p = np.empty((n, 3))
    quat = np.empty((n, 4))
    pen = np.empty((n, 3))
    # chunks keep the temporaries small (in cache, reused by the allocator): ~3× faster than
    # whole-array temporaries for N in the 10⁵ range
    for i in range(0, n, _CHUNK):
        j = min(i + _CHUNK, n)
        _pose_chunk(qa[i:j], ga[i:j], model, R[i:j], p[i:j], quat[i:j], pen[i:j])
    return StylusPose(p, R, quat, pen)


_CHUNK = 8192


def _sincos(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin and cos from t = tan(a/2) (numpy's tan is SIMD, ~6× faster than its sin + cos here);
    within ~2 ulp of np.sin/np.cos for every finite angle (tan(a/2) never overflows)."""
    t = np.tan(0.5 * a)
    t2 = t * t
    d = 1.0 / (1.0 + t2)
    return 2.0 * t * d, (1.0 - t2) * d


def _pose_chunk(qa, ga, model, R, p, quat, pen) -> None:
    """The scalar form's expressions on 1-D arrays, written into the output slices."""
    s1, c1 = _sincos(qa[:, 0])
    s2, c2 = _sincos(qa[:, 1])
    s3, c3 = _sincos(qa[:, 2])
    sy, cy = _sincos(ga[:, 0])
    st, ct = _sincos(ga[:, 1] + model.gimbal_pitch_tilt)
    sr, cr = _sincos(ga[:, 2])
    ctcr, ctsr = ct * cr, ct * sr
    ax, ay, az = -st * cr, cy * ctcr + sy * sr, sy * ctcr - cy * sr
    bx, by, bz = -st * sr, cy * ctsr - sy * cr, sy * ctsr + cy * cr
    cx, cyy, cz = ct, cy * st, sy * st
    ua, ub, uc = s3 * ax + c3 * ay, s3 * bx + c3 * by, s3 * cx + c3 * cyy
    rows = (c1 * ua + s1 * az, c1 * ub + s1 * bz, c1 * uc + s1 * cz,
            s1 * ua - c1 * az, s1 * ub - c1 * bz, s1 * uc - c1 * cz,
            s3 * ay - c3 * ax, s3 * by - c3 * bx, s3 * cyy - c3 * cx)
    Rf = R.reshape(-1, 9)
    for k in range(9):
        Rf[:, k] = rows[k]
    r = model.l2 * c2 + model.l3 * s3
    x, y, z = c1 * r, s1 * r, model.l1 + model.l2 * s2 - model.l3 * c3
    p[:, 0], p[:, 1], p[:, 2] = x, y, z
    L = model.stylus_length
    pen[:, 0], pen[:, 1], pen[:, 2] = x + L * rows[2], y + L * rows[5], z + L * rows[8]
    _quat_from_rows(*rows, out=quat)


def stylus_angular_jacobian(q, gimbal, model: DeviceModel = OMNI) -> np.ndarray:
    """∂ω/∂(θ̇1, θ̇2, θ̇3, yaẘ, pitch̊, roll̊): the stylus's angular velocity Jacobian (base frame).

    Columns are the joint axes in the base frame: the waist axis z, zero for
    the shoulder (the parallelogram keeps the forearm's frame), the elbow
    axis, the forearm (yaw), the yawed pitch axis and −z_s (roll).
    (3,) inputs → (3, 6); (N, 3) → (N, 3, 6).
    """
    pose = stylus_pose(q, gimbal, model)
    qa, ga = as_vectors(q, "q", 3), as_vectors(gimbal, "gimbal", 3)
    lead = pose.position.shape[:-1]
    q1 = np.broadcast_to(qa, lead + (3,))[..., 0]
    q3 = np.broadcast_to(qa, lead + (3,))[..., 2]
    yaw = np.broadcast_to(ga, lead + (3,))[..., 0]
    s1, c1, s3, c3, sy, cy = np.sin(q1), np.cos(q1), np.sin(q3), np.cos(q3), np.sin(yaw), np.cos(yaw)
    J = np.zeros(lead + (3, 6))
    J[..., 2, 0] = 1.0
    J[..., 0, 2], J[..., 1, 2] = s1, -c1
    J[..., 0, 3], J[..., 1, 3], J[..., 2, 3] = c1 * s3, s1 * s3, -c3
    J[..., 0, 4] = s1 * cy - c1 * c3 * sy
    J[..., 1, 4] = -c1 * cy - s1 * c3 * sy
    J[..., 2, 4] = -s3 * sy
    J[..., :, 5] = -pose.rotation[..., :, 2]
    return J


def stylus_angular_velocity(q, qd, gimbal, gimbal_rate, model: DeviceModel = OMNI) -> np.ndarray:
    """Angular velocity ω (rad/s, base frame) of the stylus from joint and gimbal rates (rad/s).

    Shapes (3,) → (3,); (N, 3) → (N, 3) (a (3,) argument broadcasts).
    """
    J = stylus_angular_jacobian(q, gimbal, model)
    rates = np.concatenate(np.broadcast_arrays(as_vectors(qd, "qd", 3), as_vectors(gimbal_rate, "gimbal_rate", 3)),
                           axis=-1)
    return np.einsum("...ij,...j->...i", J, np.broadcast_to(rates, J.shape[:-2] + (6,)))


# -- gimbal ranges ------------------------------------------------------------
def _yaw_into_range(yaw, lo: float):
    """Yaw shifted by whole turns into [lo, lo + 2π) (the URDF's yaw range is given past 2π)."""
    return lo + (yaw - lo) % _TWO_PI


def gimbal_within_limits(gimbal, model: DeviceModel = OMNI):
    """Whether model gimbal angles lie in the model's ranges (yaw compared modulo 2π).

    (3,) → bool; (N, 3) → (N,) bool array. ``ValueError`` for NaN/inf or wrong shapes.
    """
    g = as_vectors(gimbal, "gimbal", 3)
    (ylo, yhi), (plo, phi), (rlo, rhi) = (model.gimbal_yaw_range, model.gimbal_pitch_range,
                                          model.gimbal_roll_range)
    yaw = _yaw_into_range(g[..., 0], ylo)
    ok = (yaw <= yhi) & (g[..., 1] >= plo) & (g[..., 1] <= phi) & (g[..., 2] >= rlo) & (g[..., 2] <= rhi)
    return bool(ok) if g.ndim == 1 else ok


def clamp_gimbal(gimbal, model: DeviceModel = OMNI) -> np.ndarray:
    """Model gimbal angles clamped into the model's ranges (yaw into its range, nearest end).

    Same shape as the input: (3,) or (N, 3). The simulated gimbal's hard stops.
    """
    g = as_vectors(gimbal, "gimbal", 3).copy()
    (ylo, yhi), (plo, phi), (rlo, rhi) = (model.gimbal_yaw_range, model.gimbal_pitch_range,
                                          model.gimbal_roll_range)
    yaw = _yaw_into_range(g[..., 0], ylo)
    gap_mid = yhi + 0.5 * (ylo + _TWO_PI - yhi)  # out-of-range yaw goes to the nearer stop
    g[..., 0] = np.where(yaw <= yhi, yaw, np.where(yaw < gap_mid, yhi, ylo))
    g[..., 1] = np.clip(g[..., 1], plo, phi)
    g[..., 2] = np.clip(g[..., 2], rlo, rhi)
    return g


def __getattr__(name: str) -> Any:
    """``GimbalFit`` and ``fit_gimbal_map`` live in ``calibration.gimbal_fit``, which imports
    this module: they are re-exported on first use."""
    if name in ("GimbalFit", "fit_gimbal_map"):
        from .calibration import gimbal_fit
        return getattr(gimbal_fit, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
