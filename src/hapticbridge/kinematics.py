"""Kinematics of the OMNI arm: FK, transform, Jacobian, IK, limits; SI units, base frame.

Conventions (README "Units and frames"; the formulas and where they come
from: docs/device.md): base frame z up along the waist axis, x from it toward
the user, y to the user's right; lengths in metres, angles in radians. θ1
waist, θ2 shoulder (upper arm's elevation), θ3 the ABSOLUTE elbow angle: the
forearm points along (sin θ3, −cos θ3) in the arm's plane, whatever θ2 is
(the parallelogram keeps it so). At q = (0, 0, 0) the tip is at (l2, 0, l1 − l3).

Two layers:

- Scalar fast paths for the servo tick (``fk_fast``, ``jacobian_fast``,
  ``fk_jacobian_fast``, ``ik_fast``, ``jacobian_transpose_times``): plain
  floats in, tuples out, nothing allocated beyond the result, no input
  validation except where it is free (``ik_fast`` rejects NaN through its
  reach test).
- Public array functions (``fk``, ``fk_transform``, ``jacobian``, ``ik``,
  ``det_jacobian``, ``manipulability``, ``singularity_distance``,
  ``within_limits``, ``clamp_joints``, ``tip_velocity``): accept a list,
  tuple or array of shape (3,) — answered through the scalar formulas — or
  (N, 3), answered with vectorised numpy over cache-sized chunks of rows
  (no Python loop over samples).
  Non-finite input raises ``ValueError`` naming NaN or inf; unreachable
  targets raise ``hapticbridge.UnreachableError`` (a ``ValueError``).

Vendor (OpenHaptics) frame and unit conversions live in ``frames`` and are
re-exported here.
"""
from __future__ import annotations

from math import atan2, cos, hypot, isfinite, pi, sin, sqrt
from typing import Optional, Sequence, Union

import numpy as np

from .errors import UnreachableError
from .frames import (VENDOR_TO_BASE_ROTATION, base_to_vendor_position_mm,
                     base_to_vendor_position_mm_fast, model_joints_to_vendor,
                     model_torque_to_vendor_mNm, vendor_joints_to_model,
                     vendor_position_mm_to_base, vendor_position_mm_to_base_fast,
                     vendor_torque_mNm_to_model, vendor_transform_to_base,
                     vendor_force_to_base, base_force_to_vendor,
                     vendor_velocity_mm_s_to_base, base_velocity_to_vendor_mm_s)
from .model import OMNI, TOUCH, DeviceModel

__all__ = [
    "OMNI", "TOUCH", "DeviceModel",
    # scalar fast paths
    "fk_fast", "jacobian_fast", "fk_jacobian_fast", "ik_fast", "jacobian_transpose_times",
    # array API
    "fk", "fk_transform", "jacobian", "det_jacobian", "manipulability", "ik",
    "singularity_distance", "within_limits", "clamp_joints", "tip_velocity",
    "BRANCHES", "REACH_TOLERANCE", "AXIS_EPSILON",
    # vendor frame (from .frames)
    "VENDOR_TO_BASE_ROTATION", "vendor_joints_to_model", "model_joints_to_vendor",
    "model_torque_to_vendor_mNm", "vendor_torque_mNm_to_model",
    "vendor_position_mm_to_base", "base_to_vendor_position_mm",
    "vendor_position_mm_to_base_fast", "base_to_vendor_position_mm_fast",
    "vendor_transform_to_base", "vendor_force_to_base", "base_force_to_vendor",
    "vendor_velocity_mm_s_to_base", "base_velocity_to_vendor_mm_s",
    # the stylus pose (from .stylus)
    "stylus_pose",
]

ArrayLike = Union[Sequence[float], Sequence[Sequence[float]], np.ndarray]

#: IK branches: elbow_up is the device's own posture (cos(θ3 − θ2) > 0)
BRANCHES = ("elbow_up", "elbow_down")
#: a target this close (m) outside the reachable shell counts as on its boundary
REACH_TOLERANCE = 1e-12
#: a target this close (m) to the waist axis has no defined θ1 (q_hint or 0 is used)
AXIS_EPSILON = 1e-12


# --------------------------------------------------------------------------
# scalar fast paths (servo tick): plain floats, no validation
# --------------------------------------------------------------------------

