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
``.../command`` JSON stream, decoded and validated in Zenoh's callback and applied
through the device's own command methods: effective at the start of the next tick,
clamps and faults as for local commands. A bad or refused message is counted in
``status()["command_errors"]`` (its text in ``last_command_error``), never applied,
never raised here.

The servo thread never calls Zenoh: a tap packs each tick into a preallocated ring
(net/ring.py) and wakes the I/O thread after the tick; the I/O thread publishes every
row since its last wake (a row overwritten before it was read is counted in
``dropped``) and runs the remote commander's watchdog: a servo_* stream silent for
more than ``command_timeout`` s is ramped to zero force over ``ramp`` s (servo_cf:
the force scaled; servo_cp / servo_jp: the gains scaled, through the same command
methods), then ``free()``; operating_state then says commander "silent".
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import threading
import time
from typing import Any, Callable, Mapping, Optional, Sequence

from ..errors import CommandError, HapticBridgeError
from .ring import ROW, TickRing
from .session import NetError, NetOptions, build_config, is_loopback, open_session, parse_endpoint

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
#: the I/O thread's longest sleep (s) when no tick wakes it (device stopped, lock-step idle)
IDLE = 0.005
#: close(): how long (s) the I/O thread may take to publish the rows still in the ring
#: (the rest is counted in ``dropped``)
DRAIN = 1.0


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


