"""The firmware logic of the emulator: a SimulatedOmni behind the protocol, no I/O.

:class:`FirmwareCore` behaves like the firmware's main loop body: it owns the
device clock's sequence, obeys COMMAND (motor counts × scale µN·m), runs the
command watchdog, answers GET_INFO / CONFIG / HEARTBEAT and latches faults.
It sees messages, never bytes: a link (sim/links.py) frames them, and the
emulator (sim/emulator.py) schedules the ticks and injects the link faults.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Callable

from .. import protocol as P
from ..errors import URLError
from ..model import OMNI, DeviceModel
from .hand import HAND_NAMES as HANDS

if TYPE_CHECKING:
    from .omni import SimulatedOmni

__all__ = ["FirmwareCore", "MAX_RATE_HZ"]

#: the fastest stream rate the firmware accepts (Hz); a CONFIG above it is refused (FAULT_BAD_CONFIG)
MAX_RATE_HZ = 10_000


class FirmwareCore:
    """The firmware logic around a SimulatedOmni, independent of the link.

    ``handle(msg, now_ns, out)`` processes one host message; ``tick(now_ns,
    out)`` advances the arm to ``now_ns`` and appends the STATE to send.
    Replies go into ``out`` (a list of messages).
    """

    def __init__(self, model: DeviceModel = OMNI, seed: int = 0, rate_hz: int = P.DEFAULT_RATE_HZ,
                 watchdog_us: int = P.DEFAULT_WATCHDOG_US, serial_number: int = 0x00C0FFEE,
                 substeps: int = 8, hand: str = "none", tremor: float = 0.02) -> None:
        from .omni import SimulatedOmni  # imported here: numpy only where the firmware runs
        if hand not in HANDS:
            raise URLError(f"unknown hand {hand!r}; choose one of {', '.join(HANDS)}")
        self.hand_name = hand
        self.tremor = float(tremor)
        self.model = model
        self.seed = seed
        self.serial_number = serial_number
        self.default_rate_hz = int(rate_hz)
        self.default_watchdog_us = int(watchdog_us)
        self._make_sim: Callable[[], SimulatedOmni] = \
            lambda: SimulatedOmni(model, seed=seed, substeps=substeps)
        self.watchdog_trips = 0
        self.commands = 0
        self.enabled_commands = 0    # COMMANDs received with enable = 1 (applied or not)
        self.bad_commands = 0
        self.reboots = 0
        self.pending: list[P.Message] = []   # injected messages, sent before the next STATE
        self._bogus = (0, 0)         # (seq offset, frames): injected out-of-sequence STATEs
        self.boot(time.perf_counter_ns(), first=True)

    def boot(self, now_ns: int, first: bool = False) -> None:
        """Power-on state: seq 0, clock 0, motors off, STATUS_BOOT, default config."""
        self.sim = self._make_sim()
        self._attach_hand()
        self.boot_ns = now_ns
        self.last_step_ns = now_ns
        self.seq = 0
        self.rate_hz = self.default_rate_hz
        self.watchdog_us = self.default_watchdog_us
        self.booting = True
        self.motors_on = False
        self.tripped = False
        self.armed = False          # the watchdog runs from the first valid COMMAND
        self.last_cmd_ns = now_ns
        self.torque = (0.0, 0.0, 0.0)   # N·m applied to the joints
        self.overrun = False
        self.fault_code = 0          # a latched firmware fault (FAULT_OVERCURRENT…), 0 = none
        self.fault_detail = 0
        self.fault_persist = False   # its cause remains: CLEAR_FAULT clears it, it latches again
        if not first:
            self.reboots += 1

    def _attach_hand(self) -> None:
        """The simulated user's hand on the stylus (as ``mock://?hand=``): none, still, circle, figure8."""
        from .hand import hand_by_name
        self.sim.set_hand(hand_by_name(self.hand_name, self.sim.tip_position(), self.tremor))

    @property
    def period_ns(self) -> int:
        """The stream period (ns) at the configured rate."""
        return 1_000_000_000 // self.rate_hz

    def status_flags(self) -> int:
        """The STATUS_* bits of the next STATE and HEARTBEAT."""
        s = 0
        if self.motors_on and not self.tripped:
            s |= P.STATUS_MOTORS_ON
        if self.tripped:
            s |= P.STATUS_WATCHDOG
        if self.booting:
            s |= P.STATUS_BOOT
        if self.overrun:
            s |= P.STATUS_OVERRUN
        if self.fault_code:
            s |= P.STATUS_FAULT
        return s

    def inject_fault(self, code: int, detail: int, persist: bool = False, message: bool = True) -> None:
        """Latch a firmware fault: motors off, STATUS_FAULT, FAULT(code, detail) sent once
        (``message`` False: only the status bit tells); CONFIG with CLEAR_FAULT clears it
        unless ``persist`` (its cause remains: it latches again at once)."""
        self.fault_code, self.fault_detail, self.fault_persist = int(code), int(detail), bool(persist)
        self.motors_on = False
        self.torque = (0.0, 0.0, 0.0)
        if message:
            self.pending.append(P.Fault(self.fault_code, self.fault_detail))

    def inject_seq_jump(self, n: int, frames: int = 1) -> None:
        """The next ``frames`` STATEs carry seq + ``n`` (time as usual); ``frames`` 0:
        the sequence counter itself jumps by ``n``."""
        if frames <= 0:
            self.seq += int(n)
        else:
            self._bogus = (int(n), int(frames))

    def hello(self) -> P.Hello:
        """The HELLO this firmware sends: protocol version, model, capabilities, serial number."""
        code = P.MODEL_TOUCH if self.model.name.upper() == "TOUCH" else P.MODEL_OMNI
        return P.Hello(P.PROTOCOL_MAJOR, P.PROTOCOL_MINOR, code,
                       P.CAP_GIMBAL | P.CAP_BUTTONS | P.CAP_INKWELL | P.CAP_FAULT_INJECTION,
                       int(self.model.counts_per_rev), self.serial_number)

    def handle(self, msg: P.Message, now_ns: int, out: list[P.Message]) -> None:
        """Process one host message received at ``now_ns``; replies go into ``out``."""
        if type(msg) is P.Command:
            self.commands += 1
            if msg.enable:
                self.enabled_commands += 1
            self.last_cmd_ns = now_ns
            self.armed = True
            if self.fault_code:         # a latched fault: the motors stay off until CLEAR_FAULT
                self.torque = (0.0, 0.0, 0.0)
                self.motors_on = False
                return
            if self.tripped:
                if not msg.enable:      # the host's deliberate re-arm
                    self.tripped = False
                self.torque = (0.0, 0.0, 0.0)
                self.motors_on = False
                return
            self.motors_on = bool(msg.enable)
            if msg.enable:
                k = msg.scale * 1e-6
                self.torque = (msg.motor1 * k, msg.motor2 * k, msg.motor3 * k)
            else:
                self.torque = (0.0, 0.0, 0.0)
        elif type(msg) is P.Config:
            if not 1 <= msg.rate_hz <= MAX_RATE_HZ:
                out.append(P.Fault(P.FAULT_BAD_CONFIG, msg.rate_hz))
            else:
                self.rate_hz = msg.rate_hz
                self.watchdog_us = msg.watchdog_us
            self.booting = False
            if msg.flags & P.CONFIG_CLEAR_FAULT:
                self.tripped = False
                self.armed = False
                code, detail, persist = self.fault_code, self.fault_detail, self.fault_persist
                self.fault_code = 0
            out.append(P.Config(self.rate_hz, self.watchdog_us, 0))
            if msg.flags & P.CONFIG_CLEAR_FAULT and code and persist:   # its cause remains
                self.inject_fault(code, detail, persist=True)
                out.extend(self.pending)
                self.pending.clear()
        elif type(msg) is P.GetInfo:
            out.append(self.hello())
        elif type(msg) is P.Heartbeat:
            out.append(P.Heartbeat(msg.counter, self.status_flags()))
        # HELLO, STATE, FAULT from a host are meaningless: ignored

    def tick(self, now_ns: int, out: list[P.Message]) -> P.State:
        """Advance physics to ``now_ns``, run the watchdog, append and return the STATE."""
        if self.pending:
            out.extend(self.pending)
            self.pending.clear()
        if self.armed and self.watchdog_us and not self.tripped:
            silent_us = (now_ns - self.last_cmd_ns) // 1000
            if silent_us > self.watchdog_us:
                self.tripped = True
                self.motors_on = False
                self.torque = (0.0, 0.0, 0.0)
                self.watchdog_trips += 1
                out.append(P.Fault(P.FAULT_WATCHDOG, min(silent_us, 2**32 - 1)))
        dt = (now_ns - self.last_step_ns) * 1e-9
        if dt > 0.0:
            tau = self.torque if (self.motors_on and not self.tripped) else (0.0, 0.0, 0.0)
            self.sim.step(min(dt, 0.05), tau)
            self.last_step_ns = now_ns
        self.overrun = dt > 1.5 * self.period_ns * 1e-9
        e1, e2, e3 = self.sim.encoder_counts()
        g1, g2, g3 = self.sim.gimbal_counts()
        clip = lambda g: 0 if g < 0 else (65535 if g > 65535 else int(g))  # noqa: E731
        seq = self.seq
        if self._bogus[1]:
            seq += self._bogus[0]
            self._bogus = (self._bogus[0], self._bogus[1] - 1)
        st = P.State(seq & 0xFFFFFFFF, ((now_ns - self.boot_ns) // 1000) & 0xFFFFFFFF,
                     int(e1), int(e2), int(e3), clip(g1), clip(g2), clip(g3),
                     int(self.sim.buttons) & 0xFF, self.status_flags())
        self.seq += 1
        out.append(st)
        return st

    def status(self) -> dict:
        """The firmware's state: rate, watchdog, applied torque (N·m), counters, the arm's q (rad)."""
        return {"seq": self.seq, "rate_hz": self.rate_hz, "watchdog_us": self.watchdog_us,
                "motors_on": self.motors_on and not self.tripped, "tripped": self.tripped,
                "applied_torque": list(self.torque if self.motors_on and not self.tripped else (0.0,) * 3),
                "commands": self.commands, "enabled_commands": self.enabled_commands,
                "watchdog_trips": self.watchdog_trips,
                "reboots": self.reboots, "booting": self.booting, "fault_code": self.fault_code,
                "q": list(self.sim.q), "t": self.sim.t}