def fk_fast(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple[float, float, float]:
    """Tip (gimbal centre) position (m, base frame) from joint angles (rad); plain floats."""
    l3 = model.l3
    r = model.l2 * cos(q2) + l3 * sin(q3)
    return (cos(q1) * r, sin(q1) * r, model.l1 + model.l2 * sin(q2) - l3 * cos(q3))


def jacobian_fast(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple:
    """∂(x, y, z)/∂(θ1, θ2, θ3) as a row-major 9-tuple (m/rad); plain floats."""
    l2, l3 = model.l2, model.l3
    s1, c1 = sin(q1), cos(q1)
    l2s2, l2c2 = l2 * sin(q2), l2 * cos(q2)
    l3s3, l3c3 = l3 * sin(q3), l3 * cos(q3)
    r = l2c2 + l3s3
    return (-r * s1, -c1 * l2s2, c1 * l3c3,
            r * c1, -s1 * l2s2, s1 * l3c3,
            0.0, l2c2, l3s3)


def fk_jacobian_fast(q1: float, q2: float, q3: float, model: DeviceModel = OMNI) -> tuple:
    """(x, y, z, J00, J01, …, J22): position (m) and row-major Jacobian (m/rad) in one pass."""
    l2, l3 = model.l2, model.l3
    s1, c1 = sin(q1), cos(q1)
    l2s2, l2c2 = l2 * sin(q2), l2 * cos(q2)
    l3s3, l3c3 = l3 * sin(q3), l3 * cos(q3)
    r = l2c2 + l3s3
    return (c1 * r, s1 * r, model.l1 + l2s2 - l3c3,
            -r * s1, -c1 * l2s2, c1 * l3c3,
            r * c1, -s1 * l2s2, s1 * l3c3,
            0.0, l2c2, l3s3)


def jacobian_transpose_times(J9: Sequence[float], fx: float, fy: float, fz: float) -> tuple[float, float, float]:
    """Joint torques τ = Jᵀ·F (N·m) from a row-major 9-tuple J (m/rad) and a tip force (N).

    ``J9`` is what ``jacobian_fast`` returns (or ``fk_jacobian_fast(...)[3:]``).
    """
    return (J9[0] * fx + J9[3] * fy + J9[6] * fz,
            J9[1] * fx + J9[4] * fy + J9[7] * fz,
            J9[2] * fx + J9[5] * fy + J9[8] * fz)


def _describe_bad(values) -> str:
    kinds = []
    for v in values:
        if v != v:
            kinds.append("NaN")
        elif not isfinite(v):
            kinds.append("inf")
    return " and ".join(sorted(set(kinds))) or "non-finite values"


def _unreachable_message(x: float, y: float, z: float, R: float, model: DeviceModel) -> str:
    lo, hi = model.reach_min, model.reach_max
    where = (f"{R - hi:.6g} m beyond the outer limit" if R > hi
             else f"{lo - R:.6g} m inside the inner limit")
    return (f"target ({x:.6g}, {y:.6g}, {z:.6g}) m is unreachable for {model.name}: "
            f"it is {R:.6g} m from the shoulder (0, 0, {model.l1:.6g}) m, {where}; "
            f"reachable distances from the shoulder are {lo:.6g} to {hi:.6g} m "
            f"(pass clamp=True to project onto the reachable set)")


def ik_fast(x: float, y: float, z: float, model: DeviceModel = OMNI,
            q_hint: Optional[Sequence[float]] = None, branch: str = "elbow_up",
            clamp: bool = False) -> tuple[float, float, float]:
    """Joint angles (rad) putting the tip at (x, y, z) (m, base frame); plain floats.

    Geometric solution with atan2 throughout. ``branch`` "elbow_up" (the
    device's posture, cos(θ3 − θ2) > 0) or "elbow_down". θ1 stays within
    90° of ``q_hint[0]`` (default: the waist range's centre), reaching back
    with a negative horizontal reach for targets behind the waist axis. On
    the waist axis (x = y = 0) θ1 is undefined: ``q_hint[0]`` is used when
    given, else 0.
    Outside the reachable shell (distance from the shoulder (0, 0, l1) not
    within [reach_min, reach_max]) raises ``UnreachableError`` saying where
    the point is, or with ``clamp=True`` solves for the nearest reachable
    point instead. NaN/inf raise ``ValueError``. Joint limits are not
    applied: check with ``within_limits``.
    """
    l1 = model.l1
    l2 = model.l2
    l3 = model.l3
    dz = z - l1
    r = hypot(x, y)
    R = hypot(r, dz)
    hi = l2 + l3
    if not (R <= hi + REACH_TOLERANCE and R >= abs(l2 - l3) - REACH_TOLERANCE):
        # also reached by NaN (every comparison is False)
        if not (isfinite(x) and isfinite(y) and isfinite(z)):
            raise ValueError(f"ik target must be finite, got ({x}, {y}, {z}): contains "
                             f"{_describe_bad((x, y, z))}")
        if not clamp:
            raise UnreachableError(_unreachable_message(x, y, z, R, model))
        lo = abs(l2 - l3)
        target = hi if R > hi else lo
        if R > 0.0:
            x, y, dz = x / R * target, y / R * target, dz / R * target
        else:  # at the shoulder with reach_min > 0: every direction is as near; go forward
            x, y, dz = target, 0.0, 0.0
        r = hypot(x, y)
        R = target
        z = dz + l1
    if branch == "elbow_up":
        sign = 1.0
    elif branch == "elbow_down":
        sign = -1.0
    else:
        raise ValueError(f"unknown IK branch {branch!r}; expected one of {BRANCHES}")
    if r < AXIS_EPSILON:
        q1 = float(q_hint[0]) if q_hint is not None else 0.0
    else:
        # face the point, or turn the base 180° and reach back (signed r), whichever
        # keeps θ1 within 90° of the hint (default: the waist range's centre)
        ref = float(q_hint[0]) if q_hint is not None else 0.5 * (model.waist_range[0] + model.waist_range[1])
        if (x >= 0.0) if ref == 0.0 else (x * cos(ref) + y * sin(ref) >= 0.0):
            q1 = atan2(y, x)
        else:
            q1 = atan2(-y, -x)
            r = -r
    if R > AXIS_EPSILON:   # as the batch path: within 1e-12 m of the shoulder the arm is folded
        # the shoulder's angle β in the triangle (l2, l3, R), by atan2: 2·l2·R·cos β and,
        # from Heron's product, 2·l2·R·sin β (no acos: no domain error, no precision lost near β = 0)
        h = (R + l2 + l3) * (R + l2 - l3) * (l2 + l3 - R) * (R - l2 + l3)
        q2 = atan2(dz, r) + sign * atan2(sqrt(h) if h > 0.0 else 0.0, l2 * l2 - l3 * l3 + R * R)
    else:  # l2 == l3 and the tip at (within 1e-12 m of) the shoulder (folded): θ2 free, keep the hint
        q2 = float(q_hint[1]) if q_hint is not None else pi / 2.0
    q3 = atan2(r - l2 * cos(q2), l1 + l2 * sin(q2) - z)
    return (q1, q2, q3)


# --------------------------------------------------------------------------
# input handling for the array API
# --------------------------------------------------------------------------

def _scalar3(v) -> Optional[tuple[float, float, float]]:
    """Three floats when ``v`` is one 3-vector (list, tuple, (3,) array), else None."""
    if isinstance(v, np.ndarray):
        if v.shape != (3,):
            return None
        a, b, c = v.tolist()
    elif isinstance(v, (tuple, list)) and len(v) == 3:
        if any(isinstance(e, (str, bytes)) for e in v):
            raise ValueError(f"expected three numbers, got {v!r}")
        try:
            a, b, c = float(v[0]), float(v[1]), float(v[2])
        except TypeError:  # a sequence of three rows: the batch path
            return None
    else:
        return None
    try:
        a, b, c = float(a), float(b), float(c)
    except (TypeError, ValueError):
        raise ValueError(f"expected three numbers, got {v!r}") from None
    return a, b, c


def _check_finite3(v: tuple[float, float, float], name: str) -> None:
    if not (isfinite(v[0]) and isfinite(v[1]) and isfinite(v[2])):
        raise ValueError(f"{name} must be finite, got {v}: contains {_describe_bad(v)}")


# --------------------------------------------------------------------------
# batch machinery: cache-sized chunks, sin/cos through the half-angle tangent
# --------------------------------------------------------------------------

#: rows per chunk in the batch kernels (scratch arrays stay in the CPU cache)
_CHUNK = 4096


def _sincos(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin q, cos q) written into the buffers ``a``, ``b`` (same shape as q); returns views.

    With t = tan(q/2): sin q = 2t/(1+t²), cos q = 2/(1+t²) − 1. numpy's
    vectorised tan is several times faster than its sin and cos on float64;
    the result differs from them by at most a few 1e-16 (absolute).
    """
    np.multiply(q, 0.5, out=b)
    np.tan(b, out=b)            # b = t
    np.multiply(b, b, out=a)
    a += 1.0
    np.divide(2.0, a, out=a)    # a = 2/(1+t²)
    b *= a                      # b = sin q
    a -= 1.0                    # a = cos q
    return b, a


def _trig_chunks(a: np.ndarray):
    """Yield (i, j, s, c) for consecutive row chunks of the (N, 3) angles ``a``:
    s, c are (3, m) arrays of the sines and cosines of rows i..j (reused buffers)."""
    n = a.shape[0]
    B = max(1, min(n, _CHUNK))
    qt = np.empty((3, B))
    sa = np.empty((3, B))
    sb = np.empty((3, B))
    for i in range(0, n, B):
        j = min(n, i + B)
        m = j - i
        q = qt[:, :m]
        q[...] = a[i:j].T
        s, c = _sincos(q, sa[:, :m], sb[:, :m])
        yield i, j, s, c


def _as_batch(v, name: str) -> np.ndarray:
    """A finite float (N, 3) array from ``v``; clear ValueError otherwise."""
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers of shape (3,) or (N, 3), got {type(v).__name__}") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (N, 3), got shape {a.shape}")
    if isfinite(float(np.add.reduce(a, axis=None))):  # NaN/inf propagate: a cheap first test
        return a
    finite = np.isfinite(a)
    if not finite.all():
        bad_rows = np.flatnonzero(~finite.all(axis=1))
        row = int(bad_rows[0])
        kinds = "NaN" if np.isnan(a).any() else "inf"
        if kinds == "NaN" and np.isinf(a).any():
            kinds = "NaN and inf"
        raise ValueError(f"{name} contains {kinds} in {bad_rows.size} of {a.shape[0]} rows "
                         f"(first: row {row} = {a[row].tolist()})")
    return a  # finite values whose sum overflowed


def _single(v, name: str) -> Optional[tuple[float, float, float]]:
    s = _scalar3(v)
    if s is not None:
        _check_finite3(s, name)
    return s


# --------------------------------------------------------------------------
# array API
# --------------------------------------------------------------------------

def fk(q: ArrayLike, model: DeviceModel = OMNI) -> np.ndarray:
    """Tip position (m, base frame) for joint angles q (rad): (3,) → (3,), (N, 3) → (N, 3)."""
    s = _single(q, "q")
    if s is not None:
        return np.array(fk_fast(s[0], s[1], s[2], model))
    a = _as_batch(q, "q")
    l1, l2, l3 = model.l1, model.l2, model.l3
    out = np.empty_like(a)
    w = np.empty(min(len(a), _CHUNK))
    for i, j, S, C in _trig_chunks(a):
        o = out[i:j]
        r = np.multiply(C[1], l2, out=w[:j - i])
        S[2] *= l3
        r += S[2]  # r = l2·c2 + l3·s3
        np.multiply(C[0], r, out=o[:, 0])
        np.multiply(S[0], r, out=o[:, 1])
        np.multiply(S[1], l2, out=r)
        C[2] *= l3
        r -= C[2]
        r += l1
        o[:, 2] = r
    return out


def fk_transform(q: ArrayLike, model: DeviceModel = OMNI) -> np.ndarray:
    """Homogeneous transform of DH frame 3 in the base frame: (3,) → (4, 4), (N, 3) → (N, 4, 4).

    Rotation [[c1·s3, c1·c3, s1], [s1·s3, s1·c3, −c1], [−c3, s3, 0]] (x3 along
    the forearm, z3 along the elbow axis); translation = fk(q) in metres.
    """
    s = _single(q, "q")
    if s is not None:
        q1, q2, q3 = s
        s1, c1, s3, c3 = sin(q1), cos(q1), sin(q3), cos(q3)
        r = model.l2 * cos(q2) + model.l3 * s3
        return np.array(((c1 * s3, c1 * c3, s1, c1 * r),
                         (s1 * s3, s1 * c3, -c1, s1 * r),
                         (-c3, s3, 0.0, model.l1 + model.l2 * sin(q2) - model.l3 * c3),
                         (0.0, 0.0, 0.0, 1.0)))
    a = _as_batch(q, "q")
    T = np.zeros((a.shape[0], 4, 4))
    for i, j, S, C in _trig_chunks(a):
        t = T[i:j]
        s1, s2, s3 = S
        c1, c2, c3 = C
        r = model.l2 * c2 + model.l3 * s3
        np.multiply(c1, s3, out=t[:, 0, 0])
        np.multiply(c1, c3, out=t[:, 0, 1])
        t[:, 0, 2] = s1
        np.multiply(c1, r, out=t[:, 0, 3])
        np.multiply(s1, s3, out=t[:, 1, 0])
        np.multiply(s1, c3, out=t[:, 1, 1])
        np.negative(c1, out=t[:, 1, 2])
        np.multiply(s1, r, out=t[:, 1, 3])
        np.negative(c3, out=t[:, 2, 0])
        t[:, 2, 1] = s3
        t[:, 2, 3] = model.l1 + model.l2 * s2 - model.l3 * c3
    T[:, 3, 3] = 1.0
    return T


def jacobian(q: ArrayLike, model: DeviceModel = OMNI) -> np.ndarray:
    """Analytic Jacobian ∂p/∂q (m/rad): (3,) → (3, 3), (N, 3) → (N, 3, 3)."""
    s = _single(q, "q")
    if s is not None:
        return np.array(jacobian_fast(s[0], s[1], s[2], model)).reshape(3, 3)
    a = _as_batch(q, "q")
    l2, l3 = model.l2, model.l3
    n = a.shape[0]
    J = np.empty((n, 3, 3))
    flat = J.reshape(n, 9)
    blk = np.empty((9, max(1, min(n, _CHUNK))))  # one chunk's J, row-major entries as rows
    blk[6] = 0.0
    for i, j, S, C in _trig_chunks(a):
        b = blk[:, :j - i]
        s1, s2, s3 = S
        c1, c2, c3 = C
        s2 *= l2  # l2·s2, in place in the chunk buffers
        s3 *= l3
        c2 *= l2
        c3 *= l3
        r = np.add(c2, s3, out=b[3])        # r = l2·c2 + l3·s3
        ns1 = np.negative(s1, out=b[4])     # −s1
        np.multiply(r, ns1, out=b[0])       # −r·s1
        np.multiply(c1, s2, out=b[1])
        np.negative(b[1], out=b[1])         # −c1·l2·s2
        np.multiply(c1, c3, out=b[2])       # c1·l3·c3
        np.multiply(s2, ns1, out=b[4])      # −s1·l2·s2
        np.multiply(r, c1, out=b[3])        # r·c1
        np.multiply(s1, c3, out=b[5])       # s1·l3·c3
        b[7] = c2
        b[8] = s3
        flat[i:j] = b.T
    return J


def det_jacobian(q: ArrayLike, model: DeviceModel = OMNI) -> Union[float, np.ndarray]:
    """det J = l2·l3·r·cos(θ3 − θ2) (m³/rad³), r = l2·cos θ2 + l3·sin θ3; float or (N,)."""
    l2, l3 = model.l2, model.l3
    s = _single(q, "q")
    if s is not None:
        _, q2, q3 = s
        return l2 * l3 * (l2 * cos(q2) + l3 * sin(q3)) * cos(q3 - q2)
    a = _as_batch(q, "q")
    out = np.empty(a.shape[0])
    for i, j, S, C in _trig_chunks(a):
        _, s2, s3 = S
        _, c2, c3 = C
        # cos(θ3 − θ2) = c3·c2 + s3·s2
        out[i:j] = (l2 * l3) * (l2 * c2 + l3 * s3) * (c3 * c2 + s3 * s2)
    return out


def manipulability(q: ArrayLike, model: DeviceModel = OMNI) -> Union[float, np.ndarray]:
    """Yoshikawa's manipulability sqrt(det(J·Jᵀ)) = |det J| (m³/rad³); 0 at a singularity."""
    d = det_jacobian(q, model)
    return abs(d) if isinstance(d, float) else np.abs(d)


def singularity_distance(q: ArrayLike, model: DeviceModel = OMNI) -> Union[float, np.ndarray]:
    """Distance (m) of the tip from the nearest singular set; float or (N,).

    The singular sets are the waist axis (r = 0, θ1 undefined), the outer
    sphere of radius l2 + l3 about the shoulder (stretched arm) and the inner
    sphere of radius |l2 − l3| (folded arm). The result is
    min(|r|, (l2 + l3) − ρ, ρ − |l2 − l3|) with ρ the shoulder-to-tip distance,
    ρ² = l2² + l3² + 2·l2·l3·sin(θ3 − θ2): a Euclidean distance to each set.
    """
    l2, l3 = model.l2, model.l3
    s = _single(q, "q")
    if s is not None:
        _, q2, q3 = s
        r = abs(l2 * cos(q2) + l3 * sin(q3))
        rho = sqrt(max(0.0, l2 * l2 + l3 * l3 + 2.0 * l2 * l3 * sin(q3 - q2)))
        return min(r, (l2 + l3) - rho, rho - abs(l2 - l3))
    a = _as_batch(q, "q")
    out = np.empty(a.shape[0])
    for i, j, S, C in _trig_chunks(a):
        _, s2, s3 = S
        _, c2, c3 = C
        r = np.abs(l2 * c2 + l3 * s3)
        # sin(θ3 − θ2) = s3·c2 − c3·s2
        rho = np.sqrt(np.maximum(0.0, l2 * l2 + l3 * l3 + 2.0 * l2 * l3 * (s3 * c2 - c3 * s2)))
        out[i:j] = np.minimum(r, np.minimum((l2 + l3) - rho, rho - abs(l2 - l3)))
    return out


def tip_velocity(q: ArrayLike, qd: ArrayLike, model: DeviceModel = OMNI) -> np.ndarray:
    """Tip velocity v = J(q)·q̇ (m/s) for joint rates q̇ (rad/s): (3,) → (3,), (N, 3) → (N, 3)."""
    s = _single(q, "q")
    if s is not None:
        d = _single(qd, "qd")
        if d is None:
            raise ValueError(f"qd must have shape (3,) like q, got {np.shape(qd)}")
        J = jacobian_fast(s[0], s[1], s[2], model)
        return np.array((J[0] * d[0] + J[1] * d[1] + J[2] * d[2],
                         J[3] * d[0] + J[4] * d[1] + J[5] * d[2],
                         J[6] * d[0] + J[7] * d[1] + J[8] * d[2]))
    a = _as_batch(q, "q")
    da = _as_batch(qd, "qd")
    if da.shape != a.shape:
        raise ValueError(f"qd must have the shape of q {a.shape}, got {da.shape}")
    l2, l3 = model.l2, model.l3
    out = np.empty_like(a)
    for i, j, S, C in _trig_chunks(a):
        s1, s2, s3 = S
        c1, c2, c3 = C
        d1, d2, d3 = da[i:j, 0], da[i:j, 1], da[i:j, 2]
        w = (l2 * c2 + l3 * s3) * d1          # r·θ̇1: tangential speed
        u = l3 * c3 * d3 - l2 * s2 * d2       # ṙ: radial speed in the arm's plane
        out[i:j, 0] = c1 * u - s1 * w
        out[i:j, 1] = s1 * u + c1 * w
        out[i:j, 2] = l2 * c2 * d2 + l3 * s3 * d3
    return out


def _ranges(model: DeviceModel):
    return model.waist_range, model.shoulder_range, model.elbow_rel_range


def within_limits(q: ArrayLike, model: DeviceModel = OMNI, tol: float = 0.0) -> Union[bool, np.ndarray]:
    """Whether joint angles lie in the device's mechanical ranges (± ``tol`` rad).

    The check is θ1 ∈ waist_range, θ2 ∈ shoulder_range and the RELATIVE
    elbow θ3 − θ2 ∈ elbow_rel_range (the parallelogram limits the angle
    between the links, not the absolute θ3). bool for (3,), (N,) bool array
    for (N, 3).
    """
    (w0, w1), (s0, s1), (e0, e1) = _ranges(model)
    s = _single(q, "q")
    if s is not None:
        q1, q2, q3 = s
        rel = q3 - q2
        return (w0 - tol <= q1 <= w1 + tol and s0 - tol <= q2 <= s1 + tol
                and e0 - tol <= rel <= e1 + tol)
    a = _as_batch(q, "q")
    rel = a[:, 2] - a[:, 1]
    return ((a[:, 0] >= w0 - tol) & (a[:, 0] <= w1 + tol)
            & (a[:, 1] >= s0 - tol) & (a[:, 1] <= s1 + tol)
            & (rel >= e0 - tol) & (rel <= e1 + tol))


def clamp_joints(q: ArrayLike, model: DeviceModel = OMNI) -> np.ndarray:
    """The nearest angles inside the limits, joint by joint: (3,) → (3,), (N, 3) → (N, 3).

    θ1 and θ2 are clipped to their ranges; then θ3 is clipped so that the
    relative elbow θ3 − θ2 (with the clipped θ2) lies in elbow_rel_range.
    """
    (w0, w1), (s0, s1), (e0, e1) = _ranges(model)
    s = _single(q, "q")
    a = np.array([s]) if s is not None else _as_batch(q, "q")
    out = np.empty_like(a)
    out[:, 0] = np.clip(a[:, 0], w0, w1)
    out[:, 1] = np.clip(a[:, 1], s0, s1)
    out[:, 2] = out[:, 1] + np.clip(a[:, 2] - out[:, 1], e0, e1)
    return out[0] if s is not None else out


def ik(p: ArrayLike, model: DeviceModel = OMNI, branch: str = "elbow_up", *,
       clamp: bool = False, q_hint: Optional[ArrayLike] = None, limits: bool = False) -> np.ndarray:
    """Joint angles (rad) placing the tip at p (m, base frame): (3,) → (3,), (N, 3) → (N, 3).

    Geometric, atan2 everywhere. ``branch``: "elbow_up" (default, the
    device's own posture) or "elbow_down". A target outside the reachable
    shell (distance from the shoulder (0, 0, l1) outside [|l2 − l3|, l2 + l3])
    raises ``UnreachableError`` stating the distance and the limits; with
    ``clamp=True`` it is projected radially onto the shell instead (the
    nearest reachable point). θ1 is chosen within 90° of ``q_hint[0]``
    (default: the centre of the waist range): a target behind the waist
    axis is reached with the base facing forward and a negative horizontal
    reach r. On the waist axis θ1 is undefined: it is taken from ``q_hint``
    (previous angles, (3,) or (N, 3)) when given, else 0.
    Joint limits are not applied unless ``limits=True``: then a solution
    outside them (``within_limits``) raises ``UnreachableError`` naming the
    joint and its range; see also ``clamp_joints``.
    """
    if branch not in BRANCHES:
        raise ValueError(f"unknown IK branch {branch!r}; expected one of {BRANCHES}")
    s = _single(p, "p")
    if s is not None:
        hint = None
        if q_hint is not None:
            hint = _single(q_hint, "q_hint")
            if hint is None:
                raise ValueError(f"q_hint must have shape (3,) for a single target, got {np.shape(q_hint)}")
        q = np.array(ik_fast(s[0], s[1], s[2], model, hint, branch, clamp))
        if limits:
            _require_limits(q[None, :], model)
        return q
    a = _as_batch(p, "p")
    n = a.shape[0]
    hints: Optional[np.ndarray] = None
    if q_hint is not None:
        hints = np.asarray(q_hint, dtype=float)
        if hints.shape == (3,):
            hints = np.broadcast_to(hints, (n, 3))
        hints = _as_batch(hints, "q_hint")
        if hints.shape != (n, 3):
            raise ValueError(f"q_hint must have shape (3,) or ({n}, 3), got {hints.shape}")
    sign = 1.0 if branch == "elbow_up" else -1.0
    out = np.empty((n, 3))
    for i in range(0, n, _CHUNK):
        j = min(n, i + _CHUNK)
        _ik_block(a, i, j, None if hints is None else hints[i:j], model, sign, clamp, out[i:j])
    if limits:
        _require_limits(out, model)
    return out


def _require_limits(q: np.ndarray, model: DeviceModel) -> None:
    """UnreachableError for the first row of IK solutions outside the joint limits."""
    ok = within_limits(q, model)
    if np.all(ok):
        return
    bad = np.flatnonzero(~np.asarray(ok, dtype=bool))
    k = int(bad[0])
    q1, q2, q3 = (float(v) for v in q[k])
    names = (("θ1 (waist)", q1, model.waist_range), ("θ2 (shoulder)", q2, model.shoulder_range),
             ("θ3 − θ2 (relative elbow)", q3 - q2, model.elbow_rel_range))
    why = "; ".join(f"{n} = {v:.4f} rad outside [{lo:.4f}, {hi:.4f}]"
                    for n, v, (lo, hi) in names if not lo <= v <= hi)
    where = f"{bad.size} of {q.shape[0]} targets; first, row {k}: " if q.shape[0] > 1 else ""
    raise UnreachableError(f"{where}the target is within reach but the solution violates the "
                           f"{model.name} joint limits: {why}")


def _ik_block(a: np.ndarray, i: int, j: int, hint: Optional[np.ndarray], model: DeviceModel,
              sign: float, clamp: bool, out: np.ndarray) -> None:
    """Vectorised IK of rows i..j of the targets ``a`` into ``out`` (see ``ik``)."""
    l1, l2, l3 = model.l1, model.l2, model.l3
    lo, hi = abs(l2 - l3), l2 + l3
    x = a[i:j, 0]
    y = a[i:j, 1]
    dz = a[i:j, 2] - l1
    r2 = x * x
    r2 += y * y
    r = np.sqrt(r2)
    R2 = r2
    R2 += dz * dz
    R = np.sqrt(R2)
    bad = (R > hi + REACH_TOLERANCE) | (R < lo - REACH_TOLERANCE)
    if bad.any():
        idx = np.flatnonzero(bad)
        if not clamp:
            allR = np.sqrt(a[:, 0] ** 2 + a[:, 1] ** 2 + (a[:, 2] - l1) ** 2)
            nbad = int(np.count_nonzero((allR > hi + REACH_TOLERANCE) | (allR < lo - REACH_TOLERANCE)))
            k = int(idx[0])
            raise UnreachableError(f"{nbad} of {a.shape[0]} targets are unreachable; first, row {i + k}: "
                                   + _unreachable_message(float(x[k]), float(y[k]), float(a[i + k, 2]),
                                                          float(R[k]), model))
        Rb = R[idx]
        target = np.where(Rb > hi, hi, lo)
        scale = target / np.where(Rb > 0.0, Rb, 1.0)
        x, y = x.copy(), y.copy()
        x[idx] *= scale
        y[idx] *= scale
        dz[idx] *= scale
        x[idx[Rb == 0.0]] = lo  # at the shoulder every direction is as near: go forward
        r = np.sqrt(x * x + y * y)
        R[idx] = target
    # θ1: face the point, or turn the base 180° and reach back (signed r)
    if hint is None:
        ref = 0.5 * (model.waist_range[0] + model.waist_range[1])
        facing = (x * cos(ref) + y * sin(ref)) >= 0.0
    else:
        facing = (x * np.cos(hint[:, 0]) + y * np.sin(hint[:, 0])) >= 0.0
    sgn = np.where(facing, 1.0, -1.0)
    q1 = out[:, 0]
    np.arctan2(sgn * y, sgn * x, out=q1)
    on_axis = r < AXIS_EPSILON
    r *= sgn
    if on_axis.any():
        q1[on_axis] = hint[on_axis, 0] if hint is not None else 0.0
    # θ2 = atan2(dz, r) ± β, β the shoulder's angle in the triangle (l2, l3, R):
    # 2·l2·R·cos β = l2² − l3² + R², 2·l2·R·sin β = sqrt(Heron's product); then
    # cos θ2 and sin θ2 by the angle-sum formulas (no further trigonometry)
    positive = R > AXIS_EPSILON   # below a picometre the triangle is numerically folded (R² underflows)
    Rs = np.where(positive, R, 1.0)
    num = R * R
    num += l2 * l2 - l3 * l3
    heron = (R + (l2 + l3)) * (R + (l2 - l3)) * ((l2 + l3) - R) * (R - (l2 - l3))
    np.maximum(heron, 0.0, out=heron)
    np.sqrt(heron, out=heron)
    q2 = out[:, 1]
    np.arctan2(dz, r, out=q2)
    q2 += sign * np.arctan2(heron, num)
    heron *= sign
    inv = 1.0 / (2.0 * Rs * Rs)  # (l2/R)·(1/(2·l2·R))
    l2c2 = (r * num - dz * heron) * inv
    l2s2 = (dz * num + r * heron) * inv
    folded = ~positive  # l2 == l3 and the tip at (within 1e-12 m of) the shoulder: θ2 free, keep the hint
    if folded.any():
        q2f = hint[folded, 1] if hint is not None else pi / 2.0
        q2[folded] = q2f
        l2c2[folded] = l2 * np.cos(q2f)
        l2s2[folded] = l2 * np.sin(q2f)
    r -= l2c2
    l2s2 -= dz
    np.arctan2(r, l2s2, out=out[:, 2])


from .stylus import stylus_pose  # noqa: E402  (re-exported last: stylus.py imports no kinematics)
