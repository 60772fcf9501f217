"""Hand models for the simulated OMNI: what a user's hand does to the stylus.

A hand is a spring-damper pulling the tip (gimbal centre) toward a scripted
target path, plus an optional constant push, a seeded physiological tremor,
a pen twist (gimbal angles) and scripted button presses. Positions are in
metres in the base frame, forces in newtons, time in seconds counted from the
moment the hand is attached to the simulator (``SimulatedOmni.set_hand``).

Default gains, 200 N/m and 2 N·s/m, are a relaxed human grip on a pen: a
human arm holding still shows an endpoint stiffness of a few hundred N/m and
damping of a few N·s/m; a relaxed pen grip sits at the low end.
"""
from __future__ import annotations

from bisect import bisect_right
from math import cos, isfinite, pi, sin, sqrt
from typing import Callable, Optional, Sequence, Union

__all__ = ["Hand", "StillHand", "CircleHand", "FigureEightHand", "RecordedHand",
           "PressHand", "NoHand", "press", "hand_by_name", "HAND_NAMES",
           "DEFAULT_STIFFNESS", "DEFAULT_DAMPING"]

#: relaxed human pen grip (N/m, N·s/m)
DEFAULT_STIFFNESS = 200.0
DEFAULT_DAMPING = 2.0

Vec3 = tuple[float, float, float]
GimbalPath = Union[None, Sequence[float], Callable[[float], Optional[Sequence[float]]]]

_PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2), "yx": (1, 0), "zx": (2, 0), "zy": (2, 1)}


