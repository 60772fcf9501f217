"""Plain data that crosses module boundaries: raw samples, motor commands, state.

RawSample and MotorCommand are mutable, preallocated once per device and
refilled every tick (the servo path allocates nothing that outlives a tick).
DeviceState is the immutable snapshot the public API hands out.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import numpy as np

__all__ = ["RawSample", "MotorCommand", "DeviceState", "DeviceInfo", "Limits",
           "JOINT_COUNTS", "JOINT_VENDOR_RAD", "JOINT_MODEL_RAD",
           "TORQUE_MODEL_NM", "TORQUE_VENDOR_MNM", "TORQUE_COUNTS"]

# What a transport's RawSample.joints hold (Transport.joint_units):
JOINT_COUNTS = "counts"          # encoder counts (firmware, simulated encoders)
JOINT_VENDOR_RAD = "vendor_rad"  # OpenHaptics joint angles j0..j2 (rad, vendor signs)
JOINT_MODEL_RAD = "model_rad"    # already model angles θ1..θ3 (replay)
# What a transport's MotorCommand.values hold (Transport.torque_units):
TORQUE_MODEL_NM = "model_Nm"     # model joint torques τ1..τ3 (N·m)
TORQUE_VENDOR_MNM = "vendor_mNm"  # OpenHaptics joint torques (mN·m, vendor signs)
TORQUE_COUNTS = "counts"         # integer motor units, scaled by the calibration


class Limits(NamedTuple):
    """A device's command limits: the tip force norm (N) every force is clamped to, and the
    largest Cartesian stiffness (N/m) and damping (N·s/m) servo_cp and the controllers take."""
    max_force: float
    max_stiffness: float
    max_damping: float


class RawSample:
    """One reading of the device, as the transport delivers it (vendor units).

    Attributes: ``t`` device (or host) time in seconds; ``seq`` sequence number
    (int, -1 when the transport has none); ``joints`` three values in the
    transport's ``joint_units``; ``gimbal`` three values in the transport's
    ``gimbal_units`` ("counts" or "vendor_rad"); ``buttons`` bitmask;
    ``status`` transport/firmware status flags (0 = fine); ``fresh`` whether
    this is a new sample since the previous read; ``discontinuity`` True when
    the readings jump here by design (a looped replay starting again): the
    pipeline restarts its estimate on this sample (velocity 0) instead of
    taking the jump for motion.
    """

    __slots__ = ("t", "seq", "joints", "gimbal", "buttons", "status", "fresh", "discontinuity")

    def __init__(self) -> None:
        self.t = 0.0
        self.seq = -1
        self.joints = [0.0, 0.0, 0.0]
        self.gimbal = [0.0, 0.0, 0.0]
        self.buttons = 0
        self.status = 0
        self.fresh = False
        self.discontinuity = False

    def copy(self) -> "RawSample":
        s = RawSample()
        s.t, s.seq, s.buttons, s.status, s.fresh = self.t, self.seq, self.buttons, self.status, self.fresh
        s.discontinuity = self.discontinuity
        s.joints = list(self.joints)
        s.gimbal = list(self.gimbal)
        return s

    def __repr__(self) -> str:
        return (f"RawSample(t={self.t:.6f}, seq={self.seq}, joints={self.joints}, "
                f"gimbal={self.gimbal}, buttons={self.buttons}, status={self.status})")


class MotorCommand:
    """Motor output for one tick, in the transport's ``torque_units``.

    ``values`` three numbers; ``enable`` False switches the motors off.
    """

    __slots__ = ("values", "enable", "seq")

    def __init__(self) -> None:
        self.values = [0.0, 0.0, 0.0]
        self.enable = False
        self.seq = 0

    def zero(self) -> None:
        v = self.values
        v[0] = v[1] = v[2] = 0.0

    def __repr__(self) -> str:
        return f"MotorCommand(values={self.values}, enable={self.enable}, seq={self.seq})"


def _ro(a: object) -> np.ndarray:
    """A read-only float array of ``a`` (the public API's vectors: a state cannot be edited)."""
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class DeviceState:
    """A snapshot of the device after one servo tick. SI units, base frame.

    t: device time (s); tick: servo tick number; q, qd: filtered joint angles
    (rad) and velocities (rad/s); position, velocity: tip (gimbal centre) in the
    base frame (m, m/s); orientation: stylus orientation as a unit quaternion
    (x, y, z, w) in the base frame; gimbal: stylus gimbal angles yaw, pitch,
    roll (rad, model convention); buttons: bitmask; force: the tip force
    commanded this tick after safety (N); torque: joint torques sent (N·m);
    fault: None, or the latched fault's description; raw: the raw joint
    readings (counts or vendor units); mode: the active command mode;
    measured: whether the state holds a reading of the device at all (the device
    reads its first sample when it opens; if none came, q, position, velocity…
    are NaN and measured is False until the first tick: never zeros that look
    like a pose).
    """

    t: float
    tick: int
    q: np.ndarray
    qd: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    gimbal: np.ndarray
    buttons: int
    force: np.ndarray
    torque: np.ndarray
    fault: Optional[str] = None
    orientation: np.ndarray = field(default_factory=lambda: _ro((0.0, 0.0, 0.0, 1.0)))
    raw: np.ndarray = field(default_factory=lambda: _ro((0.0, 0.0, 0.0)))
    mode: str = "free"
    measured: bool = True

    def as_dict(self) -> dict:
        """Plain-Python form (lists, floats) for JSON."""
        out = {}
        for k, v in self.__dict__.items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


@dataclass(frozen=True)
class DeviceInfo:
    """Identity of an opened device, as far as the transport knows it."""

    url: str
    transport: str
    model: str
    serial: str = ""
    firmware: str = ""
    vendor: str = ""
    clock: str = "host"
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.__dict__)
