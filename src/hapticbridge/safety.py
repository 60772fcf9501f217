"""Safety: command validation, force and torque clamps, state guards, a fault latch.

The pipeline runs every tick, in this order (SI units, base frame)::

    safety.check_state(p, v)               velocity / workspace guards → latch
    ... controller + on_tick fill F (N) and τ_extra (N·m) ...
    F = safety.clamp_force(*F)             norm clamp to max_force, direction kept
    τ = safety.clamp_torque(*(Jᵀ·F + τ_extra))   per-joint clamp to torque_limits
    safety.limit_output(F, τ_extra, J, τ)  both, in place (the pipeline's call)

and writes zero output while ``safety.faulted``. The clamps are also NaN
safe: a non-finite value that reaches them latches a fault and yields zero.

Fault latch: the FIRST fault wins and is kept (code, reason, wall time and
the safety tick at which it happened) until ``clear()``; while latched the
clamps return zeros, so output stays zero whatever the caller does.

Guards:

- velocity: ``|v| > max_velocity`` (m/s, tip speed) latches ``velocity``.
- workspace (off by default): a ``SphereWorkspace`` or ``BoxWorkspace`` in
  the base frame. ``workspace_action="latch"`` (default) latches
  ``workspace`` when the tip leaves it; ``"count"`` only counts excursions
  (``workspace_exits``), for logging studies without stopping them. Soft
  walls belong in the controller or an ``on_tick`` callback, not here: a
  safety guard that pushes is a controller in disguise.
- user callback: ``guard_user(fn, state)`` runs an ``on_tick`` function,
  latching ``user_callback`` if it raises, ``bad_user_force`` if it returns
  anything but None or three finite real numbers (a list, tuple or array of
  shape (3,): not a str, bytes, dict, set, bools or complex numbers; see
  ``vector_problem``), and ``user_overrun`` after ``overrun_limit``
  consecutive ticks over ``user_budget_s``.

Norms are overflow-safe: a huge but finite force (1e300 N) is clamped to
``max_force`` like any other, only inf and NaN latch ``bad_output``.

Fault kinds are the ``FaultKind`` enum, whose values are the small integer
codes the state and recordings carry (0 meaning no fault); ``fault_code`` is
that plain int and ``fault_name`` its name (``FaultKind.label``).
"""
from __future__ import annotations

import math
import numbers
import threading
import time
from collections.abc import Mapping, Sequence, Set
from enum import IntEnum
from time import perf_counter_ns
from types import MappingProxyType
from typing import Any, Callable, Optional, Union

from .errors import CommandError
from .model import OMNI, DeviceModel

__all__ = ["FAULT_CODES", "FAULT_NAMES", "FaultKind", "Safety", "SphereWorkspace", "BoxWorkspace",
           "validate_vector", "validate_scalar"]


class FaultKind(IntEnum):
    """Why the fault latch closed. The values are the fault codes written into the
    state and recordings (the file format: never renumber); 0 is no fault."""

    NONE = 0
    USER_CALLBACK = 1      # an on_tick callback raised
    USER_OVERRUN = 2       # on_tick over its budget overrun_limit ticks in a row
    BAD_USER_FORCE = 3     # on_tick returned something that is not 3 finite numbers
    TRANSPORT = 4          # the transport failed to read or write
    LINK_LOST = 5          # no fresh sample for too long, or the link closed
    VELOCITY = 6           # tip speed over max_velocity
    WORKSPACE = 7          # tip outside the workspace guard
    INTERNAL = 8           # a bug in the tick or the servo loop
    DEVICE = 9             # the device (firmware, vendor driver) reported a fault
    BAD_OUTPUT = 10        # a non-finite force or torque reached the clamps

    @property
    def label(self) -> str:
        """The name shown in states, stats and JSON ("link_lost")."""
        return self.name.lower()


