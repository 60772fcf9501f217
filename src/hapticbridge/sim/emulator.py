"""The hardware-in-the-loop emulator: a simulated OMNI behind the firmware protocol.

It behaves like firmware: it owns the clock and streams STATE at the
configured rate, obeys COMMAND (motor counts × scale µN·m), runs the
command watchdog, answers GET_INFO / CONFIG / HEARTBEAT and reports faults.
For tests it can inject faults: drop, corrupt, garbage, delay, stall,
reboot, unplug, and the firmware's own: a sequence jump, a HELLO of another
version, a FAULT (overcurrent, encoder…) latched with STATUS_FAULT.

    with hb.emulate("pty") as emu:           # a separate process on a pseudo-terminal
        with hb.open(emu.url) as dev: ...     # emu.url == "serial:/dev/pts/N"
    hb.emulate("tcp:127.0.0.1:0")             # serial over a socket: serial:socket://…
    hb.emulate("can:virtual:omni0?node=1")    # python-can virtual bus, in this process

``emu.inject(kind, **params)`` and ``emu.status()`` work the same in-process
and across the process boundary (JSON lines on the child's stdin/stdout).
The parts: the firmware logic (sim/firmware.py), the links and their framing
(sim/links.py), the firmware thread with its schedule and the link faults
(here), the child process and its JSON control (sim/emulator_process.py).
"""
from __future__ import annotations

import collections
import os
import random
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Optional, Union

from .. import protocol as P
from ..errors import URLError
from ..model import MODELS, DeviceModel
from ..runtime import CpuLatencyRequest, fast_switching, request_short_slice, set_timer_slack
from .emulator_process import EmulatorProcess, serve_forever
from .firmware import MAX_RATE_HZ, FirmwareCore
from .hand import HAND_NAMES as HANDS   # the simulated user's hand (as mock://?hand=); "none": nobody
from .links import Link, open_link

if TYPE_CHECKING:
    from .hand import Hand

__all__ = ["emulate", "Emulator", "EmulatorProcess", "FirmwareCore", "FAULT_KINDS", "HANDS", "serve_forever"]

FAULT_KINDS = ("drop", "corrupt", "garbage", "delay", "stall", "reboot", "unplug",
               "seq_jump", "hello", "fault")
_CATCH_UP_NS = 250_000_000  # late by more than this, the emulator skips ticks instead
_TIMER_SLACK_NS = 1000      # the firmware thread's sleeps end within 1 µs of their time (Linux: 50 µs)


def _thread_timer_slack(ns: int) -> Optional[int]:
    """Linux: set the calling thread's timer slack to ``ns`` and read it back (ns); None elsewhere."""
    if not set_timer_slack(ns):
        return None
    import ctypes
    return int(ctypes.CDLL(None, use_errno=True).prctl(30, 0, 0, 0, 0))   # PR_GET_TIMERSLACK


