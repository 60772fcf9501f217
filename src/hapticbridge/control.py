"""The controller: what tip force and joint torques each servo mode asks for (SI, base frame).

Modes: free, cf, cp, jp, jf and hold (``ServoMode``), each command a typed target
(``targets.py``) set from any thread and taken at the next tick. The control
laws, the approach to far targets, gravity and friction compensation, the
default gains and the limits are described in docs/control.md.
"""
from __future__ import annotations

from math import hypot, sqrt
from typing import Any, Optional, Sequence, Union

from .dynamics import gravity_torque
from .errors import CommandError, UnreachableError
from .kinematics import fk_fast, ik_fast, jacobian_fast
from .model import OMNI, DeviceModel
from .safety import validate_scalar, validate_vector
from .targets import (CF as _CF, CP as _CP, HOLD as _HOLD, JF as _JF, JP as _JP, MODE_CODES, MODE_NAMES,
                      MODES, CartesianForce, CartesianPosition, Free, Hold, JointPosition, JointTorque,
                      ServoMode, Target)

__all__ = ["Controller", "ServoMode", "MODES", "MODE_CODES", "MODE_NAMES", "gravity_torque",
           "Free", "CartesianForce", "CartesianPosition", "JointPosition", "JointTorque", "Hold", "Target"]

#: modes whose gravity feed-forward is on by default, by code
_GRAVITY_DEFAULT = tuple(m in (ServoMode.CP, ServoMode.JP, ServoMode.HOLD) for m in ServoMode)

Gains = Union[float, Sequence[float], None]