#: fault name → code (plain ints), read-only, derived from FaultKind
FAULT_CODES: Mapping[str, int] = MappingProxyType({k.label: k.value for k in FaultKind})
#: fault code → name, read-only
FAULT_NAMES: Mapping[int, str] = MappingProxyType({k.value: k.label for k in FaultKind})


def _speed(v: float) -> str:
    """A speed for a message: 3 decimals, or 4 significant digits when huge (1.414e+200)."""
    return f"{v:.3f}" if v < 1e6 else f"{v:.4g}"


def _bad(name: str, detail: str) -> CommandError:
    return CommandError(f"{name}: {detail}")


def validate_scalar(x: Any, name: str, *, minimum: Optional[float] = None,
                    maximum: Optional[float] = None) -> float:
    """``x`` as a finite float, optionally within [minimum, maximum]; else CommandError."""
    if isinstance(x, (bool, str, bytes)) or x is None:
        raise _bad(name, f"expected a number, got {x!r}")
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise _bad(name, f"expected a number, got {x!r}") from None
    if not math.isfinite(v):
        raise _bad(name, f"must be finite, got {v!r}")
    if minimum is not None and v < minimum:
        raise _bad(name, f"must be ≥ {minimum:g}, got {v:g}")
    if maximum is not None and v > maximum:
        raise _bad(name, f"must be ≤ {maximum:g}, got {v:g}")
    return v


def _short(x: Any, limit: int = 80) -> str:
    """``repr(x)`` cut to ``limit`` characters (messages name what was given, not all of it)."""
    r = repr(x)
    return r if len(r) <= limit else r[:limit - 1] + "…"


def _not_a_number(item: Any) -> bool:
    """Whether one element of a vector is not a real number: bools (Python's and numpy's),
    strings, None, containers, complex numbers."""
    if item is None or isinstance(item, (bool, str, bytes, bytearray)) or hasattr(item, "__len__"):
        return True
    if isinstance(item, numbers.Complex) and not isinstance(item, numbers.Real):
        return True                              # complex, numpy's complex (float() drops .imag)
    dtype = getattr(item, "dtype", None)         # numpy scalars: np.bool_ is not a number here
    return dtype is not None and getattr(dtype, "kind", "f") not in _REAL_KINDS


#: numpy dtype kinds of real numbers (signed, unsigned, floating)
_REAL_KINDS = ("i", "u", "f")
#: scalar types known to be real numbers (not bool, not complex); numpy's join at first sight
_REAL_TYPES = {float, int}


def quick_vector(x: Any) -> Optional[tuple]:
    """Three finite floats from a tuple or list of known real types or a numeric numpy array
    of shape (3,), cheaply; None when it is anything else (``vector_problem`` decides then)."""
    t = type(x)
    if t is tuple or t is list:
        if len(x) != 3:
            return None
        a, b, c = x
        r = _REAL_TYPES
        ta, tb, tc = type(a), type(b), type(c)
        if not (ta in r and tb in r and tc in r):
            for v in (a, b, c):
                if type(v) not in r:
                    if _not_a_number(v):
                        return None
                    try:
                        float(v)
                    except (TypeError, ValueError, OverflowError):
                        return None
                    r.add(type(v))     # e.g. numpy.float32: a real number type, checked once
    elif getattr(x, "shape", None) == (3,) and getattr(getattr(x, "dtype", None), "kind", None) in _REAL_KINDS:
        a, b, c = x.tolist()       # a numpy array of reals
    else:
        return None
    try:
        a, b, c = float(a), float(b), float(c)
    except (TypeError, ValueError, OverflowError):
        return None
    if a - a == 0.0 and b - b == 0.0 and c - c == 0.0:    # each finite (inf - inf, NaN: NaN)
        return (a, b, c)
    return None


