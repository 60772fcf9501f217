"""``hb.open("zenoh:/omni?connect=tcp/HOST:PORT")``: a served device with the local API.

A ``RemoteDevice`` subscribes to the serving process's native state stream
(``hapticbridge/<domain>/<ns>/state``: one packed ``recording.layout`` slot per
tick, the attachment's sequence number the tick and its source timestamp the
serving host's wall clock) and to ``operating_state`` (the fault's text, the
commander), reads ``info`` and ``stats`` from their queryables, and publishes
commands as JSON on ``hapticbridge/<domain>/<ns>/command``. The serving device
applies each command through its own method of that name, so its clamps, limits
and faults apply as for a local command.

Commands are checked here first with the local rules (shape, NaN/inf, gains,
options, the model's reachability, a latched fault seen in the stream), so a bad
one raises the same exception a local device raises. The active servo command is
re-published at ``keepalive`` Hz (default 200) from an I/O thread: the server's
watchdog (50 ms by default) ramps the force to zero only when this process or the
link is gone. ``on_tick`` and ``serve`` are local-only (``NotLocal``). A server
silent for ``timeout`` seconds (no tick and no operating_state, which it re-publishes
every 100 ms), or silent for 0.25 s once its node's liveliness token is gone, is a
lost device: ``state()``/``run()`` raise DeviceLost and ``fault`` says so.

Units: SI in the serving device's base frame (m, m/s, rad, rad/s, N, N·m, s).
"""
from __future__ import annotations

import json
import math
import os
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Optional, Sequence
from urllib.parse import parse_qsl

import numpy as np

from .. import cleanup
from ..errors import CommandError, DeviceLost, FaultError, HapticBridgeError, NotLocal, TransportError, URLError
from ..model import MODELS, DeviceModel
from ..recording.layout import FIELDS, SLOT_SIZE, SLOT_STRUCT
from ..safety import FAULT_NAMES, validate_vector
from ..targets import MODE_CODES, MODE_NAMES
from ..transports.base import DeviceURL
from ..transports.options import ZENOH_OPTIONS, parse_query
from ..types import DeviceInfo, DeviceState, Limits, _ro

if TYPE_CHECKING:
    from .session import NetOptions

__all__ = ["RemoteDevice", "RemoteScheme", "open_remote", "is_remote_url", "parse_remote_url",
           "SCHEME", "LATENCY_WINDOW"]

SCHEME = "zenoh"
#: the one-way latencies stats()["link"] takes its percentiles over (the last this many samples)
LATENCY_WINDOW = 16384
#: once the serving node's liveliness token is gone, this much silence (s) is a lost device
#: (not ``timeout``: the server said it left, or its link closed)
GONE_SILENCE = 0.25
#: operating_state's commander "silent" stops the keepalive of a command sent longer ago than
#: this (s): a "silent" from before the server took a newer command arrives within a round trip
SILENT_MARGIN = 0.25
#: received state samples waiting for this process (1 s at 1 kHz); older ones are dropped
STATE_QUEUE = 1024

# -- the slot's layout: where each field sits in SLOT_STRUCT.unpack's tuple (index first) -----
_AT: dict[str, slice] = {}
_pos = 1
for _f in FIELDS:
    _AT[_f.name] = slice(_pos, _pos + _f.n)
    _pos += _f.n
_T, _TICK, _SEQ = _AT["t"].start, _AT["tick"].start, _AT["seq"].start
_BUTTONS, _FAULT, _MODE, _STATUS = (_AT["buttons"].start, _AT["fault_code"].start,
                                    _AT["mode_code"].start, _AT["status"].start)
_Q, _QD, _P, _V, _G, _QUAT = _AT["q"], _AT["qd"], _AT["position"], _AT["velocity"], _AT["gimbal"], _AT["orientation"]
_F, _TQ, _RAW, _RAWG = _AT["force"], _AT["torque"], _AT["raw"], _AT["raw_gimbal"]
_unpack = SLOT_STRUCT.unpack
_FREE = MODE_CODES["free"]


def is_remote_url(url: Any) -> bool:
    """Whether ``url`` names a device served over the network (``zenoh:…``)."""
    return isinstance(url, str) and url.strip().lower().startswith(SCHEME + ":")


def parse_remote_url(url: str) -> DeviceURL:
    """``zenoh:/omni?connect=tcp/127.0.0.1:7447`` → DeviceURL(scheme "zenoh", path = the
    namespace "/omni" (``zenoh:`` alone: "/omni"; ``zenoh:/``: the root namespace), params).
    A repeated ``connect`` or ``listen`` adds endpoints (as a comma-separated list does).
    URLError if malformed."""
    text = url.strip()
    scheme, _, rest = text.partition(":")
    if scheme.lower() != SCHEME:
        raise URLError(f"not a {SCHEME}: URL: {url!r}")
    path, _, query = rest.partition("?")
    namespace = "/" + path.strip("/") if path else "/omni"       # "zenoh:/" is the root namespace
    params: dict[str, str] = {}
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise URLError(f"malformed query {query!r} in {url!r}: expected key=value&…") from None
    for key, value in pairs:
        if key in params and key in ("connect", "listen"):
            params[key] += "," + value
        else:
            params[key] = value
    return DeviceURL(text=text, scheme=SCHEME, path=namespace, params=params)


class RemoteScheme:
    """The ``zenoh:`` scheme's declaration (not a transport: the device is served elsewhere):
    its URL options, which ``hapticbridge info --options zenoh:`` lists."""

    scheme = SCHEME
    options = ZENOH_OPTIONS

    @classmethod
    def parse_options(cls, url: DeviceURL) -> dict[str, Any]:
        """Every declared option's value for ``url``; URLError for an unknown or ill-typed one."""
        return parse_query(cls.options, url.params, url.text, SCHEME)