class Controller:
    """Turns the active command into a tip force and joint torques each tick.

    ``model``: the DeviceModel (gains, limits, gravity); ``dt``: servo period
    (s). ``approach_distance`` (m), ``max_speed`` (m/s), ``max_accel``
    (m/s²) and their joint-space twins shape the approach to far targets;
    ``gravity_compensation`` None (per mode), True or False: see
    docs/control.md. The default gains are attributes (``cp_stiffness``, ``jp_kp``, …).
    Setters validate (CommandError, UnreachableError) and may be called from
    any thread; ``compute`` runs on the servo thread.
    """

    def __init__(self, model: DeviceModel = OMNI, dt: float = 0.001, *,
                 max_speed: float = 0.25, max_accel: float = 2.0, approach_distance: float = 0.005,
                 max_joint_speed: float = 2.0, max_joint_accel: float = 15.0,
                 approach_angle: float = 0.04, gravity_compensation: Optional[bool] = None,
                 friction_compensation: bool = False, friction_gain: float = 300.0) -> None:
        self.model = model
        self.dt = validate_scalar(dt, "dt", minimum=1e-6, maximum=1.0)
        self.max_speed = validate_scalar(max_speed, "max_speed", minimum=1e-6)
        self.max_accel = validate_scalar(max_accel, "max_accel", minimum=1e-6)
        self.approach_distance = validate_scalar(approach_distance, "approach_distance", minimum=0.0)
        self.max_joint_speed = validate_scalar(max_joint_speed, "max_joint_speed", minimum=1e-6)
        self.max_joint_accel = validate_scalar(max_joint_accel, "max_joint_accel", minimum=1e-6)
        self.approach_angle = validate_scalar(approach_angle, "approach_angle", minimum=0.0)
        self.gravity_compensation = gravity_compensation
        #: opt-in stiction integrator in cp/jp/hold (see docs/control.md)
        self.friction_compensation = bool(friction_compensation)
        self.friction_gain = validate_scalar(friction_gain, "friction_gain", minimum=0.0)
        lever = 0.5 * (model.l2 + model.l3)
        self.lever2 = lever * lever
        k0, d0 = model.nominal_stiffness, model.nominal_damping
        #: defaults (see the table in docs/control.md)
        self.cp_stiffness = 0.5 * k0
        self.cp_damping = 0.5 * d0
        self.cp_joint_stiffness = 0.5 * k0 * self.lever2
        self.cp_joint_damping = 0.5 * d0 * self.lever2
        self.jp_kp = k0 * self.lever2
        self.jp_kd = d0 * self.lever2
        self.max_stiffness = 4.0 * k0
        self.max_damping = 4.0 * d0
        #: the fastest cp ``velocity`` feed-forward accepted (m/s): ten times the tip speed guard;
        #: beyond it D·v and J⁻¹·v would only saturate the clamps (or overflow)
        self.max_feedforward_speed = 10.0 * model.max_velocity
        #: the command: replaced whole by the setters (one assignment), read once a tick
        self._target: Target = Free()
        # servo-thread state: the setpoint of the active target and its motion
        self._active: Optional[Target] = None
        self._sp = [0.0, 0.0, 0.0]      # Cartesian setpoint (m)
        self._sq = [0.0, 0.0, 0.0]      # joint setpoint (rad)
        self._spv = [0.0, 0.0, 0.0]     # its velocity (m/s)
        self._sqv = [0.0, 0.0, 0.0]     # joint setpoint velocity (rad/s)
        self._p0 = [0.0, 0.0, 0.0]      # approach segment start, Cartesian
        self._q0 = [0.0, 0.0, 0.0]      # approach segment start, joints
        self._seg_len = 0.0             # segment length (m for cp, rad for jp); 0 = no approach
        self._seg_s = 0.0               # distance travelled along it
        self._seg_v = 0.0               # speed along it now
        self._has_cart_sp = False
        self._has_joint_sp = False
        self._integ = [0.0, 0.0, 0.0]   # stiction integrator (N·m), bounded by the Coulomb torques

    # -- reading ----------------------------------------------------------------
    @property
    def mode(self) -> str:
        """Name of the active mode: free, cf, cp, jp, jf or hold (``servo_mode.label``)."""
        return self._target.mode.label

    @property
    def servo_mode(self) -> ServoMode:
        """The active mode."""
        return self._target.mode

    @property
    def mode_code(self) -> int:
        """Small int of the active mode (``ServoMode`` value), for recordings."""
        return self._target.code

    @property
    def command(self) -> Target:
        """The active command: a typed target (Free, CartesianForce, CartesianPosition,
        JointPosition, JointTorque or Hold), to read, not to change."""
        return self._target

    @property
    def target(self) -> dict:
        """The active command's mode and fields as a dict (SI units; ``command.as_dict()``)."""
        return self._target.as_dict()

    def gravity_enabled(self, mode: Union[ServoMode, str, None] = None) -> bool:
        """Whether gravity feed-forward is applied in ``mode`` (a ServoMode or its label;
        default: the active one)."""
        code = self._target.code if mode is None else ServoMode.parse(mode).value
        g = self.gravity_compensation
        return _GRAVITY_DEFAULT[code] if g is None else bool(g)

    @property
    def friction_torque(self) -> tuple:
        """The stiction integrator's present output per joint (N·m); zeros when off."""
        return tuple(self._integ)

    @property
    def setpoint(self) -> tuple:
        """(p_s, q_s): the moving Cartesian (m) and joint (rad) setpoints now."""
        return tuple(self._sp), tuple(self._sq)

    # -- mode setters (application threads) ---------------------------------------
    def free(self) -> None:
        """No output (gravity feed-forward only if ``gravity_compensation`` is True)."""
        self._target = Free()

    def set_cf(self, fx: float, fy: float, fz: float) -> None:
        """A constant tip force (N, base frame); safety clamps its norm."""
        f = validate_vector((fx, fy, fz), "servo_cf force")
        self._target = CartesianForce(fx=f[0], fy=f[1], fz=f[2])

    def set_jf(self, t1: float, t2: float, t3: float) -> None:
        """Direct joint torques (N·m); safety clamps them per joint."""
        t = validate_vector((t1, t2, t3), "servo_jf torque")
        self._target = JointTorque(t1=t[0], t2=t[1], t3=t[2])

    def set_cp(self, x: float, y: float, z: float, stiffness: Gains = None, damping: Gains = None,
               q_hint: Optional[Sequence[float]] = None, clamp: bool = False, *,
               joint_stiffness: Gains = None, joint_damping: Gains = None,
               velocity: Optional[Sequence[float]] = None, speed: Optional[float] = None,
               accel: Optional[float] = None) -> tuple:
        """Go to and hold the tip position (x, y, z) (m, base frame) by impedance.

        ``stiffness`` N/m and ``damping`` N·s/m: a number or three (diagonal,
        base-frame axes); ``joint_stiffness`` N·m/rad and ``joint_damping``
        N·m·s/rad for the joint PD to the IK solution (0 turns it off).
        ``velocity`` (m/s): the target's own velocity, fed forward to the
        damping (streams, trajectories; default 0). ``speed`` (m/s) and
        ``accel`` (m/s²) bound the approach to a far target. ``q_hint``:
        present joint angles, to pick θ1 on the base axis. Unreachable:
        UnreachableError, or with ``clamp=True`` the nearest reachable point
        (``clamp`` a bool: anything else, 0 and 1 too, is CommandError).
        Returns the target used (x, y, z) (m).
        """
        p = validate_vector((x, y, z), "servo_cp position")
        clamp = _flag(clamp, "servo_cp clamp")
        if q_hint is not None:
            q_hint = validate_vector(q_hint, "servo_cp q_hint")
        vel = (0.0, 0.0, 0.0) if velocity is None else validate_vector(velocity, "servo_cp velocity")
        speed_ff = hypot(*vel)
        if speed_ff > self.max_feedforward_speed:
            raise CommandError(f"servo_cp velocity: {speed_ff:.4g} m/s is faster than the "
                               f"{self.max_feedforward_speed:g} m/s accepted (max_feedforward_speed)")
        kx, ky, kz = self._gains(stiffness, self.cp_stiffness, self.max_stiffness, "servo_cp stiffness (N/m)")
        dx, dy, dz = self._gains(damping, self.cp_damping, self.max_damping, "servo_cp damping (N·s/m)")
        k1, k2, k3 = self._gains(joint_stiffness, self.cp_joint_stiffness, self.max_stiffness * self.lever2,
                                 "servo_cp joint_stiffness (N·m/rad)")
        d1, d2, d3 = self._gains(joint_damping, self.cp_joint_damping, self.max_damping * self.lever2,
                                 "servo_cp joint_damping (N·m·s/rad)")
        sp = self.max_speed if speed is None else validate_scalar(speed, "servo_cp speed (m/s)", minimum=1e-6)
        ac = self.max_accel if accel is None else validate_scalar(accel, "servo_cp accel (m/s²)", minimum=1e-6)
        p, q = self.solve_target(p, q_hint=q_hint, clamp=clamp)
        w = _joint_velocity(q, vel, self.model)
        self._target = CartesianPosition(px=p[0], py=p[1], pz=p[2], q1=q[0], q2=q[1], q3=q[2],
                                         kx=kx, ky=ky, kz=kz, dx=dx, dy=dy, dz=dz,
                                         k1=k1, k2=k2, k3=k3, d1=d1, d2=d2, d3=d3,
                                         vx=vel[0], vy=vel[1], vz=vel[2], w1=w[0], w2=w[1], w3=w[2],
                                         speed=sp, accel=ac)
        return p

    def set_jp(self, q1: float, q2: float, q3: float, kp: Gains = None, kd: Gains = None,
               clamp: bool = False, *, velocity: Optional[Sequence[float]] = None,
               speed: Optional[float] = None, accel: Optional[float] = None) -> tuple:
        """Go to and hold joint angles (rad; θ3 absolute) by joint PD.

        ``kp`` N·m/rad, ``kd`` N·m·s/rad: a number or one per joint;
        ``velocity`` (rad/s) the target's own velocity, fed forward (default
        0); ``speed`` (rad/s) and ``accel`` (rad/s²) bound the approach to a
        far target, on the joint that moves most. Angles outside the joint
        ranges: UnreachableError, or clamped with ``clamp=True`` (a bool:
        anything else, 0 and 1 too, is CommandError). Returns the target used (rad).
        """
        q = validate_vector((q1, q2, q3), "servo_jp angles")
        clamp = _flag(clamp, "servo_jp clamp")
        w = (0.0, 0.0, 0.0) if velocity is None else validate_vector(velocity, "servo_jp velocity")
        k1, k2, k3 = self._gains(kp, self.jp_kp, self.max_stiffness * self.lever2, "servo_jp kp (N·m/rad)")
        d1, d2, d3 = self._gains(kd, self.jp_kd, self.max_damping * self.lever2, "servo_jp kd (N·m·s/rad)")
        sp = (self.max_joint_speed if speed is None
              else validate_scalar(speed, "servo_jp speed (rad/s)", minimum=1e-6))
        ac = (self.max_joint_accel if accel is None
              else validate_scalar(accel, "servo_jp accel (rad/s²)", minimum=1e-6))
        msg = joint_limit_violation(q, self.model)
        if msg:
            if not clamp:
                raise UnreachableError(f"servo_jp target {_fmt(q)} rad: {msg} (pass clamp=True to clamp it)")
            q = clamp_to_joint_limits(q, self.model)
        self._target = JointPosition(q1=q[0], q2=q[1], q3=q[2], k1=k1, k2=k2, k3=k3,
                                     d1=d1, d2=d2, d3=d3, w1=w[0], w2=w[1], w3=w[2], speed=sp, accel=ac)
        return q

    def hold(self, q_now: Optional[Sequence[float]] = None) -> None:
        """Hold a pose: cp (default gains, gravity ff) at fk(q_now) with q_now as
        the joint target; ``q_now=None`` holds wherever the next tick finds the arm."""
        k, d = self.cp_stiffness, self.cp_damping
        kq, dq = self.cp_joint_stiffness, self.cp_joint_damping
        p: Sequence[float]
        q: Sequence[float]
        if q_now is None:       # the pose is written in by the first tick that sees it
            p = q = (0.0, 0.0, 0.0)
        else:
            q = validate_vector(q_now, "hold pose")
            p = fk_fast(q[0], q[1], q[2], self.model)
        self._target = Hold(px=p[0], py=p[1], pz=p[2], q1=q[0], q2=q[1], q3=q[2],
                            kx=k, ky=k, kz=k, dx=d, dy=d, dz=d, k1=kq, k2=kq, k3=kq, d1=dq, d2=dq, d3=dq,
                            speed=self.max_speed, accel=self.max_accel, capture=q_now is None)

    # -- target solving (off the hot path) -------------------------------------------
    def solve_target(self, p: Sequence[float], q_hint: Optional[Sequence[float]] = None,
                     clamp: bool = False) -> tuple:
        """(p, q): a Cartesian target (m) and its elbow-up joint solution (rad).

        Raises UnreachableError (reach shell or joint ranges) unless ``clamp``,
        which returns the nearest reachable point instead.
        """
        m = self.model
        # UnreachableError says where the point is and the reach limits; clamp projects radially
        q = ik_fast(p[0], p[1], p[2], m, q_hint, "elbow_up", clamp)
        x, y, z = fk_fast(q[0], q[1], q[2], m) if clamp else p
        msg = joint_limit_violation(q, m)
        if msg:
            if not clamp:
                raise UnreachableError(f"servo_cp target {_fmt((x, y, z))} m needs joints {_fmt(q)} rad: "
                                       f"{msg} (pass clamp=True for the nearest reachable point)")
            q = clamp_to_joint_limits(q, m)
            x, y, z = fk_fast(q[0], q[1], q[2], m)
        return (x, y, z), q

    def _gains(self, value: Gains, default: float, maximum: float, name: str) -> tuple:
        if value is None:
            return (default, default, default)
        if not hasattr(value, "__len__"):
            v = validate_scalar(value, name, minimum=0.0, maximum=maximum)
            return (v, v, v)
        vals = validate_vector(value, name)
        for v in vals:
            validate_scalar(v, name, minimum=0.0, maximum=maximum)
        return vals

    # -- the hot path ------------------------------------------------------------------
    def compute(self, q: Sequence[float], qd: Sequence[float], p: Sequence[float],
                v: Sequence[float], J: Sequence[float], force_out: list, torque_out: list) -> int:
        """One tick: write the tip force (N, base frame) into ``force_out`` and
        the extra joint torque (N·m) into ``torque_out`` (lists of 3); returns
        the code of the mode that ran (``mode_code``).

        q, qd: joint angles (rad) and velocities (rad/s); p, v: tip position (m)
        and velocity (m/s); J: the row-major 9-tuple Jacobian (unused by the
        present modes, kept for the pipeline's contract). Plain floats only.
        """
        t = self._target                     # one read: the switch is atomic
        if t is not self._active:
            self._begin(t, q, p)
        code = t.code                        # a plain int; comparing t.code narrows t's type
        t1 = t2 = t3 = 0.0
        if t.code == _CP or t.code == _HOLD or t.code == _JP:
            sq, sqv = self._sq, self._sqv
            if self._seg_len > 0.0:
                self._advance(t)
            if t.code == _JP:                # joint PD alone
                force_out[0] = force_out[1] = force_out[2] = 0.0
            else:                            # Cartesian PD, with the joint PD beside it
                sp, spv = self._sp, self._spv
                force_out[0] = t.kx * (sp[0] - p[0]) + t.dx * (spv[0] - v[0])
                force_out[1] = t.ky * (sp[1] - p[1]) + t.dy * (spv[1] - v[1])
                force_out[2] = t.kz * (sp[2] - p[2]) + t.dz * (spv[2] - v[2])
            t1 = t.k1 * (sq[0] - q[0]) + t.d1 * (sqv[0] - qd[0])
            t2 = t.k2 * (sq[1] - q[1]) + t.d2 * (sqv[1] - qd[1])
            t3 = t.k3 * (sq[2] - q[2]) + t.d3 * (sqv[2] - qd[2])
            if self.friction_compensation and self._seg_len == 0.0:
                i1, i2, i3 = self._integrate(sq, q)
                t1 += i1
                t2 += i2
                t3 += i3
        elif t.code == _CF:
            force_out[0], force_out[1], force_out[2] = t.fx, t.fy, t.fz
        else:
            force_out[0] = force_out[1] = force_out[2] = 0.0
            if t.code == _JF:
                t1, t2, t3 = t.t1, t.t2, t.t3
        g = self.gravity_compensation
        if _GRAVITY_DEFAULT[code] if g is None else g:
            g1, g2, g3 = gravity_torque(q[0], q[1], q[2], self.model)
            t1 += g1
            t2 += g2
            t3 += g3
        torque_out[0], torque_out[1], torque_out[2] = t1, t2, t3
        return code

    def _integrate(self, sq: list, q: Sequence[float]) -> tuple:
        """One step of the stiction integrator on the joint error; each joint's
        output stays within ± its Coulomb torque (model.dynamics.coulomb)."""
        i, k, lim = self._integ, self.friction_gain * self.dt, self.model.dynamics.coulomb
        for j in 0, 1, 2:
            x = i[j] + k * (sq[j] - q[j])
            c = lim[j]
            i[j] = c if x > c else (-c if x < -c else x)
        return i[0], i[1], i[2]

    def _advance(self, t: Union[CartesianPosition, Hold, JointPosition]) -> None:
        """Move the setpoint one tick along the approach segment (trapezoidal speed)."""
        L, s, dt, a = self._seg_len, self._seg_s, self.dt, t.accel
        v = self._seg_v + a * dt
        if v > t.speed:
            v = t.speed
        rem = L - s
        h = 0.5 * a * dt                     # the speed that still stops in ``rem`` at ``a``, per tick
        v_stop = sqrt(h * h + 2.0 * a * rem) - h
        if v > v_stop:
            v = v_stop
        s += v * dt
        sp, sq, spv, sqv, p0, q0 = self._sp, self._sq, self._spv, self._sqv, self._p0, self._q0
        if s >= L:                           # arrived: the target's own values from now on
            self._seg_len = self._seg_s = self._seg_v = 0.0
            if t.code != _JP:
                sp[0], sp[1], sp[2] = t.px, t.py, t.pz
                spv[0], spv[1], spv[2] = t.vx, t.vy, t.vz
            sq[0], sq[1], sq[2] = t.q1, t.q2, t.q3
            sqv[0], sqv[1], sqv[2] = t.w1, t.w2, t.w3
            return
        self._seg_s, self._seg_v = s, v
        f, r = s / L, v / L
        if t.code != _JP:                    # the Cartesian setpoint moves along the line, ...
            dx, dy, dz = t.px - p0[0], t.py - p0[1], t.pz - p0[2]
            sp[0], sp[1], sp[2] = p0[0] + f * dx, p0[1] + f * dy, p0[2] + f * dz
            spv[0], spv[1], spv[2] = r * dx, r * dy, r * dz
        d1, d2, d3 = t.q1 - q0[0], t.q2 - q0[1], t.q3 - q0[2]   # ... the joint one in proportion
        sq[0], sq[1], sq[2] = q0[0] + f * d1, q0[1] + f * d2, q0[2] + f * d3
        sqv[0], sqv[1], sqv[2] = r * d1, r * d2, r * d3

    def _begin(self, t: Target, q: Sequence[float], p: Sequence[float]) -> None:
        """Start following a new target: a stream step is taken at once, a far
        target gets an approach segment from the present setpoint."""
        prev = self._active
        self._active = t
        code = t.code
        sp, sq, spv, sqv, p0, q0 = self._sp, self._sq, self._spv, self._sqv, self._p0, self._q0
        ig = self._integ
        if prev is None or not (prev.code == code or (prev.code in (_CP, _HOLD) and code in (_CP, _HOLD))):
            ig[0] = ig[1] = ig[2] = 0.0                      # a change of mode: start afresh
        if t.code == _CP or t.code == _HOLD:
            if t.code == _HOLD and t.capture:  # hold where the arm is now
                t.px, t.py, t.pz = p[0], p[1], p[2]
                t.q1, t.q2, t.q3 = q[0], q[1], q[2]
                t.capture = False
            if not (self._has_cart_sp and prev is not None and prev.code in (_CP, _HOLD)):
                sp[0], sp[1], sp[2] = p[0], p[1], p[2]
                sq[0], sq[1], sq[2] = q[0], q[1], q[2]
                spv[0] = spv[1] = spv[2] = sqv[0] = sqv[1] = sqv[2] = 0.0
            dx, dy, dz = t.px - sp[0], t.py - sp[1], t.pz - sp[2]
            L = sqrt(dx * dx + dy * dy + dz * dz)
            self._has_cart_sp = self._has_joint_sp = True
            if L <= self.approach_distance:
                self._seg_len = self._seg_s = self._seg_v = 0.0
                sp[0], sp[1], sp[2] = t.px, t.py, t.pz
                sq[0], sq[1], sq[2] = t.q1, t.q2, t.q3
                spv[0], spv[1], spv[2] = t.vx, t.vy, t.vz
                sqv[0], sqv[1], sqv[2] = t.w1, t.w2, t.w3
                return
            v0 = (spv[0] * dx + spv[1] * dy + spv[2] * dz) / L   # keep the speed along the new line
            p0[0], p0[1], p0[2] = sp[0], sp[1], sp[2]
        elif t.code == _JP:
            if not (self._has_joint_sp and prev is not None and prev.code in (_JP, _CP, _HOLD)):
                sq[0], sq[1], sq[2] = q[0], q[1], q[2]
                sqv[0] = sqv[1] = sqv[2] = 0.0
            d1, d2, d3 = t.q1 - sq[0], t.q2 - sq[1], t.q3 - sq[2]
            L = max(abs(d1), abs(d2), abs(d3))
            self._has_cart_sp, self._has_joint_sp = False, True
            if L <= self.approach_angle:
                self._seg_len = self._seg_s = self._seg_v = 0.0
                sq[0], sq[1], sq[2] = t.q1, t.q2, t.q3
                sqv[0], sqv[1], sqv[2] = t.w1, t.w2, t.w3
                return
            v0 = (sqv[0] * d1 + sqv[1] * d2 + sqv[2] * d3) / L
        else:
            self._seg_len = self._seg_s = self._seg_v = 0.0
            self._has_cart_sp = self._has_joint_sp = False
            return
        q0[0], q0[1], q0[2] = sq[0], sq[1], sq[2]
        ig[0] = ig[1] = ig[2] = 0.0                          # a far target: start afresh
        self._seg_len, self._seg_s = L, 0.0
        self._seg_v = 0.0 if v0 < 0.0 else (t.speed if v0 > t.speed else v0)

    def __repr__(self) -> str:
        return f"Controller(model={self.model.name}, mode={self.mode!r})"


