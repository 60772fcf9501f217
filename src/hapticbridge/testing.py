"""Hardware-free testing of applications: a scriptable simulated OMNI, tick
traces and assertion helpers with readable failure messages.

The pytest plugin (``hapticbridge.pytest_plugin``) hands these out as
fixtures; they work without pytest too::

    from hapticbridge.testing import SimulatedOmniHarness, plane, assert_outside
    with SimulatedOmniHarness(seed=1) as omni:
        omni.move_to((0.15, 0.0, 0.02))
        with omni.trace() as tr:
            omni.run(0.5)
        assert_outside(tr, plane((0, 0, 0.0), (0, 0, 1)))

Units: SI in the base frame (m, s, N), as everywhere in hapticbridge.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable, Optional, Sequence, Union

import numpy as np

import hapticbridge as hb
from .errors import NotSimulated

if TYPE_CHECKING:
    from .sim.hand import Hand

__all__ = ["SimulatedOmniHarness", "Trace", "NotSimulated", "plane", "sphere",
           "assert_outside", "assert_force_below", "assert_force_follows",
           "assert_no_missed_ticks", "assert_zero_output"]


#: default RMS tremor of a scripted hand (N): seeded, so runs differ by seed and repeat by seed
TREMOR = 0.02


# -- traces ------------------------------------------------------------------
class Trace:
    """Every tick's time, position, velocity, commanded force and torque while active.

    Use as a context manager from ``harness.trace()``; afterwards the
    attributes ``t`` (N,), ``tick`` (N,), ``position``, ``velocity``,
    ``force`` (sent, after the safety clamp), ``requested`` (what the
    controller and ``on_tick`` asked for, before the clamp), ``torque`` (N, 3)
    and ``fault`` (N,) are numpy arrays.
    """

    def __init__(self, device) -> None:
        self._device = device
        self._rows: list[tuple] = []
        self._faults: list[int] = []
        self._ticks_missed_at_start = 0
        self.missed = 0

    def _tap(self, p) -> None:
        pp, v, f, tq, r = p.p, p.v, p.force, p.torque, p.force_requested
        self._rows.append((p.t, p.tick, pp[0], pp[1], pp[2], v[0], v[1], v[2],
                           f[0], f[1], f[2], tq[0], tq[1], tq[2], r[0], r[1], r[2]))
        self._faults.append(p.fault_code)

    def __enter__(self) -> "Trace":
        self._ticks_missed_at_start = self._device.stats()["missed"]
        self._device.add_tap(self._tap)
        return self

    def __exit__(self, *exc) -> None:
        self._device.remove_tap(self._tap)
        self.missed = self._device.stats()["missed"] - self._ticks_missed_at_start
        a = np.array(self._rows, dtype=float).reshape(-1, 17)
        self.t = a[:, 0]
        self.tick = a[:, 1].astype(np.int64)
        self.position = a[:, 2:5]
        self.velocity = a[:, 5:8]
        self.force = a[:, 8:11]
        self.torque = a[:, 11:14]
        self.requested = a[:, 14:17]
        self.fault = np.array(self._faults, dtype=np.int64)

    def __len__(self) -> int:
        return len(self._rows)


# -- surfaces: signed distance, positive outside ---------------------------------
Surface = Callable[[np.ndarray], np.ndarray]


class _Described:
    """A surface function with a ``description`` for assertion messages."""

    __slots__ = ("distance", "description")

    def __init__(self, distance: Surface, description: str) -> None:
        self.distance = distance
        self.description = description

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return self.distance(p)

    def __repr__(self) -> str:
        return f"<surface: {self.description}>"


def plane(point: Sequence[float], normal: Sequence[float]) -> Surface:
    """The half-space on the ``normal`` side of the plane through ``point`` is outside (m)."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    p0 = np.asarray(point, dtype=float)

    def distance(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p) - p0) @ n
    return _Described(distance, f"plane through {_v(p0)} with normal {_v(n)}")


def sphere(center: Sequence[float], radius: float) -> Surface:
    """A solid ball of ``radius`` (m) around ``center``: outside is away from it."""
    c = np.asarray(center, dtype=float)

    def distance(p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.asarray(p) - c, axis=-1) - radius
    return _Described(distance, f"sphere at {_v(c)} of radius {radius} m")


# -- assertions ----------------------------------------------------------------
def _v(values, digits: int = 4) -> tuple:
    """Plain floats for messages (numpy 2 would print np.float64(...))."""
    return tuple(round(float(x), digits) for x in values)


def _at(trace: Trace, i: int) -> str:
    return f"t = {trace.t[i]:.3f} s (tick {int(trace.tick[i])})"