# -- the emulator (in-process) -------------------------------------------------------
class Emulator:
    """The firmware emulator running in a thread of this process.

    ``url`` is what a host connects to; ``inject(kind, **params)`` injects a
    fault, ``status()`` reports the firmware state; ``close()`` stops it.
    """

    def __init__(self, url: str = "pty", *, model: str | DeviceModel = "omni", seed: int = 0,
                 rate_hz: int = P.DEFAULT_RATE_HZ, watchdog_ms: float = P.DEFAULT_WATCHDOG_US / 1000,
                 spin_us: int = 100, serial_number: int = 0x00C0FFEE, rt: bool = False,
                 hand: str = "none") -> None:
        if isinstance(model, str):
            try:
                model = MODELS[model.lower()]
            except KeyError:
                raise URLError(f"unknown model {model!r}; known: {', '.join(MODELS)}") from None
        if not 1 <= int(rate_hz) <= MAX_RATE_HZ:
            raise URLError(f"emulator rate must be 1..{MAX_RATE_HZ} Hz, got {rate_hz!r}")
        self.core = FirmwareCore(model, seed, int(rate_hz), int(round(watchdog_ms * 1000)),
                                 serial_number, hand=hand)
        self.link: Link = open_link(url)
        self.url = self.link.url
        self.spin_ns = int(spin_us) * 1000
        self.rt = bool(rt)              # opt-in SCHED_FIFO for the firmware thread (benchmarks)
        self.rt_active = False
        self.rt_error: Optional[str] = None
        self.pm_qos_active = False      # rt also holds a PM QoS request (see runtime.CpuLatencyRequest)
        self.timer_slack_ns: Optional[int] = None   # the firmware thread's, once it runs (Linux)
        self.short_slice = False        # the firmware thread got a short EEVDF slice (runtime)
        self._lock = threading.Lock()
        self._faults = {"drop": 0, "corrupt": 0, "delay_n": 0}
        self._delay_ns = 0
        self._delayed: collections.deque[tuple[int, P.Message, bool]] = collections.deque()
        self._stall_until = 0
        self._unplug_until = 0
        self._garbage = 0
        self._reboot = False
        self._rng = random.Random(seed)
        self.frames_sent = 0
        self.frames_dropped = 0
        self._stop = threading.Event()
        # a firmware thread next to a servo thread: hand the GIL over every 0.1 ms, not 5 ms
        self._switching = fast_switching(1e-4).__enter__()
        self._thread = threading.Thread(target=self._run, name="hb-emulator", daemon=True)
        self._thread.start()

    # -- control ---------------------------------------------------------------
    def inject(self, kind: str, **params: Any) -> None:
        """Inject a fault: ``drop(n)``, ``corrupt(n)``, ``garbage(n bytes)``,
        ``delay(seconds, n)``, ``stall(seconds)``, ``reboot()``, ``unplug(seconds)``;
        the firmware's: ``seq_jump(n, frames=1)`` (the next ``frames`` STATEs carry seq + n;
        frames=0: the counter jumps), ``hello(major, minor, serial)`` (a HELLO mid-stream),
        ``fault(code, detail, persist=False, message=True)`` (a latched firmware fault,
        STATUS_FAULT; see FirmwareCore.inject_fault)."""
        now = time.perf_counter_ns()
        with self._lock:
            if kind == "drop":
                self._faults["drop"] += int(params.get("n", 1))
            elif kind == "corrupt":
                self._faults["corrupt"] += int(params.get("n", 1))
            elif kind == "garbage":
                self._garbage += int(params.get("n", 64))
            elif kind == "delay":
                self._delay_ns = int(float(params.get("seconds", 0.005)) * 1e9)
                self._faults["delay_n"] += int(params.get("n", 1))
            elif kind == "stall":
                self._stall_until = now + int(float(params.get("seconds", 0.05)) * 1e9)
            elif kind == "reboot":
                self._reboot = True
            elif kind == "unplug":
                self._unplug_until = now + int(float(params.get("seconds", 0.1)) * 1e9)
                self.link.unplug(True)
            elif kind == "seq_jump":
                self.core.inject_seq_jump(int(params.get("n", 2**30)), int(params.get("frames", 1)))
            elif kind == "hello":
                h = self.core.hello()
                self.core.pending.append(h._replace(major=int(params.get("major", P.PROTOCOL_MAJOR + 1)),
                                                    minor=int(params.get("minor", 0)),
                                                    serial=int(params.get("serial", h.serial))))
            elif kind == "fault":
                self.core.inject_fault(int(params.get("code", P.FAULT_OVERCURRENT)),
                                       int(params.get("detail", 1)), bool(params.get("persist", False)),
                                       bool(params.get("message", True)))
            else:
                raise ValueError(f"unknown fault {kind!r}; known: {', '.join(FAULT_KINDS)}")

    def status(self) -> dict[str, Any]:
        """The firmware's state: applied torque (N·m), watchdog, counters, the arm's q (rad)."""
        with self._lock:
            s = self.core.status()
        s.update(url=self.url, frames_sent=self.frames_sent, frames_dropped=self.frames_dropped,
                 rt_active=self.rt_active, rt_error=self.rt_error, pm_qos=self.pm_qos_active,
                 timer_slack_ns=self.timer_slack_ns, short_slice=self.short_slice,
                 rx=self.link.counters())
        return s

    def set_hand(self, hand: Optional[Hand]) -> None:
        """Put a simulated hand on the stylus (see sim/hand.py)."""
        with self._lock:
            self.core.sim.set_hand(hand)

    def close(self) -> None:
        """Stop the firmware thread and release the link."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(2.0)
        self.link.close()
        self._switching.__exit__(None, None, None)

    def __enter__(self) -> "Emulator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the firmware main loop ---------------------------------------------------
    def _send(self, msgs: list[P.Message], now: int) -> None:
        for m in msgs:
            is_state = type(m) is P.State
            corrupt = False
            if is_state:
                f = self._faults
                if f["drop"]:
                    f["drop"] -= 1
                    self.frames_dropped += 1
                    continue
                if f["corrupt"]:
                    f["corrupt"] -= 1
                    corrupt = True
                if f["delay_n"]:
                    f["delay_n"] -= 1
                    self._delayed.append((now + self._delay_ns, m, corrupt))
                    continue
                if self._delayed:   # keep the order: the line is a FIFO
                    self._delayed.append((now, m, corrupt))
                    continue
            self._emit(m, corrupt)

    def _emit(self, m: P.Message, corrupt: bool) -> None:
        if self.link.send_message(m, corrupt) and type(m) is P.State:
            self.frames_sent += 1

    def _flush_delayed(self, now: int) -> None:
        d = self._delayed
        while d and d[0][0] <= now:
            _, m, corrupt = d.popleft()
            self._emit(m, corrupt)

    def _receive(self, now: int, out: list[P.Message]) -> None:
        core = self.core
        for msg in self.link.recv_messages():
            core.handle(msg, now, out)

    def _run(self) -> None:
        core = self.core
        out: list = []
        perf = time.perf_counter_ns
        qos = None
        self.timer_slack_ns = _thread_timer_slack(_TIMER_SLACK_NS)
        # a frame a period late reaches the host with the next one, which supersedes it: on a
        # busy machine, a wake-up behind a CPU-bound task's 1.4 ms slice is that late
        self.short_slice = request_short_slice()
        if self.rt:
            self._enter_rt()
            qos = CpuLatencyRequest(0)       # idle CPUs poll instead of halting: warm wake-ups
            self.pm_qos_active = qos.open()
            if not self.pm_qos_active:
                self.rt_error = "; ".join(e for e in (self.rt_error, qos.error) if e)
        try:
            self._loop(core, out, perf)
        finally:
            if qos is not None:
                qos.close()
                self.pm_qos_active = False

    def _loop(self, core: FirmwareCore, out: list[P.Message], perf: Callable[[], int]) -> None:
        with self._lock:
            self._send([core.hello()], perf())
        next_ns = perf() + core.period_ns
        while not self._stop.is_set():
            now = perf()
            with self._lock:
                if self._stall_until and now >= self._stall_until:   # the hang ends
                    self._stall_until = 0
                    next_ns = now
                if self._unplug_until and now >= self._unplug_until:
                    self._unplug_until = 0
                    self.link.unplug(False)
                if not self._stall_until:
                    if self._reboot:
                        self._reboot = False
                        core.boot(now)
                        self.link.reset()
                        self._send([core.hello(), P.Fault(P.FAULT_REBOOT, 0)], now)
                        next_ns = now + core.period_ns
                    self._receive(now, out)
                    if self._garbage:
                        self._inject_garbage()
                    if now >= next_ns:
                        # the device clock is perfect: sample at the deadline, even when this
                        # process was scheduled late (then frames leave in a burst, catching up)
                        core.tick(next_ns, out)
                        next_ns += core.period_ns
                        if now - next_ns > _CATCH_UP_NS:   # far behind: skip ahead (OVERRUN)
                            next_ns = now + core.period_ns
                    if out:
                        self._send(out, now)
                        out.clear()
                    self._flush_delayed(now)
            # wait for the next deadline: sleep (waking on input), then wait out the last stretch
            # in time.sleep(0) calls (with the 1 µs timer slack above each is a yield of ~20 µs,
            # not the 50-70 µs sleep it was). Not a pure spin: measured with both CLI pairs at
            # once on a busy machine, spinning used up the thread's 0.1 ms slice before the
            # tick, which was then preempted (2-3 pp fewer fresh ticks than yielding).
            until = next_ns
            if self._delayed and self._delayed[0][0] < until:
                until = self._delayed[0][0]
            remaining = until - perf()
            if self._stall_until:
                time.sleep(0.0005)
            elif remaining > self.spin_ns:
                self.link.wait((remaining - self.spin_ns) * 1e-9)
            elif remaining > 0:
                time.sleep(0)   # yield the GIL and the CPU while waiting

    def _enter_rt(self) -> None:
        """SCHED_FIFO for this thread if permitted (root, CAP_SYS_NICE or rtprio); else say why.
        The loop sleeps every period, so a FIFO firmware thread never hogs a CPU."""
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
            self.rt_active = True
        except (AttributeError, OSError) as exc:
            self.rt_error = f"SCHED_FIFO not available: {exc}"

    def _inject_garbage(self) -> None:
        n, self._garbage = self._garbage, 0
        self.link.send_garbage(self._rng, n)


def emulate(url: str = "pty", *, process: Optional[bool] = None,
            **options: Any) -> Union[Emulator, EmulatorProcess]:
    """Serve a simulated OMNI behind the firmware protocol on ``url`` (a context manager).

    ``url``: ``pty`` (a pseudo-terminal; connect to ``emu.url``,
    ``serial:/dev/pts/N``), ``tcp:HOST:PORT`` (port 0 picks one; connect to
    ``serial:socket://HOST:PORT``) or ``can:<interface>:<channel>?node=N``
    (``virtual`` buses exist only inside this process). ``process``: run the
    firmware in a child process (default for pty and tcp, so that it does not
    share the GIL with your servo loop) or in a thread (default for CAN).
    Options: ``model`` ("omni"/"touch"), ``seed``, ``rate_hz`` (default 1000),
    ``watchdog_ms`` (default 10), ``hand`` ("none" — nobody holds the stylus —,
    "still", "circle", "figure8"), ``spin_us``, ``rt`` (opt-in SCHED_FIFO for the
    firmware thread when permitted; never needed for correctness).
    """
    if not isinstance(url, str) or not url:
        raise URLError(f"emulator URL must be a non-empty string, got {url!r}")
    if process is None:
        process = not url.startswith("can:")
    if process:
        if url.startswith("can:virtual"):
            raise URLError("a python-can virtual bus exists only inside one process: "
                           "use process=False for can:virtual:…")
        return EmulatorProcess(url, **options)
    return Emulator(url, **options)
