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
"""
from __future__ import annotations

import collections
import json
import os
import random
import select
import socket
import subprocess
import sys
import threading
import time
from typing import Callable, Optional

from .. import protocol as P
from ..errors import TransportError, URLError
from ..model import OMNI, TOUCH, DeviceModel
from ..servo import CpuLatencyRequest, _set_timer_slack, fast_switching, request_short_slice
from .hand import HAND_NAMES as HANDS

__all__ = ["emulate", "Emulator", "EmulatorProcess", "FirmwareCore", "FAULT_KINDS", "HANDS", "serve_forever"]

FAULT_KINDS = ("drop", "corrupt", "garbage", "delay", "stall", "reboot", "unplug",
               "seq_jump", "hello", "fault")
#: the simulated user's hand (as mock://?hand=): HANDS; "none": the arm on a bench, nobody holding it
_MODELS = {"omni": OMNI, "touch": TOUCH}
_MAX_RATE_HZ = 10_000
_CATCH_UP_NS = 250_000_000  # late by more than this, the emulator skips ticks instead
_TIMER_SLACK_NS = 1000      # the firmware thread's sleeps end within 1 µs of their time (Linux: 50 µs)


def _thread_timer_slack(ns: int) -> Optional[int]:
    """Linux: set the calling thread's timer slack to ``ns`` and read it back (ns); None elsewhere."""
    if not _set_timer_slack(ns):
        return None
    import ctypes
    return int(ctypes.CDLL(None, use_errno=True).prctl(30, 0, 0, 0, 0))   # PR_GET_TIMERSLACK


class FirmwareCore:
    """The firmware logic around a SimulatedOmni, independent of the link.

    ``handle(msg, now_ns, out)`` processes one host message; ``tick(now_ns,
    out)`` advances the arm to ``now_ns`` and appends the STATE to send.
    Replies go into ``out`` (a list of messages).
    """

    def __init__(self, model: DeviceModel = OMNI, seed: int = 0, rate_hz: int = P.DEFAULT_RATE_HZ,
                 watchdog_us: int = P.DEFAULT_WATCHDOG_US, serial_number: int = 0x00C0FFEE,
                 substeps: int = 8, hand: str = "none", tremor: float = 0.02) -> None:
        from .omni import SimulatedOmni  # imported here: the protocol side must not need the sim
        if hand not in HANDS:
            raise URLError(f"unknown hand {hand!r}; choose one of {', '.join(HANDS)}")
        self.hand_name = hand
        self.tremor = float(tremor)
        self.model = model
        self.seed = seed
        self.serial_number = serial_number
        self.default_rate_hz = int(rate_hz)
        self.default_watchdog_us = int(watchdog_us)
        self._make_sim = lambda: SimulatedOmni(model, seed=seed, substeps=substeps)
        self.watchdog_trips = 0
        self.commands = 0
        self.enabled_commands = 0    # COMMANDs received with enable = 1 (applied or not)
        self.bad_commands = 0
        self.reboots = 0
        self.pending: list = []      # injected messages, sent before the next STATE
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
        return 1_000_000_000 // self.rate_hz

    def status_flags(self) -> int:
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
        code = P.MODEL_TOUCH if self.model.name.upper() == "TOUCH" else P.MODEL_OMNI
        return P.Hello(P.PROTOCOL_MAJOR, P.PROTOCOL_MINOR, code,
                       P.CAP_GIMBAL | P.CAP_BUTTONS | P.CAP_INKWELL | P.CAP_FAULT_INJECTION,
                       int(self.model.counts_per_rev), self.serial_number)

    def handle(self, msg, now_ns: int, out: list) -> None:
        t = type(msg)
        if t is P.Command:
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
        elif t is P.Config:
            if not 1 <= msg.rate_hz <= _MAX_RATE_HZ:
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
        elif t is P.GetInfo:
            out.append(self.hello())
        elif t is P.Heartbeat:
            out.append(P.Heartbeat(msg.counter, self.status_flags()))
        # HELLO, STATE, FAULT from a host are meaningless: ignored

    def tick(self, now_ns: int, out: list) -> P.State:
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
        return {"seq": self.seq, "rate_hz": self.rate_hz, "watchdog_us": self.watchdog_us,
                "motors_on": self.motors_on and not self.tripped, "tripped": self.tripped,
                "applied_torque": list(self.torque if self.motors_on and not self.tripped else (0.0,) * 3),
                "commands": self.commands, "enabled_commands": self.enabled_commands,
                "watchdog_trips": self.watchdog_trips,
                "reboots": self.reboots, "booting": self.booting, "fault_code": self.fault_code,
                "q": list(self.sim.q), "t": self.sim.t}


