"""``mock://``: the simulated OMNI (sim/omni.py) served as a transport.

URL options: ``MockTransport.options`` (``hapticbridge info --options mock:``), e.g.
``mock://?realtime=0&seed=3&hand=circle&q0=0,0.35,0.35``.

- ``realtime=1`` (the default), host clock: between ticks (the servo loop's
  ``between_ticks`` hook, outside the timed tick) the simulation advances one
  period with the torque just written, as a real device's time passes while
  the host waits; each ``read`` then catches up to the wall-clock time since
  ``open`` in whole sub-steps (a catch-up longer than 50 ms after a stall is
  dropped, not replayed). Through a stall of the servo loop the torque last
  written keeps acting, as on a device without a command watchdog (the
  firmware protocol's device switches its motors off after its 10 ms watchdog
  and the serial host latches a fault); the physics stays in fixed sub-steps
  however long the catch-up.
- ``realtime=0``, virtual clock (lock-step): each ``read`` advances exactly one
  servo period; a run is a pure function of the seed and the commands.
- ``hand``: ``still`` holds the stylus where it starts (like a user resting a
  hand on the pen: gravity sags it a few mm), ``circle`` (2 cm radius, 0.5 Hz,
  horizontal) or ``figure8`` (3 cm, 0.25 Hz, horizontal) about the start point,
  ``none`` releases it (it falls onto its stops).
- ``model`` (e.g. ``touch``): the device model preset, resolved by ``hb.open``.

Units at this edge: joints and gimbal in counts (the encoders and
potentiometers), torques in N·m at the model joints (the simulation
saturates them at ``model.torque_limits``).
"""
from __future__ import annotations

from math import floor, isfinite
from time import perf_counter
from typing import Optional

from ..errors import TransportError, URLError
from ..model import OMNI, DeviceModel
from ..sim.hand import HAND_NAMES as HANDS, hand_by_name
from ..sim.omni import DEFAULT_Q0, SimulatedOmni
from ..types import DeviceInfo, JOINT_COUNTS, MotorCommand, RawSample, TORQUE_MODEL_NM
from .base import Clock, DeviceURL, Transport
from .options import MODEL, Option, floats

__all__ = ["MockTransport", "HANDS"]

#: the longest wall-clock gap one read catches up on (s); beyond it time is dropped
MAX_CATCHUP = 0.05