def _net_options(url: DeviceURL, opts: dict) -> "NetOptions":
    from .session import NetError, NetOptions, endpoints
    try:
        return NetOptions.from_env(
            listen=endpoints([opts["listen"]]), connect=endpoints([opts["connect"]]), mode=opts["mode"],
            domain=opts["domain"], namespace=url.path, tls_ca=opts["tls-ca"], tls_cert=opts["tls-cert"],
            tls_key=opts["tls-key"], config_file=opts["zenoh-config"], insecure=opts["insecure"])
    except NetError as exc:
        raise URLError(f"{url.text!r}: {exc}") from None


#: hb.open keywords that belong to the serving side: what each one would mean there
_SERVING_SIDE = {"calibration": None, "rate_hz": None, "rt": False, "cpu": None, "process": False,
                 "max_force": None, "start_timeout": None, "estimator": "steady"}


def open_remote(url: str, *, model: Optional[DeviceModel] = None, **options: Any) -> "RemoteDevice":
    """``hb.open("zenoh:…")``: the RemoteDevice (the options of ``hb.open`` that set up a servo
    loop belong to the serving process and are refused unless left at their defaults)."""
    unknown = sorted(k for k in options if k not in _SERVING_SIDE)
    if unknown:
        raise CommandError(f"unknown option(s) for open(): {', '.join(unknown)}")
    bad = sorted(k for k, v in options.items() if v != _SERVING_SIDE[k])
    if bad:
        given = ", ".join(f"{k}={options[k]!r}" for k in bad)
        raise CommandError(
            f"open({url!r}): {given}: an option of the process that serves the device (its servo loop, "
            f"calibration and limits are there: give it to that process's hb.open or `hapticbridge serve`); "
            f"a zenoh: device takes only model= (the served device's model when it is not a preset)")
    return RemoteDevice(url, model=model)