# -- links ----------------------------------------------------------------------
class _ByteLink:
    """A byte stream: a pty master or an accepted TCP connection."""

    def __init__(self, url: str) -> None:
        self.listener: Optional[socket.socket] = None
        self.conn: Optional[socket.socket] = None
        self.fd = -1
        self.slave_fd = -1
        self.down = False
        if url == "pty":
            import pty
            import tty
            self.fd, self.slave_fd = pty.openpty()
            tty.setraw(self.slave_fd)            # no echo, no line discipline
            os.set_blocking(self.fd, False)
            self.url = "serial:" + os.ttyname(self.slave_fd)
        elif url.startswith("tcp:"):
            host, _, port = url[4:].rpartition(":")
            try:
                port_n = int(port)
            except ValueError:
                raise URLError(f"emulator URL {url!r}: expected tcp:HOST:PORT") from None
            self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind((host or "127.0.0.1", port_n))
            self.listener.listen(1)
            self.listener.setblocking(False)
            h, p = self.listener.getsockname()[:2]
            self.url = f"serial:socket://{h}:{p}"
        else:  # pragma: no cover - dispatch guarantees the forms
            raise URLError(f"unknown emulator link {url!r}")

    def _accept(self) -> None:
        if self.listener is None or self.conn is not None or self.down:
            return
        try:
            conn, _ = self.listener.accept()
        except (BlockingIOError, OSError):
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.conn = conn

    def _rfd(self):
        if self.listener is not None:
            return self.conn
        return self.fd

    def wait(self, timeout: float) -> None:
        """Sleep up to ``timeout`` seconds, waking early when bytes arrive."""
        self._accept()
        fds = [] if self.down else [f for f in (self._rfd(), self.listener if self.conn is None else None)
                                    if f is not None and f != -1]
        if timeout <= 0:
            return
        if fds:
            try:
                select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                time.sleep(timeout)
        else:
            time.sleep(timeout)

    def recv(self) -> bytes:
        if self.down:
            return b""
        self._accept()
        try:
            if self.listener is not None:
                if self.conn is None:
                    return b""
                data = self.conn.recv(65536)
                if not data:           # the host closed the connection
                    self.conn.close()
                    self.conn = None
                return data
            return os.read(self.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            if self.conn is not None:
                self.conn.close()
                self.conn = None
            return b""

    def send(self, data: bytes) -> bool:
        if self.down or not data:
            return False
        try:
            if self.listener is not None:
                if self.conn is None:
                    return False
                self.conn.send(data)
            else:
                os.write(self.fd, data)
            return True
        except (BlockingIOError, InterruptedError):
            return False            # nobody reading: a UART drops the bytes
        except OSError:
            if self.conn is not None:
                self.conn.close()
                self.conn = None
            return False

    def unplug(self, down: bool) -> None:
        self.down = down
        if down and self.conn is not None:
            self.conn.close()
            self.conn = None

    def close(self) -> None:
        for s in (self.conn, self.listener):
            if s is not None:
                s.close()
        for fd in (self.fd, self.slave_fd):
            if fd != -1:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.conn = self.listener = None
        self.fd = self.slave_fd = -1


class _CanLink:
    """python-can bus of one node (any interface; ``virtual`` is in-process)."""

    def __init__(self, url: str) -> None:
        import can
        from ..transports.base import parse_url
        parsed = parse_url(url)
        iface, _, channel = parsed.path.partition(":")
        if not iface or not channel:
            raise URLError(f"emulator URL {url!r}: expected can:<interface>:<channel>?node=N")
        self.node = parsed.get("node", 1, int)
        self.bitrate = parsed.get("bitrate", None, int)
        kw = {"interface": iface, "channel": channel}
        if self.bitrate:
            kw["bitrate"] = self.bitrate
        if iface == "virtual":
            kw["receive_own_messages"] = False
        try:
            self.bus = can.Bus(**kw)
        except Exception as exc:  # noqa: BLE001 - python-can raises many types
            raise TransportError(f"cannot open CAN bus {iface}:{channel}: {exc}") from exc
        self._msg = can.Message
        self.decoder = P.CanDecoder(self.node)
        self.url = f"can:{iface}:{channel}?node={self.node}"
        self.down = False
        self._pending = collections.deque()

    def wait(self, timeout: float) -> None:
        if timeout <= 0:
            return
        if self.down:
            time.sleep(timeout)
            return
        m = self.bus.recv(timeout)
        if m is not None:
            self._pending.append(m)

    def recv_messages(self) -> list:
        out = []
        pend = self._pending
        while True:
            m = pend.popleft() if pend else self.bus.recv(0.0)
            if m is None:
                break
            if self.down:
                continue
            msg = self.decoder.feed(m.arbitration_id, bytes(m.data))
            # device-originated frames (another emulator on the bus) are not for us
            if msg is not None and self.decoder.last not in ("CONFIG_ACK", "HEARTBEAT"):
                out.append(msg)
        return out

    def send_message(self, msg, corrupt: bool = False) -> None:
        if self.down:
            return
        for arb, data in P.can_encode(msg, self.node, to_device=False):
            if corrupt:
                data = bytes(data[:-1]) if data else b"\x00"  # a wrong DLC: dropped by the receiver
            self.send_raw(arb, data)

    def send_raw(self, arb: int, data: bytes) -> None:
        try:
            self.bus.send(self._msg(arbitration_id=arb, data=data, is_extended_id=False))
        except Exception:  # noqa: BLE001 - a full bus drops the frame, like hardware
            pass

    def unplug(self, down: bool) -> None:
        self.down = down

    def close(self) -> None:
        self.bus.shutdown()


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
                model = _MODELS[model.lower()]
            except KeyError:
                raise URLError(f"unknown model {model!r}; known: {', '.join(_MODELS)}") from None
        if not 1 <= int(rate_hz) <= _MAX_RATE_HZ:
            raise URLError(f"emulator rate must be 1..{_MAX_RATE_HZ} Hz, got {rate_hz!r}")
        self.core = FirmwareCore(model, seed, int(rate_hz), int(round(watchdog_ms * 1000)),
                                 serial_number, hand=hand)
        if url == "pty" or url.startswith("tcp:"):
            self.link = _ByteLink(url)
            self.kind = "serial"
        elif url.startswith("can:"):
            self.link = _CanLink(url)
            self.kind = "can"
        else:
            raise URLError(f"emulator URL {url!r}: expected pty, tcp:HOST:PORT or "
                           f"can:<interface>:<channel>?node=N")
        self.url = self.link.url
        self.spin_ns = int(spin_us) * 1000
        self.rt = bool(rt)              # opt-in SCHED_FIFO for the firmware thread (benchmarks)
        self.rt_active = False
        self.rt_error: Optional[str] = None
        self.pm_qos_active = False      # rt also holds a PM QoS request (see servo.CpuLatencyRequest)
        self.timer_slack_ns: Optional[int] = None   # the firmware thread's, once it runs (Linux)
        self.short_slice = False        # the firmware thread got a short EEVDF slice (servo.request_short_slice)
        self.decoder = P.FrameDecoder()
        self._lock = threading.Lock()
        self._faults = {"drop": 0, "corrupt": 0, "delay_n": 0}
        self._delay_ns = 0
        self._delayed: collections.deque = collections.deque()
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
    def inject(self, kind: str, **params) -> None:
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

    def status(self) -> dict:
        """The firmware's state: applied torque (N·m), watchdog, counters, the arm's q (rad)."""
        with self._lock:
            s = self.core.status()
        s.update(url=self.url, frames_sent=self.frames_sent, frames_dropped=self.frames_dropped,
                 rt_active=self.rt_active, rt_error=self.rt_error, pm_qos=self.pm_qos_active,
                 timer_slack_ns=self.timer_slack_ns, short_slice=self.short_slice,
                 rx=self.decoder.counters() if self.kind == "serial" else self.link.decoder.counters())
        return s

    def set_hand(self, hand) -> None:
        """Put a simulated hand on the stylus (see sim/hand.py)."""
        with self._lock:
            self.core.sim.set_hand(hand)

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(2.0)
        self.link.close()
        self._switching.__exit__(None, None, None)

    def __enter__(self) -> "Emulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the firmware main loop ---------------------------------------------------
    def _send(self, msgs: list, now: int) -> None:
        link = self.link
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

    def _emit(self, m, corrupt: bool) -> None:
        if self.kind == "serial":
            frame = P.encode(m)
            if corrupt:
                b = bytearray(frame)
                i = len(b) // 2
                x = b[i] ^ 0x5A
                b[i] = x if x else 0x01     # never a delimiter: the frame stays one frame
                frame = bytes(b)
            if self.link.send(frame) and type(m) is P.State:
                self.frames_sent += 1
        else:
            self.link.send_message(m, corrupt)
            if type(m) is P.State:
                self.frames_sent += 1

    def _flush_delayed(self, now: int) -> None:
        d = self._delayed
        while d and d[0][0] <= now:
            _, m, corrupt = d.popleft()
            self._emit(m, corrupt)

    def _receive(self, now: int, out: list) -> None:
        core = self.core
        if self.kind == "serial":
            data = self.link.recv()
            while data:
                for msg in self.decoder.feed(data):
                    core.handle(msg, now, out)
                data = self.link.recv()
        else:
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

    def _loop(self, core, out: list, perf) -> None:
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
                        self.decoder.reset()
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
        rng = self._rng
        if self.kind == "serial":
            self.link.send(bytes(rng.randrange(1, 256) for _ in range(n)))
        else:
            for _ in range(max(1, n // 8)):
                self.link.send_raw((rng.randrange(0x80, 0x7FF) & ~0xF) | self.link.node,
                                   bytes(rng.randrange(256) for _ in range(rng.randrange(9))))


# -- the emulator in a child process -------------------------------------------------
class EmulatorProcess:
    """``python -m hapticbridge emulate URL --control`` as a child process.

    Same ``url``, ``inject``, ``status`` and ``close`` as :class:`Emulator`;
    commands travel as JSON lines over the child's stdin/stdout.
    """

    def __init__(self, url: str = "pty", *, model: str = "omni", seed: int = 0,
                 rate_hz: int = P.DEFAULT_RATE_HZ, watchdog_ms: float = P.DEFAULT_WATCHDOG_US / 1000,
                 spin_us: int = 100, rt: bool = False, hand: str = "none",
                 start_timeout: float = 20.0) -> None:
        cmd = [sys.executable, "-m", "hapticbridge", "emulate", url, "--control",
               "--model", str(model), "--seed", str(seed), "--rate", str(rate_hz),
               "--watchdog-ms", str(watchdog_ms), "--spin-us", str(spin_us),
               "--hand", str(hand)] + (["--rt"] if rt else [])
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1)
        self._lock = threading.Lock()
        first = self._readline(start_timeout)
        if not first or not (first.startswith("serial:") or first.startswith("can:")):
            err = ""
            try:
                self.proc.kill()
                err = self.proc.communicate(timeout=5)[1]
            except Exception:  # noqa: BLE001
                pass
            raise TransportError(f"the emulator did not start ({first!r}): {err.strip()[-800:]}")
        self.url = first.strip()

    def _readline(self, timeout: float) -> str:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            return ""
        return self.proc.stdout.readline()

    def _call(self, req: dict, timeout: float = 10.0) -> dict:
        with self._lock:
            if self.proc.poll() is not None:
                raise TransportError(f"the emulator process exited (code {self.proc.returncode})")
            self.proc.stdin.write(json.dumps(req) + "\n")
            self.proc.stdin.flush()
            line = self._readline(timeout)
        if not line:
            raise TransportError("the emulator process did not answer")
        reply = json.loads(line)
        if "error" in reply:
            raise ValueError(reply["error"])
        return reply

    def inject(self, kind: str, **params) -> None:
        """See :meth:`Emulator.inject`."""
        self._call({"inject": kind, **params})

    def status(self) -> dict:
        """See :meth:`Emulator.status`."""
        return self._call({"status": True})

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for f in (self.proc.stdout, self.proc.stderr):
            if f:
                f.close()

    def __enter__(self) -> "EmulatorProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def emulate(url: str = "pty", *, process: Optional[bool] = None, **options):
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


def serve_forever(url: str, *, control: bool = False, seconds: Optional[float] = None,
                  print_fn: Callable[[str], None] = print, **options) -> int:
    """The ``hapticbridge emulate`` command: print the URL first, then serve.

    With ``control``, JSON lines on stdin drive it (``{"inject": "drop", "n": 5}``,
    ``{"status": true}``); stdin closing ends it.
    """
    emu = Emulator(url, **options)
    try:
        print_fn(emu.url)
        sys.stdout.flush()
        deadline = None if seconds is None else time.monotonic() + seconds
        if control:
            for line in sys.stdin:
                line = line.strip()
                if not line:
                    continue
                try:
                    req = json.loads(line)
                    if "status" in req:
                        reply = emu.status()
                    else:
                        kind = req.pop("inject")
                        emu.inject(kind, **req)
                        reply = {"ok": True}
                except Exception as exc:  # noqa: BLE001 - report, keep serving
                    reply = {"error": f"{type(exc).__name__}: {exc}"}
                print_fn(json.dumps(reply))
                sys.stdout.flush()
                if deadline is not None and time.monotonic() > deadline:
                    break
        else:
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
    return 0