# -- helpers (off the hot path) -------------------------------------------------------
def _joint_velocity(q: Sequence[float], v: Sequence[float], model: DeviceModel) -> tuple:
    """q̇ = J(q)⁻¹·v (rad/s) for a tip velocity v (m/s); zero for v = 0 or at a singularity.

    Plain floats (Cramer's rule): streaming ``set_cp`` calls may come every tick."""
    vx, vy, vz = v[0], v[1], v[2]
    if vx == 0.0 and vy == 0.0 and vz == 0.0:
        return (0.0, 0.0, 0.0)
    a, b, c, d, e, f, g, h, i = jacobian_fast(q[0], q[1], q[2], model)
    co0, co1, co2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co0 + b * co1 + c * co2
    if abs(det) < 1e-9:
        return (0.0, 0.0, 0.0)
    return ((vx * co0 + b * (f * vz - vy * i) + c * (vy * h - e * vz)) / det,
            (a * (vy * i - f * vz) + vx * co1 + c * (d * vz - vy * g)) / det,
            (a * (e * vz - vy * h) + b * (vy * g - d * vz) + vx * co2) / det)


def _flag(value: Any, name: str) -> bool:
    """A yes/no option: a bool (Python's or numpy's); CommandError for anything else, 0 and 1
    too (``clamp="no"`` would otherwise be truthy, ``clamp=1`` a number where a flag belongs)."""
    if value is True or value is False:
        return value
    if getattr(getattr(value, "dtype", None), "kind", None) == "b" and getattr(value, "ndim", 0) == 0:
        return bool(value)
    raise CommandError(f"{name}: expected True or False, got {value!r}")


