"""The servo-thread view: how code on the servo thread sees and drives the device.

Two views of one pipeline, built once per device (nothing allocated a tick):

- ``TickView`` (observers: ``dev.add_tap(fn)``, the recorder, the teleop I/O
  wake-up) reads the tick's values and has no command methods. Its vectors
  are the pipeline's own live lists (SI, base frame), valid during the call:
  read them, copy what you keep (``tuple(view.position)``), never write them.
- ``ServoView`` (``dev.on_tick(fn)``: users' code, the teleop follower) reads
  the same values and also commands: ``servo_cf``, ``servo_cp``, ``servo_jp``,
  ``servo_jf``, ``hold``, ``free``, with the Device methods' validation,
  clamping and fault checks (``FaultError`` while faulted). A command issued
  inside ``on_tick`` is effective THIS tick: the controller's output is
  recomputed for it before the tick's force goes to safety and the motors
  (``view.force`` read before the command is the force of the previous target);
  with ``next_tick=True`` it acts from the next tick on, this tick's output
  unchanged (for a command computed from this tick's force: the teleop follower).

The command functions here (``refuse_if_faulted``, ``check_options``,
``command_*``) are the one implementation behind both the views and Device.
"""
from __future__ import annotations

import inspect
from typing import TYPE_CHECKING, Any, Optional, Sequence

from .control import Controller
from .errors import CommandError, FaultError
from .safety import Safety

if TYPE_CHECKING:
    from .pipeline import Pipeline

__all__ = ["TickView", "ServoView", "check_options", "refuse_if_faulted", "CP_ACCEPTED",
           "JP_ACCEPTED", "command_cf", "command_cp", "command_jp", "command_jf"]

#: the keyword options servo_cp / servo_jp accept (theirs and those passed on to the Controller)
CP_ACCEPTED = ("stiffness", "damping", "clamp") + tuple(
    n for n, p in inspect.signature(Controller.set_cp).parameters.items() if p.kind is p.KEYWORD_ONLY)
JP_ACCEPTED = ("kp", "kd", "clamp") + tuple(
    n for n, p in inspect.signature(Controller.set_jp).parameters.items() if p.kind is p.KEYWORD_ONLY)


def check_options(call: str, options: dict, accepted: Sequence[str]) -> None:
    """CommandError naming the unknown keyword options of ``call`` and the accepted ones."""
    unknown = sorted(k for k in options if k not in accepted)
    if unknown:
        raise CommandError(f"{call}: unknown option(s) {', '.join(unknown)}; "
                           f"it takes {', '.join(accepted)}")


def refuse_if_faulted(safety: Safety) -> None:
    """FaultError while a fault is latched (a command would change nothing: output stays zero)."""
    if safety.faulted:
        raise FaultError(f"device is in a latched fault ({safety.fault}); "
                         f"output stays zero until clear_fault()")


def command_cf(ctl: Controller, safety: Safety, force: Sequence[float]) -> None:
    """servo_cf: a tip force (N, base frame); safety clamps its norm."""
    refuse_if_faulted(safety)
    f = safety.validate_vector(force, "servo_cf force")
    ctl.set_cf(*f)


def command_cp(ctl: Controller, safety: Safety, position: Sequence[float],
               hint: Optional[Sequence[float]], stiffness: Optional[float], damping: Optional[float],
               clamp: bool, options: dict) -> tuple:
    """servo_cp: Cartesian impedance to ``position`` (m); ``hint`` the present joint angles
    (rad, picks θ1 on the base axis) or None. Returns the target used (m)."""
    refuse_if_faulted(safety)
    check_options("servo_cp", options, CP_ACCEPTED)
    p = safety.validate_vector(position, "servo_cp position")
    return ctl.set_cp(p[0], p[1], p[2], stiffness=stiffness, damping=damping, q_hint=hint, clamp=clamp, **options)


def command_jp(ctl: Controller, safety: Safety, q: Sequence[float], kp: Optional[float],
               kd: Optional[float], options: dict) -> None:
    """servo_jp: joint PD to the angles ``q`` (rad; θ3 absolute)."""
    refuse_if_faulted(safety)
    check_options("servo_jp", options, JP_ACCEPTED)
    v = safety.validate_vector(q, "servo_jp angles")
    ctl.set_jp(v[0], v[1], v[2], kp=kp, kd=kd, **options)


def command_jf(ctl: Controller, safety: Safety, torque: Sequence[float]) -> None:
    """servo_jf: joint torques (N·m), clamped to the motor limits."""
    refuse_if_faulted(safety)
    t = safety.validate_vector(torque, "servo_jf torque")
    ctl.set_jf(*t)


_LISTS = {
    "_p": "the pipeline (private)",
    "q": "joint angles (rad)", "qd": "joint velocities (rad/s)",
    "position": "tip position (m, base frame)", "velocity": "tip velocity (m/s, base frame)",
    "gimbal": "gimbal yaw, pitch, roll (rad)",
    "force": "in on_tick: the controller's force this tick so far (N); in a tap: the force sent",
    "torque": "joint torques (N·m): the previous tick's in on_tick, this tick's in a tap",
    "raw": "raw joint readings (transport units)",
    "raw_gimbal": "raw gimbal readings (transport units)",
    "force_requested": "controller + on_tick force before the safety clamp (N; taps)",
    "p": "the older name of position", "v": "the older name of velocity",
}


