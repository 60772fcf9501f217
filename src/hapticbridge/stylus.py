"""The stylus's full pose: gimbal kinematics, orientation quaternions, gimbal unit conversions.

The OMNI senses six degrees of freedom: the three actuated joints place the
gimbal centre (the point ``kinematics.fk`` computes) and three potentiometers
measure the stylus's yaw, pitch and roll about axes that meet at that point.

Conventions (used everywhere in hapticbridge)
---------------------------------------------
- Quaternions are ``(x, y, z, w)``, **w last**, unit norm, with ``w ≥ 0``.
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

Vendor readings (transport edge)
--------------------------------
``HD_CURRENT_GIMBAL_ANGLES`` (g0, g1, g2, rad) map to model angles as
``angle_i = sign_i·g_i + offset_i`` with ``DeviceModel.gimbal_signs`` /
``gimbal_offsets`` (defaults (+1, +1, +1) and (2π, 0, 0)): the identity map
sawSensablePhantom uses between the vendor's angles and its own URDF, with yaw
shifted by one turn so that it lands inside the URDF's yaw range 3.92..8.83.
With it every URDF range is centred near vendor zero, and at the inkwell pose
(0°, 15°, −36°) with vendor zero the pen points straight down (7° from the
vertical), into the inkwell. A ROS driver's map (yaw = −g0 + π, pitch = −g1 −
3π/4, roll = −g2 − π) is offered as ``ROS_GIMBAL_SIGNS`` / ``ROS_GIMBAL_OFFSETS``
for comparison; for this URDF it puts vendor zero outside the pitch range.
Per-device zero offsets belong in the calibration file; ``fit_gimbal_map``
identifies a unit's signs and yaw/pitch offsets from the vendor's own stylus
transform (HD_CURRENT_TRANSFORM) recorded at a few dozen poses.

Firmware and simulated potentiometers report counts:
``g = (counts − model.gimbal_center_count) · model.gimbal_rad_per_count``.

Two layers, as in ``kinematics``: scalar fast paths (plain floats in, tuples
out, no validation, nothing allocated beyond the result) for the servo tick,
and validating array functions with a batch form.
"""
from __future__ import annotations

from math import cos, floor, pi, sin, sqrt
from typing import NamedTuple, Optional, Sequence

import numpy as np

from .model import OMNI, DeviceModel

__all__ = [
    "stylus_quaternion_continuous",
    "QUATERNION_ORDER", "GIMBAL_COUNT_MAX", "ROS_GIMBAL_SIGNS", "ROS_GIMBAL_OFFSETS",
    # scalar fast paths
    "stylus_rotation_fast", "stylus_quaternion_fast", "stylus_pose_fast", "quat_from_rotation_fast",
    "gimbal_counts_to_vendor", "vendor_gimbal_to_counts",
    "vendor_gimbal_to_model", "model_gimbal_to_vendor",
    "gimbal_counts_to_model", "model_gimbal_to_counts",
    # array API
    "StylusPose", "stylus_pose", "quat_from_matrix", "matrix_from_quat",
    "quat_multiply", "quat_conjugate", "quat_angle", "quat_make_continuous",
    "stylus_angular_jacobian", "stylus_angular_velocity",
    "gimbal_within_limits", "clamp_gimbal", "ROTATION_TOLERANCE",
    # identification of a unit's map
    "GimbalFit", "fit_gimbal_map",
]

#: the component order of every quaternion in hapticbridge (w last)
QUATERNION_ORDER = "xyzw"
#: largest potentiometer count (12-bit converter, about 11 useful bits)
GIMBAL_COUNT_MAX = 4095
#: a public ROS driver's vendor → URDF map (yaw = −g0 + π, pitch = −g1 − 3π/4, roll = −g2 − π)
ROS_GIMBAL_SIGNS = (-1.0, -1.0, -1.0)
ROS_GIMBAL_OFFSETS = (pi, -0.75 * pi, -pi)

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