class MockTransport(Transport):
    """The simulated OMNI behind the Transport interface (``transport.sim`` is the SimulatedOmni)."""

    scheme = "mock"
    joint_units = JOINT_COUNTS
    gimbal_units = "counts"
    torque_units = TORQUE_MODEL_NM
    options = (
        Option("realtime", bool, True, "1: host clock, the simulation keeps up with the wall clock; "
                                       "0: lock-step virtual time, a pure function of the seed"),
        Option("seed", int, 0, "seeds the potentiometer noise and the hand's tremor"),
        Option("hand", str, "still", "what the simulated hand does with the stylus", choices=HANDS),
        Option("q0", floats(3), DEFAULT_Q0, "start joint angles θ1,θ2,θ3 (rad, θ3 absolute)"),
        Option("substeps", int, 8, "physics sub-steps per servo period", low=1),
        Option("tremor", float, 0.02, "RMS of the hand's seeded ~10 Hz tremor (N)", low=0.0),
        Option("encoder_noise", float, 0.0, "seeded RMS noise of the encoders (counts)", low=0.0),
        Option("gimbal_noise", float, 0.5, "seeded RMS noise of the potentiometers (counts)", low=0.0),
        MODEL,
    )

    def __init__(self, url: DeviceURL, model: DeviceModel = OMNI) -> None:
        super().__init__(url, model)
        o = self.opts
        self.realtime: bool = o["realtime"]
        self.clock = Clock.HOST if self.realtime else Clock.VIRTUAL
        self.seed: int = o["seed"]
        self.hand_name: str = o["hand"]
        try:
            self.sim = SimulatedOmni(model, seed=self.seed, substeps=o["substeps"], q0=o["q0"],
                                     encoder_noise=o["encoder_noise"], gimbal_noise=o["gimbal_noise"])
        except ValueError as exc:
            raise URLError(f"{url.text!r}: {exc}") from None
        self.tremor: float = o["tremor"]
        self._attach_hand()
        self._tau = (0.0, 0.0, 0.0)
        self.last_command_values = (0.0, 0.0, 0.0)
        self.last_command_enabled = False
        self._seq = 0
        self._wall0 = 0.0
        self._sim_t0 = 0.0
        self._read_t = 0.0
        self._read_wall = 0.0
        self._joints = self._gimbal = (0, 0, 0)
        self._sampled = False    # the sensors not yet sampled since open
        self.dropped_time = 0.0   # wall-clock seconds not simulated after stalls (host clock)

    def _attach_hand(self) -> None:
        self.sim.set_hand(hand_by_name(self.hand_name, self.sim.tip_position(), self.tremor))

    # -- life cycle --------------------------------------------------------------
    def open(self) -> None:
        self._seq = 0
        self._sim_t0 = self.sim.t
        self._wall0 = perf_counter()
        self._read_t = self.sim.t
        self._read_wall = self._wall0
        self._sampled = False    # sampled at the first read (no noise drawn before it: lock-step
        #                          runs stay the same function of the seed)
        self.is_open = True

    def close(self) -> None:
        self._tau = (0.0, 0.0, 0.0)
        self.sim.applied_torque = (0.0, 0.0, 0.0)      # the motors are off
        # last_command_* keep what the host last wrote: tests check that it was a zero
        self.is_open = False

    # -- physics -----------------------------------------------------------------
    def _refresh(self) -> None:
        """Sample the encoders and potentiometers after the physics advanced."""
        sim = self.sim
        self._joints = sim.encoder_counts()
        self._gimbal = sim.gimbal_counts()
        self._sampled = True

    def _catch_up(self) -> None:
        """Host clock: advance the simulation to the wall clock in whole sub-steps."""
        sim = self.sim
        h = self.period / sim.substeps
        behind = (perf_counter() - self._wall0) - (sim.t - self._sim_t0)
        if behind > MAX_CATCHUP:
            self._wall0 += behind - MAX_CATCHUP
            self.dropped_time += behind - MAX_CATCHUP
            behind = MAX_CATCHUP
        k = floor(behind / h)
        if k > 0:
            sim.step(k * h, self._tau)
            self._refresh()

    def between_ticks(self) -> None:
        """Host clock, called by the servo loop after each tick: advance the physics
        to just short of the next deadline (one period after the last read), with
        the torque just written, so that the next ``read`` normally steps nothing."""
        if not (self.is_open and self.realtime):
            return
        sim = self.sim
        if sim.t > self._read_t:          # already advanced since the last read
            return
        # aim half a sub-step short of the next deadline: the next read then finds
        # the simulation within the loop's jitter of the wall clock and steps nothing
        dt = (self._read_wall - self._wall0) - (sim.t - self._sim_t0) + self.period \
            - 0.5 * self.period / sim.substeps
        if dt > 0.0:
            sim.step(dt, self._tau)
            self._refresh()

    # -- I/O ------------------------------------------------------------------
    def read(self, sample: RawSample, timeout: Optional[float] = None) -> bool:
        """Fill ``sample``, advancing the simulation first: to the wall clock (host
        clock; most of it already done by ``between_ticks``) or by one period (lock-step)."""
        if not self.is_open:
            raise TransportError(f"{self.url.text!r} is not open")
        sim = self.sim
        if self.realtime:
            self._catch_up()
            fresh = sim.t > self._read_t
        else:
            sim.step(self.period, self._tau)
            self._refresh()
            fresh = True
        if not self._sampled:
            self._refresh()
        if fresh:
            self._seq += 1
            self._read_t = sim.t
            self._read_wall = perf_counter()
        sample.t = sim.t
        sample.seq = self._seq
        j, g = sample.joints, sample.gimbal
        j[0], j[1], j[2] = self._joints
        g[0], g[1], g[2] = self._gimbal
        sample.buttons = sim.buttons
        sample.status = 0
        sample.fresh = fresh
        return fresh

    def write(self, cmd: MotorCommand) -> None:
        """Hold ``cmd.values`` (N·m at the model joints) over the next period; disabled → zero."""
        if not self.is_open:
            raise TransportError(f"{self.url.text!r} is not open")
        if cmd.enable:
            v = cmd.values
            t1, t2, t3 = float(v[0]), float(v[1]), float(v[2])
            if not (isfinite(t1) and isfinite(t2) and isfinite(t3)):
                raise TransportError(f"non-finite motor command {list(v)!r} refused")
            self._tau = (t1, t2, t3)
        else:
            self._tau = (0.0, 0.0, 0.0)
        self.last_command_values = self._tau
        self.last_command_enabled = bool(cmd.enable)

    # -- identity and calibration ------------------------------------------------
    def info(self) -> DeviceInfo:
        sim = self.sim
        return DeviceInfo(url=self.url.text, transport=self.scheme, model=self.model.name,
                          serial=f"SIM-{self.seed}", firmware="simulated", vendor="hapticbridge",
                          clock=self.clock,
                          extra={"seed": self.seed, "hand": self.hand_name, "substeps": sim.substeps,
                                 "realtime": self.realtime, "tremor_N": self.tremor})

    def calibration_defaults(self) -> dict:
        """The simulator's own encoding (``sim.encoder_offsets``/``encoder_signs``: by default
        zero at q = 0, counting up with the angle); the gimbal per ``sim.gimbal_map``."""
        sim = self.sim
        gm = sim.gimbal_map
        cpr = float(self.model.counts_per_rev)
        return {"joints": {"signs": list(sim.encoder_signs), "offsets": list(sim.encoder_offsets),
                           "counts_per_rev": [cpr] * 3, "angle_offsets": [0.0, 0.0, 0.0]},
                "gimbal": {k: list(v) for k, v in gm.items()}}
