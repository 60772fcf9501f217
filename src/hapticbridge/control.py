"""The controller: what force and torque each servo mode asks for (SI, base frame).

Modes (``Controller.mode`` / ``mode_code``), set from any thread, effective at
the next tick:

====== ==== =================================================================
mode   code output each tick
====== ==== =================================================================
free   0    nothing (F = 0, τ = 0)
cf     1    F = F* (a constant tip force)
cp     2    Cartesian impedance to p*: F = K·(p_s − p) + D·(v_s − v), plus a
            joint PD to the IK solution q* of p*: τ = Kq·(q_s − q) + Dq·(q̇_s − q̇)
jp     3    joint PD to q*: τ = Kp·(q_s − q) + Kd·(q̇_s − q̇)
jf     4    τ = τ* (direct joint torque)
hold   5    cp at the pose where the hold began (both parts, no approach motion)
====== ==== =================================================================

plus gravity feed-forward ``τ += dynamics.gravity_torque(q)`` where enabled.
``F`` goes to ``force_out`` (N), ``τ`` to ``torque_out`` (N·m); the pipeline
then adds the user's on_tick force, clamps (safety) and sends Jᵀ·F + τ.

Approach: a new cp/jp target is not a step. The setpoint (p_s, q_s) moves
from where it was (or, entering the mode, from the measured pose) to the
target on a straight line at ``max_speed`` (Cartesian) / ``max_joint_speed``
(joint space, fastest joint), with its velocity (v_s, q̇_s) fed forward to
the damping. So a far target never slams the arm into the force clamp or the
velocity guard, and a stream of small targets (teleoperation, trajectories)
is followed without lag: each new target continues from the last setpoint.

Why both parts in cp: the Cartesian spring gives the feel users expect
(isotropic stiffness in the base frame); the joint PD to the IK solution
keeps stiffness where Jᵀ·K·J is weak (near the stretched-arm singularity).
With gravity feed-forward the remaining error is Coulomb friction over the
total stiffness, ≈ 0.1 mm on the OMNI at the defaults: no integral term.

Defaults (``model`` = OMNI values shown; l = (l2 + l3)/2 = 0.135 m):

=========================== ============================ =========== ======
parameter                   default                      OMNI        unit
=========================== ============================ =========== ======
cp stiffness K              0.5 · nominal_stiffness      350         N/m
cp damping D                0.5 · nominal_damping        2.5         N·s/m
cp joint stiffness Kq       0.5 · nominal_stiffness · l² 6.38        N·m/rad
cp joint damping Dq         0.5 · nominal_damping · l²   0.0456      N·m·s/rad
jp kp                       nominal_stiffness · l²       12.76       N·m/rad
jp kd                       nominal_damping · l²         0.0911      N·m·s/rad
max_speed (cp approach)     0.25                         0.25        m/s
max_joint_speed (jp)        2.0                          2.0         rad/s
largest K accepted          4 · nominal_stiffness        2800        N/m
largest D accepted          4 · nominal_damping          20          N·s/m
=========================== ============================ =========== ======

So at the defaults the cp total stiffness at the home pose equals the
device's nominal rendering stiffness, and every gain is within it. Joint
gain limits are the Cartesian ones times l².

Gravity feed-forward (``gravity_compensation``): None (default) means per
mode, ON in cp, jp and hold (they hold poses), OFF in free, cf and jf (the
output is exactly what was asked: free is unpowered, cf gives τ = Jᵀ·F, jf
gives τ = τ*). True or False overrides it for every mode.

Unreachable cp targets (outside the reach shell around the shoulder, or
needing a joint outside its range) raise ``hb.UnreachableError`` naming the
limits; ``clamp=True`` instead moves the target to the nearest reachable
point (radially onto the shell, then joints into their ranges). jp targets
outside the joint ranges likewise raise UnreachableError unless clamp=True.
"""
from __future__ import annotations

from math import sqrt
from typing import Optional, Sequence, Union

from .dynamics import gravity_torque
from .errors import CommandError, UnreachableError
from .kinematics import fk_fast, ik_fast
from .model import OMNI, DeviceModel
from .safety import validate_scalar, validate_vector

__all__ = ["Controller", "MODES", "MODE_CODES", "MODE_NAMES", "gravity_torque"]