def quat_from_rotation_fast(r00: float, r01: float, r02: float,
                            r10: float, r11: float, r12: float,
                            r20: float, r21: float, r22: float) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w ≥ 0, of a rotation matrix given row-major; plain floats.

    Shepperd's method: the largest of w², x², y², z² is taken from the
    diagonal, so the result stays accurate near 180° turns.
    """
    tr = r00 + r11 + r22
    if tr >= r00 and tr >= r11 and tr >= r22:
        s = 2.0 * sqrt(1.0 + tr)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 >= r22:
        s = 2.0 * sqrt(1.0 - r00 + r11 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * sqrt(1.0 - r00 - r11 + r22)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if w < 0.0:
        return (-x, -y, -z, -w)
    return (x, y, z, w + 0.0)  # + 0.0 turns a −0.0 into 0.0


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


# -- gimbal unit conversions (transport edge; floats or numpy arrays) --------
def _wrap(a):
    """Angle(s) into [−π, π)."""
    return (a + pi) % _TWO_PI - pi


def gimbal_counts_to_vendor(c0, c1, c2, model: DeviceModel = OMNI) -> tuple:
    """Potentiometer counts → vendor gimbal angles (rad): (c − centre) · rad_per_count."""
    k, c = model.gimbal_rad_per_count, model.gimbal_center_count
    return ((c0 - c) * k, (c1 - c) * k, (c2 - c) * k)


def vendor_gimbal_to_counts(g0, g1, g2, model: DeviceModel = OMNI) -> tuple:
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
    return tuple(np.clip(np.floor(np.asarray(g, dtype=float) * k + c), 0, GIMBAL_COUNT_MAX)
                 .astype(np.int64) for g in (g0, g1, g2))


def vendor_gimbal_to_model(g0, g1, g2, model: DeviceModel = OMNI,
                           signs: Optional[Sequence[float]] = None,
                           offsets: Optional[Sequence[float]] = None) -> tuple:
    """Vendor gimbal angles (rad, HD_CURRENT_GIMBAL_ANGLES) → model (yaw, pitch, roll) (rad).

    ``angle_i = sign_i · g_i + offset_i``; signs and offsets default to the
    model's ``gimbal_signs`` / ``gimbal_offsets`` (a calibration may pass its own).
    """
    s0, s1, s2 = model.gimbal_signs if signs is None else signs
    o0, o1, o2 = model.gimbal_offsets if offsets is None else offsets
    return (s0 * g0 + o0, s1 * g1 + o1, s2 * g2 + o2)


def model_gimbal_to_vendor(yaw, pitch, roll, model: DeviceModel = OMNI,
                           signs: Optional[Sequence[float]] = None,
                           offsets: Optional[Sequence[float]] = None) -> tuple:
    """Model (yaw, pitch, roll) (rad) → vendor gimbal angles (rad), wrapped into [−π, π).

    The inverse of ``vendor_gimbal_to_model`` up to whole turns (a
    potentiometer reads an angle, not a turn count).
    """
    s0, s1, s2 = model.gimbal_signs if signs is None else signs
    o0, o1, o2 = model.gimbal_offsets if offsets is None else offsets
    return (_wrap((yaw - o0) / s0), _wrap((pitch - o1) / s1), _wrap((roll - o2) / s2))


def gimbal_counts_to_model(c0, c1, c2, model: DeviceModel = OMNI,
                           signs: Optional[Sequence[float]] = None,
                           offsets: Optional[Sequence[float]] = None) -> tuple:
    """Potentiometer counts → model (yaw, pitch, roll) (rad)."""
    return vendor_gimbal_to_model(*gimbal_counts_to_vendor(c0, c1, c2, model), model,
                                  signs, offsets)


def model_gimbal_to_counts(yaw, pitch, roll, model: DeviceModel = OMNI,
                           signs: Optional[Sequence[float]] = None,
                           offsets: Optional[Sequence[float]] = None) -> tuple:
    """Model (yaw, pitch, roll) (rad) → potentiometer counts (what a simulated pot reports)."""
    return vendor_gimbal_to_counts(*model_gimbal_to_vendor(yaw, pitch, roll, model, signs, offsets),
                                   model)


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


def _as_vectors(a, name: str, width: int) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers of shape ({width},) or (N, {width})") from None
    if arr.ndim not in (1, 2) or arr.shape[-1] != width:
        raise ValueError(f"{name} must have shape ({width},) or (N, {width}), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        kind = "NaN" if np.isnan(arr).any() else "inf"
        raise ValueError(f"{name} must be finite: contains {kind}")
    return arr


def stylus_pose(q, gimbal, model: DeviceModel = OMNI) -> StylusPose:
    """Full stylus pose from joint angles and model gimbal angles (both rad, base frame).

    ``q`` (θ1, θ2, θ3 absolute) and ``gimbal`` (yaw, pitch, roll) each of shape
    (3,) or (N, 3); a (3,) one is broadcast against an (N, 3) other. Returns a
    ``StylusPose`` (position, rotation, quaternion (x, y, z, w), pen point).
    Non-finite input or wrong shapes raise ``ValueError``.
    """
    qa = _as_vectors(q, "q", 3)
    ga = _as_vectors(gimbal, "gimbal", 3)
    if qa.ndim == 1 and ga.ndim == 1:
        q1, q2, q3 = qa.tolist()
        rot = stylus_rotation_fast(q1, q2, q3, *ga.tolist(), model)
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


def _quat_from_rows(r00, r01, r02, r10, r11, r12, r20, r21, r22,
                    out: Optional[np.ndarray] = None) -> np.ndarray:
    """Shepperd's method on 1-D arrays of matrix entries, the same branches as the scalar form.

    Each branch is evaluated only on the rows that take it.
    """
    if out is None:
        out = np.empty((r00.shape[0], 4))
    tr = r00 + r11 + r22
    case_w = (tr >= r00) & (tr >= r11) & (tr >= r22)
    rest = ~case_w
    case_x = rest & (r00 >= r11) & (r00 >= r22)
    rest &= ~case_x
    case_y = rest & (r11 >= r22)
    case_z = rest & ~case_y
    if case_w.all():  # the common case: no fancy indexing at all
        s = 2.0 * np.sqrt(1.0 + tr)
        out[:, 0] = (r21 - r12) / s
        out[:, 1] = (r02 - r20) / s
        out[:, 2] = (r10 - r01) / s
        out[:, 3] = 0.25 * s
    else:
        for mask, k in ((case_w, 3), (case_x, 0), (case_y, 1), (case_z, 2)):
            i = np.flatnonzero(mask)
            if not i.size:
                continue
            a00, a11, a22 = r00[i], r11[i], r22[i]
            a01, a02, a10, a12, a20, a21 = r01[i], r02[i], r10[i], r12[i], r20[i], r21[i]
            if k == 3:
                s = 2.0 * np.sqrt(1.0 + tr[i])
                q = ((a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s, 0.25 * s)
            elif k == 0:
                s = 2.0 * np.sqrt(np.maximum(1.0 + a00 - a11 - a22, 0.0))
                q = (0.25 * s, (a01 + a10) / s, (a02 + a20) / s, (a21 - a12) / s)
            elif k == 1:
                s = 2.0 * np.sqrt(np.maximum(1.0 - a00 + a11 - a22, 0.0))
                q = ((a01 + a10) / s, 0.25 * s, (a12 + a21) / s, (a02 - a20) / s)
            else:
                s = 2.0 * np.sqrt(np.maximum(1.0 - a00 - a11 + a22, 0.0))
                q = ((a02 + a20) / s, (a12 + a21) / s, 0.25 * s, (a10 - a01) / s)
            out[i, 0], out[i, 1], out[i, 2], out[i, 3] = q
    neg = out[:, 3] < 0.0
    if neg.any():
        out[neg] *= -1.0
    out[:, 3] += 0.0  # −0.0 → 0.0, as in the scalar form
    return out


#: how far from orthonormal (max |RᵀR − I|) or from det +1 a matrix may be and still count as a rotation
ROTATION_TOLERANCE = 1e-6


def quat_from_matrix(R) -> np.ndarray:
    """Rotation matrix (3, 3) or (N, 3, 3) → unit quaternion(s) (x, y, z, w), w ≥ 0.

    Raises ``ValueError`` for NaN/inf, wrong shapes, or a matrix that is not
    a proper rotation (orthonormal with det +1, within ROTATION_TOLERANCE).
    """
    try:
        a = np.asarray(R, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("R must be numbers of shape (3, 3) or (N, 3, 3)") from None
    if a.shape[-2:] != (3, 3) or a.ndim not in (2, 3):
        raise ValueError(f"R must have shape (3, 3) or (N, 3, 3), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("R must be finite: contains " + ("NaN" if np.isnan(a).any() else "inf"))
    b = a.reshape(-1, 3, 3)
    if a.ndim == 2:
        _check_rotations(b.reshape(1, 9), 0, single=True)
        return np.array(quat_from_rotation_fast(*a.ravel().tolist()))
    flat = b.reshape(-1, 9)
    out = np.empty((flat.shape[0], 4))
    for i in range(0, flat.shape[0], _CHUNK):
        f = flat[i:i + _CHUNK]
        _check_rotations(f, i)
        _quat_from_rows(*(f[:, k] for k in range(9)), out=out[i:i + _CHUNK])
    return out


def _check_rotations(f: np.ndarray, first: int, single: bool = False) -> None:
    """Raise ValueError unless every row of ``f`` (row-major 3×3 entries) is a proper rotation."""
    c0, c1, c2 = (f[:, 0], f[:, 3], f[:, 6]), (f[:, 1], f[:, 4], f[:, 7]), (f[:, 2], f[:, 5], f[:, 8])

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    err = np.maximum.reduce([np.abs(dot(c0, c0) - 1.0), np.abs(dot(c1, c1) - 1.0),
                             np.abs(dot(c2, c2) - 1.0), np.abs(dot(c0, c1)), np.abs(dot(c0, c2)),
                             np.abs(dot(c1, c2))])
    cross = (c1[1] * c2[2] - c1[2] * c2[1], c1[2] * c2[0] - c1[0] * c2[2], c1[0] * c2[1] - c1[1] * c2[0])
    det = dot(c0, cross)
    bad = (err > ROTATION_TOLERANCE) | (np.abs(det - 1.0) > ROTATION_TOLERANCE)
    if bad.any():
        i = int(np.argmax(bad))
        where = "" if single else f", matrix {first + i}"
        raise ValueError(f"R is not a proper rotation (orthonormality error {err[i]:.3g}, "
                         f"det {det[i]:.6g}{where})")


def matrix_from_quat(quat) -> np.ndarray:
    """Quaternion(s) (x, y, z, w), (4,) or (N, 4) → rotation matrix (3, 3) or (N, 3, 3).

    The quaternion is normalised first; a zero (or non-finite) one raises ``ValueError``.
    """
    a = _as_vectors(quat, "quaternion", 4)
    norm = np.linalg.norm(a, axis=-1, keepdims=True)
    if (norm < 1e-12).any():
        raise ValueError("quaternion must not be zero (no rotation has a zero quaternion)")
    x, y, z, w = np.moveaxis(a / norm, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    R = np.stack((1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
                  2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
                  2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)), axis=-1)
    return R.reshape(a.shape[:-1] + (3, 3))


def stylus_angular_jacobian(q, gimbal, model: DeviceModel = OMNI) -> np.ndarray:
    """∂ω/∂(θ̇1, θ̇2, θ̇3, yaẘ, pitch̊, roll̊): the stylus's angular velocity Jacobian (base frame).

    Columns are the joint axes in the base frame: the waist axis z, zero for
    the shoulder (the parallelogram keeps the forearm's frame), the elbow
    axis, the forearm (yaw), the yawed pitch axis and −z_s (roll).
    (3,) inputs → (3, 6); (N, 3) → (N, 3, 6).
    """
    pose = stylus_pose(q, gimbal, model)
    qa, ga = _as_vectors(q, "q", 3), _as_vectors(gimbal, "gimbal", 3)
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
    rates = np.concatenate(np.broadcast_arrays(_as_vectors(qd, "qd", 3), _as_vectors(gimbal_rate, "gimbal_rate", 3)),
                           axis=-1)
    return np.einsum("...ij,...j->...i", J, np.broadcast_to(rates, J.shape[:-2] + (6,)))


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product a ⊗ b of quaternions (x, y, z, w): the rotation b, then a (R_a · R_b).

    (4,) or (N, 4) each, broadcast; not renormalised.
    """
    qa, qb = _as_vectors(a, "a", 4), _as_vectors(b, "b", 4)
    ax, ay, az, aw = np.moveaxis(qa, -1, 0)
    bx, by, bz, bw = np.moveaxis(qb, -1, 0)
    return np.stack((aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz), axis=-1)


def quat_conjugate(q) -> np.ndarray:
    """(−x, −y, −z, w): the inverse rotation of a unit quaternion; (4,) or (N, 4)."""
    out = _as_vectors(q, "q", 4).copy()
    out[..., :3] *= -1.0
    return out


def quat_angle(a, b) -> np.ndarray:
    """Angle (rad, 0..π) of the rotation between orientations a and b (x, y, z, w); (4,) or (N, 4)."""
    qa, qb = _as_vectors(a, "a", 4), _as_vectors(b, "b", 4)
    na, nb = np.linalg.norm(qa, axis=-1), np.linalg.norm(qb, axis=-1)
    if (na < 1e-12).any() or (nb < 1e-12).any():
        raise ValueError("quaternion must not be zero")
    d = np.abs(np.sum(qa * qb, axis=-1)) / (na * nb)
    ang = 2.0 * np.arccos(np.clip(d, 0.0, 1.0))
    return float(ang) if ang.ndim == 0 else ang


def quat_make_continuous(quats) -> np.ndarray:
    """A sequence (N, 4) with signs flipped so neighbours never jump to the opposite
    hemisphere (q and −q are the same rotation; w ≥ 0 canonical form can jump near w = 0).
    For plotting, filtering or interpolating recorded orientations."""
    q = _as_vectors(quats, "quats", 4)
    if q.ndim != 2:
        raise ValueError(f"quats must have shape (N, 4), got shape {q.shape}")
    if len(q) < 2:
        return q.copy()
    flips = np.concatenate(([False], np.sum(q[1:] * q[:-1], axis=1) < 0.0))
    sign = np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)
    return q * sign[:, None]


