"""Unit quaternions and rotation matrices: conversions, algebra, checks.

Conventions (used everywhere in hapticbridge): quaternions are ``(x, y, z, w)``,
**w last**, unit norm; conversions from a matrix return the canonical form
``w ≥ 0`` (q and −q are the same rotation). Rotation matrices are proper
(orthonormal, det +1), given as (3, 3) arrays or, on the hot path, as
row-major 9-tuples.

Two layers, as in ``kinematics``: a scalar fast path
(``quat_from_rotation_fast``: plain floats in, a tuple out, no validation) for
the servo tick, and validating array functions taking (4,) or (N, 4)
quaternions and (3, 3) or (N, 3, 3) matrices.
"""
from __future__ import annotations

from math import sqrt
from typing import Optional, Union

import numpy as np

from ._arrays import as_vectors

__all__ = ["QUATERNION_ORDER", "ROTATION_TOLERANCE", "quat_from_rotation_fast",
           "quat_from_matrix", "matrix_from_quat", "quat_multiply", "quat_conjugate",
           "quat_angle", "quat_make_continuous"]

#: the component order of every quaternion in hapticbridge (w last)
QUATERNION_ORDER = "xyzw"
#: how far from orthonormal (max |RᵀR − I|) or from det +1 a matrix may be and still count as a rotation
ROTATION_TOLERANCE = 1e-6
#: rows per chunk of the batch conversion (temporaries stay in the CPU cache)
_CHUNK = 8192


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
        _quat_from_rows(f[:, 0], f[:, 1], f[:, 2], f[:, 3], f[:, 4], f[:, 5], f[:, 6], f[:, 7], f[:, 8],
                        out=out[i:i + _CHUNK])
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
    a = as_vectors(quat, "quaternion", 4)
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


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product a ⊗ b of quaternions (x, y, z, w): the rotation b, then a (R_a · R_b).

    (4,) or (N, 4) each, broadcast; not renormalised.
    """
    qa, qb = as_vectors(a, "a", 4), as_vectors(b, "b", 4)
    ax, ay, az, aw = np.moveaxis(qa, -1, 0)
    bx, by, bz, bw = np.moveaxis(qb, -1, 0)
    return np.stack((aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz), axis=-1)


def quat_conjugate(q) -> np.ndarray:
    """(−x, −y, −z, w): the inverse rotation of a unit quaternion; (4,) or (N, 4)."""
    out = as_vectors(q, "q", 4).copy()
    out[..., :3] *= -1.0
    return out


def quat_angle(a, b) -> Union[float, np.ndarray]:
    """Angle (rad, 0..π) of the rotation between orientations a and b (x, y, z, w); (4,) or (N, 4)."""
    qa, qb = as_vectors(a, "a", 4), as_vectors(b, "b", 4)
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
    q = as_vectors(quats, "quats", 4)
    if q.ndim != 2:
        raise ValueError(f"quats must have shape (N, 4), got shape {q.shape}")
    if len(q) < 2:
        return q.copy()
    flips = np.concatenate(([False], np.sum(q[1:] * q[:-1], axis=1) < 0.0))
    sign = np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)
    return q * sign[:, None]