class _Topic:
    """One CRTK topic published: its key, zenoh publishers (the rmw_zenoh key's, and the
    zenoh-bridge-ros2dds key's when asked), gid, decimation; ``put(payload, attachment)``;
    ``att(seq, ns)``: its attachment (net/ros2.attachment_encoder: the gid packed once)."""

    __slots__ = ("name", "key", "pubs", "gid", "every", "token_key", "put", "att")

    def __init__(self, name: str, key: str, pubs: tuple, gid: bytes, every: int, token_key: str) -> None:
        from .ros2 import attachment_encoder
        self.name, self.key, self.pubs, self.gid, self.every, self.token_key = name, key, pubs, gid, every, token_key
        self.att = attachment_encoder(gid)
        if len(pubs) == 1:
            self.put = pubs[0].put
        else:
            puts = tuple(p.put for p in pubs)

            def put(payload: bytes, attachment: bytes) -> None:
                for fn in puts:
                    fn(payload, attachment=attachment)
            self.put = put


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
                 ring_capacity: int = 4096, url: Optional[str] = None) -> None:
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
        # -- counters (status) --
        self.published = 0
        self.rows = 0                # ticks (ring rows) published
        self.dropped = 0             # ticks never published (overwritten in the ring, or left at close)
        self.commands = 0
        self.command_errors = 0
        self.last_command_error: Optional[str] = None
        self.io_error: Optional[str] = None
        self.io_cpu_s = 0.0          # CPU time of the I/O thread so far (s)
        self.publish_errors = 0      # rows whose publishing raised (the I/O thread went on)
        self.last_publish_error: Optional[str] = None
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
        self._io_dead: Optional[str] = None   # the I/O thread's death: no watchdog, commands refused
        self._cmd_lock = threading.RLock()
        self._closed = False
        self._close_lock = threading.Lock()
        self._tokens: list = []
        self._subs: list = []
        self._queryables: list = []
        self._topics: dict[str, _Topic] = {}
        self._state_pub: Any = None
        self._state_gid = b""
        self._thread: Optional[threading.Thread] = None
        self._stop = False
        self._tap: Optional[Callable] = None
        self.ring = TickRing(ring_capacity)
        # -- the session and its declarations --
        self.session = open_session(self.options)
        try:
            self._declare()
            self.endpoints: tuple[str, ...] = self._resolve_endpoints(port0, configured)
            self._thread = threading.Thread(target=self._run, name="hapticbridge-serve-io", daemon=True)
            self._thread.start()
            self._tap = self.ring.make_tap(orientation=False)     # the quaternion: _run's
            dev.add_tap(self._tap)
        except BaseException:
            self._teardown()
            raise

    # -- declarations ---------------------------------------------------------------
    def _declare(self) -> None:
        import zenoh
        ros2, s = self._ros2, self.session
        dom, ns, node = self.domain, self.namespace, self.node_name
        zid = str(s.zid())
        qos = ros2.qos_string()
        liv = s.liveliness()
        self._tokens.append(liv.declare_token(ros2.node_token(dom, zid, 0, ns, node)))
        eid = 0
        for name in OUT_TOPICS:
            ros_type = ros2.TOPICS[name][0]
            tname = ros2.topic_name(ns, name)
            key = ros2.topic_key(dom, tname, ros_type)
            eid += 1
            tok = ros2.entity_token(dom, zid, 0, eid, "MP", ns, node, tname, ros_type, qos)
            cdr_enc = zenoh.Encoding("application/cdr")
            pubs: tuple = (s.declare_publisher(key, encoding=cdr_enc),)
            if self.ros2dds:
                pubs += (s.declare_publisher(ros2dds_key(ns, name), encoding=cdr_enc),)
            gid = hashlib.sha256(tok.encode()).digest()[:16]
            self._topics[name] = _Topic(name, key, pubs, gid, self.every.get(name, 1), tok)
            self._tokens.append(liv.declare_token(tok))
        skey = native_key(dom, ns, "state")
        self._state_pub = s.declare_publisher(skey)
        self._state_gid = hashlib.sha256(f"{zid}/{skey}".encode()).digest()[:16]
        if self.commands_enabled:
            handlers = {"servo_cf": self._on_servo_cf, "servo_cp": self._on_servo_cp,
                        "servo_jp": self._on_servo_jp, "state_command": self._on_state_command}
            for name in IN_TOPICS:
                ros_type = ros2.TOPICS[name][0]
                tname = ros2.topic_name(ns, name)
                key = ros2.topic_key(dom, tname, ros_type)
                eid += 1
                tok = ros2.entity_token(dom, zid, 0, eid, "MS", ns, node, tname, ros_type, qos)
                self._command_sub(key, name, handlers[name])
                if self.ros2dds:
                    self._command_sub(ros2dds_key(ns, name), name, handlers[name])
                self._tokens.append(liv.declare_token(tok))
            self._command_sub(native_key(dom, ns, "command"), "command", self._on_native)
        self._queryables.append(s.declare_queryable(native_key(dom, ns, "info"), self._on_info))
        self._queryables.append(s.declare_queryable(native_key(dom, ns, "stats"), self._on_stats))

    def _command_sub(self, key: str, what: str, fn: Callable[[Any], None]) -> None:
        """A command subscription: ``fn(sample)`` decodes, validates and applies it in Zenoh's
        callback thread, so it is effective at the very next tick. (Handing the samples to the
        I/O thread instead, through a ring channel taken after each tick, kept Zenoh's threads
        off the GIL but cost the round trip a period: the command then waited for the tick
        after its arrival, 1..2 periods instead of 0..1.)"""
        self._subs.append(self.session.declare_subscriber(key, self._guarded(what, fn, key)))

    def _resolve_endpoints(self, port0: bool, configured: tuple[str, ...]) -> tuple[str, ...]:
        """The listening locators: the admin space's (real ports) when a port was 0, else as
        configured (the options' listen endpoints, or the config file's)."""
        if port0:
            zid = str(self.session.zid())
            for reply in self.session.get(f"@/{zid}/*", timeout=2.0):     # peer, router or client
                if reply.ok is not None:
                    try:
                        locs = json.loads(reply.ok.payload.to_string()).get("locators") or []
                    except (ValueError, AttributeError):
                        continue
                    if locs:
                        return tuple(str(x) for x in locs)
            raise NetError("serve(): the session gave no listening locator for a port-0 endpoint; "
                           "pass an explicit port (listen=('tcp/127.0.0.1:7447',))")
        return configured

    # -- commands (Zenoh's callback threads) -------------------------------------------------
    def _guarded(self, what: str, fn: Callable[[Any], None], key: str = "") -> Callable[[Any], None]:
        def callback(sample: Any) -> None:
            try:
                # exactly the key: a wildcard put that overlaps it (hapticbridge/**) reaches this
                # subscriber, and command_subjects' access control does not cover it
                if key and str(sample.key_expr) != key:
                    raise NetError(f"published on {str(sample.key_expr)!r}, not the command key {key!r}")
                fn(sample)
            except Exception as exc:  # noqa: BLE001 - a bad message is counted, never raised
                self._refused(what, exc)
        return callback

    def _refused(self, what: str, exc: BaseException) -> None:
        with self._cmd_lock:
            self.command_errors += 1
            self.last_command_error = f"{what}: {type(exc).__name__}: {exc}"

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
                raise CommandError(f"refused: the server's I/O thread died ({self._io_dead}): no "
                                   f"watchdog would end a remote command; close and serve again")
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
            self.message = None if op in STREAMS or op == "free" else f"remote {op}"

    def _payload(self, sample: Any) -> bytes:
        return bytes(sample.payload.to_bytes())

    def _frame(self, frame_id: str, what: str) -> None:
        base = self._ros2.BASE_FRAME
        if frame_id not in ("", base):
            raise CommandError(f"{what}: frame_id {frame_id!r} is not the bridge's base frame {base!r} "
                               f"(no transform here: command in {base!r})")

    def _on_servo_cf(self, sample: Any) -> None:
        _, frame, force, _torque = self._cdr.decode_wrench_stamped(self._payload(sample))
        self._frame(frame, "servo_cf")
        self._apply("servo_cf", ([float(f) for f in force],))

    def _on_servo_cp(self, sample: Any) -> None:
        _, frame, p, _quat = self._cdr.decode_pose_stamped(self._payload(sample))
        self._frame(frame, "servo_cp")
        self._apply("servo_cp", ([float(x) for x in p],))

    def _on_servo_jp(self, sample: Any) -> None:
        _, _frame, got_names, got_position, _vel, _eff = self._cdr.decode_joint_state(self._payload(sample))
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

    def _on_state_command(self, sample: Any) -> None:
        text = self._cdr.decode_string(self._payload(sample)).strip()
        if text not in STATE_COMMANDS:
            raise CommandError(f"state_command: {text[:40]!r} is not one of {', '.join(STATE_COMMANDS)}")
        self._apply(text)

    def _on_native(self, sample: Any) -> None:
        raw = self._payload(sample)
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

    # -- the watchdog (I/O thread) --------------------------------------------------------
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

    # -- publishing (I/O thread) ------------------------------------------------------------
    def _run(self) -> None:
        from ..control import MODE_CODES
        ring = self.ring
        cdr, ros2 = self._cdr, self._ros2
        read = ring.read_filled
        quat = [0.0, 0.0, 0.0, 1.0]     # the stylus quaternion, continuous from row to row
        model = self.dev.model
        topics = self._topics
        t_js, t_cp, t_cv = topics["measured_js"], topics["measured_cp"], topics["measured_cv"]
        t_cf, t_bt, t_os = topics["measured_cf"], topics["buttons"], topics["operating_state"]
        every_state = self.every["state"]
        state_put, state_att = self._state_pub.put, ros2.attachment_encoder(self._state_gid)
        att_cp, att_cf, att_js, att_cv, att_bt, att_os = (t_cp.att, t_cf.att, t_js.att, t_cv.att,
                                                          t_bt.att, t_os.att)
        put_cf, put_cp, put_js, put_cv, put_bt, put_os = (t_cf.put, t_cp.put, t_js.put, t_cv.put,
                                                          t_bt.put, t_os.put)
        e_cf, e_cp, e_js, e_cv, e_bt = t_cf.every, t_cp.every, t_js.every, t_cv.every, t_bt.every
        names = ros2.JOINT_NAMES
        zero3 = (0.0, 0.0, 0.0)
        Q, QD, P, V, F, TQ = (ROW["q"], ROW["qd"], ROW["position"], ROW["velocity"],
                              ROW["force"], ROW["torque"])
        T, BT, FC, MC, HT = (ROW["t"].start, ROW["buttons"].start, ROW["fault_code"].start,
                             ROW["mode_code"].start, ROW["host_t"].start)
        enc_js, enc_cp, enc_tw = cdr.encode_joint_state, cdr.encode_pose_stamped, cdr.encode_twist_stamped
        enc_wr, enc_joy = cdr.encode_wrench_stamped, cdr.encode_joy
        next_n: Optional[int] = None
        os_seq = 0              # operating_state's own message counter (rmw_zenoh: a gap = a lost message)
        os_last = -math.inf
        # operating_state from the start, before any tick (a stopped or lock-step device too:
        # it is what a remote device takes for the server's heartbeat)
        st = self.dev.state()
        os_key: tuple = (1 if st.fault else 0, MODE_CODES.get(st.mode, 0), self.commander, self.message)
        os_bytes = cdr.encode_string(self._operating_state(os_key, st.t, st.tick))
        os_ns = time.time_ns()
        last_t, last_n, last_ns = st.t, st.tick, os_ns
        fc_seen: Any = None     # the last row's raw fault and mode codes (os_key rebuilt on a change)
        mc_seen: Any = None
        thread_time, monotonic = time.thread_time, time.monotonic
        try:
            drain_end = math.inf
            while True:
                if not self._stop:
                    ring.wait(IDLE)
                stopping = self._stop          # close(): publish what the ring holds, then leave
                if stopping:
                    drain_end = min(drain_end, time.monotonic() + DRAIN)
                head = ring.head
                if next_n is None and ring.first is not None:
                    next_n = ring.first
                if next_n is not None:
                    if head - next_n > ring.capacity:     # overwritten already
                        self.dropped += head - ring.capacity - next_n
                        next_n = head - ring.capacity
                    while next_n < head:
                        if stopping and time.monotonic() > drain_end:
                            self.dropped += head - next_n      # not published before close gave up
                            next_n = head
                            break
                        n = next_n
                        next_n += 1
                        try:
                            got = read(n, quat, model)     # the orientation, off the servo thread
                            if got is None:
                                self.dropped += 1
                                continue
                            raw, v = got
                            ns = int(v[HT] * 1e9)
                            put = 0
                            # latency-critical first: measured_cf (a remote commander's round
                            # trip waits for it) and measured_cp (followers), then the native
                            # stream (remote devices), then the rest
                            if n % e_cf == 0:
                                put_cf(enc_wr(ns, v[F], zero3), attachment=att_cf(n // e_cf, ns))
                                put += 1
                            if n % e_cp == 0:
                                put_cp(enc_cp(ns, v[P], quat), attachment=att_cp(n // e_cp, ns))
                                put += 1
                            if n % every_state == 0:
                                state_put(raw, attachment=state_att(n, ns))
                                put += 1
                            if n % e_js == 0:
                                put_js(enc_js(ns, names, v[Q], v[QD], v[TQ]), attachment=att_js(n // e_js, ns))
                                put += 1
                            if n % e_cv == 0:
                                put_cv(enc_tw(ns, v[V], zero3), attachment=att_cv(n // e_cv, ns))
                                put += 1
                            if n % e_bt == 0:
                                b = int(v[BT])
                                put_bt(enc_joy(ns, (), (b & 1, (b >> 1) & 1)), attachment=att_bt(n // e_bt, ns))
                                put += 1
                            fc, mc = v[FC], v[MC]
                            if fc != fc_seen or mc != mc_seen or self.commander is not os_key[2] \
                                    or self.message is not os_key[3]:
                                fc_seen, mc_seen = fc, mc
                                key = (int(fc), int(mc), self.commander, self.message)
                                if key != os_key:
                                    os_key = key
                                    os_bytes = cdr.encode_string(self._operating_state(key, v[T], n))
                                    os_last = -math.inf
                                    os_ns = ns
                            last_t, last_n, last_ns = v[T], n, ns
                            now = monotonic()
                            if now - os_last >= STATE_PERIOD:
                                os_seq += 1
                                put_os(os_bytes, attachment=att_os(os_seq, os_ns))
                                os_last = now
                                put += 1
                            self.published += put
                            self.rows += 1
                            if n & 31 == 0 and not stopping:   # a backlog does not hold up the watchdog
                                self._watchdog(now)
                        except Exception as exc:  # noqa: BLE001 - a put that failed: counted, the stream goes on
                            self.publish_errors += 1
                            self.last_publish_error = f"{type(exc).__name__}: {exc}"
                if stopping:
                    break
                now = time.monotonic()
                self._watchdog(now)      # first, and whatever publishing does after it
                try:
                    if (self.commander, self.message) != os_key[2:]:
                        os_key = (os_key[0], os_key[1], self.commander, self.message)
                        os_bytes = cdr.encode_string(self._operating_state(os_key, last_t, last_n))
                        os_ns = last_ns
                        os_last = -math.inf
                    if now - os_last >= STATE_PERIOD:
                        os_seq += 1
                        t_os.put(os_bytes, attachment=att_os(os_seq, os_ns))
                        os_last = now
                        self.published += 1
                except Exception as exc:  # noqa: BLE001 - a failed put: counted, the thread goes on
                    self.publish_errors += 1
                    self.last_publish_error = f"operating_state: {type(exc).__name__}: {exc}"
                self.io_cpu_s = thread_time()
        except BaseException as exc:  # noqa: BLE001 - kept for status(); the subscribers see silence
            self._io_died(exc)

    def _io_died(self, exc: BaseException) -> None:
        """The I/O thread's end by an error: no watchdog any more, so later remote commands are
        refused (counted, ``last_command_error`` says why) and a remote command in force ends."""
        self.io_error = f"{type(exc).__name__}: {exc}"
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
                self.message = "the server's I/O thread died: remote commands refused, device freed"


    def _operating_state(self, key: tuple, t: float, tick: int) -> str:
        from ..control import MODE_NAMES
        fault_code, mode_code, commander, message = key
        fault = None
        if fault_code:
            try:
                fault = self.dev.fault
            except Exception:  # noqa: BLE001 - closing
                fault = None
            if fault is None:
                fault = f"fault code {fault_code}"
        return json.dumps({"state": "FAULT" if fault_code else "ENABLED",
                           "mode": MODE_NAMES.get(mode_code, str(mode_code)), "fault": fault,
                           "commander": commander, "message": message, "t": t, "tick": tick})

    # -- queryables (zenoh callback threads) -------------------------------------------------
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

    def _on_info(self, query: Any) -> None:
        try:
            query.reply(query.key_expr, json.dumps(self.info_dict(), default=str))
        except Exception as exc:  # noqa: BLE001 - never raised in a zenoh thread
            self._query_failed(query, exc)

    def _on_stats(self, query: Any) -> None:
        try:
            s = dict(self.dev.stats())
            s["serve"] = self.status()
            query.reply(query.key_expr, json.dumps(s, default=str))
        except Exception as exc:  # noqa: BLE001
            self._query_failed(query, exc)

    @staticmethod
    def _query_failed(query: Any, exc: BaseException) -> None:
        try:
            query.reply_err(f"{type(exc).__name__}: {exc}")
        except Exception:  # noqa: BLE001
            pass

    # -- status and life cycle ----------------------------------------------------------------
    def status(self) -> dict:
        """Counters for display (any thread): samples published, ring rows dropped, remote
        commands applied and refused, the commander ("none", "remote", "silent"), the age of
        the last remote command (s, None before one), the I/O thread's error, the endpoints."""
        age = time.monotonic() - self._last_cmd
        return {"published": self.published, "rows": self.rows, "dropped": self.dropped,
                "commands": self.commands, "repeats": self.repeats, "repeats_ignored": self.repeats_ignored,
                "command_errors": self.command_errors, "last_command_error": self.last_command_error,
                "commander": self.commander, "message": self.message,
                "last_command_age": age if math.isfinite(age) else None,
                "publish_errors": self.publish_errors, "last_publish_error": self.last_publish_error,
                "io_error": self.io_error, "io_cpu_s": self.io_cpu_s, "endpoints": list(getattr(self, "endpoints", ())),
                "closed": self._closed}

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop publishing, undeclare the tokens, subscribers and queryables, close the
        session; a remote commander's stream still active is ended with ``free()``. Idempotent."""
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
        if self._tap is not None:
            try:
                self.dev.remove_tap(self._tap)
            except Exception:  # noqa: BLE001
                pass
        self._stop = True
        self.ring.wake()
        if self._thread is not None:
            self._thread.join(2.0)
        for group in (self._subs, self._queryables, self._tokens):
            for ent in group:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - the session may be gone
                    pass
            group.clear()
        for t in self._topics.values():
            for pub in t.pubs:
                try:
                    pub.undeclare()
                except Exception:  # noqa: BLE001
                    pass
        if self._state_pub is not None:
            try:
                self._state_pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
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