def assert_outside(trace: Trace, surface: Surface, tolerance: float = 0.0) -> None:
    """The tip stayed outside ``surface`` (penetration ≤ ``tolerance`` m) on every tick."""
    if len(trace) == 0:
        raise AssertionError("the trace is empty: run the device inside `with omni.trace():`")
    d = np.asarray(surface(trace.position))
    i = int(np.argmin(d))
    if d[i] < -tolerance:
        inside = int(np.count_nonzero(d < -tolerance))
        desc = getattr(surface, "description", "the surface")
        raise AssertionError(
            f"the tip went {-d[i] * 1000:.2f} mm into {desc} at {_at(trace, i)}, position "
            f"{_v(trace.position[i] * 1000, 2)} mm; tolerance {tolerance * 1000:.2f} mm; "
            f"{inside} of {len(trace)} ticks inside")


def assert_force_below(trace: Trace, newtons: float, requested: bool = True) -> None:
    """The tip force never exceeded ``newtons`` (N, vector norm): by default the force the
    application ASKED for (controller + on_tick, before the device's clamp, so a request
    the clamp cut down still fails); ``requested=False`` checks the force sent."""
    if len(trace) == 0:
        raise AssertionError("the trace is empty: run the device inside `with omni.trace():`")
    forces = trace.requested if requested else trace.force
    mag = np.linalg.norm(forces, axis=1)
    i = int(np.argmax(mag))
    if mag[i] > newtons:
        over = int(np.count_nonzero(mag > newtons))
        what = "requested" if requested else "sent"
        raise AssertionError(
            f"the force {what} reached {mag[i]:.3f} N > {newtons:.3f} N at {_at(trace, i)}, force "
            f"{_v(forces[i], 3)} N; {over} of {len(trace)} ticks over the limit")


def assert_force_follows(trace: Trace, profile: Callable[[float], Sequence[float]],
                         tolerance: float, start: float = 0.0) -> None:
    """The commanded force stayed within ``tolerance`` (N) of ``profile(t)`` (N) for t ≥ ``start``."""
    if len(trace) == 0:
        raise AssertionError("the trace is empty: run the device inside `with omni.trace():`")
    want = np.array([profile(t) for t in trace.t], dtype=float).reshape(-1, 3)
    err = np.linalg.norm(trace.force - want, axis=1)
    err[trace.t < start] = 0.0
    i = int(np.argmax(err))
    if err[i] > tolerance:
        raise AssertionError(
            f"the force departed {err[i]:.3f} N from the profile at {_at(trace, i)}: commanded "
            f"{_v(trace.force[i], 3)} N, expected {_v(want[i], 3)} N; "
            f"tolerance {tolerance:.3f} N")


def assert_no_missed_ticks(source) -> None:
    """The servo loop missed no tick: pass a Trace, a Device (or harness) or a stats dict."""
    if isinstance(source, Trace):
        missed, ticks = source.missed, len(source)
        if len(source) > 1:
            gaps = np.diff(source.tick)
            if np.any(gaps != 1):
                j = int(np.argmax(gaps != 1))
                raise AssertionError(f"the trace skips from tick {int(source.tick[j])} to "
                                     f"{int(source.tick[j + 1])} at {_at(source, j)}")
    else:
        stats = source if isinstance(source, dict) else source.stats()
        missed, ticks = stats["missed"], stats["ticks"]
    if missed:
        raise AssertionError(f"the servo loop missed {missed} tick(s) (of {ticks + missed})")


def assert_zero_output(device) -> None:
    """The motors were left at zero (the transport's last command disabled or all zeros)."""
    transport = getattr(device, "transport", None)
    values = getattr(transport, "last_command_values", None)
    enabled = getattr(transport, "last_command_enabled", None)
    cmd = getattr(getattr(device, "pipeline", None), "cmd", None)   # the last command written
    if values is None and cmd is not None:      # the command itself, not the state's torque
        values, enabled = tuple(cmd.values), cmd.enable
    if values is None:
        st = device.state()
        values, enabled = tuple(st.torque), any(st.torque)
    if enabled and any(v != 0.0 for v in values):
        raise AssertionError(f"the motors were left at {tuple(values)} (enabled), not zero")


