"""``Device.serve``: the servo loop's ticks published on Zenoh, remote commands taken.

What a served device puts on the network (keys in net/ros2.py's rmw_zenoh form,
``<ns>`` the namespace without its leading slash):

- the CRTK topics measured_js, measured_cp, measured_cv, measured_cf, buttons
  (CDR, net/cdr.py) and operating_state (a JSON String: at each change, at least
  every 100 ms), each sample's attachment carrying sequence_number = the publisher's
  message count (the tick // n at decimation n: the tick itself at the default 1;
  operating_state its own count) and source_timestamp = the tick's wall clock (ns),
  the header stamp the same time;
- ``hapticbridge/<domain>/<ns>/state``: the tick's 320-byte ring record
  (recording.layout.SLOT_STRUCT, index = tick, host_t = wall clock), sequence_number = tick;
- queryables ``hapticbridge/<domain>/<ns>/info`` and ``.../stats`` (JSON);
- the rmw_zenoh liveliness tokens of one node and of each publisher and subscription.

It takes servo_cf, servo_cp, servo_jp, state_command (CRTK, CDR) and the native
``.../command`` JSON stream: the samples arrive in the publisher process, come here
unparsed over a socket pair (net/publisher.py's framing, no pickle from the process
that faces the network), and are decoded, validated and applied by this process's
command thread through the device's own command methods: effective at the start of
the next tick (the servo thread waits briefly for a command in flight, see
``_take_commands``), clamps and faults as for local commands. A bad or refused message
is counted in ``status()["command_errors"]`` (its text in ``last_command_error``),
never applied, never raised here.

The servo thread never calls Zenoh: a tap packs each tick into a shared-memory ring
(net/ring.py) and wakes nobody; the publisher process (net/publisher.py) owns the Zenoh
session and publishes every row (a row overwritten before it was read is counted in
``dropped``). The command thread runs the remote commander's watchdog: a servo_* stream
silent for more than ``command_timeout`` s is ramped to zero force over ``ramp`` s
(servo_cf: the force scaled; servo_cp / servo_jp: the gains scaled, through the same
command methods), then ``free()``; operating_state then says commander "silent".
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import select
import socket
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Mapping, Optional, Sequence

from ..errors import CommandError, HapticBridgeError
from .framing import decode
from .ring import SharedTickRing
from .session import NetError, NetOptions, build_config, is_loopback, parse_endpoint

__all__ = ["Server", "ServerProxy", "OUT_TOPICS", "IN_TOPICS", "NATIVE_OPS", "STATE_COMMANDS",
           "native_key", "serve_device"]

#: the CRTK topics published (net/ros2.TOPICS "out") and taken ("in")
OUT_TOPICS = ("measured_js", "measured_cp", "measured_cv", "measured_cf", "buttons", "operating_state")
IN_TOPICS = ("servo_cf", "servo_cp", "servo_jp", "state_command")
#: what ``decimation`` may name: the CRTK topics at the tick rate and the native state stream
DECIMATED = ("measured_js", "measured_cp", "measured_cv", "measured_cf", "buttons", "state")
#: the native command stream's operations (each the device's method of that name)
NATIVE_OPS = ("servo_cf", "servo_cp", "servo_jp", "servo_jf", "free", "hold", "clear_fault")
#: the streamed commands the watchdog keeps alive (or ramps down)
STREAMS = ("servo_cf", "servo_cp", "servo_jp", "servo_jf")
STATE_COMMANDS = ("free", "hold", "clear_fault")
#: operating_state is re-published at least this often (s) when nothing changes
STATE_PERIOD = 0.1
#: the command thread's longest wait (s) for a message when no remote stream is in force
IDLE = 0.5
#: ... while a remote stream is in force (the watchdog's granularity), and while it is ramped down
WATCH = 0.005
RAMP_STEP = 0.001
#: the longest the servo thread waits (s) for a remote command in flight to be applied
HANDOFF = 0.0002
#: ... a wait installed while commands come, removed after this long (s) without one
INPUT_IDLE = 1.0
#: close(): how long (s) the publisher may take to publish the rows still in the ring
#: (the rest is counted in ``dropped``)
DRAIN = 1.0
#: the longest text kept of a refused command or a message (a reply must stay far below a
#: socket datagram's limit, and a log line readable)
TEXT_MAX = 300
#: the longest queryable reply (bytes of JSON) sent to the publisher in one datagram
REPLY_MAX = 60000


def ros2dds_key(namespace: str, topic: str) -> str:
    """``<ns>/<topic>``: the key zenoh-bridge-ros2dds routes a DDS topic on (no domain, type or
    hash; its ros2_name_to_key_expr), used when serving with ``ros2dds=True``."""
    ns = namespace.strip("/")
    return f"{ns}/{topic}" if ns else topic


def native_key(domain: int, namespace: str, what: str) -> str:
    """``hapticbridge/<domain>/<ns>/<what>``: the bridge's own keys (outside the rmw key space);
    the root namespace ``/`` gives ``hapticbridge/<domain>/<what>`` (as session.command_keys)."""
    ns = namespace.strip("/")
    return f"hapticbridge/{domain}/{ns}/{what}" if ns else f"hapticbridge/{domain}/{what}"


def _finite(x: Any, name: str, *, minimum: float = 0.0, allow_none: bool = False) -> Optional[float]:
    if x is None and allow_none:
        return None
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x < minimum:
        raise CommandError(f"serve(): {name} must be a finite number >= {minimum:g}, got {x!r}")
    return float(x)


def _scaled(gain: Any, default: float, scale: float) -> Any:
    """A gain (a number, three, or None for ``default``) times ``scale``."""
    if gain is None:
        return default * scale
    if isinstance(gain, (list, tuple)):
        return [float(g) * scale for g in gain]
    return float(gain) * scale


class Server:
    """A device served on Zenoh (``dev.serve(...)``); see the module doc. ``close()``
    (idempotent, also a context manager's exit, and the device's own close) stops
    publishing, undeclares everything and frees a remote commander's force.

    ``endpoints``: the locators the session listens on (real ports: with a port 0
    endpoint the session's admin space, read-only, is switched on to tell it)."""

    def __init__(self, dev: Any, *, listen: Sequence[str] = (), connect: Sequence[str] = (),
                 namespace: str = "/omni", domain: Optional[int] = None,
                 zenoh_config: Optional[str] = None, tls_ca: Optional[str] = None,
                 tls_cert: Optional[str] = None, tls_key: Optional[str] = None,
                 rate: Optional[float] = None, decimation: Optional[Mapping[str, int]] = None,
                 command_timeout: Optional[float] = 0.05, ramp: float = 0.02,
                 node_name: str = "hapticbridge", commands: bool = True, insecure: bool = False,
                 command_subjects: Sequence[str] = (), ros2dds: bool = False,
                 ring_capacity: int = 4096, url: Optional[str] = None, start_timeout: float = 30.0) -> None:
        from . import cdr, ros2
        self._cdr, self._ros2 = cdr, ros2
        self.dev = dev
        servo_rate = float(getattr(dev, "rate_hz", 1000.0))
        # -- the options (CommandError / NetError before anything opens) --
        if isinstance(listen, str) or isinstance(connect, str):
            raise CommandError("serve(): listen and connect take a sequence of endpoints, "
                               "e.g. listen=('tcp/127.0.0.1:7447',)")
        every = {name: 1 for name in DECIMATED}
        if rate is not None:
            r = _finite(rate, "rate (Hz)", minimum=1e-9)
            assert r is not None
            if r <= 0.0:
                raise CommandError(f"serve(): rate must be > 0 Hz, got {rate!r}")
            n = max(1, int(round(servo_rate / r)))
            every = {name: n for name in DECIMATED}
        for name, n in dict(decimation or {}).items():
            if name not in every:
                raise CommandError(f"serve(): decimation names an unknown topic {name!r}; "
                                   f"it takes {', '.join(DECIMATED)}")
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise CommandError(f"serve(): decimation[{name!r}] must be an int >= 1 "
                                   f"(publish every n-th tick), got {n!r}")
            every[name] = n
        self.command_timeout = _finite(command_timeout, "command_timeout (s)", minimum=1e-4,
                                       allow_none=True)
        ramp_s = _finite(ramp, "ramp (s)")
        assert ramp_s is not None
        self.ramp = ramp_s
        if not isinstance(node_name, str) or not node_name or "/" in node_name:
            raise CommandError(f"serve(): node_name must be a plain ROS node name, got {node_name!r}")
        self.node_name = node_name
        self.commands_enabled = bool(commands)
        self.ros2dds = bool(ros2dds)
        if isinstance(command_subjects, str):
            raise CommandError("serve(): command_subjects takes a sequence of certificate common names")
        cfg = os.fspath(zenoh_config) if zenoh_config is not None else None
        options = NetOptions.from_env(listen=tuple(listen), connect=tuple(connect), namespace=namespace,
                                      domain=domain, tls_ca=tls_ca, tls_cert=tls_cert, tls_key=tls_key,
                                      config_file=cfg, insecure=bool(insecure),
                                      command_subjects=tuple(command_subjects))
        configured = _listen_endpoints(options)
        port0 = any(parse_endpoint(ep)[2] == 0 for ep in configured)
        if port0:      # the real port is only told by the session's admin space (read-only)
            off = [ep for ep in configured
                   if parse_endpoint(ep)[2] == 0 and not is_loopback(parse_endpoint(ep)[1])]
            if off:    # peers could read that admin space (the session's config, its links)
                raise NetError(f"serve(): a port-0 endpoint off this machine ({', '.join(off)}): give its "
                               f"port (a free port is told through Zenoh's admin space, which peers "
                               f"could then read; on loopback that is only local processes)")
            options = options.with_(extra=options.extra + (("adminspace/enabled", True),))
        self.options = options
        self.namespace = self.options.namespace
        self.domain = self.options.domain
        for other in list(getattr(dev, "_servers", None) or ()):
            if not other.closed and (other.domain, other.namespace) == (self.domain, self.namespace):
                raise CommandError(f"serve(): this device is already served as {self.namespace} in domain "
                                   f"{self.domain} ({', '.join(other.endpoints) or 'no listener'}); close that "
                                   f"server first, or serve under another namespace")
        self.every = every
        self.url = url if url is not None else _device_url(dev)
        # -- counters (status; the publishing ones are the publisher process's, in the ring) --
        self.commands = 0
        self.command_errors = 0
        self.last_command_error: Optional[str] = None
        self.io_error: Optional[str] = None
        self.commander = "none"      # "none" | "remote" | "silent"
        self.message: Optional[str] = None
        self._last_cmd = -math.inf   # monotonic time of the last accepted remote command
        self._stream: Optional[tuple] = None   # (op, args, kwargs) of the remote servo_* stream
        self._target: Any = None     # the controller's command our last remote or ramp command set
        self._ramp_start: Optional[float] = None
        self._stream_msg: Optional[bytes] = None   # the native stream's last new command (its n)
        self._native_live = False    # whether the stream in force is _stream_msg's
        self.repeats = 0             # native keepalive repeats that refreshed a live stream
        self.repeats_ignored = 0     # repeats of a stream that had ended (ramped, freed, overridden)
        self._io_dead: Optional[str] = None   # serving failed: no watchdog, commands refused
        self._cmd_lock = threading.RLock()
        self._closed = False
        self._close_lock = threading.Lock()
        self._thread: Optional[threading.Thread] = None
        self._stop = False
        self._handlers: dict[str, Callable[[bytes], None]] = {
            "servo_cf": self._on_servo_cf, "servo_cp": self._on_servo_cp, "servo_jp": self._on_servo_jp,
            "state_command": self._on_state_command, "command": self._on_native}
        self._tap: Optional[Callable] = None
        self._input: Optional[Callable[[], None]] = None
        self._input_on = False                    # whether the servo thread runs it (_handoff)
        self._input_lock = threading.Lock()
        self._last_counted = -math.inf            # monotonic time of the last counted command
        self.input_idle = INPUT_IDLE              # s without a command before it is removed
        self._applied = 0                         # the newest counted command handled (its number)
        self.handoff = HANDOFF                    # s, the servo thread's longest wait for one
        self.handoff_waits = 0                    # ticks that waited for a command in flight
        self.handoff_timeouts = 0                 # ... and went on without it
        self._applied_bell = threading.Lock()     # released when one is: the servo thread waits on it
        self._applied_bell.acquire()
        # -- the publisher process: the session and its declarations --
        build_config(self.options)     # NetError now (TLS files, exposure), before a process starts
        self.ring = SharedTickRing(ring_capacity)
        self._sock: Optional[socket.socket] = None
        self._proc: Optional[subprocess.Popen] = None
        self._final: Optional[dict] = None      # the publisher's counters at close
        self.endpoints: tuple[str, ...] = ()
        #: the Zenoh session id of the publisher process (its liveliness tokens carry it)
        self.zid: Optional[str] = None
        try:
            self._sock = self._spawn(port0, configured)
            self.endpoints = self._await_ready(start_timeout)
            self._thread = threading.Thread(target=self._run, name="hapticbridge-serve-commands", daemon=True)
            self._thread.start()
            self._tap = self.ring.make_tap(orientation=False)     # the quaternion: the publisher's
            dev.add_tap(self._tap)
            if self.commands_enabled and hasattr(dev, "add_input"):
                self._input = self._take_commands()     # installed while commands come (_handoff)
        except BaseException:
            self._teardown()
            raise

    def _spawn(self, port0: bool, configured: tuple[str, ...]) -> socket.socket:
        """Start the publisher process (net/publisher.py), its configuration on its stdin;
        our end of the socket pair to it."""
        from ..control import MODE_CODES
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            st = self.dev.state()
            cfg = {"fd": theirs.fileno(), "ring": self.ring.name, "capacity": self.ring.capacity,
                   "options": self.options, "port0": port0, "configured": configured, "every": self.every,
                   "namespace": self.namespace, "domain": self.domain, "node_name": self.node_name,
                   "ros2dds": self.ros2dds, "commands": self.commands_enabled, "model": self.dev.model,
                   "period": float(getattr(self.dev, "period", 0.001)),
                   "initial": (float(st.t), int(st.tick), 1 if st.fault else 0, MODE_CODES.get(st.mode, 0)),
                   "fault_text": st.fault}
            env = dict(os.environ)       # this very package, installed or not
            pkg_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
            env["PYTHONPATH"] = os.pathsep.join(x for x in (pkg_root, env.get("PYTHONPATH", "")) if x)
            # a fresh interpreter (not fork: the servo thread runs; not multiprocessing's spawn:
            # it would re-run the user's __main__ script), as the recorder's writer
            proc = subprocess.Popen([sys.executable, "-m", "hapticbridge.net.publisher"],
                                    stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, close_fds=True,
                                    pass_fds=(theirs.fileno(),), env=env)
            self._proc = proc
            assert proc.stdin is not None
            try:
                proc.stdin.write(pickle.dumps(cfg, protocol=pickle.HIGHEST_PROTOCOL))
            except OSError:
                pass      # it died at once: _await_ready tells its exit code
            finally:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        return ours

    def _await_ready(self, timeout: float) -> tuple[str, ...]:
        """The publisher's listening endpoints once its session is open and declared; NetError
        with its reason when it failed (a port taken, a bad config…) or did not start in time."""
        assert self._sock is not None and self._proc is not None
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise NetError(f"serve(): the publisher process did not open its zenoh session within "
                               f"{timeout:g} s")
            ready, _, _ = select.select([self._sock], [], [], min(left, 0.5))
            if not ready:
                if self._proc.poll() is not None:
                    raise NetError(f"serve(): the publisher process exited with code {self._proc.returncode} "
                                   f"before its session was open")
                continue
            data = self._sock.recv(1 << 17)
            if not data:
                code = self._proc.wait(5.0)
                raise NetError(f"serve(): the publisher process exited with code {code} before its "
                               f"session was open")
            msg = decode(data)
            if msg[0] == "ready":
                self.zid = msg[2]
                return tuple(msg[1])
            if msg[0] == "error":
                kind, text = msg[1], msg[2]
                raise NetError(text if kind == "NetError" else f"serve(): the publisher process failed: "
                               f"{kind}: {text}")

    # -- commands (the command thread) ----------------------------------------------------------
    def _refused(self, what: str, exc: BaseException) -> None:
        with self._cmd_lock:
            self.command_errors += 1
            self.last_command_error = _short(f"{what}: {type(exc).__name__}: {exc}")

    def _dev_lock(self) -> Any:
        """The device's command lock (held while a command is set, local or ours), so that
        checking the active command and setting ours is one step; a no-op without one."""
        lock = getattr(self.dev, "_command_lock", None)
        return lock if lock is not None else contextlib.nullcontext()

    def _apply(self, op: str, args: tuple = (), kwargs: Optional[dict] = None,
               msg: Optional[bytes] = None) -> None:
        """Apply one remote command through the device's own method (raises when refused).
        ``msg``: a native command's payload; the same payload again (the sender's keepalive:
        the same ``n``) is a repeat, never applied: it only keeps its stream alive while that
        stream is live and still the device's active command; after the stream ended (ramped
        down, freed, commanded locally) a repeat is ignored (counted in ``repeats_ignored``)."""
        kwargs = kwargs or {}
        with self._cmd_lock:
            if self._closed:
                return
            if self._io_dead is not None:
                raise CommandError(f"refused: serving failed ({self._io_dead}): no watchdog would "
                                   f"end a remote command; close and serve again")
            if msg is not None and msg == self._stream_msg:
                with self._dev_lock():
                    live = (self._native_live and self._stream is not None and self._ramp_start is None
                            and self._ours())
                if live:
                    self._last_cmd = time.monotonic()
                    self.repeats += 1
                else:
                    self.repeats_ignored += 1
                return
            with self._dev_lock():     # no local command between ours and reading it back
                getattr(self.dev, op)(*args, **kwargs)
                self._target = self._command()
            self.commands += 1
            self._last_cmd = time.monotonic()
            self._stream = (op, args, kwargs) if op in STREAMS else None
            if msg is not None and op in STREAMS:
                self._stream_msg = msg
            # the stream in force is that native message's (a CRTK one is not kept alive by it)
            self._native_live = msg is not None and op in STREAMS
            self._ramp_start = None
            # a stream is the remote's until it ends; free / hold / clear_fault leave no stream
            # for the watchdog to keep (a remote hold holds on with no keepalive): "none"
            self.commander = "remote" if op in STREAMS else "none"
            self.message = None if op in STREAMS or op == "free" else _short(f"remote {op}")

    def _frame(self, frame_id: str, what: str) -> None:
        base = self._ros2.BASE_FRAME
        if frame_id not in ("", base):
            raise CommandError(f"{what}: frame_id {frame_id!r} is not the bridge's base frame {base!r} "
                               f"(no transform here: command in {base!r})")

    def _on_servo_cf(self, payload: bytes) -> None:
        _, frame, force, _torque = self._cdr.decode_wrench_stamped(payload)
        self._frame(frame, "servo_cf")
        self._apply("servo_cf", ([float(f) for f in force],))

    def _on_servo_cp(self, payload: bytes) -> None:
        _, frame, p, _quat = self._cdr.decode_pose_stamped(payload)
        self._frame(frame, "servo_cp")
        self._apply("servo_cp", ([float(x) for x in p],))

    def _on_servo_jp(self, payload: bytes) -> None:
        _, _frame, got_names, got_position, _vel, _eff = self._cdr.decode_joint_state(payload)
        joints = self._ros2.JOINT_NAMES
        names = list(got_names)
        position = [float(x) for x in got_position]
        if names:
            if sorted(names) != sorted(joints) or len(names) != len(position):
                raise CommandError(f"servo_jp: joint names {names} are not {list(joints)}")
            position = [position[names.index(j)] for j in joints]
        if len(position) != len(joints):
            raise CommandError(f"servo_jp: {len(position)} joint positions, the device has {len(joints)}")
        self._apply("servo_jp", (position,))

    def _on_state_command(self, payload: bytes) -> None:
        text = self._cdr.decode_string(payload).strip()
        if text not in STATE_COMMANDS:
            raise CommandError(f"state_command: {text[:40]!r} is not one of {', '.join(STATE_COMMANDS)}")
        self._apply(text)

    def _on_native(self, payload: bytes) -> None:
        raw = payload
        if len(raw) > 65536:
            raise CommandError(f"command: {len(raw)} bytes is too long for a command")
        try:
            msg = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise CommandError(f"command: not JSON ({exc})") from None
        if not isinstance(msg, dict):
            raise CommandError("command: the payload must be a JSON object {op, args, kwargs, n}")
        op = msg.get("op")
        args = msg.get("args", [])
        kwargs = msg.get("kwargs", {})
        if op not in NATIVE_OPS:
            raise CommandError(f"command: op {op!r} is not one of {', '.join(NATIVE_OPS)}")
        if not isinstance(args, list) or not isinstance(kwargs, dict):
            raise CommandError("command: args must be a list and kwargs an object")
        n = msg.get("n")
        if n is not None and (isinstance(n, bool) or not isinstance(n, int)):
            raise CommandError(f"command: n must be an int (the sender's counter), got {n!r}")
        self._apply(op, tuple(args), {str(k): v for k, v in kwargs.items()},
                    raw if n is not None else None)

    # -- the watchdog (the command thread) --------------------------------------------------------
    def _command(self) -> Any:
        """The device controller's active command (a target object, through the facade's
        ``_active_command``; None when the device does not tell)."""
        active = getattr(self.dev, "_active_command", None)
        return active() if active is not None else None

    def _ours(self) -> bool:
        """Whether the active command is still the one the remote stream (or its ramp) set:
        a local command since then (or a fault's free) takes the device from the watchdog."""
        return self._target is None or self._command() is self._target

    def _watchdog(self, now: float) -> None:
        timeout = self.command_timeout
        if timeout is None or self._stream is None:
            return
        try:
            self._watchdog_step(now, timeout)
        except Exception as exc:  # noqa: BLE001 - the watchdog itself failed: end the stream
            with self._cmd_lock:
                self._stream = None
                self._ramp_start = None
                self.last_command_error = f"watchdog: {type(exc).__name__}: {exc}"
            try:
                self.dev.free()
            except Exception:  # noqa: BLE001
                pass

    def _watchdog_step(self, now: float, timeout: float) -> None:
        with self._cmd_lock, self._dev_lock():    # compare-and-set: a local command stays
            stream = self._stream
            if stream is None or now - self._last_cmd <= timeout or self._closed:
                return
            if not self._ours():          # commanded locally meanwhile: not ours to ramp down
                self._stream = None
                self._ramp_start = None
                self.commander = "none"
                self.message = "remote commander silent; the device was commanded locally since"
                return
            if self._ramp_start is None:
                self._ramp_start = now
                self.commander = "silent"
                self.message = (f"remote commander silent for more than {timeout * 1000:g} ms: "
                                f"force ramped to zero over {self.ramp * 1000:g} ms, then free")
            frac = 1.0 - (now - self._ramp_start) / self.ramp if self.ramp > 0 else 0.0
            try:
                if frac <= 0.0:
                    self._stream = None
                    self._ramp_start = None
                    self.dev.free()
                else:
                    self._ramped(stream, frac)
                    self._target = self._command()
            except Exception as exc:  # noqa: BLE001 - faulted / closed: the output is zero anyway
                self._stream = None
                self._ramp_start = None
                try:
                    self.dev.free()
                except Exception:  # noqa: BLE001
                    pass
                self.last_command_error = f"watchdog: {type(exc).__name__}: {exc}"

    def _ramped(self, stream: tuple, frac: float) -> None:
        """The stream's last command with its force (cf, jf) or gains (cp, jp) scaled by ``frac``."""
        op, args, kwargs = stream
        dev = self.dev
        if op in ("servo_cf", "servo_jf"):
            getattr(dev, op)([float(x) * frac for x in args[0]])
            return
        gains = getattr(dev, "_default_gains", None)
        default = gains() if gains is not None else {}
        kw = dict(kwargs)
        names: tuple[str, ...]
        scaled: tuple[str, ...]
        if op == "servo_cp":
            names = ("stiffness", "damping", "clamp")
            for i, a in enumerate(args[1:4]):
                kw.setdefault(names[i], a)
            scaled = ("stiffness", "damping", "joint_stiffness", "joint_damping")
        else:
            names = ("kp", "kd")
            for i, a in enumerate(args[1:3]):
                kw.setdefault(names[i], a)
            scaled = ("kp", "kd")
        for name in scaled:
            kw[name] = _scaled(kw.get(name), float(default.get(name, 0.0)), frac)
        getattr(dev, op)(args[0], **kw)

    def _take_commands(self) -> Callable[[], None]:
        """The servo thread's input (Device.add_input): a command the publisher sent and this
        process's command thread has not applied yet is waited for, up to HANDOFF s, so that
        the tick about to run applies it. The wait releases the GIL, which is what the command
        thread needs: without it, a command arriving while the servo thread holds the GIL
        (its spin before the deadline, the tick, a simulator's physics) waits for the tick
        after. A count waited for once is not waited for again (a command that never comes)."""
        sent = self.ring.sent_reader()
        acquire = self._applied_bell.acquire
        clock = time.perf_counter
        server = self
        waited = [0]

        def take_commands() -> None:
            n = sent()
            if n == waited[0] or n <= server._applied:
                return
            waited[0] = n
            server.handoff_waits += 1
            end = clock() + server.handoff
            while server._applied < n:
                left = end - clock()
                if left <= 0.0:
                    server.handoff_timeouts += 1
                    return
                acquire(True, left)
        return take_commands

    def _handoff(self, on: bool) -> None:
        """Install (a command came) or remove (none for ``input_idle`` s) the servo thread's
        wait for commands in flight: a served device nobody commands pays nothing for it each
        tick; the first command of a stream may take effect a tick later than the next ones."""
        with self._input_lock:      # close() removes it under the same lock, for good
            if self._input is None or on == self._input_on or (on and (self._closed or self._stop)):
                return
            try:
                if on:
                    self.dev.add_input(self._input)
                else:
                    self.dev.remove_input(self._input)
            except HapticBridgeError:       # the device closed meanwhile: nothing to wait in
                return
            self._input_on = on

    # -- the serving process's thread: commands, queries, the watchdog ---------------------------
    def _send(self, *msg: Any) -> bool:
        """One message to the publisher, never blocking (the command thread runs the watchdog:
        a publisher that stopped reading must not hold it up). False when it could not go."""
        sock = self._sock
        if sock is None:
            return False
        try:
            sock.send(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL), socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return False
        return True

    def _run(self) -> None:
        """The publisher's messages (commands, queries), the watchdog, and the commander's state
        told back to the publisher (for operating_state), until close or the publisher's end."""
        sock = self._sock
        assert sock is not None
        told: tuple = ("none", None)
        recv, monotonic = sock.recv, time.monotonic
        try:
            while not self._stop:
                # a live remote stream needs the watchdog; otherwise block (nothing to do per tick)
                wait = IDLE if self._stream is None else (RAMP_STEP if self._ramp_start is not None else WATCH)
                ready, _, _ = select.select([sock], [], [], wait)
                if ready:
                    data = recv(1 << 17)
                    if not data:
                        break
                    try:
                        msg = decode(data)
                    except ValueError as exc:      # never expected of our publisher: counted
                        self._refused("message", exc)
                        continue
                    self._handle(msg)
                self._watchdog(monotonic())
                if self._input_on and monotonic() - self._last_counted > self.input_idle:
                    self._handoff(False)
                state = (self.commander, self.message)
                if state != told and not self._stop and self._send("state", *state):
                    told = state
        except BaseException as exc:  # noqa: BLE001 - kept for status(); the device freed
            if not self._stop:
                self._io_died(exc)
                # nobody reads the publisher's commands now: end it (its subscribers see the
                # server leave) rather than let it fill the socket and stall its publishing
                with contextlib.suppress(OSError):
                    if self._proc is not None:
                        self._proc.terminate()
            return
        if not self._stop:     # the publisher process ended by itself (killed, crashed)
            proc = self._proc
            code: Any = None
            try:
                code = proc.wait(2.0) if proc is not None else None
            except subprocess.TimeoutExpired:      # its socket closed, the process lingers: end it
                code = "none yet (terminated)"
                with contextlib.suppress(OSError):
                    if proc is not None:
                        proc.terminate()
            finally:
                why = None
                with contextlib.suppress(Exception):
                    why = self.ring.counters().get("io_error")
                self._io_died(NetError(f"the publisher process exited with code {code}"
                                       + (f" ({why})" if why else "")))

    def _handle(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "cmd":
            _, what, key, got_key, payload, seq = msg
            if seq:
                self._last_counted = time.monotonic()
                if not self._input_on:
                    self._handoff(True)
            try:
                # exactly the key: a wildcard put that overlaps it (hapticbridge/**) reaches the
                # subscriber, and command_subjects' access control does not cover it
                if got_key != key:
                    raise NetError(f"published on {got_key!r}, not the command key {key!r}")
                self._handlers[what](payload)
            except Exception as exc:  # noqa: BLE001 - a bad message is counted, never raised
                self._refused(what, exc)
            finally:
                if seq:      # the servo thread may be waiting for it (_take_commands); by its
                    # number, not a count: a message lost on the way never leaves the two apart
                    self._applied = max(self._applied, seq)
                    bell = self._applied_bell
                    if bell.locked():
                        with contextlib.suppress(RuntimeError):
                            bell.release()
        elif kind == "query":
            _, qid, what = msg
            try:
                if what == "info":
                    text = json.dumps(self.info_dict(), default=str)
                else:
                    s = dict(self.dev.stats())
                    s["serve"] = self.status()
                    text = json.dumps(s, default=str)
                if len(text) > REPLY_MAX:
                    raise ValueError(f"the {what} reply is {len(text)} bytes, more than {REPLY_MAX}")
                self._send("reply", qid, True, text)
            except Exception as exc:  # noqa: BLE001
                self._send("reply", qid, False, f"{type(exc).__name__}: {exc}")
        elif kind == "fault?":
            try:
                fault = self.dev.fault
            except Exception:  # noqa: BLE001 - closing
                fault = None
            self._send("fault", fault)

    def _io_died(self, exc: BaseException) -> None:
        """The publisher process's end (killed, crashed) or the command thread's: no network or
        no watchdog any more, so a remote command in force ends (``free()``) and later ones are
        refused (counted, ``last_command_error`` says why)."""
        self.io_error = _short(f"{type(exc).__name__}: {exc}")
        self._handoff(False)         # no command comes any more: nothing to wait for
        with self._cmd_lock, self._dev_lock():
            self._io_dead = self.io_error
            stream, self._stream = self._stream, None
            self._ramp_start = None
            remote = stream is not None or self.commander == "remote"
            if remote and self._ours():
                try:
                    self.dev.free()
                except Exception:  # noqa: BLE001
                    pass
            if self.commander != "none":
                self.commander = "none"
                self.message = f"serving failed ({self.io_error}): remote commands refused, device freed"

    # -- the info queryable ------------------------------------------------------------------
    def info_dict(self) -> dict:
        """The ``info`` queryable's reply (see net_contract: device identity, model, limits…)."""
        from .. import __version__
        dev = self.dev
        info = dev.info()
        lim = dev.limits
        return {"info": info.as_dict(), "model": dev.model.name,
                "limits": {"max_force": lim.max_force, "max_stiffness": lim.max_stiffness,
                           "max_damping": lim.max_damping},
                "period": float(getattr(dev, "period", 0.001)), "clock": str(dev.clock),
                "url": self.url, "command_timeout": self.command_timeout,
                "decimation": dict(self.every), "version": __version__}

    # -- status and life cycle ----------------------------------------------------------------
    def _counters(self) -> dict:
        if self._final is not None:
            return self._final
        try:
            return self.ring.counters()
        except (ValueError, TypeError):      # closed meanwhile
            return self._final or {}

    def status(self) -> dict:
        """Counters for display (any thread): samples published, ring rows dropped (both the
        publisher process's), remote commands applied and refused, the commander ("none",
        "remote", "silent"), the age of the last remote command (s, None before one), the
        publisher's error, its CPU time (s) and pid, the endpoints."""
        age = time.monotonic() - self._last_cmd
        c = self._counters()
        return {"published": c.get("published", 0), "rows": c.get("rows", 0), "dropped": c.get("dropped", 0),
                "commands": self.commands, "repeats": self.repeats, "repeats_ignored": self.repeats_ignored,
                "command_errors": self.command_errors, "last_command_error": self.last_command_error,
                "commander": self.commander, "message": self.message,
                "last_command_age": age if math.isfinite(age) else None,
                "publish_errors": c.get("publish_errors", 0), "last_publish_error": c.get("last_publish_error"),
                "io_error": self.io_error or c.get("io_error"), "io_cpu_s": c.get("cpu_s", 0.0),
                "publisher_pid": self._proc.pid if self._proc is not None else None,
                "handoff": self._input_on, "handoff_waits": self.handoff_waits,
                "handoff_timeouts": self.handoff_timeouts,
                "endpoints": list(self.endpoints), "closed": self._closed}

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop publishing (the rows still in the ring are published first, for up to a
        second), undeclare everything, end the publisher process; a remote commander's stream
        still active is ended with ``free()``. Idempotent."""
        with self._close_lock:
            if self._closed:
                return
            with self._cmd_lock:
                self._closed = True
                stream = self._stream if self._ours() else None
                self._stream = None
            if stream is not None:
                try:
                    self.dev.free()
                except Exception:  # noqa: BLE001 - the device may be closing
                    pass
            self._teardown()

    def _teardown(self) -> None:
        self._closed = True
        with self._input_lock:
            if self._input is not None:
                with contextlib.suppress(Exception):
                    self.dev.remove_input(self._input)
                self._input_on = False
        if self._tap is not None:
            try:
                self.dev.remove_tap(self._tap)
            except Exception:  # noqa: BLE001
                pass
            _tick_over(self.dev)     # a tick in flight has finished with the ring, closed below
        self._stop = True
        proc = self._proc
        try:       # a publisher that never said ready reads nothing: end it at once
            stopped = self.zid is not None and self._send("stop")
        except OSError:          # it is gone already
            stopped = True
        if proc is not None and not stopped:     # it reads nothing: no drain to wait for
            with contextlib.suppress(OSError):
                proc.terminate()
        if proc is not None:
            try:
                proc.wait(DRAIN + 5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if self._thread is not None:
            self._thread.join(2.0)
        with contextlib.suppress(Exception):
            self._final = dict(self.ring.counters())
        if self._sock is not None:
            self._sock.close()
        self.ring.close()
        detach = getattr(self.dev, "_servers", None)
        if isinstance(detach, list) and self in detach:
            detach.remove(self)

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else ", ".join(self.endpoints) or "no listener"
        return f"<Server {self.namespace} domain={self.domain} {state}>"


def _short(text: str) -> str:
    return text if len(text) <= TEXT_MAX else text[:TEXT_MAX - 1] + "…"


def _tick_over(dev: Any, timeout: float = 0.1) -> None:
    """Return once the servo loop of ``dev`` (running) has begun a tick after this call, so that
    a tap or input removed just before is not running any more (at most ``timeout`` s)."""
    loop = getattr(dev, "loop", None)
    try:
        if loop is None or not loop.running:
            return
        n = loop.ticks
    except Exception:  # noqa: BLE001 - a device closing
        return
    end = time.monotonic() + timeout
    while loop.ticks <= n + 1 and time.monotonic() < end:
        time.sleep(0.0005)


def _listen_endpoints(options: NetOptions) -> tuple[str, ...]:
    """The endpoints a session of ``options`` listens on: the options' own, else the config file's."""
    if options.listen or not options.config_file:
        return tuple(options.listen)
    eps = json.loads(build_config(options).get_json("listen/endpoints"))
    if isinstance(eps, dict):      # the per-mode form {"peer": [...], "router": [...]}
        eps = eps.get(options.mode, [])
    return tuple(str(e) for e in eps or ())


def _device_url(dev: Any) -> str:
    try:
        return str(dev.transport.url.text)
    except AttributeError:
        return str(getattr(dev, "url", ""))



def serve_device(dev: Any, **options: Any) -> Server:
    """``Device.serve``: a Server of ``dev`` (a thread-mode Device), closed with it."""
    server = Server(dev, **options)
    servers = getattr(dev, "_servers", None)
    if isinstance(servers, list):
        servers.append(server)
    return server


class ServerProxy:
    """``ProcessDevice.serve``: the Server runs in the servo process; this handle asks it
    (``status()``, ``close()``) over the device's request pipe. Closed with the device."""

    def __init__(self, call: Callable[..., Any], key: int, endpoints: Sequence[str],
                 is_closed: Callable[[], bool]) -> None:
        self._call, self._key = call, key
        self.endpoints: tuple[str, ...] = tuple(endpoints)
        self._is_closed = is_closed
        self._closed = False
        self._final: dict = {}

    @property
    def closed(self) -> bool:
        return self._closed or self._is_closed()

    def status(self) -> dict:
        if self.closed:
            return dict(self._final, closed=True)
        return dict(self._call("serve_status", self._key))

    def close(self) -> None:
        if self.closed:
            self._closed = True
            return
        self._closed = True
        try:
            self._final = dict(self._call("serve_stop", self._key))
        except HapticBridgeError:   # the device closed meanwhile: its servers with it
            pass

    def __enter__(self) -> "ServerProxy":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Server (servo process) {', '.join(self.endpoints) or 'no listener'}>"
