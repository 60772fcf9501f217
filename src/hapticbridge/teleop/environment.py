"""A physical environment for a simulated follower: a stiff wall its tip can press.

``Wall(point, normal, stiffness, damping)`` is a half-space: outside it (on
the ``normal`` side of the plane through ``point``) nothing; inside, a
spring-damper pushes the tip back out (N, base frame). ``attach_wall(dev,
wall)`` makes it act on a ``mock://`` device's simulated arm: after each
tick a device tap sets ``sim.external_force`` from the TRUE tip position and
velocity, held over the next tick like every other tip force in the
simulator. The follower's controller does not know the wall is there.
"""
from __future__ import annotations

from math import isfinite, sqrt
from typing import Any, Sequence

__all__ = ["Wall", "attach_wall"]


class Wall:
    """A plane wall: ``point`` (m) on it, ``normal`` pointing out of the wall (free side)."""

    def __init__(self, point: Sequence[float], normal: Sequence[float] = (0.0, 0.0, 1.0),
                 stiffness: float = 2000.0, damping: float = 2.0) -> None:
        px, py, pz = (float(v) for v in point)
        nx, ny, nz = (float(v) for v in normal)
        n = sqrt(nx * nx + ny * ny + nz * nz)
        if not (n > 0.0 and all(isfinite(v) for v in (px, py, pz, n))):
            raise ValueError(f"wall needs a finite point and a non-zero normal, got {point!r}, {normal!r}")
        if not (isfinite(stiffness) and stiffness >= 0.0 and isfinite(damping) and damping >= 0.0):
            raise ValueError("wall stiffness (N/m) and damping (N·s/m) must be finite and >= 0")
        self.point = (px, py, pz)
        self.normal = (nx / n, ny / n, nz / n)
        self.stiffness, self.damping = float(stiffness), float(damping)
        self.force_now = (0.0, 0.0, 0.0)

    def depth(self, p: Sequence[float]) -> float:
        """Penetration (m) of p into the wall; ≤ 0 outside."""
        n, q = self.normal, self.point
        return -((p[0] - q[0]) * n[0] + (p[1] - q[1]) * n[1] + (p[2] - q[2]) * n[2])

    def force(self, p: Sequence[float], v: Sequence[float]) -> tuple:
        """Force (N) the wall puts on a tip at p (m) moving at v (m/s)."""
        d = self.depth(p)
        if d <= 0.0:
            return (0.0, 0.0, 0.0)
        n = self.normal
        vn = v[0] * n[0] + v[1] * n[1] + v[2] * n[2]
        mag = self.stiffness * d - self.damping * vn
        if mag < 0.0:                  # a wall pushes, never pulls
            mag = 0.0
        return (mag * n[0], mag * n[1], mag * n[2])


def attach_wall(dev, wall: Wall):
    """Let ``wall`` act on the simulated arm of ``dev`` (a mock:// device). Returns the tap."""
    sim = getattr(dev, "simulator", None)      # the facade's (None: not a mock:// device)
    if sim is None:
        raise ValueError("attach_wall needs a simulated device (mock://)")

    def tap(_view: Any) -> None:   # a tap: gets the tick's read-only view
        f = wall.force(sim.tip_position(), sim.tip_velocity())
        wall.force_now = f
        sim.external_force = f

    dev.add_tap(tap)
    return tap