# -- gimbal ranges ------------------------------------------------------------
def _yaw_into_range(yaw, lo: float):
    """Yaw shifted by whole turns into [lo, lo + 2π) (the URDF's yaw range is given past 2π)."""
    return lo + (yaw - lo) % _TWO_PI


def gimbal_within_limits(gimbal, model: DeviceModel = OMNI):
    """Whether model gimbal angles lie in the model's ranges (yaw compared modulo 2π).

    (3,) → bool; (N, 3) → (N,) bool array. ``ValueError`` for NaN/inf or wrong shapes.
    """
    g = _as_vectors(gimbal, "gimbal", 3)
    (ylo, yhi), (plo, phi), (rlo, rhi) = (model.gimbal_yaw_range, model.gimbal_pitch_range,
                                          model.gimbal_roll_range)
    yaw = _yaw_into_range(g[..., 0], ylo)
    ok = (yaw <= yhi) & (g[..., 1] >= plo) & (g[..., 1] <= phi) & (g[..., 2] >= rlo) & (g[..., 2] <= rhi)
    return bool(ok) if g.ndim == 1 else ok


def clamp_gimbal(gimbal, model: DeviceModel = OMNI) -> np.ndarray:
    """Model gimbal angles clamped into the model's ranges (yaw into its range, nearest end).

    Same shape as the input: (3,) or (N, 3). The simulated gimbal's hard stops.
    """
    g = _as_vectors(gimbal, "gimbal", 3).copy()
    (ylo, yhi), (plo, phi), (rlo, rhi) = (model.gimbal_yaw_range, model.gimbal_pitch_range,
                                          model.gimbal_roll_range)
    yaw = _yaw_into_range(g[..., 0], ylo)
    gap_mid = yhi + 0.5 * (ylo + _TWO_PI - yhi)  # out-of-range yaw goes to the nearer stop
    g[..., 0] = np.where(yaw <= yhi, yaw, np.where(yaw < gap_mid, yhi, ylo))
    g[..., 1] = np.clip(g[..., 1], plo, phi)
    g[..., 2] = np.clip(g[..., 2], rlo, rhi)
    return g