def _fmt(v: Sequence[float]) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in v) + ")"


def joint_limit_violation(q: Sequence[float], model: DeviceModel = OMNI) -> str:
    """A sentence saying which joint is outside its range, or "" (rad; elbow relative)."""
    q1, q2, q3 = q
    problems = []
    lo, hi = model.waist_range
    if not lo <= q1 <= hi:
        problems.append(f"waist θ1 = {q1:.4f} outside [{lo}, {hi}]")
    lo, hi = model.shoulder_range
    if not lo <= q2 <= hi:
        problems.append(f"shoulder θ2 = {q2:.4f} outside [{lo}, {hi}]")
    lo, hi = model.elbow_rel_range
    if not lo <= q3 - q2 <= hi:
        problems.append(f"elbow θ3 − θ2 = {q3 - q2:.4f} outside [{lo}, {hi}]")
    return "; ".join(problems)


def clamp_to_joint_limits(q: Sequence[float], model: DeviceModel = OMNI) -> tuple:
    """Joint angles (rad) moved into the model's ranges (elbow range relative to θ2)."""
    q1 = min(max(q[0], model.waist_range[0]), model.waist_range[1])
    q2 = min(max(q[1], model.shoulder_range[0]), model.shoulder_range[1])
    rel = min(max(q[2] - q2, model.elbow_rel_range[0]), model.elbow_rel_range[1])
    return (q1, q2, q2 + rel)