def vector_problem(x: Any, n: int = 3) -> "tuple[Optional[tuple], str]":
    """``(values, "")`` with ``values`` a tuple of ``n`` finite floats, or ``(None, what is
    wrong)``: the one rule for a vector (a command's and an ``on_tick`` force).

    A vector is a sequence (list, tuple, range, array.array…) or an array of shape
    (n,) of real numbers. Not one: str/bytes (their characters or bytes are not
    numbers), dicts and sets (no order), generators and other one-shot iterables,
    bools, complex numbers, NaN and ±inf.
    """
    if x is None or isinstance(x, (str, bytes, bytearray, memoryview)) or not hasattr(x, "__len__"):
        return None, f"expected {n} numbers (a list, tuple or array), got {_short(x)}"
    if isinstance(x, (Mapping, Set)):
        return None, (f"expected {n} numbers (a list, tuple or array), got a {type(x).__name__} "
                      f"{_short(x)} (its order is not an axis order)")
    shape = getattr(x, "shape", None)
    if shape is not None:
        if tuple(shape) != (n,):
            return None, f"expected shape ({n},), got shape {tuple(shape)}"
        kind = getattr(getattr(x, "dtype", None), "kind", "f")
        if kind not in _REAL_KINDS and kind != "O":      # object arrays: element by element
            return None, f"expected {n} real numbers, got an array of dtype {x.dtype}: {_short(x)}"
    elif not isinstance(x, Sequence):
        return None, (f"expected {n} numbers (a list, tuple or array), got a {type(x).__name__} "
                      f"{_short(x)}")
    try:
        items = list(x)
    except TypeError:
        return None, f"expected {n} numbers, got {_short(x)}"
    if len(items) != n:
        return None, f"expected {n} numbers, got {len(items)}: {_short(x)}"
    out = []
    for i, item in enumerate(items):
        if _not_a_number(item):
            return None, f"element {i} is not a number: {_short(item)}"
        try:
            v = float(item)
        except (TypeError, ValueError, OverflowError):
            return None, f"element {i} is not a number: {_short(item)}"
        if not math.isfinite(v):
            return None, f"element {i} must be finite, got {v!r} in {_short(items)}"
        out.append(v)
    return tuple(out), ""


def validate_vector(x: Any, name: str, n: int = 3) -> tuple:
    """``x`` as a tuple of ``n`` finite floats; CommandError naming ``name`` otherwise.

    Accepts a sequence or an array of shape (n,) of real numbers (lists, tuples,
    numpy arrays); rejects strings, bytes, dicts, sets, one-shot iterables, nested
    shapes, bools, complex numbers, NaN and ±inf, saying which element is bad.
    """
    if n == 3:
        values = quick_vector(x)
        if values is not None:
            return values
    values, problem = vector_problem(x, n)
    if values is None:
        raise _bad(name, problem)
    return values


class SphereWorkspace:
    """A ball in the base frame: centre (m) and radius (m)."""

    __slots__ = ("cx", "cy", "cz", "radius", "_r2")

    def __init__(self, center: Sequence[float], radius: float) -> None:
        self.cx, self.cy, self.cz = validate_vector(center, "workspace centre")
        self.radius = validate_scalar(radius, "workspace radius", minimum=0.0)
        if self.radius == 0.0:
            raise CommandError("workspace radius must be > 0")
        self._r2 = self.radius * self.radius

    @classmethod
    def nominal(cls, model: DeviceModel = OMNI) -> "SphereWorkspace":
        """The model's nominal workspace: ``workspace_radius`` around the home tip."""
        return cls(model.vendor_origin, model.workspace_radius)

    def contains(self, x: float, y: float, z: float) -> bool:
        dx, dy, dz = x - self.cx, y - self.cy, z - self.cz
        return dx * dx + dy * dy + dz * dz <= self._r2

    def describe(self, x: float, y: float, z: float) -> str:
        d = math.hypot(x - self.cx, y - self.cy, z - self.cz)    # no overflow of the squares
        return (f"tip ({x:.4f}, {y:.4f}, {z:.4f}) m is {d - self.radius:.4f} m outside the sphere of "
                f"radius {self.radius:.4f} m at ({self.cx:.4f}, {self.cy:.4f}, {self.cz:.4f})")

    def __repr__(self) -> str:
        return f"SphereWorkspace(center=({self.cx}, {self.cy}, {self.cz}), radius={self.radius})"


