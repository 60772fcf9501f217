"""The simulated OMNI: rigid-body dynamics of the three actuated joints.

Physics (model joint angles, θ3 absolute, SI units; see dynamics.py):

    M(q)·q̈ + C(q, q̇) + G(q) = τ_motor + Jᵀ·F_tip − b·q̇ − friction

- pose-dependent inertia M and Coriolis/centrifugal C of the point-mass model,
  gravity G exactly ``dynamics.gravity_torque`` (what gravity feed-forward
  cancels);
- motor torque saturation at ``model.torque_limits``;
- viscous friction and Coulomb friction with stiction (an impulse bounded by
  the Coulomb torque per sub-step: a joint whose net torque stays below it
  stops dead instead of creeping);
- hard stops at the model joint limits (waist, shoulder and the elbow relative
  to the shoulder): inelastic contacts, positions projected and the outward
  velocity removed in the inertia metric;
- encoders quantised at ``model.counts_per_rev`` (optional seeded count noise),
  gimbal potentiometers quantised with seeded noise, buttons;
- a hand model (sim/hand.py) and ``external_force`` acting at the tip through Jᵀ.

Integration: semi-implicit (symplectic) Euler with fixed sub-steps,
``substeps`` per servo tick (``tick``, 1 ms); tip forces (hand, external) are
evaluated once per tick and held over its sub-steps, as a real servo's
output would be. ``step(dt)`` with dt longer than a tick runs several ticks.
Everything in plain floats: the mock transport calls it inside the servo tick.
"""
from __future__ import annotations

import random
from math import ceil, cos, exp, floor, isfinite, pi, sin, sqrt
from typing import Optional, Sequence

from ..calibration import default_gimbal_count_map
from ..dynamics import gravity_torque
from ..kinematics import fk_fast, fk_jacobian_fast
from ..model import OMNI, DeviceModel
from .hand import Hand, NoHand

__all__ = ["SimulatedOmni", "DEFAULT_Q0"]

#: default start pose (rad): waist centred, upper arm raised 0.35 rad, forearm
#: square to it: the tip near the middle of the workspace, away from every stop
DEFAULT_Q0 = (0.0, 0.35, 0.35)

_TREMOR_HZ = 10.0   # centre of physiological tremor (Hz)
_INF = float("inf")
_EPS = 1e-12        # rad: a stop counts as engaged this close to it
_TOUCH = 1e-6       # rad: moving into a stop this close is contact (far below a count, 4e-4 rad)