def _vec3(value, name: str) -> Vec3:
    try:
        x, y, z = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three numbers (x, y, z), got {value!r}") from None
    if not (isfinite(x) and isfinite(y) and isfinite(z)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return (x, y, z)


def _positive(value, name: str) -> float:
    v = float(value)
    if not (isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def _non_negative(value, name: str) -> float:
    v = float(value)
    if not (isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
    return v


def _plane_axes(plane: str) -> tuple[int, int]:
    try:
        return _PLANES[plane.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"plane must be one of {sorted(_PLANES)}, got {plane!r}") from None


class Hand:
    """A hand holding the stylus: spring ``stiffness`` (N/m) and damper
    ``damping`` (N·s/m) toward ``target(t)`` moving at ``target_velocity(t)``.

    ``push``: constant extra force (N, base frame), see ``press``.
    ``tremor``: RMS of a seeded ~10 Hz tremor force (N), drawn by the simulator.
    ``gimbal_path``: None (the pen is not twisted), fixed (yaw, pitch, roll) or
    a function of t giving model gimbal angles (rad) or None.
    """

    def __init__(self, stiffness: float = DEFAULT_STIFFNESS, damping: float = DEFAULT_DAMPING, *,
                 tremor: float = 0.0, push: Sequence[float] = (0.0, 0.0, 0.0),
                 gimbal_path: GimbalPath = None) -> None:
        self.stiffness = _non_negative(stiffness, "stiffness")
        self.damping = _non_negative(damping, "damping")
        self.tremor = _non_negative(tremor, "tremor")
        self.push = _vec3(push, "push")
        self.set_gimbal_path(gimbal_path)
        self._button_script: list[tuple[float, float, int]] = []

    # -- the path ------------------------------------------------------------
    def target(self, t: float) -> Optional[Vec3]:
        """Where the hand pulls the tip at time t (m, base frame); None: no spring."""
        return None

    def target_velocity(self, t: float) -> Vec3:
        """Velocity of the target (m/s); the damper acts on the tip's velocity relative to it."""
        return (0.0, 0.0, 0.0)

    def force(self, t: float, p: Sequence[float], v: Sequence[float]) -> Vec3:
        """Force (N, base frame) the hand applies to the tip at position p (m) and velocity v (m/s)."""
        fx, fy, fz = self.push
        tgt = self.target(t)
        if tgt is not None:
            k, b = self.stiffness, self.damping
            tvx, tvy, tvz = self.target_velocity(t)
            fx += k * (tgt[0] - p[0]) + b * (tvx - v[0])
            fy += k * (tgt[1] - p[1]) + b * (tvy - v[1])
            fz += k * (tgt[2] - p[2]) + b * (tvz - v[2])
        return (fx, fy, fz)

    # -- extras ------------------------------------------------------------
    def press(self, force: Union[float, Sequence[float]], direction: Optional[Sequence[float]] = None) -> "Hand":
        """Add a constant push: a 3-vector (N), or a magnitude (N) along ``direction``. Returns self."""
        self.push = _push_vector(force, direction)
        return self

    def set_gimbal_path(self, gimbal_path: GimbalPath) -> "Hand":
        """Twist the pen: None, fixed (yaw, pitch, roll) in rad, or a function of t. Returns self."""
        self._gimbal: Union[None, Vec3, Callable[[float], Optional[Sequence[float]]]]
        if gimbal_path is None or callable(gimbal_path):
            self._gimbal = gimbal_path
        else:
            self._gimbal = _vec3(gimbal_path, "gimbal_path")
        return self

    def gimbal(self, t: float) -> Optional[Sequence[float]]:
        """Model gimbal angles (yaw, pitch, roll, rad) the hand holds the pen at, or None."""
        g = self._gimbal
        if g is None or isinstance(g, tuple):
            return g
        return g(t)

    def script_buttons(self, presses: Sequence[tuple[float, float, int]]) -> "Hand":
        """Scripted button presses: (t_on, t_off, bitmask) triples (s). Returns self."""
        script = []
        for item in presses:
            try:
                t_on, t_off, mask = item
                t_on, t_off, mask = float(t_on), float(t_off), int(mask)
            except (TypeError, ValueError):
                raise ValueError(f"a button press is (t_on, t_off, bitmask), got {item!r}") from None
            if not (isfinite(t_on) and isfinite(t_off) and t_off >= t_on and mask >= 0):
                raise ValueError(f"a button press needs finite t_on <= t_off and a bitmask >= 0, got {item!r}")
            script.append((t_on, t_off, mask))
        self._button_script = script
        return self

    def buttons(self, t: float) -> Optional[int]:
        """Button bitmask the script holds at time t, or None when there is no script."""
        if not self._button_script:
            return None
        mask = 0
        for t_on, t_off, m in self._button_script:
            if t_on <= t < t_off:
                mask |= m
        return mask

    def __repr__(self) -> str:
        return f"{type(self).__name__}(stiffness={self.stiffness}, damping={self.damping})"


def _push_vector(force, direction) -> Vec3:
    if direction is None:
        return _vec3(force, "force")
    dx, dy, dz = _vec3(direction, "direction")
    n = sqrt(dx * dx + dy * dy + dz * dz)
    if n == 0.0:
        raise ValueError("direction must not be the zero vector")
    f = float(force)
    if not isfinite(f):
        raise ValueError(f"force must be finite, got {force!r}")
    return (f * dx / n, f * dy / n, f * dz / n)


class NoHand(Hand):
    """The stylus released: no force at all (same as ``set_hand(None)``)."""

    def __init__(self) -> None:
        super().__init__(0.0, 0.0)

    def force(self, t, p, v) -> Vec3:
        return (0.0, 0.0, 0.0)


class PressHand(Hand):
    """A constant force on the tip and nothing else (pushing into a wall)."""

    def __init__(self, force: Union[float, Sequence[float]], direction: Optional[Sequence[float]] = None,
                 **kw) -> None:
        super().__init__(0.0, 0.0, push=_push_vector(force, direction), **kw)


def press(force: Union[float, Sequence[float]], direction: Optional[Sequence[float]] = (0.0, 0.0, -1.0)) -> PressHand:
    """A hand pushing with a constant force: a magnitude (N) along ``direction``
    (default straight down), or a 3-vector (N) with ``direction=None``."""
    return PressHand(force, direction)


class StillHand(Hand):
    """Holds the tip at a fixed point p (m, base frame)."""

    def __init__(self, p: Sequence[float], stiffness: float = DEFAULT_STIFFNESS,
                 damping: float = DEFAULT_DAMPING, **kw) -> None:
        super().__init__(stiffness, damping, **kw)
        self.p = _vec3(p, "p")

    def target(self, t: float) -> Vec3:
        return self.p

    def force(self, t: float, p: Sequence[float], v: Sequence[float]) -> Vec3:
        # Hand.force for a fixed target, inlined (it runs every tick)
        k, b = self.stiffness, self.damping
        x, y, z = self.p
        fx, fy, fz = self.push
        return (fx + k * (x - p[0]) - b * v[0], fy + k * (y - p[1]) - b * v[1], fz + k * (z - p[2]) - b * v[2])


class _PeriodicHand(Hand):
    """A closed path in a plane through ``center``, ramped in over ``ramp`` seconds
    (the amplitude grows smoothly from zero so the hand does not jerk)."""

    def __init__(self, center, size, freq, plane, stiffness, damping, ramp, **kw) -> None:
        super().__init__(stiffness, damping, **kw)
        self.center = _vec3(center, "center")
        self.size = _positive(size, "size")
        self.freq = _positive(freq, "freq")
        self.plane = plane
        self.axes = _plane_axes(plane)
        self.ramp = _non_negative(ramp, "ramp")
        self._w = 2.0 * pi * self.freq

    def _scale(self, t: float) -> float:
        if self.ramp <= 0.0 or t >= self.ramp:
            return 1.0
        if t <= 0.0:
            return 0.0
        s = t / self.ramp
        return s * s * (3.0 - 2.0 * s)

    def _uv(self, t: float) -> tuple[float, float, float, float]:
        """In-plane offset (u, v) and its velocity (du, dv) at full amplitude."""
        raise NotImplementedError

    def target(self, t: float) -> Vec3:
        u, v, _, _ = self._uv(t)
        s = self._scale(t)
        out = list(self.center)
        i, j = self.axes
        out[i] += s * u
        out[j] += s * v
        return (out[0], out[1], out[2])

    def target_velocity(self, t: float) -> Vec3:
        _, _, du, dv = self._uv(t)
        s = self._scale(t)
        out = [0.0, 0.0, 0.0]
        i, j = self.axes
        out[i] = s * du
        out[j] = s * dv
        return (out[0], out[1], out[2])

    def force(self, t: float, p: Sequence[float], v: Sequence[float]) -> Vec3:
        # the same spring-damper as Hand.force, the path evaluated once (it runs every tick)
        u, w, du, dw = self._uv(t)
        s = self._scale(t)
        i, j = self.axes
        tgt = list(self.center)
        tvel = [0.0, 0.0, 0.0]
        tgt[i] += s * u
        tgt[j] += s * w
        tvel[i] = s * du
        tvel[j] = s * dw
        k, b = self.stiffness, self.damping
        fx, fy, fz = self.push
        return (fx + k * (tgt[0] - p[0]) + b * (tvel[0] - v[0]),
                fy + k * (tgt[1] - p[1]) + b * (tvel[1] - v[1]),
                fz + k * (tgt[2] - p[2]) + b * (tvel[2] - v[2]))


class CircleHand(_PeriodicHand):
    """Moves the tip around a circle of ``radius`` (m) about ``center`` at ``freq`` (Hz)
    in ``plane`` ("xy", "xz" or "yz" of the base frame), starting at the centre and
    spiralling out over ``ramp`` seconds."""

    def __init__(self, center: Sequence[float], radius: float = 0.02, freq: float = 0.5, plane: str = "xy",
                 stiffness: float = DEFAULT_STIFFNESS, damping: float = DEFAULT_DAMPING,
                 ramp: float = 1.0, **kw) -> None:
        super().__init__(center, radius, freq, plane, stiffness, damping, ramp, **kw)
        self.radius = self.size

    def _uv(self, t: float):
        w, r = self._w, self.size
        c, s = cos(w * t), sin(w * t)
        return (r * c, r * s, -r * w * s, r * w * c)


class FigureEightHand(_PeriodicHand):
    """A figure eight (1:2 Lissajous) of half-width ``size`` (m) about ``center`` at
    ``freq`` (Hz, one full eight per period) in ``plane``, ramped in over ``ramp`` s."""

    def __init__(self, center: Sequence[float], size: float = 0.03, freq: float = 0.25, plane: str = "xy",
                 stiffness: float = DEFAULT_STIFFNESS, damping: float = DEFAULT_DAMPING,
                 ramp: float = 1.0, **kw) -> None:
        super().__init__(center, size, freq, plane, stiffness, damping, ramp, **kw)

    def _uv(self, t: float):
        w, a = self._w, self.size
        return (a * sin(w * t), 0.5 * a * sin(2.0 * w * t),
                a * w * cos(w * t), a * w * cos(2.0 * w * t))


class RecordedHand(Hand):
    """Follows a recorded path: ``times`` (s, increasing) and ``positions`` ((N, 3) m,
    base frame), linearly interpolated; holds the last point after the end (or
    repeats the path with ``loop=True``). Optional ``gimbals`` ((N, 3) model
    gimbal angles, rad) twist the pen along, and ``buttons`` ((N,) bitmasks)
    press the buttons as recorded. ``RecordedHand.from_recording`` replays a
    hapticbridge recording (a human's motion) on the simulated device."""

    def __init__(self, times: Sequence[float], positions: Sequence[Sequence[float]],
                 stiffness: float = DEFAULT_STIFFNESS, damping: float = DEFAULT_DAMPING,
                 loop: bool = False, *, gimbals: Optional[Sequence[Sequence[float]]] = None,
                 buttons: Optional[Sequence[int]] = None, **kw) -> None:
        super().__init__(stiffness, damping, **kw)
        ts = [float(t) for t in times]
        ps = [_vec3(p, f"positions[{i}]") for i, p in enumerate(positions)]
        if len(ts) == 0 or len(ts) != len(ps):
            raise ValueError(f"times and positions must be non-empty and of the same length, "
                             f"got {len(ts)} and {len(ps)}")
        for i, t in enumerate(ts):
            if not isfinite(t):
                raise ValueError(f"times[{i}] is not finite: {t!r}")
            if i and t <= ts[i - 1]:
                raise ValueError(f"times must increase strictly: times[{i}]={t} after {ts[i - 1]}")
        self.times, self.positions, self.loop = ts, ps, bool(loop)
        self.duration = ts[-1] - ts[0]
        self.gimbals: Optional[list[Vec3]] = None
        if gimbals is not None:
            gs = [_vec3(g, f"gimbals[{i}]") for i, g in enumerate(gimbals)]
            if len(gs) != len(ts):
                raise ValueError(f"gimbals must have one row per time, got {len(gs)} for {len(ts)}")
            self.gimbals = gs
            self.set_gimbal_path(self._recorded_gimbal)
        self.button_values = None
        if buttons is not None:
            bs = [int(b) for b in buttons]
            if len(bs) != len(ts) or any(b < 0 for b in bs):
                raise ValueError(f"buttons must be one bitmask >= 0 per time, got {len(bs)} for {len(ts)}")
            self.button_values = bs

    @classmethod
    def from_recording(cls, recording, *, start: float = 0.0, stop: Optional[float] = None,
                       gimbal: bool = True, buttons: bool = True, **kw) -> "RecordedHand":
        """A hand replaying a recording: a path to a hapticbridge MCAP file or a loaded
        ``hapticbridge.record.Recording`` (anything with ``t``, ``position`` and
        optionally ``gimbal``, ``buttons`` arrays). ``start``/``stop``: the window
        (s, device time of the recording); time 0 of the hand is ``start``."""
        if not hasattr(recording, "position"):
            from ..recording.reader import load
            recording = load(recording)
        t = [float(x) for x in recording.t]
        if not t:
            raise ValueError("the recording holds no samples")
        t0 = t[0] + float(start)
        t1 = t[-1] if stop is None else t[0] + float(stop)
        keep = [i for i, x in enumerate(t) if t0 <= x <= t1]
        if not keep:
            raise ValueError(f"no samples between start={start} s and stop={stop} s of the recording")
        times = [t[i] - t0 for i in keep]
        pos = [recording.position[i] for i in keep]
        gims = [recording.gimbal[i] for i in keep] if gimbal and hasattr(recording, "gimbal") else None
        btns = [int(recording.buttons[i]) for i in keep] if buttons and hasattr(recording, "buttons") else None
        return cls(times, pos, gimbals=gims, buttons=btns, **kw)

    def _recorded_gimbal(self, t: float) -> Vec3:
        t = self._local(t)
        gs, ts = self.gimbals, self.times
        assert gs is not None               # set_gimbal_path(self._recorded_gimbal) only with gimbals
        i = self._segment(t)
        if i < 0:
            return gs[0]
        if i >= len(ts) - 1:
            return gs[-1]
        a, b = gs[i], gs[i + 1]
        s = (t - ts[i]) / (ts[i + 1] - ts[i])
        return (a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), a[2] + s * (b[2] - a[2]))

    def buttons(self, t: float) -> Optional[int]:
        if self.button_values is None:
            return super().buttons(t)
        i = self._segment(self._local(t))
        return self.button_values[max(i, 0)]

    def _local(self, t: float) -> float:
        t0 = self.times[0]
        if self.loop and self.duration > 0.0 and t > self.times[-1]:
            return t0 + (t - t0) % self.duration
        return t

    def _segment(self, t: float) -> int:
        return bisect_right(self.times, t) - 1

    def target(self, t: float) -> Vec3:
        t = self._local(t)
        ts, ps = self.times, self.positions
        i = self._segment(t)
        if i < 0:
            return ps[0]
        if i >= len(ts) - 1:
            return ps[-1]
        a, b = ps[i], ps[i + 1]
        s = (t - ts[i]) / (ts[i + 1] - ts[i])
        return (a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), a[2] + s * (b[2] - a[2]))

    def target_velocity(self, t: float) -> Vec3:
        t = self._local(t)
        ts, ps = self.times, self.positions
        i = self._segment(t)
        if i < 0 or i >= len(ts) - 1:
            return (0.0, 0.0, 0.0)
        a, b = ps[i], ps[i + 1]
        dt = ts[i + 1] - ts[i]
        return ((b[0] - a[0]) / dt, (b[1] - a[1]) / dt, (b[2] - a[2]) / dt)


#: the hands a URL can name (``mock://?hand=…``, the emulator's ``hand=`` option)
HAND_NAMES = ("still", "circle", "figure8", "none")


def hand_by_name(name: str, p: Sequence[float], tremor: float = 0.0) -> Optional[Hand]:
    """The hand a URL names, around the tip position ``p`` (m): "still" holds it there,
    "circle" (20 mm, 0.5 Hz) and "figure8" (30 mm, 0.25 Hz) trace the xy plane, "none"
    lets go (None)."""
    if name == "still":
        return StillHand(p, tremor=tremor)
    if name == "circle":
        return CircleHand(p, radius=0.02, freq=0.5, plane="xy", tremor=tremor)
    if name == "figure8":
        return FigureEightHand(p, size=0.03, freq=0.25, plane="xy", tremor=tremor)
    if name == "none":
        return None
    raise ValueError(f"hand must be one of {', '.join(HAND_NAMES)}, got {name!r}")