# -- identifying a unit's gimbal map from the vendor's own stylus transform ---------
class GimbalFit(NamedTuple):
    """Result of ``fit_gimbal_map``: model angle = ``signs``·g + ``offsets`` for this unit.

    ``body_rotation`` C relates the measured frames to the stylus frame
    (R_measured = R_stylus · C); ``rms_error_rad`` is the RMS angle between
    fitted and measured orientations; ``in_range`` the fraction of samples
    whose fitted model angles lie inside the model's gimbal ranges.
    """

    signs: tuple
    offsets: tuple
    body_rotation: np.ndarray
    rms_error_rad: float
    in_range: float


def _procrustes(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The rotation(s) C maximising Σ tr((A_i·C)ᵀ·B_i) (A, B: (..., N, 3, 3))."""
    H = np.einsum("...nki,...nkj->...ij", A, B)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def fit_gimbal_map(q, gimbal_vendor, rotations, model: DeviceModel = OMNI, *,
                   roll_offset: Optional[float] = None, grid: int = 8, iterations: int = 40) -> GimbalFit:
    """Identify a unit's vendor → model gimbal map from independently measured stylus orientations.

    ``q`` (N, 3) model joint angles, ``gimbal_vendor`` (N, 3) the vendor's
    gimbal readings (rad), ``rotations`` (N, 3, 3) the stylus orientations in
    the base frame, e.g. the rotations of ``frames.vendor_transform_to_base``
    of HD_CURRENT_TRANSFORM, whose body axes need not be ours: a constant C
    (R_measured = R_stylus · C) is fitted too. Because C is free, a constant
    roll offset is indistinguishable from a turn of C about the stylus axis:
    the roll offset is held at ``roll_offset`` (default: the model's).

    All eight sign combinations are searched on a ``grid``² of yaw and pitch
    offsets (C in closed form by orthogonal Procrustes), the best refined by
    Gauss-Newton. Of fits explaining the data equally well (the X-Z-X chain
    has a mirror solution) the one keeping the most samples inside the
    model's gimbal ranges wins; offsets are shifted by whole turns to put the
    samples in range. At least 6 well-spread samples are required.
    """
    qa, ga = _as_vectors(q, "q", 3), _as_vectors(gimbal_vendor, "gimbal_vendor", 3)
    try:
        B = np.asarray(rotations, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("rotations must be numbers of shape (N, 3, 3)") from None
    if qa.ndim != 2 or ga.shape != qa.shape or B.shape != (qa.shape[0], 3, 3):
        raise ValueError(f"q, gimbal_vendor and rotations must have shapes (N, 3), (N, 3), (N, 3, 3); "
                         f"got {qa.shape}, {ga.shape}, {B.shape}")
    n = qa.shape[0]
    if n < 6:
        raise ValueError(f"need at least 6 samples to fit the gimbal map, got {n}")
    if not np.isfinite(B).all():
        raise ValueError("rotations must be finite: contains " + ("NaN" if np.isnan(B).any() else "inf"))
    _check_rotations(B.reshape(n, 9), 0)
    o2 = float(model.gimbal_offsets[2] if roll_offset is None else roll_offset)
    ticks = -pi + _TWO_PI * np.arange(grid) / grid
    grid_o = np.stack(np.meshgrid(ticks, ticks, [o2], indexing="ij"), axis=-1).reshape(-1, 3)
    m = len(grid_o)
    Qrep = np.tile(qa, (m, 1))
    Bm = np.broadcast_to(B, (m, n, 3, 3))

    def rotations_for(signs, offsets):
        return stylus_pose(qa, ga * signs + offsets, model).rotation

    fits = []
    for signs in [np.array((a, b, c)) for a in (1.0, -1.0) for b in (1.0, -1.0) for c in (1.0, -1.0)]:
        A = stylus_pose(Qrep, (ga[None] * signs + grid_o[:, None]).reshape(-1, 3), model).rotation
        A = A.reshape(m, n, 3, 3)
        score = np.einsum("gnij,gnij->g", A @ _procrustes(A, Bm)[:, None], Bm)
        x = grid_o[int(np.argmax(score)), :2].copy()
        for _ in range(iterations):  # Gauss-Newton on (yaw, pitch) offsets, C re-solved each time
            o = np.array((x[0], x[1], o2))
            A = rotations_for(signs, o)
            r = (A @ _procrustes(A, B) - B).ravel()
            J = np.empty((r.size, 2))
            for j in range(2):
                d = np.zeros(3)
                d[j] = 1e-7
                Aj = rotations_for(signs, o + d)
                J[:, j] = ((Aj @ _procrustes(Aj, B) - B).ravel() - r) / 1e-7
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
            x += np.clip(step, -0.5, 0.5)
            if np.abs(step).max() < 1e-11:
                break
        o = np.array((x[0], x[1], o2))
        A = rotations_for(signs, o)
        C = _procrustes(A, B)
        cosang = np.clip((np.einsum("nij,nij->n", A @ C, B) - 1.0) / 2.0, -1.0, 1.0)
        rms = float(np.sqrt(np.mean(np.arccos(cosang) ** 2)))
        offsets, frac = _offsets_into_range(ga * signs, o, model)
        fits.append(GimbalFit(tuple(float(v) for v in signs), offsets, C, rms, frac))
    best = min(f.rms_error_rad for f in fits)
    tied = [f for f in fits if f.rms_error_rad <= 1.01 * best + 1e-6]
    return max(tied, key=lambda f: (f.in_range, -f.rms_error_rad))


def _offsets_into_range(sg: np.ndarray, o: np.ndarray, model: DeviceModel) -> tuple:
    """Shift each offset by whole turns to put the most samples inside its range; and the
    fraction of samples inside every range (compared modulo a turn: readings may wrap)."""
    out, ok = [], np.ones(len(sg), dtype=bool)
    for k, (lo, hi) in enumerate((model.gimbal_yaw_range, model.gimbal_pitch_range, model.gimbal_roll_range)):
        base = _wrap(o[k])
        best = max((base + _TWO_PI * t for t in range(-2, 3)),
                   key=lambda c: (np.count_nonzero((sg[:, k] + c >= lo) & (sg[:, k] + c <= hi)), -abs(c)))
        out.append(float(best))
        ok &= (sg[:, k] + best - lo) % _TWO_PI <= hi - lo
    return tuple(out), float(np.mean(ok))
