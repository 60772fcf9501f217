"""Device models: geometry, limits and nominal figures of the OMNI family.

Every length is in metres, every angle in radians, forces in newtons and
torques in newton-metres. docs/device.md says where each value comes from;
values marked "estimate" are documented guesses, kept here in one place so
that they can be identified from data later.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

__all__ = ["DeviceModel", "OMNI", "TOUCH", "MODELS"]


@dataclass(frozen=True)
class DeviceModel:
    """Geometry and limits of one OMNI-like device (SI units, base frame).

    Joint angles follow the Denavit-Hartenberg convention of the project:
    θ1 waist, θ2 shoulder, θ3 elbow measured ABSOLUTELY from the horizontal
    (the parallelogram keeps it so). The elbow's mechanical range is given
    relative to the shoulder (θ3 − θ2).
    """

    name: str = "OMNI"
    #: base to shoulder height, upper arm, forearm (m)
    l1: float = 0.135
    l2: float = 0.135
    l3: float = 0.135
    #: joint ranges (rad): waist θ1, shoulder θ2, elbow relative θ3 − θ2
    waist_range: tuple[float, float] = (-0.98, 0.98)
    shoulder_range: tuple[float, float] = (0.0, 1.75)
    elbow_rel_range: tuple[float, float] = (-0.81, 1.25)
    #: encoder counts per joint revolution on the three actuated joints
    counts_per_rev: int = 15000
    #: nominal maximum exertable force at the tip (N) and the continuous one (estimate)
    max_force: float = 3.3
    max_continuous_force: float = 0.88
    #: motor torque limits at the joints (N·m); estimate: 3.3 N at ≈ 0.18 m lever
    torque_limits: tuple[float, float, float] = (0.6, 0.6, 0.6)
    #: nominal rendering figures (stiffness N/m, damping N·s/m, workspace radius m)
    nominal_stiffness: float = 700.0
    nominal_damping: float = 5.0
    workspace_radius: float = 0.10
    #: velocity guard at the tip (m/s); the vendor's default software limit is similar
    max_velocity: float = 2.0
    #: extra fixed offset of the vendor origin in the base frame (m), a calibration parameter
    vendor_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: gimbal: potentiometer ranges (rad) for yaw, pitch, roll in the URDF convention
    gimbal_yaw_range: tuple[float, float] = (3.92, 8.83)
    gimbal_pitch_range: tuple[float, float] = (-0.5, 1.75)
    gimbal_roll_range: tuple[float, float] = (-2.58, 2.58)
    #: gimbal potentiometer resolution (rad/count) and centre count (USB units)
    gimbal_rad_per_count: float = math.radians(0.0735)
    gimbal_center_count: int = 2048
    #: pen point: distance from the gimbal centre along the stylus axis (m)
    stylus_length: float = 0.039
    #: vendor gimbal radians → model (URDF) angles: angle = sign·g + offset (frames.py);
    #: yaw offset 2π puts vendor zero inside the URDF yaw range; per-device values are calibration
    gimbal_signs: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gimbal_offsets: tuple[float, float, float] = (2.0 * math.pi, 0.0, 0.0)
    #: fixed tilt of the pitch axis in the gimbal chain (rad; the URDF's pitch-joint rpy)
    gimbal_pitch_tilt: float = 0.5
    #: the dynamics estimates used by the simulated device and gravity feed-forward
    dynamics: "DynamicsParams" = field(default_factory=lambda: DynamicsParams())

    def __post_init__(self) -> None:
        """Reject a model that cannot describe an arm, with a message naming the field."""
        def number(name: str, positive: bool = False, nonnegative: bool = False) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"DeviceModel.{name} must be a finite number, got {v!r}")
            if (positive and not v > 0) or (nonnegative and not v >= 0):
                raise ValueError(f"DeviceModel.{name} must be {'> 0' if positive else '>= 0'}, got {v!r}")

        def vector(name: str, n: int, positive: bool = False, ordered: bool = False) -> None:
            v = getattr(self, name)
            try:
                t = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError(f"DeviceModel.{name} must be {n} numbers, got {v!r}") from None
            if len(t) != n or not all(math.isfinite(x) for x in t):
                raise ValueError(f"DeviceModel.{name} must be {n} finite numbers, got {v!r}")
            if positive and not all(x > 0 for x in t):
                raise ValueError(f"DeviceModel.{name} must be positive, got {v!r}")
            if ordered and not t[0] <= t[1]:
                raise ValueError(f"DeviceModel.{name} must be (low, high) with low <= high, got {v!r}")
            object.__setattr__(self, name, t)  # lists (e.g. from JSON) become tuples

        number("l1", nonnegative=True)
        number("l2", positive=True)
        number("l3", positive=True)
        for name in ("waist_range", "shoulder_range", "elbow_rel_range",
                     "gimbal_yaw_range", "gimbal_pitch_range", "gimbal_roll_range"):
            vector(name, 2, ordered=True)
        if isinstance(self.counts_per_rev, bool) or not isinstance(self.counts_per_rev, int) \
                or self.counts_per_rev <= 0:
            raise ValueError(f"DeviceModel.counts_per_rev must be a positive integer, got {self.counts_per_rev!r}")
        for name in ("max_force", "max_continuous_force", "max_velocity", "workspace_radius"):
            number(name, positive=True)
        for name in ("nominal_stiffness", "nominal_damping", "stylus_length"):
            number(name, nonnegative=True)
        vector("torque_limits", 3, positive=True)
        vector("vendor_offset", 3)
        vector("gimbal_signs", 3)
        vector("gimbal_offsets", 3)

    @property
    def rad_per_count(self) -> float:
        """Encoder resolution of the actuated joints (rad/count)."""
        return 2.0 * math.pi / self.counts_per_rev

    @property
    def reach_max(self) -> float:
        """Largest distance from the shoulder (0, 0, l1) the tip can reach (m)."""
        return self.l2 + self.l3

    @property
    def reach_min(self) -> float:
        """Smallest distance from the shoulder (0, 0, l1) the tip can reach (m)."""
        return abs(self.l2 - self.l3)

    @property
    def vendor_origin(self) -> tuple[float, float, float]:
        """The vendor frame's origin in the base frame (m): the home tip plus offset."""
        ox, oy, oz = self.vendor_offset
        return (self.l2 + ox, oy, self.l1 - self.l3 + oz)

    def with_(self, **changes) -> "DeviceModel":
        """A copy with some fields changed (the model is frozen)."""
        return replace(self, **changes)