class BoxWorkspace:
    """An axis-aligned box in the base frame: lower and upper corners (m)."""

    __slots__ = ("lo", "hi")

    def __init__(self, lo: Sequence[float], hi: Sequence[float]) -> None:
        self.lo = validate_vector(lo, "workspace lower corner")
        self.hi = validate_vector(hi, "workspace upper corner")
        for i in range(3):
            if not self.lo[i] < self.hi[i]:
                raise CommandError(f"workspace box: lower corner {self.lo} must be below "
                                   f"the upper corner {self.hi} on every axis")

    def contains(self, x: float, y: float, z: float) -> bool:
        lo, hi = self.lo, self.hi
        return lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]

    def describe(self, x: float, y: float, z: float) -> str:
        return f"tip ({x:.4f}, {y:.4f}, {z:.4f}) m is outside the box {self.lo} .. {self.hi} m"

    def __repr__(self) -> str:
        return f"BoxWorkspace(lo={self.lo}, hi={self.hi})"


Workspace = Union[SphereWorkspace, BoxWorkspace]


class Safety:
    """Validation, clamps, guards and the fault latch of one device (SI units).

    max_force: tip force norm limit (N), default ``model.max_force``;
    torque_limits: per-joint |τ| limits (N·m), default ``model.torque_limits``;
    max_velocity: tip speed guard (m/s), default ``model.max_velocity``;
    ``max_velocity=0`` switches the guard off;
    workspace: None (off), ``"nominal"`` (the model's sphere), or a
    ``SphereWorkspace`` / ``BoxWorkspace``; workspace_action "latch" or "count";
    user_budget_s / overrun_limit: ``guard_user``'s time budget per call and
    how many consecutive overruns latch a fault.
    """

    def __init__(self, model: DeviceModel = OMNI, max_force: Optional[float] = None,
                 torque_limits: Optional[Sequence[float]] = None,
                 max_velocity: Optional[float] = None,
                 workspace: Union[None, str, Workspace] = None, *,
                 workspace_action: str = "latch", user_budget_s: float = 0.0005,
                 overrun_limit: int = 5) -> None:
        self.model = model
        mf = model.max_force if max_force is None else max_force
        self.max_force = mf
        tl = model.torque_limits if torque_limits is None else torque_limits
        t1, t2, t3 = validate_vector(tl, "torque_limits")
        if min(t1, t2, t3) < 0.0:
            raise CommandError(f"torque_limits must be ≥ 0, got {tl!r}")
        self.torque_limits = (t1, t2, t3)
        mv = model.max_velocity if max_velocity is None else max_velocity
        self.max_velocity = mv
        self.workspace = workspace
        self.workspace_action = workspace_action
        self.user_budget_ns = int(validate_scalar(user_budget_s, "user_budget_s", minimum=0.0) * 1e9)
        if not isinstance(overrun_limit, int) or overrun_limit < 1:
            raise CommandError(f"overrun_limit must be an int ≥ 1, got {overrun_limit!r}")
        self.overrun_limit = overrun_limit
        self._lock = threading.Lock()
        # latch
        self.faulted = False
        self.fault: Optional[str] = None
        self.fault_code = 0
        self.fault_time: Optional[float] = None
        self.fault_tick: Optional[int] = None
        # counters
        self.ticks = 0
        self.force_clamps = 0
        self.torque_clamps = 0
        self.velocity_trips = 0
        self.workspace_exits = 0
        self.user_overruns = 0
        self._consecutive_overruns = 0
        self.faults_latched = 0
        self._outside = False

    @property
    def max_force(self) -> float:
        """Tip force norm limit (N); settable."""
        return self._max_force

    @max_force.setter
    def max_force(self, value: float) -> None:
        v = validate_scalar(value, "max_force", minimum=0.0)
        self._max_force, self._f2 = v, v * v

    @property
    def max_velocity(self) -> float:
        """Tip speed guard (m/s), 0 = off; settable."""
        return self._max_velocity

    @max_velocity.setter
    def max_velocity(self, value: float) -> None:
        v = validate_scalar(value, "max_velocity", minimum=0.0)
        self._max_velocity, self._v2 = v, v * v

    @property
    def workspace(self) -> Optional[Workspace]:
        """The workspace guard: None (off) or a Sphere/BoxWorkspace; settable, also to "nominal"."""
        return self._workspace

    @workspace.setter
    def workspace(self, value: Union[None, str, Workspace]) -> None:
        if isinstance(value, str) and value == "nominal":
            value = SphereWorkspace.nominal(self.model)
        if value is not None and not isinstance(value, (SphereWorkspace, BoxWorkspace)):
            raise CommandError(f"workspace must be None, 'nominal', a SphereWorkspace or a "
                               f"BoxWorkspace, got {value!r}")
        self._outside = False
        self._workspace = value

    @property
    def workspace_action(self) -> str:
        """What leaving the workspace does: "latch" a fault or only "count" it; settable."""
        return self._workspace_action

    @workspace_action.setter
    def workspace_action(self, value: str) -> None:
        if value not in ("latch", "count"):
            raise CommandError(f"workspace_action must be 'latch' or 'count', got {value!r}")
        self._workspace_action = value

    # -- validation (application threads) ---------------------------------------
    @staticmethod
    def validate_vector(x: Any, name: str, n: int = 3) -> tuple:
        """See :func:`validate_vector`: a tuple of ``n`` finite floats or CommandError."""
        return validate_vector(x, name, n)

    # -- fault latch --------------------------------------------------------------
    def latch(self, code: int, reason: str) -> bool:
        """Latch a fault; the first one wins. Returns True if this call latched it."""
        with self._lock:
            if self.faulted:
                return False
            self.fault_code = int(code) if code else FaultKind.INTERNAL.value
            self.fault = str(reason)
            self.fault_time = time.monotonic()
            self.fault_tick = self.ticks
            self.faults_latched += 1
            self.faulted = True
            return True

    def clear(self) -> Optional[str]:
        """Clear the latched fault (output may resume); returns the cleared reason."""
        with self._lock:
            reason = self.fault
            self.faulted = False
            self.fault = None
            self.fault_code = 0
            self.fault_time = None
            self.fault_tick = None
            self._consecutive_overruns = 0
            self._outside = False
            return reason

    @property
    def fault_name(self) -> str:
        """The latched fault's short name ("none" when clear)."""
        return FAULT_NAMES.get(self.fault_code, "unknown")

    # -- hot path: clamps -----------------------------------------------------------
    def clamp_force(self, fx: float, fy: float, fz: float) -> tuple:
        """Tip force (N) with its norm clamped to ``max_force``, direction kept.

        Zero while faulted; a non-finite input latches ``bad_output`` and gives zero.
        """
        if self.faulted:
            return (0.0, 0.0, 0.0)
        n2 = fx * fx + fy * fy + fz * fz
        if n2 <= self._f2:
            return (fx, fy, fz)
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
            self.latch(FaultKind.BAD_OUTPUT, f"non-finite force command ({fx}, {fy}, {fz}) N")
            return (0.0, 0.0, 0.0)
        self.force_clamps += 1
        # scaled first: fx² overflows to inf for |fx| > 1.3e154, a finite force all the same
        m = max(abs(fx), abs(fy), abs(fz))
        fx, fy, fz = fx / m, fy / m, fz / m
        s = self._max_force / math.hypot(fx, fy, fz)
        return (fx * s, fy * s, fz * s)

    def clamp_torque(self, t1: float, t2: float, t3: float) -> tuple:
        """Joint torques (N·m) each clamped to ±``torque_limits``.

        Zero while faulted; a non-finite input latches ``bad_output`` and gives zero.
        """
        if self.faulted:
            return (0.0, 0.0, 0.0)
        l1, l2, l3 = self.torque_limits
        if -l1 <= t1 <= l1 and -l2 <= t2 <= l2 and -l3 <= t3 <= l3:
            return (t1, t2, t3)
        if not (math.isfinite(t1) and math.isfinite(t2) and math.isfinite(t3)):
            self.latch(FaultKind.BAD_OUTPUT, f"non-finite torque command ({t1}, {t2}, {t3}) N·m")
            return (0.0, 0.0, 0.0)
        self.torque_clamps += 1
        return (l1 if t1 > l1 else (-l1 if t1 < -l1 else t1),
                l2 if t2 > l2 else (-l2 if t2 < -l2 else t2),
                l3 if t3 > l3 else (-l3 if t3 < -l3 else t3))

    def limit_output(self, force: list, extra: Sequence[float], J: Sequence[float], torque: list) -> bool:
        """The output stage, once a tick, in place: the tip force (N, base frame) in
        ``force`` clamped as by ``clamp_force``, then ``torque`` = Jᵀ·F + ``extra``
        (N·m; ``J`` the row-major 9-tuple Jacobian) clamped as by ``clamp_torque``.
        Returns False, both zeroed, while faulted (also when a clamp latched a fault)."""
        if not self.faulted:
            fx, fy, fz = force[0], force[1], force[2]
            if not fx * fx + fy * fy + fz * fz <= self._f2:     # over the limit, or NaN
                fx, fy, fz = self.clamp_force(fx, fy, fz)
                force[0], force[1], force[2] = fx, fy, fz
            t1 = J[0] * fx + J[3] * fy + J[6] * fz + extra[0]
            t2 = J[1] * fx + J[4] * fy + J[7] * fz + extra[1]
            t3 = J[2] * fx + J[5] * fy + J[8] * fz + extra[2]
            l1, l2, l3 = self.torque_limits
            if not (-l1 <= t1 <= l1 and -l2 <= t2 <= l2 and -l3 <= t3 <= l3):
                t1, t2, t3 = self.clamp_torque(t1, t2, t3)
            if not self.faulted:
                torque[0], torque[1], torque[2] = t1, t2, t3
                return True
        force[0] = force[1] = force[2] = 0.0
        torque[0] = torque[1] = torque[2] = 0.0
        return False

    # -- hot path: guards -------------------------------------------------------------
    def check_state(self, p: Sequence[float], v: Sequence[float]) -> bool:
        """Velocity and workspace guards on the tip (m, m/s, base frame), once a tick.

        Returns True when the state is fine (and no fault is latched).
        """
        self.ticks += 1
        if self.faulted:
            return False
        vx, vy, vz = v[0], v[1], v[2]
        v2 = vx * vx + vy * vy + vz * vz
        if self._v2 > 0.0 and not v2 <= self._v2:
            self.velocity_trips += 1
            speed = math.hypot(vx, vy, vz)     # v2 overflows to inf from |v| ≈ 1.3e154 m/s
            self.latch(FaultKind.VELOCITY, f"velocity guard: tip speed {_speed(speed)} m/s exceeds "
                                                f"{self.max_velocity:.3f} m/s")
            return False
        ws = self._workspace
        if ws is not None:
            x, y, z = p[0], p[1], p[2]
            if ws.contains(x, y, z):
                self._outside = False
            else:
                if not self._outside:
                    self.workspace_exits += 1
                    self._outside = True
                if self._workspace_action == "latch":
                    self.latch(FaultKind.WORKSPACE, f"workspace guard: {ws.describe(x, y, z)}")
                    return False
        return True

    def guard_user(self, fn: Callable, state: Any) -> Optional[tuple]:
        """Run a user tick callback ``fn(state)`` under guard.

        Returns its force as a tuple of 3 floats (N), or None (no force, or a
        fault/overrun this tick). Latches ``user_callback`` on an exception,
        ``bad_user_force`` on a malformed or non-finite result, and
        ``user_overrun`` after ``overrun_limit`` consecutive calls slower than
        ``user_budget_s`` (a single overrun only drops that tick's force).
        """
        if self.faulted:
            return None
        start = perf_counter_ns()
        try:
            out = fn(state)
        except BaseException as exc:  # noqa: BLE001 - user code must never kill the loop
            self.latch(FaultKind.USER_CALLBACK, f"on_tick raised {type(exc).__name__}: {exc}")
            if not isinstance(exc, Exception):
                raise   # SystemExit/KeyboardInterrupt: latched here, output zeroed by the pipeline
            return None
        if not self.check_overrun(perf_counter_ns() - start):
            return None
        if out is None:
            return None
        t = type(out)
        if (t is tuple or t is list) and len(out) == 3:     # the fast path: three floats
            fx, fy, fz = out
            if type(fx) is float and type(fy) is float and type(fz) is float:
                s = fx + fy + fz
                if s - s == 0.0:     # all finite (inf/NaN, or a sum that overflows: decided below)
                    return out if t is tuple else (fx, fy, fz)
        values = quick_vector(out)      # ints, numpy arrays and scalars
        return values if values is not None else self._user_force(out)

    def _user_force(self, out: Any) -> Optional[tuple]:
        """guard_user's full check of a result that is not plainly 3 real numbers: the
        rare ones pass (a range, an object array…); anything else latches
        ``bad_user_force`` saying what was returned."""
        values, problem = vector_problem(out, 3)
        if values is not None:
            return values
        if "must be finite" in problem:
            self.latch(FaultKind.BAD_USER_FORCE, f"on_tick returned a non-finite force "
                                                      f"{_short(out)} ({problem})")
        else:
            self.latch(FaultKind.BAD_USER_FORCE,
                       f"on_tick must return a force of 3 finite numbers (N: a list, tuple or array) "
                       f"or None; it returned a {type(out).__name__}: {problem}")
        return None

    def check_overrun(self, elapsed_ns: int, budget_ns: Optional[int] = None) -> bool:
        """Account one user-callback duration (ns) against the budget.

        Returns True when within budget. Over budget: counts it, and latches
        ``user_overrun`` once ``overrun_limit`` happen in a row.
        """
        budget = self.user_budget_ns if budget_ns is None else budget_ns
        if elapsed_ns <= budget:
            self._consecutive_overruns = 0
            return True
        self.user_overruns += 1
        self._consecutive_overruns += 1
        if self._consecutive_overruns >= self.overrun_limit:
            self.latch(FaultKind.USER_OVERRUN,
                       f"on_tick overran its budget of {budget / 1e3:.0f} µs {self._consecutive_overruns} "
                       f"ticks in a row (last {elapsed_ns / 1e3:.0f} µs)")
        return False

    # -- information ------------------------------------------------------------------
    def stats(self) -> dict:
        """Counters and the latch, as plain Python values."""
        return dict(ticks=self.ticks, force_clamps=self.force_clamps, torque_clamps=self.torque_clamps,
                    velocity_trips=self.velocity_trips, workspace_exits=self.workspace_exits,
                    user_overruns=self.user_overruns, faults_latched=self.faults_latched,
                    faulted=self.faulted, fault=self.fault, fault_code=self.fault_code,
                    fault_tick=self.fault_tick)

    def __repr__(self) -> str:
        return (f"Safety(max_force={self.max_force} N, torque_limits={self.torque_limits} N·m, "
                f"max_velocity={self.max_velocity} m/s, workspace={self.workspace!r}, fault={self.fault!r})")
