"""The controller's commands: the servo modes and one typed target per mode (SI units).

A target is built whole by a command call (``Controller.set_cp`` …) on the
application thread and swapped in with one assignment; the servo tick reads
it and dispatches on its ``code``. See docs/control.md for what each mode does.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from enum import IntEnum
from types import MappingProxyType
from typing import Any, ClassVar, Final, Literal, Union

from .errors import CommandError

__all__ = ["ServoMode", "MODES", "MODE_CODES", "MODE_NAMES", "Target", "Free", "CartesianForce",
           "CartesianPosition", "JointPosition", "JointTorque", "Hold"]

# The mode codes as plain ints: the tick compares these (an IntEnum member compares slower
# than an int), and the type checker narrows a target by them. ServoMode is built from them.
FREE: Final = 0
CF: Final = 1
CP: Final = 2
JP: Final = 3
JF: Final = 4
HOLD: Final = 5


class ServoMode(IntEnum):
    """The controller's servo modes. The values are the mode codes of the state and of
    recordings (``mode_code``: the file format, never renumber); ``label`` is the name
    shown in states, stats and JSON ("cp")."""

    FREE = FREE     # no output
    CF = CF         # a constant tip force
    CP = CP         # Cartesian impedance to a position (plus a joint PD to its IK solution)
    JP = JP         # joint PD to joint angles
    JF = JF         # direct joint torques
    HOLD = HOLD     # cp at a held pose, default gains

    @property
    def label(self) -> str:
        """The mode's name as states and JSON show it ("free", "cf", "cp", "jp", "jf", "hold")."""
        return MODES[self._value_]     # a tuple read: Enum.name is slow, and states read this

    @classmethod
    def parse(cls, mode: Union["ServoMode", str]) -> "ServoMode":
        """A ServoMode from itself or its label ("cp"); CommandError for anything else."""
        if isinstance(mode, ServoMode):
            return mode
        try:
            return _BY_LABEL[mode]
        except (KeyError, TypeError):
            raise CommandError(f"unknown mode {mode!r}; modes: {', '.join(MODES)}") from None


#: the mode labels in code order (the codes are 0, 1, … in order)
MODES: tuple[str, ...] = tuple(m.name.lower() for m in ServoMode)
assert [m.value for m in ServoMode] == list(range(len(MODES)))
#: label → code (plain ints), read-only
MODE_CODES: Mapping[str, int] = MappingProxyType({m.label: m.value for m in ServoMode})
#: code → label, read-only
MODE_NAMES: Mapping[int, str] = MappingProxyType({m.value: m.label for m in ServoMode})
_BY_LABEL = {m.label: m for m in ServoMode}


class _TargetBase:
    """What every target has: its mode and its fields as a dict."""

    __slots__ = ()
    mode: ClassVar[ServoMode]

    def as_dict(self) -> dict:
        """``{"mode": label, field: value, …}`` (SI units), plain Python values."""
        out: dict[str, Any] = {"mode": self.mode.label}
        for f in fields(self):  # type: ignore[arg-type]  # every subclass is a dataclass
            out[f.name] = getattr(self, f.name)
        return out


@dataclass(slots=True, kw_only=True)
class Free(_TargetBase):
    """No output (F = 0, τ = 0; gravity feed-forward only if forced on)."""

    mode: ClassVar[ServoMode] = ServoMode.FREE
    code: Literal[0] = field(default=FREE, init=False, repr=False)


@dataclass(slots=True, kw_only=True)
class CartesianForce(_TargetBase):
    """A constant tip force (N, base frame)."""

    mode: ClassVar[ServoMode] = ServoMode.CF
    code: Literal[1] = field(default=CF, init=False, repr=False)
    fx: float
    fy: float
    fz: float


@dataclass(slots=True, kw_only=True)
class JointTorque(_TargetBase):
    """Direct joint torques (N·m)."""

    mode: ClassVar[ServoMode] = ServoMode.JF
    code: Literal[4] = field(default=JF, init=False, repr=False)
    t1: float
    t2: float
    t3: float


@dataclass(slots=True, kw_only=True)
class JointPosition(_TargetBase):
    """Joint angles to go to and hold by joint PD.

    q1..q3 the angles (rad, θ3 absolute); k1..k3 stiffness (N·m/rad) and d1..d3
    damping (N·m·s/rad) per joint; w1..w3 the target's own velocity (rad/s, fed
    forward); speed (rad/s) and accel (rad/s²) bound the approach to a far target.
    """

    mode: ClassVar[ServoMode] = ServoMode.JP
    code: Literal[3] = field(default=JP, init=False, repr=False)
    q1: float
    q2: float
    q3: float
    k1: float
    k2: float
    k3: float
    d1: float
    d2: float
    d3: float
    speed: float
    accel: float
    w1: float = 0.0
    w2: float = 0.0
    w3: float = 0.0


@dataclass(slots=True, kw_only=True)
class _Pose(_TargetBase):
    """The fields of a Cartesian impedance target (cp and hold).

    px..pz the tip position (m, base frame) and q1..q3 its joint solution (rad);
    kx..kz stiffness (N/m) and dx..dz damping (N·s/m) per base-frame axis;
    k1..k3 (N·m/rad) and d1..d3 (N·m·s/rad) the joint PD to q; vx..vz the
    target's own velocity (m/s) and w1..w3 its joint velocity (rad/s), fed
    forward; speed (m/s) and accel (m/s²) bound the approach to a far target.
    """

    px: float
    py: float
    pz: float
    q1: float
    q2: float
    q3: float
    kx: float
    ky: float
    kz: float
    dx: float
    dy: float
    dz: float
    k1: float
    k2: float
    k3: float
    d1: float
    d2: float
    d3: float
    speed: float
    accel: float
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    w1: float = 0.0
    w2: float = 0.0
    w3: float = 0.0


@dataclass(slots=True, kw_only=True)
class CartesianPosition(_Pose):
    """A tip position to go to and hold by Cartesian impedance plus a joint PD to its IK
    solution (fields: see ``_Pose``)."""

    mode: ClassVar[ServoMode] = ServoMode.CP
    code: Literal[2] = field(default=CP, init=False, repr=False)


@dataclass(slots=True, kw_only=True)
class Hold(_Pose):
    """cp at a held pose with the default gains. ``capture=True``: hold wherever the
    first tick that sees it finds the arm; that tick writes the pose in (px..pz,
    q1..q3) and clears ``capture``, the one change a target sees after it is swapped in."""

    mode: ClassVar[ServoMode] = ServoMode.HOLD
    code: Literal[5] = field(default=HOLD, init=False, repr=False)
    capture: bool = False


#: any target; the tick narrows it by ``code``
Target = Union[Free, CartesianForce, CartesianPosition, JointPosition, JointTorque, Hold]
