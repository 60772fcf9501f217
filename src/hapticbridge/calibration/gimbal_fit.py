"""Identifying a unit's vendor → model gimbal map from independently measured stylus orientations.

The vendor reports the stylus's gimbal angles (HD_CURRENT_GIMBAL_ANGLES) and,
separately, its orientation (HD_CURRENT_TRANSFORM). ``fit_gimbal_map`` finds
the signs and yaw/pitch offsets (``angle = sign·g + offset``, see
``hapticbridge.frames``) under which the model's gimbal chain
(``hapticbridge.stylus``) reproduces the measured orientations; the result
goes in the unit's calibration file (its ``gimbal`` section).
"""
from __future__ import annotations

from math import pi
from typing import NamedTuple, Optional

import numpy as np

from .._arrays import as_vectors
from ..frames import _wrap
from ..model import OMNI, DeviceModel
from ..quaternion import _check_rotations
from ..stylus import stylus_pose

__all__ = ["GimbalFit", "fit_gimbal_map"]

_TWO_PI = 2.0 * pi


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
    qa, ga = as_vectors(q, "q", 3), as_vectors(gimbal_vendor, "gimbal_vendor", 3)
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