class _StreamView:
    """What a tap (``add_tap``: the recorder) reads for each received tick: a TickView's fields,
    filled in place from the stream (valid during the call)."""

    __slots__ = ("t", "tick", "seq", "buttons", "fault_code", "mode_code", "status", "q", "qd",
                 "position", "velocity", "gimbal", "force", "torque", "raw", "raw_gimbal", "quat",
                 "p", "v", "orientation", "force_requested", "mode", "fault")

    def __init__(self) -> None:
        self.t, self.tick, self.seq, self.buttons = 0.0, 0, -1, 0
        self.fault_code = self.mode_code = self.status = 0
        self.q, self.qd, self.position, self.velocity = [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3
        self.gimbal, self.force, self.torque = [0.0] * 3, [0.0] * 3, [0.0] * 3
        self.raw, self.raw_gimbal, self.quat = [0.0] * 3, [0.0] * 3, [0.0, 0.0, 0.0, 1.0]
        self.p, self.v, self.orientation = self.position, self.velocity, self.quat
        self.force_requested = self.force          # not on the stream: the force sent
        self.mode = "free"
        self.fault: Optional[str] = None

    def fill(self, v: tuple) -> None:
        self.t, self.tick, self.seq, self.buttons = v[_T], v[_TICK], v[_SEQ], v[_BUTTONS]
        self.fault_code, self.mode_code, self.status = v[_FAULT], v[_MODE], v[_STATUS]
        self.q[:] = v[_Q]
        self.qd[:] = v[_QD]
        self.position[:] = v[_P]
        self.velocity[:] = v[_V]
        self.gimbal[:] = v[_G]
        self.force[:] = v[_F]
        self.torque[:] = v[_TQ]
        self.raw[:] = v[_RAW]
        self.raw_gimbal[:] = v[_RAWG]
        self.quat[:] = v[_QUAT]
        self.mode = MODE_NAMES.get(int(v[_MODE]), str(v[_MODE]))
        self.fault = FAULT_NAMES.get(int(v[_FAULT])) if v[_FAULT] else None


def _plain(value: Any) -> Any:
    """A validated option value as JSON: numbers as floats, vectors as lists, the rest as is."""
    if isinstance(value, (bool, str)) or value is None:
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if hasattr(value, "__len__"):
        return [_plain(v) for v in value]
    return value


class RemoteDevice:
    """A device served by another process (``hb.open("zenoh:/omni?connect=tcp/HOST:PORT")``).

    URL options (``hapticbridge info --options zenoh:``): ``connect``/``listen`` Zenoh
    endpoints, ``domain``, ``mode``, ``tls-ca``/``tls-cert``/``tls-key``, ``zenoh-config``,
    ``insecure``, ``timeout`` (s, default 5: the first state must arrive within it, each
    query's wait, and the stream silence that counts as a lost device), ``keepalive`` (Hz,
    default 200). Every member of ``hb.DeviceInterface``; ``on_tick`` and ``serve`` raise
    NotLocal; ``simulator`` is None; ``add_tap``/``remove_tap`` observe the received ticks
    (the recorder's feed), on the device's receiving thread.
    """

    def __init__(self, url: str, *, model: Optional[DeviceModel] = None) -> None:
        parsed = parse_remote_url(url)
        opts = RemoteScheme.parse_options(parsed)
        net = _net_options(parsed, opts)
        if not (net.connect or net.listen or net.config_file):
            raise URLError(f"{url!r}: give connect=ENDPOINT (e.g. connect=tcp/127.0.0.1:7447), listen=ENDPOINT "
                           f"or zenoh-config=FILE: multicast scouting is off, so nothing is found otherwise")
        self.url = parsed.text
        self.namespace = parsed.path
        self.domain = int(net.domain or 0)
        self.timeout = float(opts["timeout"])
        self.keepalive_hz = float(opts["keepalive"])
        self._net = net
        # the received stream (written by the zenoh thread; one tuple a tick, replaced whole)
        self._rx_lock = threading.Lock()
        self._last: Optional[tuple] = None
        self._last_rx = 0.0             # monotonic time of the last sample
        self._last_heard = 0.0          # ... of the last sample or operating_state (the link's pulse)
        self._first = threading.Event()
        self._wake = threading.Event()
        self._wake_at = math.inf        # run(): the device time that wakes it
        self._tick: Optional[int] = None
        self._every = 1                 # the state stream's decimation (info's "decimation")
        self._received = self._lost = self._bad = self._reordered = self._tap_errors = 0
        self._latency = np.zeros(LATENCY_WINDOW)     # one-way latencies (s), a circular window
        self._n_latency = 0
        self._opstate: dict = {}
        self._gone: Optional[tuple[float, str]] = None   # (when, node name): a node token deleted
        self._server_zid: Optional[str] = None    # the serving session's id (the info reply's replier)
        self._taps: tuple = ()
        self._view = _StreamView()
        # commands (the calling threads and the keepalive thread)
        self._cmd_lock = threading.Lock()
        # the command counter starts at random: a server takes the same payload again (the same
        # n) for a keepalive repeat, so a new device (another process, a restart) must not
        # replay an earlier one's first messages byte for byte
        self._n = int.from_bytes(os.urandom(6), "big")
        self._active: Optional[bytes] = None    # the servo command the keepalive re-publishes
        self._active_t = -math.inf       # monotonic time it was first published
        self._commanded = False          # a command of this process may be in force (not freed)
        self._sent = self._keepalives = self._ka_errors = 0
        self._ka_wake = threading.Event()
        self._ka_stop = threading.Event()
        self._ka_thread: Optional[threading.Thread] = None
        self._rx_thread: Optional[threading.Thread] = None
        # life cycle
        self._lock = threading.RLock()
        self._closed = False
        self._final: dict = {}
        self._server_stats: dict = {}
        self._session: Any = None
        self._entities: list = []
        from .session import open_session
        self._session = open_session(net)
        try:
            self._declare()
            self._wait_first(url)
            info = self._query_until("info", time.monotonic() + self.timeout)
            if info is None:
                raise TransportError(f"{url!r}: the device's state arrives but its info query "
                                     f"({self._key('info')}) had no answer within {self.timeout:g} s")
            self._setup(info, model)
        except BaseException:
            self._teardown()
            raise
        if self.keepalive_hz > 0:
            self._ka_thread = threading.Thread(target=self._keepalive_loop, daemon=True,
                                               name=f"hapticbridge-keepalive {self.namespace}")
            self._ka_thread.start()
        cleanup.track(self, "device", RemoteDevice.close)

    # -- plumbing ---------------------------------------------------------------------
    def _key(self, leaf: str) -> str:
        from .server import native_key      # the server's keys, by the server's function
        return native_key(self.domain, self.namespace, leaf)

    def _declare(self) -> None:
        import zenoh

        from .ros2 import TOPICS, decode_attachment, dds_type_name, topic_name
        self._decode_attachment = decode_attachment
        s = self._session
        # the state stream waits in a ring channel on Zenoh's side (no Python callback at the tick
        # rate on Zenoh's threads: its link never waits for this process's GIL); one thread here
        # takes it; a backlog past STATE_QUEUE drops the oldest, counted as lost by the tick gap
        self._state_key = self._key("state")
        state = s.declare_subscriber(self._state_key, zenoh.handlers.RingChannel(STATE_QUEUE))
        self._rx_thread = threading.Thread(target=self._rx_loop, args=(state.recv,), daemon=True,
                                           name=f"hapticbridge-remote-rx {self.namespace}")
        self._rx_thread.start()
        # operating_state: the fault's text and the commander (any type hash: rosbags not needed)
        op_key = (f"{self.domain}/{topic_name(self.namespace, 'operating_state').lstrip('/')}/"
                  f"{dds_type_name(TOPICS['operating_state'][0])}/*")
        self._entities.append(s.declare_subscriber(op_key, self._on_opstate))
        # the serving node's liveliness token (rmw_zenoh's NN token in this namespace): its
        # departure (a closed server, a closed link) makes a silent stream a lost device at once
        from .ros2 import ADMIN_SPACE, mangle
        lv_key = f"{ADMIN_SPACE}/{self.domain}/*/*/*/NN/*/{mangle(self.namespace)}/*"
        self._entities.append(s.liveliness().declare_subscriber(lv_key, self._on_node))
        self._pub = s.declare_publisher(self._key("command"), congestion_control=zenoh.CongestionControl.BLOCK,
                                        express=True)
        self._entities.append(self._pub)

    def _wait_first(self, url: str) -> None:
        if self._first.wait(self.timeout):
            return
        where = ", ".join(self._net.connect + self._net.listen) or self._net.config_file
        if self._opstate:                   # the server answers: its device does not tick
            raise TransportError(f"{url!r}: the device served as {self.namespace} via {where} sent no tick within "
                                 f"{self.timeout:g} s although its server answers (operating_state: "
                                 f"{self._opstate.get('state')}): it is stopped, or a lock-step device its owner "
                                 f"has not run yet")
        raise TransportError(f"{url!r}: no state from a device served as {self.namespace} (domain {self.domain}) "
                             f"via {where} within {self.timeout:g} s; is it served there (`hapticbridge serve URL "
                             f"--listen ENDPOINT` or dev.serve(listen=...)) and reachable?")

    def _setup(self, info: dict, model: Optional[DeviceModel]) -> None:
        fields = dict(info.get("info") or {})
        name = str(info.get("model") or fields.get("model") or "")
        if model is None:
            model = MODELS.get(name.lower())
            if model is None:
                raise HapticBridgeError(f"{self.url!r}: the served device's model {name!r} is not a preset "
                                        f"({', '.join(MODELS)}): pass it, hb.open(url, model=...)")
        elif model.name.lower() != name.lower():
            raise CommandError(f"{self.url!r}: model={model.name!r} differs from the served device's {name!r}")
        self.model: DeviceModel = model
        lim = info.get("limits") or {}
        self._limits = Limits(float(lim.get("max_force", model.max_force)),
                              float(lim.get("max_stiffness", 0.0)), float(lim.get("max_damping", 0.0)))
        self.period = float(info.get("period") or 0.001)
        self.rate_hz = 1.0 / self.period
        self._clock = str(info.get("clock") or fields.get("clock") or "host")
        self.command_timeout = info.get("command_timeout")
        every = (info.get("decimation") or {}).get("state", 1)
        with self._rx_lock:     # the samples before the info counted their gaps at 1
            self._every = every if isinstance(every, int) and every >= 1 else 1
            self._lost = 0
        extra = dict(fields.get("extra") or {})
        extra.update(served_url=info.get("url", fields.get("url", "")),
                     served_transport=fields.get("transport", ""), namespace=self.namespace,
                     domain=self.domain, server_version=info.get("version", ""),
                     command_timeout_s=self.command_timeout)
        self._info = DeviceInfo(url=self.url, transport=SCHEME, model=str(fields.get("model", model.name)),
                                serial=str(fields.get("serial", "")), firmware=str(fields.get("firmware", "")),
                                vendor=str(fields.get("vendor", "")), clock=self._clock, extra=extra)
        # the local checks: the same command functions a local device runs, on a shadow
        # controller and safety of the served model and limits (never driving anything)
        from ..control import Controller
        from ..safety import Safety
        self._shadow_safety = Safety(model, max_force=self._limits.max_force)
        self._shadow = Controller(model, dt=self.period)
        if self._limits.max_stiffness > 0:
            self._shadow.max_stiffness = self._limits.max_stiffness
        if self._limits.max_damping > 0:
            self._shadow.max_damping = self._limits.max_damping
        self._limits = Limits(self._limits.max_force, float(self._shadow.max_stiffness),
                              float(self._shadow.max_damping))

    def _query(self, leaf: str, timeout: float) -> Optional[dict]:
        """The first JSON reply of the ``leaf`` queryable, or None (no answer in ``timeout`` s)."""
        try:
            replies = self._session.get(self._key(leaf), timeout=max(0.001, timeout))
            for reply in replies:
                ok = reply.ok
                if ok is not None:
                    got = dict(json.loads(bytes(ok.payload.to_bytes())))
                    rid = reply.replier_id      # an EntityGlobalId (zid, eid)
                    if leaf == "info" and rid is not None:
                        self._server_zid = str(getattr(rid, "zid", rid)).lower()
                    return got
        except Exception:  # noqa: BLE001 - a closed session, a malformed reply: no answer
            return None
        return None

    def _query_until(self, leaf: str, deadline: float) -> Optional[dict]:
        """``_query`` again until an answer or ``deadline`` (a fresh link may not route it yet)."""
        while True:
            left = deadline - time.monotonic()
            got = self._query(leaf, min(1.0, max(0.01, left)))
            if got is not None or time.monotonic() >= deadline:
                return got
            time.sleep(0.01)

    # -- the receiving threads ------------------------------------------------------------
    def _rx_loop(self, recv: Callable[[], Any]) -> None:
        """The state stream's thread: each sample from the ring channel, until the session closes."""
        on_state = self._on_state
        while True:
            try:
                sample = recv()
            except Exception:  # noqa: BLE001 - the session closed: the channel is closed and empty
                return
            on_state(sample)

    def _on_state(self, sample: Any) -> None:
        data = sample.payload.to_bytes()
        # exactly the state key: a wildcard put overlapping it (hapticbridge/**) reaches this
        # subscription too; and a sample whose tick is not past the newest is counted, not taken
        if len(data) != SLOT_SIZE or str(sample.key_expr) != self._state_key:
            self._bad += 1
            return
        v = _unpack(data)
        now_ns = time.time_ns()
        att = sample.attachment
        with self._rx_lock:
            if att is not None:
                try:
                    src_ns = self._decode_attachment(att)[1]
                except Exception:  # noqa: BLE001 - an attachment of another shape: no latency figure
                    pass
                else:
                    self._latency[self._n_latency % LATENCY_WINDOW] = (now_ns - src_ns) * 1e-9
                    self._n_latency += 1
            tick, last = v[_TICK], self._tick
            if last is not None:
                if tick > last + self._every:      # the server publishes every n-th tick
                    self._lost += (tick - last) // self._every - 1
                elif tick <= last:
                    self._reordered += 1
                    return
            self._tick = tick
            self._received += 1
            self._last = v
            self._last_rx = self._last_heard = time.monotonic()
            taps = self._taps
            if taps:
                view = self._view
                view.fill(v)
                for fn in taps:
                    try:
                        fn(view)
                    except Exception:  # noqa: BLE001 - counted, never stops the stream
                        self._tap_errors += 1
        if not self._first.is_set():
            self._first.set()
        if v[_T] >= self._wake_at:
            self._wake.set()

    def _on_node(self, sample: Any) -> None:
        import zenoh
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        from .ros2 import parse_token
        try:        # the serving session's node only: any other node of the namespace may leave
            tok = parse_token(str(sample.key_expr))
        except Exception:  # noqa: BLE001 - not a node token of ours to judge
            return
        if self._server_zid is not None and str(tok["session_id"]).lower() == self._server_zid:
            self._gone = (time.monotonic(), str(tok["node_name"]))

    def _on_opstate(self, sample: Any) -> None:
        if "*" in str(sample.key_expr):     # a wildcard put (any type hash is taken, no wildcard)
            self._bad += 1
            return
        try:
            from .cdr import decode_string
            state = json.loads(decode_string(bytes(sample.payload.to_bytes())))
        except Exception:  # noqa: BLE001 - not ours to crash on
            return
        if isinstance(state, dict):
            self._opstate = state
            self._last_heard = time.monotonic()   # every 100 ms at least, ticking or not

    def _keepalive_loop(self) -> None:
        """Re-publish the active servo command every 1/keepalive s while there is one."""
        period = 1.0 / self.keepalive_hz
        stop, wake = self._ka_stop, self._ka_wake
        while not stop.is_set():
            msg = self._active
            if msg is None:
                wake.wait(0.5)
                wake.clear()
                continue
            due = time.monotonic() + period
            while not stop.is_set():
                left = due - time.monotonic()
                if left <= 0:
                    break
                stop.wait(left)
            if stop.is_set():
                break
            last = self._last
            # under the commands' lock: a repeat never goes out after the command that replaced it
            with self._cmd_lock:
                if self._active is not msg:          # replaced or freed meanwhile
                    continue
                if self._stream_ended():    # the server ended it: repeats would be ignored there
                    self._active = None
                    continue
                if last is not None and last[_FAULT]:    # faulted: the device came back in free mode
                    self._active = None
                    continue
                try:
                    self._pub.put(msg)
                    self._keepalives += 1
                except Exception:  # noqa: BLE001 - a closed session: counted
                    self._ka_errors += 1

    # -- the stream, read --------------------------------------------------------------
    def _silence(self) -> float:
        """Seconds since the server was last heard (a tick, or operating_state: the server
        re-publishes it at least every 100 ms, also while its device does not tick)."""
        return time.monotonic() - self._last_heard

    def _stream_ended(self) -> bool:
        """Whether the server ended the active command's stream: the link is lost (DeviceLost), or
        operating_state says commander "silent" (its watchdog ramped it down) for a command sent
        more than SILENT_MARGIN s ago (a "silent" sent before the server took a new command
        arrives within one round trip of sending it). The keepalive then stops: a repeat (the
        same ``n``) would not resume it; a new command does."""
        if self._lost_message() is not None:
            return True
        return (self._opstate.get("commander") == "silent"
                and time.monotonic() - self._active_t > SILENT_MARGIN)

    def _lost_message(self) -> Optional[str]:
        """The link-lost text once the server has been silent for ``timeout`` s (or for
        GONE_SILENCE after its node's token went), else None."""
        silent = self._silence()
        gone = self._gone
        if gone is not None:
            quick = min(self.timeout, GONE_SILENCE)
            if self._last_heard > gone[0] + quick:   # the server went on: another node left
                self._gone = None
            elif silent > quick:
                return (f"link_lost: the serving node {gone[1]!r} of {self.url!r} left (its liveliness token "
                        f"is gone) and no state came for {silent:.2f} s: the serving process, its server "
                        f"or the link closed")
        if silent <= self.timeout:
            return None
        return (f"link_lost: nothing from {self.url!r} for {silent:.1f} s (timeout {self.timeout:g} s): the "
                f"serving process or the link is gone")

    def _sample(self, call: str) -> tuple:
        """The latest tick's tuple; once closed, the one at close; DeviceLost when the stream stopped."""
        v = self._last
        if self._closed:
            if v is None:
                raise self._closed_error(call)
            return v
        lost = self._lost_message()
        if lost is not None:
            raise DeviceLost(f"{call}: {lost}")
        assert v is not None       # the first sample came before __init__ returned
        return v

    def _fault_text(self, v: tuple) -> Optional[str]:
        code = int(v[_FAULT])
        if not code:
            return None
        text = self._opstate.get("fault") if self._opstate.get("state") == "FAULT" else None
        return str(text) if text else (FAULT_NAMES.get(code) or f"fault code {code}")

    def _closed_error(self, call: str) -> HapticBridgeError:
        from ..device import closed_error
        return closed_error(self.url, call)

    def _check_open(self, call: str) -> None:
        if self._closed:
            raise self._closed_error(call)

    # -- life cycle ---------------------------------------------------------------------
    @property
    def clock(self) -> str:
        """The serving device's clock ("host", "device", "callback", "virtual")."""
        return self._clock

    @property
    def lockstep(self) -> bool:
        """Whether the served device's time advances only inside its own ``run`` (virtual clock)."""
        return self._clock == "virtual"

    def start(self) -> "RemoteDevice":
        """Nothing to start: the serving process runs the servo loop. Returns the device."""
        self._check_open("start()")
        return self

    def stop(self) -> None:
        """Stop commanding: ``free`` sent if this process commanded the device, keepalive off
        (the serving loop runs on); never raises (a lost link: nothing more to stop); a no-op
        once closed."""
        if self._closed or not self._commanded:
            return
        last = self._last
        after = (int(last[_TICK]) if last is not None else 0) + self._ticks_in_flight()
        try:
            self._publish("free", (), {}, keep=False)
        except Exception:  # noqa: BLE001 - a closed session: the server's watchdog frees it
            self._active = None
            return
        # as a local stop, done when it returns (bounded): the stream shows free at a tick
        # later than every tick that can have been under way before the free arrived
        self._wait_stream(lambda v: v[_MODE] == _FREE and v[_TICK] >= after, min(self.timeout, 1.0))

    def _ticks_in_flight(self) -> int:
        """How many ticks the stream can still show from before a command sent now took effect:
        a round trip at the stream's p99 one-way latency, the server's command pick-up, two ticks."""
        with self._rx_lock:
            n = min(self._n_latency, LATENCY_WINDOW)
            p99 = float(np.percentile(self._latency[:n], 99.0)) if n else 0.01
        return 2 + int(math.ceil((2.0 * max(0.0, p99) + 0.005) / self.period))

    def _wait_stream(self, done: Callable[[tuple], bool], seconds: float) -> bool:
        """Wait up to ``seconds`` for a received tick for which ``done(tick)``; whether one came."""
        deadline = time.monotonic() + seconds
        while True:
            v = self._last
            if v is not None and done(v):
                return True
            if time.monotonic() >= deadline or self._closed:
                return False
            time.sleep(0.001)

    def close(self) -> None:
        """Free the device if this process commanded it, stop the keepalive, close the Zenoh
        session. Idempotent; the reads (state, measured_*, fault, stats) stay those at close."""
        with self._lock:
            if self._closed:
                return
            try:
                if self._commanded and self._lost_message() is None:
                    try:
                        self._publish("free", (), {}, keep=False)
                    except Exception:  # noqa: BLE001 - a close must finish
                        pass
                self._final = {"fault": self.fault, "stats": self._live_stats(min(self.timeout, 1.0))}
            finally:
                self._closed = True
                cleanup.untrack(self)
                self._teardown()

    def _teardown(self) -> None:
        self._ka_stop.set()
        self._ka_wake.set()
        self._active = None
        thread = self._ka_thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(2.0)
        self._taps = ()
        for entity in reversed(self._entities):     # the callbacks' subscriptions, the publisher
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._entities.clear()
        if self._session is not None:       # closing it ends the receiving thread's recv()
            try:
                self._session.close()
            except Exception:  # noqa: BLE001
                pass
        rx = self._rx_thread
        if rx is not None and rx is not threading.current_thread():
            rx.join(2.0)

    def __enter__(self) -> "RemoteDevice":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def run(self, seconds: float) -> DeviceState:
        """Block until the served device's time has advanced by ``seconds`` (as the stream tells);
        DeviceLost when the server is lost, or when no tick comes for ``timeout`` s while it is
        still served (stopped, or a lock-step device its owner does not run); at most
        2·seconds + timeout of wall time. Returns the state at the end."""
        if not (isinstance(seconds, (int, float)) and not isinstance(seconds, bool)
                and math.isfinite(seconds) and seconds >= 0):
            raise CommandError(f"run() takes a finite, non-negative number of seconds, got {seconds!r}")
        self._check_open("run()")
        t_end = self._sample("run()")[_T] + seconds - 0.5 * self.period
        deadline = time.monotonic() + 2.0 * seconds + self.timeout
        self._wake.clear()
        self._wake_at = t_end
        started = time.monotonic()
        try:
            while True:
                v = self._sample("run()")
                now = time.monotonic()
                if v[_T] >= t_end or now > deadline:
                    break
                idle = now - max(started, self._last_rx)
                if idle > self.timeout:
                    raise DeviceLost(f"run(): no tick of the device served at {self.url!r} for "
                                     f"{idle:.1f} s although its server answers: it is stopped, "
                                     f"or a lock-step device its owner is not running (fault: {self.fault})")
                self._wake.wait(min(0.1, max(0.0, deadline - now)))
                self._check_open("run()")
        finally:
            self._wake_at = math.inf
        return self.state()

    # -- reading --------------------------------------------------------------------------
    def state(self) -> DeviceState:
        """A consistent snapshot of the latest received tick (one sample of the stream); once
        closed, the state at close; DeviceLost once the stream has stopped."""
        v = self._sample("state()")
        fault = self._final.get("fault") if self._closed else self._fault_text(v)
        return DeviceState(t=v[_T], tick=int(v[_TICK]), q=_ro(v[_Q]), qd=_ro(v[_QD]), position=_ro(v[_P]),
                           velocity=_ro(v[_V]), gimbal=_ro(v[_G]), buttons=int(v[_BUTTONS]), force=_ro(v[_F]),
                           torque=_ro(v[_TQ]), fault=fault, orientation=_ro(v[_QUAT]), raw=_ro(v[_RAW]),
                           mode=MODE_NAMES.get(int(v[_MODE]), str(int(v[_MODE]))),
                           measured=v[_Q.start] == v[_Q.start])

    def measured_js(self) -> np.ndarray:
        """Joint angles θ1, θ2, θ3 (rad; θ3 absolute from the horizontal)."""
        return _ro(self._sample("measured_js()")[_Q])

    def measured_jv(self) -> np.ndarray:
        """Joint velocities (rad/s)."""
        return _ro(self._sample("measured_jv()")[_QD])

    def measured_jf(self) -> np.ndarray:
        """Joint torques sent at the last tick (N·m)."""
        return _ro(self._sample("measured_jf()")[_TQ])

    def measured_cp(self) -> np.ndarray:
        """Tip (gimbal centre) position (m, base frame)."""
        return _ro(self._sample("measured_cp()")[_P])

    def measured_cv(self) -> np.ndarray:
        """Tip velocity (m/s, base frame)."""
        return _ro(self._sample("measured_cv()")[_V])

    def measured_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,) m, orientation quaternion (x, y, z, w)), base frame, of one tick."""
        v = self._sample("measured_pose()")
        return _ro(v[_P]), _ro(v[_QUAT])

    def measured_cf(self) -> np.ndarray:
        """The tip force commanded at the last tick, after the serving side's safety (N)."""
        return _ro(self._sample("measured_cf()")[_F])

    @property
    def buttons(self) -> int:
        """The stylus buttons of the latest received tick (bitmask)."""
        return int(self._sample("buttons")[_BUTTONS])

    @property
    def time(self) -> float:
        """Device time of the latest received tick (s); cheap, never raises once opened."""
        v = self._last
        return float(v[_T]) if v is not None else 0.0

    @property
    def limits(self) -> Limits:
        """The served device's command limits: max_force (N), max_stiffness (N/m), max_damping (N·s/m)."""
        return self._limits

    @property
    def simulator(self) -> None:
        """None: a served ``mock://`` device's simulated arm lives in the serving process."""
        return None

    @property
    def fault(self) -> Optional[str]:
        """The served device's latched fault, the lost link ("link_lost: …"), or None;
        once closed, the fault at close."""
        if self._closed:
            return self._final.get("fault")
        lost = self._lost_message()
        if lost is not None:
            return lost
        v = self._last
        return None if v is None else self._fault_text(v)

    def clear_fault(self) -> None:
        """Clear the served device's latched fault (it comes back in ``free`` mode); returns once
        the stream shows it cleared (or after ``timeout`` s, if it latched again at once)."""
        self._check_open("clear_fault()")
        self._sample("clear_fault()")
        self._publish("clear_fault", (), {}, keep=False)
        self._wait_stream(lambda v: not v[_FAULT], self.timeout)    # the fault shows until cleared

    # -- commanding -------------------------------------------------------------------------
    def _refuse_if_faulted(self, call: str) -> tuple:
        v = self._sample(call)
        if v[_FAULT]:
            raise FaultError(f"device is in a latched fault ({self._fault_text(v)}); "
                             f"output stays zero until clear_fault()")
        return v

    def _publish(self, op: str, args: Sequence[Any], kwargs: dict, *, keep: bool) -> None:
        """Send one command; ``keep``: the keepalive re-publishes it (the same message, the same
        ``n``: a repeat, not a new command) until another replaces it."""
        with self._cmd_lock:
            self._n += 1
            msg = json.dumps({"op": op, "args": list(args), "kwargs": kwargs, "n": self._n},
                             allow_nan=False).encode()
            self._active = msg if keep else None
            self._active_t = time.monotonic()
            self._pub.put(msg)
            self._sent += 1
            if op != "clear_fault":             # whether a command of ours may be in force
                self._commanded = op != "free"
        if keep:
            self._ka_wake.set()

    def servo_cf(self, force: Sequence[float]) -> None:
        """Command a tip force (N, base frame), clamped to the served device's limit."""
        self._check_open("servo_cf()")
        self._refuse_if_faulted("servo_cf()")
        f = validate_vector(force, "servo_cf force")
        self._publish("servo_cf", (list(f),), {}, keep=True)

    def servo_cp(self, position: Sequence[float], stiffness: Optional[float] = None,
                 damping: Optional[float] = None, clamp: bool = False, **options: Any) -> None:
        """Move the tip to ``position`` (m, base frame) with a Cartesian impedance, as
        ``Device.servo_cp`` (UnreachableError from the model's IK unless ``clamp=True``)."""
        self._check_open("servo_cp()")
        v = self._refuse_if_faulted("servo_cp()")
        from ..view import command_cp
        hint = v[_Q] if v[_Q.start] == v[_Q.start] else None
        command_cp(self._shadow, self._shadow_safety, position, hint, stiffness, damping, clamp, options)
        p = validate_vector(position, "servo_cp position")
        kwargs = {k: _plain(val) for k, val in options.items()}
        kwargs.update(stiffness=_plain(stiffness), damping=_plain(damping), clamp=clamp)
        self._publish("servo_cp", (list(p),), kwargs, keep=True)

    def servo_jp(self, q: Sequence[float], kp: Optional[float] = None, kd: Optional[float] = None,
                 **options: Any) -> None:
        """Joint PD to the angles ``q`` (rad; θ3 absolute), as ``Device.servo_jp``."""
        self._check_open("servo_jp()")
        self._refuse_if_faulted("servo_jp()")
        from ..view import command_jp
        command_jp(self._shadow, self._shadow_safety, q, kp, kd, options)
        angles = validate_vector(q, "servo_jp angles")
        kwargs = {k: _plain(val) for k, val in options.items()}
        kwargs.update(kp=_plain(kp), kd=_plain(kd))
        self._publish("servo_jp", (list(angles),), kwargs, keep=True)

    def servo_jf(self, torque: Sequence[float]) -> None:
        """Command joint torques (N·m), clamped to the served device's motor limits."""
        self._check_open("servo_jf()")
        self._refuse_if_faulted("servo_jf()")
        t = validate_vector(torque, "servo_jf torque")
        self._publish("servo_jf", (list(t),), {}, keep=True)

    def free(self) -> None:
        """No force (and no keepalive: nothing to keep alive)."""
        self._check_open("free()")
        self._sample("free()")
        self._publish("free", (), {}, keep=False)

    def hold(self) -> None:
        """Hold the pose the served device has when the command arrives."""
        self._check_open("hold()")
        self._sample("hold()")
        self._publish("hold", (), {}, keep=False)      # re-applied, it would re-capture the pose

    def on_tick(self, fn: Optional[Callable[..., Any]]) -> None:
        """Local-only: NotLocal (``None``, removing nothing, is a no-op)."""
        if fn is None:
            return
        raise NotLocal(
            f"on_tick runs on the servo thread of the process that owns the device, and {self.url!r} is "
            f"served by another process: run the callback there (open the device with hb.open on that "
            f"machine, dev.on_tick(fn), then dev.serve(...)), or command from here with servo_cf/servo_cp/"
            f"servo_jp and read state() (a stream of every tick; add_tap observes each one)")

    def add_tap(self, fn: Callable[[Any], Any]) -> None:
        """Observe every received tick: ``fn(view)`` on the device's receiving thread, ``view`` a
        TickView-like read-only object (its lists valid during the call). An exception is
        counted in stats()["link"]["tap_errors"], never stops the stream."""
        self._check_open("add_tap()")
        if not callable(fn):
            raise CommandError(f"add_tap takes a callable, got {fn!r}")
        with self._rx_lock:
            self._taps = self._taps + (fn,)

    def remove_tap(self, fn: Callable[[Any], Any]) -> None:
        """Stop calling ``fn`` (also on a closed device: a clean-up)."""
        with self._rx_lock:
            self._taps = tuple(t for t in self._taps if t is not fn)

    # -- information ----------------------------------------------------------------------------
    def _link(self) -> dict:
        """The link's figures: one-way latency of the state stream (source_timestamp → here, wall
        clocks: across machines it includes their offset), samples received, lost (tick gaps)."""
        with self._rx_lock:
            n = min(self._n_latency, LATENCY_WINDOW)
            window = self._latency[:n].copy() if n else None
            out: dict[str, Any] = {"received": self._received, "lost": self._lost, "bad_samples": self._bad,
                                   "reordered": self._reordered, "tap_errors": self._tap_errors}
        if window is not None:
            p50, p99 = np.percentile(window, [50.0, 99.0])
            out.update(latency_p50_us=round(float(p50) * 1e6, 1), latency_p99_us=round(float(p99) * 1e6, 1),
                       latency_max_us=round(float(window.max()) * 1e6, 1), latency_samples=int(n))
        else:
            out.update(latency_p50_us=None, latency_p99_us=None, latency_max_us=None, latency_samples=0)
        out.update(age_s=round(time.monotonic() - self._last_rx, 4), commands_sent=self._sent, keepalives_sent=self._keepalives,
                   keepalive_errors=self._ka_errors, keepalive_hz=self.keepalive_hz,
                   commander=self._opstate.get("commander"), message=self._opstate.get("message"))
        return out

    def _live_stats(self, timeout: float) -> dict:
        got = self._query("stats", timeout) if self._lost_message() is None else None
        if got is not None:
            self._server_stats = got
        s = dict(self._server_stats)
        if got is None:
            s["error"] = (f"no stats from the serving process within {timeout:g} s"
                          + (" (the figures are the last received)" if self._server_stats else ""))
        s["fault"] = self.fault
        s["link"] = self._link()
        return s

    def stats(self) -> dict:
        """The serving device's ``stats()`` (its servo timing and ``serve``: the server's status)
        plus ``link``: ``latency_p50_us``/``latency_p99_us``/``latency_max_us`` (one-way, over the
        last LATENCY_WINDOW samples), ``received``, ``lost`` (tick gaps), ``age_s`` (since the last
        sample), the commands and keepalives sent; once closed, those at close."""
        if self._closed:
            return dict(self._final.get("stats") or {})
        return self._live_stats(self.timeout)

    def info(self) -> DeviceInfo:
        """The served device's identity: ``transport`` "zenoh", ``url`` this URL, ``extra`` the
        serving URL and transport, namespace, domain, server version, command timeout."""
        return self._info

    def record(self, path: Any, **options: Any) -> Any:
        """Record every received tick to an MCAP file with the standard recorder (a context
        manager); a tick lost on the link is a tick missing in the file."""
        self._check_open("record()")
        from ..device import check_options, record_options
        from ..record import Recorder
        check_options("record", options, record_options())
        return Recorder(self, path, **options)

    def serve(self, *, listen: Sequence[str] = (), connect: Sequence[str] = (), namespace: str = "/omni",
              domain: Optional[int] = None, zenoh_config: Optional[str] = None,
              tls_ca: Optional[str] = None, tls_cert: Optional[str] = None, tls_key: Optional[str] = None,
              rate: Optional[float] = None, decimation: Optional[dict] = None,
              command_timeout: Optional[float] = 0.05, ramp: float = 0.02,
              node_name: str = "hapticbridge", commands: bool = True, insecure: bool = False,
              command_subjects: Sequence[str] = (), ros2dds: bool = False) -> Any:
        """Local-only: NotLocal (the device is served already, by the process that owns it)."""
        served = self._info.extra.get("served_url") or "its owner"
        raise NotLocal(f"this device is already served by {served!r} as {self.namespace} (domain {self.domain}); "
                       f"serve the device where it is opened (dev.serve(...) or `hapticbridge serve URL` in the "
                       f"process that owns it): every process that can reach it can open {self.url!r} too")

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"fault={self.fault!r}"
        return f"<RemoteDevice {self.url!r} {state}>"