@dataclass(frozen=True)
class DynamicsParams:
    """Rigid-body and friction estimates of the arm (SI). All are estimates.

    No public source gives the OMNI's masses, inertias or friction; these
    values are chosen to meet the vendor's datasheet figures (see
    dynamics.py for the point-mass model they feed):

    - apparent mass at the tip ≈ 45 g: with these values the Cartesian
      inertia Λ = (J·M⁻¹·Jᵀ)⁻¹ has eigenvalues 38-51 g over the central
      workspace (e.g. 37.9, 45.3, 50.8 g at q = (0, 0.35, 0.35));
    - backdrive friction ≈ 0.26 N at the tip: Coulomb torque = 0.26 N times
      the joint's lever at the centre of the workspace (waist r ≈ 0.17 m,
      shoulder and elbow ≈ 0.135 m);
    - gravity: up to 0.073 N·m on the shoulder and 0.048 N·m on the elbow
      (≈ 0.5 N and 0.35 N at the tip): the released arm sags, as the real
      one does, and a held pose needs feed-forward;
    - a 1 kHz loop rendering a 0.7 N/mm wall on ≈ 40 g is far from its
      stability limit (ω·T ≈ 0.14 rad).
    """

    #: reflected rotor + capstan inertia per joint (kg·m²); counterweight inertia lumped in
    rotor_inertia: tuple[float, float, float] = (1.0e-4, 0.6e-4, 1.0e-4)
    #: point masses (kg): upper arm; forearm + gimbal + stylus lumped
    m2: float = 0.030
    m3: float = 0.040
    #: centre of each point mass as a fraction of its link length (the stylus sits at the far end)
    c2: float = 0.5
    c3: float = 0.9
    #: counterweight moment on the shoulder (kg·m) that partially balances the arm
    counterbalance: float = 0.0
    #: viscous friction (N·m·s/rad) and Coulomb friction (N·m) per joint
    viscous: tuple[float, float, float] = (1.0e-3, 1.0e-3, 1.0e-3)
    coulomb: tuple[float, float, float] = (0.045, 0.035, 0.035)
    gravity: float = 9.81


OMNI = DeviceModel()
#: The Geomagic Touch: same geometry (no source says otherwise), softer nominal rendering.
TOUCH = DeviceModel(name="TOUCH", nominal_stiffness=400.0, nominal_damping=4.0, workspace_radius=0.075)
#: the models by name (lower case): ``?model=`` in URLs, ``--model`` on the command line, the emulator
MODELS: dict[str, DeviceModel] = {"omni": OMNI, "touch": TOUCH}