MODES = ("free", "cf", "cp", "jp", "jf", "hold")
MODE_CODES = {name: code for code, name in enumerate(MODES)}
MODE_NAMES = dict(enumerate(MODES))

_FREE, _CF, _CP, _JP, _JF, _HOLD = range(6)
#: modes whose gravity feed-forward is on by default
_GRAVITY_DEFAULT = (False, False, True, True, False, True)

Gains = Union[float, Sequence[float], None]


class _Target:
    """One immutable command, built whole off the hot path and swapped in atomically."""

    __slots__ = ("code", "name", "fx", "fy", "fz", "px", "py", "pz", "q1", "q2", "q3",
                 "kx", "ky", "kz", "dx", "dy", "dz", "k1", "k2", "k3", "d1", "d2", "d3",
                 "speed", "capture")

    def __init__(self, code: int, **values: float) -> None:
        self.code = code
        self.name = MODES[code]
        for k in self.__slots__[2:]:
            setattr(self, k, 0.0)
        self.capture = False
        for k, v in values.items():
            setattr(self, k, v)


class Controller:
    """Turns the active command into a tip force and joint torques each tick.

    ``model``: the DeviceModel (gains, limits, gravity); ``dt``: servo period
    (s). ``max_speed`` (m/s) and ``max_joint_speed`` (rad/s) bound the
    approach to new targets; ``gravity_compensation`` see the module doc.
    Setters validate (CommandError, UnreachableError) and may be called from
    any thread; ``compute`` runs on the servo thread.
    """

    def __init__(self, model: DeviceModel = OMNI, dt: float = 0.001, *,
                 max_speed: float = 0.25, max_joint_speed: float = 2.0,
                 gravity_compensation: Optional[bool] = None) -> None:
        self.model = model
        self.dt = validate_scalar(dt, "dt", minimum=1e-6, maximum=1.0)
        self.max_speed = validate_scalar(max_speed, "max_speed", minimum=1e-6)
        self.max_joint_speed = validate_scalar(max_joint_speed, "max_joint_speed", minimum=1e-6)
        self.gravity_compensation = gravity_compensation
        lever = 0.5 * (model.l2 + model.l3)
        self.lever2 = lever * lever
        k0, d0 = model.nominal_stiffness, model.nominal_damping
        #: defaults (see the module table)
        self.cp_stiffness = 0.5 * k0
        self.cp_damping = 0.5 * d0
        self.cp_joint_stiffness = 0.5 * k0 * self.lever2
        self.cp_joint_damping = 0.5 * d0 * self.lever2
        self.jp_kp = k0 * self.lever2
        self.jp_kd = d0 * self.lever2
        self.max_stiffness = 4.0 * k0
        self.max_damping = 4.0 * d0
        self._target = _Target(_FREE)
        # servo-thread state: the moving setpoint of the active target
        self._active: Optional[_Target] = None
        self._sp = [0.0, 0.0, 0.0]      # Cartesian setpoint (m)
        self._sq = [0.0, 0.0, 0.0]      # joint setpoint (rad)
        self._p0 = [0.0, 0.0, 0.0]      # segment start, Cartesian
        self._q0 = [0.0, 0.0, 0.0]      # segment start, joints
        self._seg_len = 0.0             # segment length (m for cp, rad for jp)
        self._seg_s = 0.0               # distance travelled along it
        self._seg_rate = 0.0            # speed along it (per second)
        self._has_cart_sp = False
        self._has_joint_sp = False

    # -- reading ----------------------------------------------------------------
    @property
    def mode(self) -> str:
        """Name of the active mode: free, cf, cp, jp, jf or hold."""
        return self._target.name

    @property
    def mode_code(self) -> int:
        """Small int of the active mode (see ``MODE_CODES``), for recordings."""
        return self._target.code

    @property
    def target(self) -> dict:
        """The active command's parameters as a dict (SI units)."""
        t = self._target
        return {k: getattr(t, k) for k in _Target.__slots__}

    def gravity_enabled(self, mode: Optional[str] = None) -> bool:
        """Whether gravity feed-forward is applied in ``mode`` (default: the active one)."""
        code = self._target.code if mode is None else _mode_code(mode)
        g = self.gravity_compensation
        return _GRAVITY_DEFAULT[code] if g is None else bool(g)

    @property
    def setpoint(self) -> tuple:
        """(p_s, q_s): the moving Cartesian (m) and joint (rad) setpoints now."""
        return tuple(self._sp), tuple(self._sq)

    # -- mode setters (application threads) ---------------------------------------
    def free(self) -> None:
        """No output (gravity feed-forward only if ``gravity_compensation`` is True)."""
        self._target = _Target(_FREE)

    def set_cf(self, fx: float, fy: float, fz: float) -> None:
        """A constant tip force (N, base frame); safety clamps its norm."""
        f = validate_vector((fx, fy, fz), "servo_cf force")
        self._target = _Target(_CF, fx=f[0], fy=f[1], fz=f[2])

    def set_jf(self, t1: float, t2: float, t3: float) -> None:
        """Direct joint torques (N·m); safety clamps them per joint."""
        t = validate_vector((t1, t2, t3), "servo_jf torque")
        self._target = _Target(_JF, q1=t[0], q2=t[1], q3=t[2])

    def set_cp(self, x: float, y: float, z: float, stiffness: Gains = None, damping: Gains = None,
               q_hint: Optional[Sequence[float]] = None, clamp: bool = False, *,
               joint_stiffness: Gains = None, joint_damping: Gains = None,
               speed: Optional[float] = None) -> tuple:
        """Go to and hold the tip position (x, y, z) (m, base frame) by impedance.

        ``stiffness`` N/m and ``damping`` N·s/m: a number or three (diagonal,
        base-frame axes); ``joint_stiffness`` N·m/rad and ``joint_damping``
        N·m·s/rad for the joint PD to the IK solution (0 turns it off);
        ``speed`` the approach speed (m/s). ``q_hint``: present joint angles,
        to pick θ1 on the base axis. Unreachable: UnreachableError, or with
        ``clamp=True`` the nearest reachable point. Returns the target used
        (x, y, z) (m).
        """
        p = validate_vector((x, y, z), "servo_cp position")
        if q_hint is not None:
            q_hint = validate_vector(q_hint, "servo_cp q_hint")
        kx, ky, kz = self._gains(stiffness, self.cp_stiffness, self.max_stiffness, "servo_cp stiffness (N/m)")
        dx, dy, dz = self._gains(damping, self.cp_damping, self.max_damping, "servo_cp damping (N·s/m)")
        k1, k2, k3 = self._gains(joint_stiffness, self.cp_joint_stiffness, self.max_stiffness * self.lever2,
                                 "servo_cp joint_stiffness (N·m/rad)")
        d1, d2, d3 = self._gains(joint_damping, self.cp_joint_damping, self.max_damping * self.lever2,
                                 "servo_cp joint_damping (N·m·s/rad)")
        sp = self.max_speed if speed is None else validate_scalar(speed, "servo_cp speed (m/s)", minimum=1e-6)
        p, q = self.solve_target(p, q_hint=q_hint, clamp=clamp)
        self._target = _Target(_CP, px=p[0], py=p[1], pz=p[2], q1=q[0], q2=q[1], q3=q[2],
                               kx=kx, ky=ky, kz=kz, dx=dx, dy=dy, dz=dz,
                               k1=k1, k2=k2, k3=k3, d1=d1, d2=d2, d3=d3, speed=sp)
        return p

    def set_jp(self, q1: float, q2: float, q3: float, kp: Gains = None, kd: Gains = None,
               clamp: bool = False, *, speed: Optional[float] = None) -> tuple:
        """Go to and hold joint angles (rad; θ3 absolute) by joint PD.

        ``kp`` N·m/rad, ``kd`` N·m·s/rad: a number or one per joint; ``speed``
        the approach speed of the fastest joint (rad/s). Angles outside the
        joint ranges: UnreachableError, or clamped with ``clamp=True``.
        Returns the target used (rad).
        """
        q = validate_vector((q1, q2, q3), "servo_jp angles")
        k1, k2, k3 = self._gains(kp, self.jp_kp, self.max_stiffness * self.lever2, "servo_jp kp (N·m/rad)")
        d1, d2, d3 = self._gains(kd, self.jp_kd, self.max_damping * self.lever2, "servo_jp kd (N·m·s/rad)")
        sp = (self.max_joint_speed if speed is None
              else validate_scalar(speed, "servo_jp speed (rad/s)", minimum=1e-6))
        msg = joint_limit_violation(q, self.model)
        if msg:
            if not clamp:
                raise UnreachableError(f"servo_jp target {_fmt(q)} rad: {msg}")
            q = clamp_to_joint_limits(q, self.model)
        self._target = _Target(_JP, q1=q[0], q2=q[1], q3=q[2], k1=k1, k2=k2, k3=k3,
                               d1=d1, d2=d2, d3=d3, speed=sp)
        return q

    def hold(self, q_now: Optional[Sequence[float]] = None) -> None:
        """Hold a pose: cp (default gains, gravity ff) at fk(q_now) with q_now as
        the joint target; ``q_now=None`` holds wherever the next tick finds the arm."""
        k, d = self.cp_stiffness, self.cp_damping
        kq, dq = self.cp_joint_stiffness, self.cp_joint_damping
        gains = dict(kx=k, ky=k, kz=k, dx=d, dy=d, dz=d, k1=kq, k2=kq, k3=kq, d1=dq, d2=dq, d3=dq,
                     speed=self.max_speed)
        if q_now is None:
            self._target = _Target(_HOLD, capture=True, **gains)
            return
        q = validate_vector(q_now, "hold pose")
        p = fk_fast(q[0], q[1], q[2], self.model)
        self._target = _Target(_HOLD, px=p[0], py=p[1], pz=p[2], q1=q[0], q2=q[1], q3=q[2], **gains)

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
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            v = validate_scalar(value, name, minimum=0.0, maximum=maximum)
            return (v, v, v)
        vals = validate_vector(value, name)
        for v in vals:
            validate_scalar(v, name, minimum=0.0, maximum=maximum)
        return vals

    # -- the hot path ------------------------------------------------------------------
    def compute(self, q: Sequence[float], qd: Sequence[float], p: Sequence[float],
                v: Sequence[float], J: Sequence[float], force_out: list, torque_out: list) -> None:
        """One tick: write the tip force (N, base frame) into ``force_out`` and
        the extra joint torque (N·m) into ``torque_out`` (lists of 3).

        q, qd: joint angles (rad) and velocities (rad/s); p, v: tip position (m)
        and velocity (m/s); J: the row-major 9-tuple Jacobian (unused by the
        present modes, kept for the pipeline's contract). Plain floats only.
        """
        t = self._target                     # one read: the switch is atomic
        code = t.code
        if t is not self._active:
            self._begin(t, q, p)
        t1 = t2 = t3 = 0.0
        if code == _CP or code == _HOLD:
            sp, sq = self._sp, self._sq
            vsx = vsy = vsz = w1 = w2 = w3 = 0.0
            L = self._seg_len
            if self._seg_s < L:
                s = self._seg_s + self._seg_rate * self.dt
                p0, q0 = self._p0, self._q0
                if s >= L:
                    s = L
                    sp[0], sp[1], sp[2] = t.px, t.py, t.pz
                    sq[0], sq[1], sq[2] = t.q1, t.q2, t.q3
                else:
                    f = s / L
                    sp[0] = p0[0] + f * (t.px - p0[0])
                    sp[1] = p0[1] + f * (t.py - p0[1])
                    sp[2] = p0[2] + f * (t.pz - p0[2])
                    sq[0] = q0[0] + f * (t.q1 - q0[0])
                    sq[1] = q0[1] + f * (t.q2 - q0[1])
                    sq[2] = q0[2] + f * (t.q3 - q0[2])
                    r = self._seg_rate / L
                    vsx, vsy, vsz = r * (t.px - p0[0]), r * (t.py - p0[1]), r * (t.pz - p0[2])
                    w1, w2, w3 = r * (t.q1 - q0[0]), r * (t.q2 - q0[1]), r * (t.q3 - q0[2])
                self._seg_s = s
            force_out[0] = t.kx * (sp[0] - p[0]) + t.dx * (vsx - v[0])
            force_out[1] = t.ky * (sp[1] - p[1]) + t.dy * (vsy - v[1])
            force_out[2] = t.kz * (sp[2] - p[2]) + t.dz * (vsz - v[2])
            t1 = t.k1 * (sq[0] - q[0]) + t.d1 * (w1 - qd[0])
            t2 = t.k2 * (sq[1] - q[1]) + t.d2 * (w2 - qd[1])
            t3 = t.k3 * (sq[2] - q[2]) + t.d3 * (w3 - qd[2])
        else:
            if code == _CF:
                force_out[0], force_out[1], force_out[2] = t.fx, t.fy, t.fz
            else:
                force_out[0] = force_out[1] = force_out[2] = 0.0
            if code == _JP:
                sq = self._sq
                w1 = w2 = w3 = 0.0
                L = self._seg_len
                if self._seg_s < L:
                    s = self._seg_s + self._seg_rate * self.dt
                    q0 = self._q0
                    if s >= L:
                        s = L
                        sq[0], sq[1], sq[2] = t.q1, t.q2, t.q3
                    else:
                        f = s / L
                        sq[0] = q0[0] + f * (t.q1 - q0[0])
                        sq[1] = q0[1] + f * (t.q2 - q0[1])
                        sq[2] = q0[2] + f * (t.q3 - q0[2])
                        r = self._seg_rate / L
                        w1, w2, w3 = r * (t.q1 - q0[0]), r * (t.q2 - q0[1]), r * (t.q3 - q0[2])
                    self._seg_s = s
                t1 = t.k1 * (sq[0] - q[0]) + t.d1 * (w1 - qd[0])
                t2 = t.k2 * (sq[1] - q[1]) + t.d2 * (w2 - qd[1])
                t3 = t.k3 * (sq[2] - q[2]) + t.d3 * (w3 - qd[2])
            elif code == _JF:
                t1, t2, t3 = t.q1, t.q2, t.q3
        g = self.gravity_compensation
        if _GRAVITY_DEFAULT[code] if g is None else g:
            g1, g2, g3 = gravity_torque(q[0], q[1], q[2], self.model)
            t1 += g1
            t2 += g2
            t3 += g3
        torque_out[0], torque_out[1], torque_out[2] = t1, t2, t3

    def _begin(self, t: _Target, q: Sequence[float], p: Sequence[float]) -> None:
        """Start following a new target: set the segment from the present setpoint."""
        prev = self._active
        self._active = t
        code = t.code
        sp, sq, p0, q0 = self._sp, self._sq, self._p0, self._q0
        if code == _HOLD:
            if t.capture:  # hold where the arm is now
                t.px, t.py, t.pz = p[0], p[1], p[2]
                t.q1, t.q2, t.q3 = q[0], q[1], q[2]
                t.capture = False
            sp[0], sp[1], sp[2] = t.px, t.py, t.pz
            sq[0], sq[1], sq[2] = t.q1, t.q2, t.q3
            self._seg_len = self._seg_s = 0.0
            self._has_cart_sp = self._has_joint_sp = True
            return
        if code == _CP:
            if not (self._has_cart_sp and prev is not None and prev.code in (_CP, _HOLD)):
                sp[0], sp[1], sp[2] = p[0], p[1], p[2]
                sq[0], sq[1], sq[2] = q[0], q[1], q[2]
            p0[0], p0[1], p0[2] = sp[0], sp[1], sp[2]
            q0[0], q0[1], q0[2] = sq[0], sq[1], sq[2]
            dx, dy, dz = t.px - sp[0], t.py - sp[1], t.pz - sp[2]
            self._seg_len = sqrt(dx * dx + dy * dy + dz * dz)
            self._seg_s = 0.0
            self._seg_rate = t.speed
            self._has_cart_sp = self._has_joint_sp = True
            return
        if code == _JP:
            if not (self._has_joint_sp and prev is not None and prev.code in (_JP, _CP, _HOLD)):
                sq[0], sq[1], sq[2] = q[0], q[1], q[2]
            q0[0], q0[1], q0[2] = sq[0], sq[1], sq[2]
            self._seg_len = max(abs(t.q1 - sq[0]), abs(t.q2 - sq[1]), abs(t.q3 - sq[2]))
            self._seg_s = 0.0
            self._seg_rate = t.speed
            self._has_cart_sp = False
            self._has_joint_sp = True
            return
        self._has_cart_sp = self._has_joint_sp = False

    def __repr__(self) -> str:
        return f"Controller(model={self.model.name}, mode={self.mode!r})"


# -- helpers (off the hot path) -------------------------------------------------------
def _mode_code(mode: str) -> int:
    try:
        return MODE_CODES[mode]
    except KeyError:
        raise CommandError(f"unknown mode {mode!r}; modes: {', '.join(MODES)}") from None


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