class _Lists:
    """The tick's vectors: the pipeline's own lists (updated in place, never replaced), so
    the views read them directly (a slot each, no property call)."""

    __slots__ = _LISTS

    q: list
    qd: list
    position: list
    velocity: list
    gimbal: list
    force: list
    torque: list
    raw: list
    raw_gimbal: list
    force_requested: list
    p: list
    v: list

    def __init__(self, pipeline: "Pipeline") -> None:
        self._p = pipeline
        self.q, self.qd, self.gimbal, self.raw = pipeline.q, pipeline.qd, pipeline.gimbal, pipeline.raw
        self.position = self.p = pipeline.p
        self.velocity = self.v = pipeline.v
        self.force, self.torque = pipeline.force, pipeline.torque
        self.force_requested = pipeline.force_requested
        self.raw_gimbal = pipeline.sample.gimbal

    mode = property(lambda self: self._p.controller.mode, doc="active command mode")
    fault = property(lambda self: self._p.safety.fault, doc="latched fault or None")
    orientation = property(lambda self: self._p.quat, doc="stylus quaternion (x, y, z, w), base frame")
    quat = property(lambda self: self._p.quat, doc="the older name of orientation")


class TickView(_Lists):
    """The read-only view of a tick that observers (taps) get after the output is written:
    no command methods. It is where the pipeline keeps the tick's scalars (written by the
    tick itself: nothing copied), so read it, never write it: a written attribute or list
    element is what the device then reports. See the module docstring."""

    __slots__ = {
        "t": "device time (s)", "tick": "tick number (as DeviceState.tick)",
        "seq": "transport sequence number of the sample (-1: none)", "buttons": "button bitmask",
        "fault_code": "latched fault code (0: none)", "mode_code": "the mode code that ran",
        "status": "transport/firmware status flags of the sample (0: fine)",
    }

    def __init__(self, pipeline: "Pipeline") -> None:
        super().__init__(pipeline)
        self.t, self.tick, self.seq, self.buttons = 0.0, 0, -1, 0
        self.fault_code = self.mode_code = self.status = 0


class ServoView(_Lists):
    """The view ``on_tick`` callbacks receive: the tick's values and commands effective this tick."""

    __slots__ = {"_s": "the tick's scalars (the pipeline's TickView)"}

    def __init__(self, pipeline: "Pipeline") -> None:
        super().__init__(pipeline)
        self._s = pipeline.observer

    t = property(lambda self: self._s.t, doc="device time (s)")
    tick = property(lambda self: self._s.tick, doc="tick number (the ticks before this one)")
    seq = property(lambda self: self._s.seq, doc="transport sequence number of the sample (-1: none)")
    buttons = property(lambda self: self._s.buttons, doc="button bitmask")

    # each command: effective this tick, or with ``next_tick=True`` from the next tick on (the
    # target is set, this tick's output stays that of the previous target: a command computed
    # from this tick's force, as the teleop follower's, acts where that force was measured)
    def servo_cf(self, force: Sequence[float], *, next_tick: bool = False) -> None:
        """A tip force (N, base frame), clamped to the device's limit."""
        p = self._p
        command_cf(p.controller, p.safety, force)
        p.commanded = not next_tick

    def servo_cp(self, position: Sequence[float], stiffness: Optional[float] = None,
                 damping: Optional[float] = None, clamp: bool = False, *, next_tick: bool = False,
                 **options: Any) -> tuple:
        """Cartesian impedance to ``position`` (m, base frame); as ``Device.servo_cp``
        (``clamp=True`` projects an unreachable target). Returns the target used (m)."""
        p = self._p
        used = command_cp(p.controller, p.safety, position, p.q if p.measured else None,
                          stiffness, damping, clamp, options)
        p.commanded = not next_tick
        return used

    def servo_jp(self, q: Sequence[float], kp: Optional[float] = None, kd: Optional[float] = None,
                 *, next_tick: bool = False, **options: Any) -> None:
        """Joint PD to the angles ``q`` (rad); as ``Device.servo_jp``."""
        p = self._p
        command_jp(p.controller, p.safety, q, kp, kd, options)
        p.commanded = not next_tick

    def servo_jf(self, torque: Sequence[float], *, next_tick: bool = False) -> None:
        """Joint torques (N·m), clamped to the motor limits."""
        p = self._p
        command_jf(p.controller, p.safety, torque)
        p.commanded = not next_tick

    def hold(self, *, next_tick: bool = False) -> None:
        """Hold the present pose (this tick's joint angles)."""
        p = self._p
        p.controller.hold(p.q)
        p.commanded = not next_tick

    def free(self, *, next_tick: bool = False) -> None:
        """No force: the stylus moves freely."""
        p = self._p
        p.controller.free()
        p.commanded = not next_tick