# -- the harness ---------------------------------------------------------------
class SimulatedOmniHarness:
    """A device for tests: lock-step simulated by default, with stylus scripting.

    ``url`` overrides the device (e.g. a real one); the scripting methods then
    raise NotSimulated. Everything else of the Device API is forwarded
    (``servo_cf``, ``state``, ``on_tick``, …).
    """

    def __init__(self, seed: int = 0, url: Optional[str] = None, **open_options) -> None:
        self.seed = seed
        #: a label for messages (``omni_factory`` sets the name it was made with)
        self.name = ""
        self.url = url or f"mock://?realtime=0&seed={seed}&hand=none"
        self.device = hb.open(self.url, **open_options)
        self.sim = self.device.simulator   # None unless the device is simulated
        self._hand: Optional[Hand] = None
        #: called with the message instead of raising NotSimulated (the pytest plugin skips)
        self.on_not_simulated: Optional[Callable[[str], None]] = None

    # context manager and forwarding
    def __enter__(self) -> "SimulatedOmniHarness":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.device.close()

    def __getattr__(self, name):
        return getattr(self.device, name)

    @property
    def simulated(self) -> bool:
        return self.sim is not None

    @property
    def lockstep(self) -> bool:
        return self.device.lockstep

    def _need_sim(self, what: str):
        if self.sim is None:
            msg = f"{what} needs the simulated device; {self.url!r} is not simulated"
            if self.on_not_simulated is not None:
                self.on_not_simulated(msg)
            raise NotSimulated(msg)
        return self.sim

    # time
    def run(self, seconds: float):
        """Advance device time by ``seconds`` (lock-step: no sleeping)."""
        return self.device.run(seconds)

    def trace(self) -> Trace:
        """Record every tick while the ``with`` block runs."""
        return Trace(self.device)

    # the hand
    def _set_hand(self, hand):
        from .sim.hand import Hand  # noqa: F401 - the simulator's hand models
        self._need_sim("scripting the hand").set_hand(hand)
        self._hand = hand
        return hand

    def move_to(self, position: Sequence[float], stiffness: float = 200.0, damping: float = 2.0,
                settle: Optional[float] = None, tremor: float = TREMOR):
        """Hold the stylus at ``position`` (m, base frame) like a hand; ``settle`` runs that long.

        ``tremor``: RMS of the hand's seeded tremor force (N); 0 for none."""
        from .sim.hand import StillHand
        self._set_hand(StillHand(position, stiffness=stiffness, damping=damping, tremor=tremor))
        if settle:
            self.run(settle)

    def follow(self, times: Sequence[float], positions: Sequence[Sequence[float]],
               stiffness: float = 200.0, damping: float = 2.0, tremor: float = TREMOR):
        """Drag the stylus along a path: positions (m) at times (s from now), linearly interpolated."""
        from .sim.hand import RecordedHand
        return self._set_hand(RecordedHand(times, positions, stiffness=stiffness, damping=damping,
                                           tremor=tremor))

    def circle(self, center: Sequence[float], radius: float, freq: float = 0.5, plane: str = "xy",
               tremor: float = TREMOR):
        """Trace a circle (m, Hz) in a base-frame plane."""
        from .sim.hand import CircleHand
        return self._set_hand(CircleHand(center, radius=radius, freq=freq, plane=plane, tremor=tremor))

    def press(self, force: Union[float, Sequence[float]], direction: Optional[Sequence[float]] = (0.0, 0.0, -1.0)):
        """Push the stylus with a constant force (N) along ``direction``, on top of the hand's path."""
        sim = self._need_sim("pressing the stylus")
        if self._hand is None:
            from .sim.hand import PressHand
            self._hand = PressHand(force, direction)
            sim.set_hand(self._hand)
        else:
            self._hand.press(force, direction)

    def release(self) -> None:
        """Let go of the stylus: no hand force at all."""
        self._need_sim("releasing the stylus").set_hand(None)
        self._hand = None

    def twist(self, yaw: float, pitch: float, roll: float) -> None:
        """Hold the pen at these gimbal angles (rad, model convention)."""
        sim = self._need_sim("twisting the pen")
        if self._hand is not None:
            self._hand.set_gimbal_path((yaw, pitch, roll))
        else:
            sim.gimbal = (yaw, pitch, roll)

    def push_button(self, mask: int = 1) -> None:
        """Press stylus button(s) (bitmask: 1 = first, 2 = second) until ``release_button``."""
        sim = self._need_sim("pressing a button")
        sim.buttons = int(sim.buttons) | int(mask)

    def release_button(self, mask: int = 1) -> None:
        sim = self._need_sim("releasing a button")
        sim.buttons = int(sim.buttons) & ~int(mask)

    def click(self, mask: int = 1, duration: float = 0.05) -> None:
        """Press and release a button over ``duration`` seconds of device time."""
        self.push_button(mask)
        self.run(duration)
        self.release_button(mask)

    def __repr__(self) -> str:
        return f"<SimulatedOmniHarness {self.url!r}>"
