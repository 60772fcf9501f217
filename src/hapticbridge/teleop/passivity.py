"""Time-domain passivity (TDPA) in the time-delay power network form.

The network between the two devices has two ports. Power INTO the network
is positive; each port sums its own input and output energy separately
(monotone sums), sends its cumulative input energy to the other side, and
dissipates whenever the energy it puts out would exceed what the other side
has reported putting in. Delay, jitter and loss only delay the comparison:
the network stays passive (Ryu, Artigas, Preusche 2010).

Position-force architecture (leader.py, follower.py):

- leader port, impedance causality: in goes the leader's velocity v_l (its
  position increment over the tick, the quantity the follower's reference
  moves by), out comes the rendered force F_l; power in ``P_l = −F_l·v_l``. The controller
  adds a variable damper: ``F_l −= α·v_l`` with α bounded by ``max_damping``
  except that it may always cancel the tick's own output (the part of F_l
  along v_l, never more than |F_l|), so the port never puts out more than
  it has been paid for.
- follower port, admittance causality: in goes the follower's controller
  force F_c (what the follower pushes on the world with, as clamped, and
  what is fed back), out comes the
  reference motion Δ (the step of its position target this tick); power in
  ``P_s = −g·F_c·Δ/dt`` with g = force_scale/position_scale (leader-equivalent
  units, so that an ideal link with scaling is lossless). The controller
  shortens the step along F_c only (motion the energy budget cannot pay for);
  the remaining error is taken up on later ticks, when energy allows, so there
  is no lasting drift.

``enabled=False`` keeps the observers (for measurement) and turns the
controllers off.
"""
from __future__ import annotations

from math import isfinite

__all__ = ["LeaderPassivity", "FollowerPassivity"]

_EPS_V2 = 1e-8      # (m/s)²: below this speed the damper cannot dissipate anything
_EPS_F2 = 1e-8      # N²


class _Port:
    def __init__(self, enabled: bool) -> None:
        self.enabled = bool(enabled)
        self.energy_in = 0.0       # J, cumulative, this port
        self.energy_out = 0.0      # J, cumulative, this port
        self.remote_in = 0.0       # J, the other port's cumulative input, as last reported
        self.dissipated = 0.0      # J, removed by this port's controller (follower: withheld
                                   #   motion energy, counted again each tick it stays withheld)
        self.active_ticks = 0      # ticks the controller acted

    def update_remote(self, energy_in: float) -> None:
        """Take the other side's reported cumulative input energy (J); sums only grow."""
        if isfinite(energy_in) and energy_in > self.remote_in:
            self.remote_in = energy_in

    def reset_remote(self) -> None:
        """Forget the other side's energy (its session restarted from zero)."""
        self.remote_in = 0.0
        self.energy_out = 0.0
        self.energy_in = 0.0

    @property
    def margin(self) -> float:
        """remote input − local output (J): ≥ 0 while this port is passive."""
        return self.remote_in - self.energy_out


class LeaderPassivity(_Port):
    """Observer and series passivity controller on the leader's force port."""

    def __init__(self, enabled: bool = True, max_damping: float = 10.0) -> None:
        super().__init__(enabled)
        if not (isfinite(max_damping) and max_damping >= 0.0):
            raise ValueError(f"max_damping must be a finite N·s/m >= 0, got {max_damping!r}")
        self.max_damping = float(max_damping)
        self.alpha = 0.0

    def step(self, fx: float, fy: float, fz: float, vx: float, vy: float, vz: float,
             dt: float) -> tuple:
        """The force (N) to render given the network's force F and the leader's velocity v (m/s)."""
        e = -(fx * vx + fy * vy + fz * vz) * dt        # energy into the network this tick
        self.alpha = 0.0
        if e < 0.0 and self.enabled:
            excess = self.energy_out - e - self.remote_in
            vv = vx * vx + vy * vy + vz * vz
            if excess > 0.0 and vv > _EPS_V2:
                a = excess / (dt * vv)
                # bounded, but never below what cancels this tick's own output (|F| at most)
                cap = -e / (dt * vv)
                if cap < self.max_damping:
                    cap = self.max_damping
                if a > cap:
                    a = cap
                self.alpha = a
                fx -= a * vx
                fy -= a * vy
                fz -= a * vz
                self.dissipated += a * vv * dt
                self.active_ticks += 1
                e = -(fx * vx + fy * vy + fz * vz) * dt
        if e >= 0.0:
            self.energy_in += e
        else:
            self.energy_out -= e
        return fx, fy, fz


class FollowerPassivity(_Port):
    """Observer and passivity controller on the follower's motion port."""

    def __init__(self, enabled: bool = True, gain: float = 1.0) -> None:
        super().__init__(enabled)
        if not (isfinite(gain) and gain >= 0.0):   # 0: no force goes back (unilateral)
            raise ValueError(f"gain must be a finite number >= 0, got {gain!r}")
        self.gain = float(gain)

    def step(self, dx: float, dy: float, dz: float, fx: float, fy: float, fz: float) -> tuple:
        """The reference step (m) to take given the wanted step Δ and the controller force F_c (N)."""
        g = self.gain
        e = g * (fx * dx + fy * dy + fz * dz)            # energy out of the network this tick
        if e > 0.0 and self.enabled:
            budget = self.remote_in - self.energy_out
            if budget < 0.0:
                budget = 0.0
            ff = fx * fx + fy * fy + fz * fz
            if e > budget and ff > _EPS_F2:
                b = (e - budget) / (g * ff)
                dx -= b * fx
                dy -= b * fy
                dz -= b * fz
                self.dissipated += e - budget
                self.active_ticks += 1
                e = budget
        if e > 0.0:
            self.energy_out += e
        else:
            self.energy_in -= e
        return dx, dy, dz