class SimulatedOmni:
    """A physically plausible OMNI arm. State ``q``, ``qd`` in model joint angles (rad, rad/s).

    ``seed`` seeds every random element (gimbal potentiometer noise, encoder
    noise if enabled, hand tremor): a run is a pure function of the seed and
    the inputs. ``substeps`` fixed sub-steps per ``tick`` seconds (≥ 4
    recommended). ``encoder_noise`` and ``gimbal_noise`` are RMS noise in counts;
    ``encoder_offsets``/``encoder_signs`` make the encoders read
    ``offset + sign·q/resolution``.

    Attributes: ``q``, ``qd`` (true state), ``t`` (s), ``gimbal`` (yaw, pitch,
    roll, rad; settable), ``buttons`` (bitmask; settable), ``hand`` (see
    ``set_hand``), ``external_force`` (N at the tip, base frame; settable),
    ``applied_torque`` (N·m the motors produced in the last step, after
    saturation). Readings: ``encoder_counts()``, ``gimbal_counts()``,
    ``tip_position()``, ``tip_velocity()``.
    """

    def __init__(self, model: DeviceModel = OMNI, seed: int = 0, substeps: int = 8,
                 q0: Optional[Sequence[float]] = None, *, gimbal0: Optional[Sequence[float]] = None,
                 tick: float = 0.001, encoder_noise: float = 0.0, gimbal_noise: float = 0.5,
                 encoder_offsets: Sequence[int] = (0, 0, 0), encoder_signs: Sequence[int] = (1, 1, 1)) -> None:
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        if not (isfinite(tick) and tick > 0.0):
            raise ValueError(f"tick must be a positive duration in seconds, got {tick!r}")
        for name, val in (("encoder_noise", encoder_noise), ("gimbal_noise", gimbal_noise)):
            if not (isfinite(val) and val >= 0.0):
                raise ValueError(f"{name} must be a non-negative RMS in counts, got {val!r}")
        try:
            offs = tuple(int(o) for o in encoder_offsets)
            signs = tuple(int(v) for v in encoder_signs)
        except (TypeError, ValueError):
            raise ValueError(f"encoder_offsets and encoder_signs must be three integers each, "
                             f"got {encoder_offsets!r}, {encoder_signs!r}") from None
        if len(offs) != 3 or len(signs) != 3 or any(v not in (1, -1) for v in signs):
            raise ValueError(f"encoder_offsets: three integers; encoder_signs: three of +1/-1; "
                             f"got {encoder_offsets!r}, {encoder_signs!r}")
        self.encoder_offsets, self.encoder_signs = offs, signs
        self.model = model
        self.seed = seed
        self.substeps = int(substeps)
        self.tick = float(tick)
        self.encoder_noise = float(encoder_noise)
        self.gimbal_noise = float(gimbal_noise)
        self._rng = random.Random(seed)
        self._gauss = self._rng.gauss
        self.gimbal_map = gm = default_gimbal_count_map(model)
        # counts = a·angle + b with a = sign/scale, b = offset − a·angle_offset
        ga = [s / k for s, k in zip(gm["signs"], gm["scales"])]
        gb = [o - a * ao for a, o, ao in zip(ga, gm["offsets"], gm["angle_offsets"])]
        self._gimbal_affine = (ga[0], ga[1], ga[2], gb[0], gb[1], gb[2])
        self.external_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.applied_torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.buttons = 0
        self.hand: Optional[Hand] = None
        self._hand_t0 = 0.0
        self._tremor = [0.0, 0.0, 0.0]
        self._prepare_constants()
        self.t = 0.0
        self.reset(DEFAULT_Q0 if q0 is None else q0, gimbal=gimbal0)

    # -- set-up ----------------------------------------------------------------
    def _prepare_constants(self) -> None:
        m, d = self.model, self.model.dynamics
        l2 = m.l2
        a = d.c2 * l2
        b = d.c3 * m.l3
        self._l2, self._b = l2, b
        self._j1 = d.rotor_inertia[0]
        self._m2a2 = d.m2 * a * a
        self._m3 = d.m3
        self._m3l2 = d.m3 * l2
        self._m3b = d.m3 * b
        self._m3l2b = d.m3 * l2 * b
        self._m22 = d.rotor_inertia[1] + d.m2 * a * a + d.m3 * l2 * l2
        self._m33 = d.rotor_inertia[2] + d.m3 * b * b
        # gravity_torque(q) = (0, g2c·cos θ2, g3c·sin θ3); checked against it below
        self._g2c = d.gravity * ((d.m2 * d.c2 + d.m3) * l2 - d.counterbalance)
        self._g3c = d.gravity * d.m3 * d.c3 * m.l3
        for qq in ((0.0, 0.0, 0.5 * pi), (0.4, 0.7, 0.2), (-0.3, 1.2, 1.9)):
            gt = gravity_torque(*qq, m)
            mine = (0.0, self._g2c * cos(qq[1]), self._g3c * sin(qq[2]))
            if any(abs(a - b) > 1e-12 * (1.0 + abs(a)) for a, b in zip(gt, mine)):
                raise RuntimeError("the simulator's gravity differs from dynamics.gravity_torque")
        if min(d.rotor_inertia) <= 0.0 or min(d.m2, d.m3) < 0.0:
            raise ValueError(f"the dynamics need positive rotor inertias and non-negative masses, "
                             f"got rotor_inertia={d.rotor_inertia}, m2={d.m2}, m3={d.m3}")
        self._visc = tuple(float(v) for v in d.viscous)
        self._coul = tuple(float(v) for v in d.coulomb)
        self._tlim = tuple(float(v) for v in m.torque_limits)
        self._waist = m.waist_range
        self._shoulder = m.shoulder_range
        self._elbow = m.elbow_rel_range
        self._rpc = m.rad_per_count

    def within_limits(self, q: Sequence[float]) -> bool:
        """Whether joint angles q (rad) lie inside the model's joint ranges."""
        q1, q2, q3 = q
        (w0, w1), (s0, s1), (e0, e1) = self._waist, self._shoulder, self._elbow
        return w0 <= q1 <= w1 and s0 <= q2 <= s1 and e0 <= q3 - q2 <= e1

    def reset(self, q: Sequence[float], qd: Sequence[float] = (0.0, 0.0, 0.0),
              gimbal: Optional[Sequence[float]] = None) -> None:
        """Put the arm at joint angles q (rad) with velocities qd (rad/s); time is kept."""
        try:
            q1, q2, q3 = (float(v) for v in q)
            v1, v2, v3 = (float(v) for v in qd)
        except (TypeError, ValueError):
            raise ValueError(f"q and qd must be three numbers each, got {q!r}, {qd!r}") from None
        if not all(isfinite(x) for x in (q1, q2, q3, v1, v2, v3)):
            raise ValueError(f"q and qd must be finite, got {q!r}, {qd!r}")
        if not self.within_limits((q1, q2, q3)):
            raise ValueError(f"q = {(q1, q2, q3)} is outside the joint ranges: waist {self._waist}, "
                             f"shoulder {self._shoulder}, elbow θ3 − θ2 {self._elbow} (rad)")
        self._q1, self._q2, self._q3 = q1, q2, q3
        self._v1, self._v2, self._v3 = v1, v2, v3
        if gimbal is None:
            gm = self.model
            gimbal = (0.5 * sum(gm.gimbal_yaw_range), 0.5 * sum(gm.gimbal_pitch_range),
                      0.5 * sum(gm.gimbal_roll_range))
        self._set_gimbal(gimbal)

    def set_hand(self, hand: Optional[Hand]) -> None:
        """Attach a hand model (None or NoHand: the stylus is released); its time starts now."""
        if hand is not None and not isinstance(hand, Hand):
            raise TypeError(f"hand must be a sim.hand.Hand or None, got {type(hand).__name__}")
        self.hand = None if isinstance(hand, NoHand) else hand
        self._hand_t0 = self.t
        self._tremor[0] = self._tremor[1] = self._tremor[2] = 0.0

    # -- state -----------------------------------------------------------------
    @property
    def q(self) -> tuple[float, float, float]:
        """True joint angles (rad), θ3 absolute."""
        return (self._q1, self._q2, self._q3)

    @property
    def qd(self) -> tuple[float, float, float]:
        """True joint velocities (rad/s)."""
        return (self._v1, self._v2, self._v3)

    @property
    def gimbal(self) -> tuple[float, float, float]:
        """Stylus gimbal angles yaw, pitch, roll (rad, model convention)."""
        return self._gimbal

    @gimbal.setter
    def gimbal(self, angles: Sequence[float]) -> None:
        self._set_gimbal(angles)

    def _set_gimbal(self, angles: Sequence[float]) -> None:
        try:
            y, p, r = (float(a) for a in angles)
        except (TypeError, ValueError):
            raise ValueError(f"gimbal angles must be three numbers (yaw, pitch, roll), got {angles!r}") from None
        if not (isfinite(y) and isfinite(p) and isfinite(r)):
            raise ValueError(f"gimbal angles must be finite, got {angles!r}")
        m = self.model
        (y0, y1), (p0, p1), (r0, r1) = m.gimbal_yaw_range, m.gimbal_pitch_range, m.gimbal_roll_range
        self._gimbal = (min(max(y, y0), y1), min(max(p, p0), p1), min(max(r, r0), r1))

    def tip_position(self) -> tuple[float, float, float]:
        """Tip (gimbal centre) position (m, base frame) of the true state."""
        return fk_fast(self._q1, self._q2, self._q3, self.model)

    def tip_velocity(self) -> tuple[float, float, float]:
        """Tip velocity J·q̇ (m/s, base frame) of the true state."""
        r = fk_jacobian_fast(self._q1, self._q2, self._q3, self.model)
        v1, v2, v3 = self._v1, self._v2, self._v3
        return (r[3] * v1 + r[4] * v2 + r[5] * v3,
                r[6] * v1 + r[7] * v2 + r[8] * v3,
                r[9] * v1 + r[10] * v2 + r[11] * v3)

    def encoder_counts(self) -> tuple[int, int, int]:
        """Encoder readings (counts) of the three joints:
        ``offset + round(sign · q / (2π/counts_per_rev))`` (by default zero at q = 0,
        counting up with the angle), plus seeded noise if ``encoder_noise`` > 0."""
        rpc = self._rpc
        s1, s2, s3 = self.encoder_signs
        o1, o2, o3 = self.encoder_offsets
        c1 = floor(s1 * self._q1 / rpc + 0.5) + o1
        c2 = floor(s2 * self._q2 / rpc + 0.5) + o2
        c3 = floor(s3 * self._q3 / rpc + 0.5) + o3
        n = self.encoder_noise
        if n > 0.0:
            g = self._gauss
            c1 += floor(g(0.0, n) + 0.5)
            c2 += floor(g(0.0, n) + 0.5)
            c3 += floor(g(0.0, n) + 0.5)
        return (c1, c2, c3)

    def gimbal_counts(self) -> tuple[int, int, int]:
        """Gimbal potentiometer readings (counts) with seeded noise, per ``gimbal_map``
        (angle = sign·(count − center)·rad_per_count + angle_offset)."""
        a1, a2, a3, b1, b2, b3 = self._gimbal_affine
        y, p, r = self._gimbal
        x1, x2, x3 = a1 * y + b1 + 0.5, a2 * p + b2 + 0.5, a3 * r + b3 + 0.5
        n = self.gimbal_noise
        if n > 0.0:
            g = self._gauss
            x1 += g(0.0, n)
            x2 += g(0.0, n)
            x3 += g(0.0, n)
        return (floor(x1), floor(x2), floor(x3))

    # -- physics ---------------------------------------------------------------
    def step(self, dt: float, tau_motor: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Advance the physics by dt seconds with motor torques tau_motor (N·m at the
        model joints, saturated at ``model.torque_limits``), held over dt."""
        if not (dt > 0.0 and dt < _INF):
            raise ValueError(f"dt must be a positive finite duration in seconds, got {dt!r}")
        t1, t2, t3 = tau_motor
        if not (-_INF < t1 < _INF and -_INF < t2 < _INF and -_INF < t3 < _INF):
            raise ValueError(f"motor torques must be finite numbers, got {tuple(tau_motor)!r}")
        l1, l2, l3 = self._tlim
        t1 = l1 if t1 > l1 else (-l1 if t1 < -l1 else float(t1))
        t2 = l2 if t2 > l2 else (-l2 if t2 < -l2 else float(t2))
        t3 = l3 if t3 > l3 else (-l3 if t3 < -l3 else float(t3))
        self.applied_torque = (t1, t2, t3)
        ticks = ceil(dt / self.tick - 1e-9)
        if ticks < 1:
            ticks = 1
        tick_dt = dt / ticks
        for _ in range(ticks):
            e1, e2, e3 = self._tip_torque(tick_dt)
            self._substeps(self.substeps, tick_dt / self.substeps, t1 + e1, t2 + e2, t3 + e3)
            self.t += tick_dt

    def _tip_torque(self, tick_dt: float) -> tuple[float, float, float]:
        """Joint torques Jᵀ·F of the tip forces (hand, tremor, external) for this tick;
        also applies the hand's pen twist and button script."""
        fx, fy, fz = self.external_force
        hand = self.hand
        if hand is None and fx == 0.0 and fy == 0.0 and fz == 0.0:
            return (0.0, 0.0, 0.0)
        r = fk_jacobian_fast(self._q1, self._q2, self._q3, self.model)
        if hand is not None:
            v1, v2, v3 = self._v1, self._v2, self._v3
            v = (r[3] * v1 + r[4] * v2 + r[5] * v3,
                 r[6] * v1 + r[7] * v2 + r[8] * v3,
                 r[9] * v1 + r[10] * v2 + r[11] * v3)
            th = self.t - self._hand_t0
            hx, hy, hz = hand.force(th, r, v)
            fx += hx
            fy += hy
            fz += hz
            if hand.tremor > 0.0:
                tr = self._tremor
                a = exp(-2.0 * pi * _TREMOR_HZ * tick_dt)
                s = hand.tremor * sqrt(1.0 - a * a)
                g = self._gauss
                tr[0] = a * tr[0] + s * g(0.0, 1.0)
                tr[1] = a * tr[1] + s * g(0.0, 1.0)
                tr[2] = a * tr[2] + s * g(0.0, 1.0)
                fx += tr[0]
                fy += tr[1]
                fz += tr[2]
            ang = hand.gimbal(th)
            if ang is not None:
                self._set_gimbal(ang)
            b = hand.buttons(th)
            if b is not None:
                self.buttons = b
        # τ = Jᵀ·F; r[3:] is the row-major Jacobian
        return (r[3] * fx + r[6] * fy + r[9] * fz,
                r[4] * fx + r[7] * fy + r[10] * fz,
                r[5] * fx + r[8] * fy + r[11] * fz)

    def _substeps(self, n: int, h: float, e1: float, e2: float, e3: float) -> None:
        """n semi-implicit Euler sub-steps of length h with joint torques e (N·m) held."""
        q1, q2, q3 = self._q1, self._q2, self._q3
        v1, v2, v3 = self._v1, self._v2, self._v3
        l2, b = self._l2, self._b
        j1, m2a2, m3, m3l2, m3b, m3l2b = self._j1, self._m2a2, self._m3, self._m3l2, self._m3b, self._m3l2b
        M22, M33 = self._m22, self._m33
        g2c, g3c = self._g2c, self._g3c
        b1, b2, b3 = self._visc
        fc1, fc2, fc3 = self._coul
        coulomb = fc1 > 0.0 or fc2 > 0.0 or fc3 > 0.0
        h1, h2, h3 = h * fc1, h * fc2, h * fc3          # Coulomb impulse bounds per sub-step
        w0, w1 = self._waist
        s0, s1 = self._shoulder
        r0, r1 = self._elbow
        s0e, s1e, r0e, r1e = s0 + _EPS, s1 - _EPS, r0 + _EPS, r1 - _EPS          # engaged
        s0t, s1t, r0t, r1t = s0 + _TOUCH, s1 - _TOUCH, r0 + _TOUCH, r1 - _TOUCH  # touching
        _sin, _cos = sin, cos
        for _ in range(n):
            s2 = _sin(q2)
            c2 = _cos(q2)
            s3 = _sin(q3)
            c3 = _cos(q3)
            r3 = l2 * c2 + b * s3
            m11 = j1 + m2a2 * c2 * c2 + m3 * r3 * r3
            m23 = m3l2b * (s3 * c2 - c3 * s2)          # sin(θ3 − θ2)
            k = m3l2b * (c3 * c2 + s3 * s2)            # cos(θ3 − θ2)
            d12 = -2.0 * s2 * (m2a2 * c2 + m3l2 * r3)  # ∂M11/∂θ2
            d13 = 2.0 * m3b * r3 * c3                  # ∂M11/∂θ3
            f1 = e1 - (d12 * v2 + d13 * v3) * v1 - b1 * v1
            f2 = e2 - k * v3 * v3 + 0.5 * d12 * v1 * v1 - g2c * c2 - b2 * v2
            f3 = e3 + k * v2 * v2 + 0.5 * d13 * v1 * v1 - g3c * s3 - b3 * v3
            idet = 1.0 / (M22 * M33 - m23 * m23)
            i22 = M33 * idet
            i33 = M22 * idet
            i23 = -m23 * idet
            v1 += h * f1 / m11
            v2 += h * (i22 * f2 + i23 * f3)
            v3 += h * (i23 * f2 + i33 * f3)
            # stops already engaged absorb the outward velocity (inelastic) before friction acts
            if (q1 >= w1 and v1 > 0.0) or (q1 <= w0 and v1 < 0.0):
                v1 = 0.0
            # (a stop within _TOUCH that the arm moves into is in contact: snap onto it)
            if not (s0t < q2 < s1t and r0t < q3 - q2 < r1t):
                ns = ne = 0.0
                if v2 < 0.0 and q2 < s0t:
                    ns, q2 = 1.0, s0
                elif v2 > 0.0 and q2 > s1t:
                    ns, q2 = -1.0, s1
                vrel = v3 - v2
                if vrel < 0.0 and q3 - q2 < r0t:
                    ne, q3 = 1.0, q2 + r0
                elif vrel > 0.0 and q3 - q2 > r1t:
                    ne, q3 = -1.0, q2 + r1
                if ns != 0.0 or ne != 0.0:
                    v2, v3 = _stop_impulse(v2, v3, ns, ne, i22, i23, i33)
            if coulomb:
                # waist: decoupled; stop dead if the impulse to do so is within the bound
                p = -v1 * m11
                if p > h1:
                    p = h1
                elif p < -h1:
                    p = -h1
                v1 += p / m11
                # shoulder + elbow: both stick if the stopping impulse fits the box ...
                p2 = -(M22 * v2 + m23 * v3)
                p3 = -(m23 * v2 + M33 * v3)
                if -h2 <= p2 <= h2 and -h3 <= p3 <= h3:
                    v2 = v3 = 0.0
                else:
                    # ... else try both sliding: full Coulomb impulses against the motion,
                    # the exact solution when neither velocity reverses ...
                    P2 = -h2 if v2 > 0.0 else h2
                    P3 = -h3 if v3 > 0.0 else h3
                    n2 = v2 + i22 * P2 + i23 * P3
                    n3 = v3 + i23 * P2 + i33 * P3
                    if (n2 > 0.0) == (v2 > 0.0) and (n3 > 0.0) == (v3 > 0.0) and n2 != 0.0 and n3 != 0.0:
                        v2, v3 = n2, n3
                    else:
                        # ... else projected Gauss-Seidel on the accumulated impulses
                        P2 = P3 = 0.0
                        for _sweep in range(3):
                            n2 = P2 - v2 / i22
                            n2 = h2 if n2 > h2 else (-h2 if n2 < -h2 else n2)
                            d = n2 - P2
                            P2 = n2
                            v2 += i22 * d
                            v3 += i23 * d
                            n3 = P3 - v3 / i33
                            n3 = h3 if n3 > h3 else (-h3 if n3 < -h3 else n3)
                            d = n3 - P3
                            P3 = n3
                            v2 += i23 * d
                            v3 += i33 * d
            q1 += h * v1
            q2 += h * v2
            q3 += h * v3
            # hard stops: inelastic, projected in the inertia metric
            if q1 > w1:
                q1 = w1
                if v1 > 0.0:
                    v1 = 0.0
            elif q1 < w0:
                q1 = w0
                if v1 < 0.0:
                    v1 = 0.0
            if not (s0e < q2 < s1e and r0e < q3 - q2 < r1e):
                if not (s0 <= q2 <= s1):
                    lim = s0 if q2 < s0 else s1
                    q3 += (lim - q2) * i23 / i22           # along M⁻¹·e2: the forearm follows
                    q2 = lim
                rel = q3 - q2
                if not (r0 <= rel <= r1):
                    lim = r0 if rel < r0 else r1
                    if q2 <= s0e or q2 >= s1e:
                        q3 = q2 + lim                      # shoulder on its stop: only the forearm moves
                    else:
                        den = i22 - 2.0 * i23 + i33        # along M⁻¹·(0, −1, 1)
                        delta = lim - rel
                        q2 += (i23 - i22) / den * delta
                        q3 += (i33 - i23) / den * delta
                        if not (s0 <= q2 <= s1):           # a corner: both stops engaged
                            q2 = s0 if q2 < s0 else s1
                            q3 = q2 + lim
                ns = 1.0 if q2 <= s0e else (-1.0 if q2 >= s1e else 0.0)
                rel = q3 - q2
                ne = 1.0 if rel <= r0e else (-1.0 if rel >= r1e else 0.0)
                if ns != 0.0 or ne != 0.0:
                    v2, v3 = _stop_impulse(v2, v3, ns, ne, i22, i23, i33)
        self._q1, self._q2, self._q3 = q1, q2, q3
        self._v1, self._v2, self._v3 = v1, v2, v3

    def __repr__(self) -> str:
        q = ", ".join(f"{x:.4f}" for x in self.q)
        return f"<SimulatedOmni t={self.t:.4f} s q=({q}) seed={self.seed}>"


def _stop_impulse(v2: float, v3: float, ns: float, ne: float,
                  i22: float, i23: float, i33: float) -> tuple[float, float]:
    """Inelastic contact of the shoulder and elbow stops on (θ̇2, θ̇3).

    ``ns``/``ne``: +1 at the lower stop, −1 at the upper, 0 when clear; the
    constraint normals are ns·(1, 0) and ne·(−1, 1) in (θ2, θ3), allowed
    motion n·v ≥ 0. Solves the two-contact LCP exactly (no contact, either one,
    or both: then v = 0) with impulses along M⁻¹·n (i.. = entries of M⁻¹).
    """
    a_s = ns * v2
    a_e = ne * (v3 - v2)
    if a_s >= 0.0 and a_e >= 0.0:
        return v2, v3
    if a_s < 0.0:                        # the shoulder stop alone
        w2, w3 = i22 * ns, i23 * ns
        lam = -a_s / (ns * w2)
        u2, u3 = v2 + lam * w2, v3 + lam * w3
        if ne * (u3 - u2) >= -1e-15:
            return u2, u3
    if a_e < 0.0:                        # the elbow stop alone
        w2, w3 = (i23 - i22) * ne, (i33 - i23) * ne
        lam = -a_e / (ne * (w3 - w2))
        u2, u3 = v2 + lam * w2, v3 + lam * w3
        if ns * u2 >= -1e-15:
            return u2, u3
    return 0.0, 0.0                      # both: the corner holds the arm
