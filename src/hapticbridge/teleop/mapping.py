"""Workspace mapping (scale, rotation, offset) and the clutch.

Leader → follower, both in metres in their own base frames::

    p_f = scale · R · p_l + offset        v_f = scale · R · v_l
    F_l = force_scale · Rᵀ · F_f          (forces back, N)

The clutch: while engaged the follower tracks the mapped leader; when it
opens (the stylus button released, by default) the follower holds and the
leader moves freely; when it closes again the offset is re-anchored so that
the present leader position maps onto the follower's held target: no jump.
"""
from __future__ import annotations

from math import cos, isfinite, sin
from typing import Optional, Sequence

__all__ = ["WorkspaceMapping", "Clutch", "rotation_from_rpy"]


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> tuple:
    """Row-major 3×3 rotation R = Rz(yaw)·Ry(pitch)·Rx(roll) (rad)."""
    cr, sr, cp, sp, cy, sy = cos(roll), sin(roll), cos(pitch), sin(pitch), cos(yaw), sin(yaw)
    return (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
            sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
            -sp, cp * sr, cp * cr)


def _finite(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if not isfinite(v):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return v


def _vec3(v, name: str) -> tuple:
    try:
        vals = [float(x) for x in v]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three numbers, got {v!r}") from None
    if len(vals) != 3 or not all(isfinite(x) for x in vals):
        raise ValueError(f"{name} must be three finite numbers, got {v!r}")
    return tuple(vals)


class WorkspaceMapping:
    """Map leader motion into the follower's workspace and forces back.

    ``scale``: position scale (follower m per leader m, > 0); ``rotation``:
    None, (roll, pitch, yaw) in rad, or a 3×3 rotation matrix (rows);
    ``offset`` (m, follower frame); ``force_scale``: leader N per follower N (≥ 0).
    """

    def __init__(self, scale: float = 1.0, rotation=None, offset: Sequence[float] = (0.0, 0.0, 0.0),
                 force_scale: float = 1.0) -> None:
        self.scale = _finite(scale, "scale")
        if self.scale <= 0.0:
            raise ValueError(f"scale must be > 0, got {scale!r}")
        self.force_scale = _finite(force_scale, "force_scale")
        if self.force_scale < 0.0:
            raise ValueError(f"force_scale must be >= 0, got {force_scale!r}")
        self.R = self._rotation(rotation)
        self.offset = list(_vec3(offset, "offset"))

    @staticmethod
    def _rotation(rotation) -> tuple:
        if rotation is None:
            return (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
        rows = list(rotation)
        if len(rows) == 3 and all(isinstance(r, (int, float)) for r in rows):
            return rotation_from_rpy(*_vec3(rows, "rotation (roll, pitch, yaw)"))
        try:
            m = [float(x) for r in rows for x in r]
        except (TypeError, ValueError):
            raise ValueError(f"rotation must be (roll, pitch, yaw) or a 3×3 matrix, got {rotation!r}") from None
        if len(m) != 9 or not all(isfinite(x) for x in m):
            raise ValueError(f"rotation must be a finite 3×3 matrix, got {rotation!r}")
        # orthonormal with det +1, to 1e-6
        for i in range(3):
            for j in range(3):
                d = sum(m[3 * i + k] * m[3 * j + k] for k in range(3))
                if abs(d - (1.0 if i == j else 0.0)) > 1e-6:
                    raise ValueError("rotation must be orthonormal (R·Rᵀ = I)")
        det = (m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6])
               + m[2] * (m[3] * m[7] - m[4] * m[6]))
        if det < 0.0:
            raise ValueError("rotation must be proper (det = +1), not a reflection")
        return tuple(m)

    @property
    def power_gain(self) -> float:
        """force_scale / scale: follower power × this = leader-equivalent power."""
        return self.force_scale / self.scale

    def position(self, x: float, y: float, z: float) -> tuple:
        """Leader position (m) → follower target (m)."""
        R, s, o = self.R, self.scale, self.offset
        return (s * (R[0] * x + R[1] * y + R[2] * z) + o[0],
                s * (R[3] * x + R[4] * y + R[5] * z) + o[1],
                s * (R[6] * x + R[7] * y + R[8] * z) + o[2])

    def velocity(self, x: float, y: float, z: float) -> tuple:
        """Leader velocity (m/s) → follower velocity (m/s)."""
        R, s = self.R, self.scale
        return (s * (R[0] * x + R[1] * y + R[2] * z),
                s * (R[3] * x + R[4] * y + R[5] * z),
                s * (R[6] * x + R[7] * y + R[8] * z))

    def force(self, x: float, y: float, z: float) -> tuple:
        """Follower-frame force (N) → leader-frame force (N), scaled by force_scale."""
        R, k = self.R, self.force_scale
        return (k * (R[0] * x + R[3] * y + R[6] * z),
                k * (R[1] * x + R[4] * y + R[7] * z),
                k * (R[2] * x + R[5] * y + R[8] * z))

    def anchor(self, leader: Sequence[float], follower: Sequence[float]) -> None:
        """Set the offset so that ``leader`` (m) maps exactly onto ``follower`` (m)."""
        o = self.offset
        o[0] = o[1] = o[2] = 0.0
        x, y, z = self.position(leader[0], leader[1], leader[2])
        o[0], o[1], o[2] = follower[0] - x, follower[1] - y, follower[2] - z

    def __repr__(self) -> str:
        return (f"WorkspaceMapping(scale={self.scale}, force_scale={self.force_scale}, "
                f"offset={tuple(round(v, 6) for v in self.offset)})")


class Clutch:
    """Engaged while the buttons in ``mask`` are held (``mask=0``: always engaged).

    ``update(buttons)`` returns (engaged, just_engaged) every tick.
    """

    def __init__(self, mask: Optional[int] = 1) -> None:
        m = 0 if mask is None else int(mask)
        if m < 0:
            raise ValueError(f"clutch mask must be a bitmask >= 0, got {mask!r}")
        self.mask = m
        self.engaged = False
        self.engagements = 0

    def update(self, buttons: int, allowed: bool = True) -> tuple:
        """``allowed``: False forces the clutch open (link lost); it re-engages anchored."""
        want = allowed and (self.mask == 0 or (int(buttons) & self.mask) == self.mask)
        edge = want and not self.engaged
        if edge:
            self.engagements += 1
        self.engaged = want
        return want, edge
