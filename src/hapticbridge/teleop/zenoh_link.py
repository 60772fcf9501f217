"""Teleoperation over Zenoh: the leader and follower states on two keys, security from Zenoh's TLS.

``ZenohLink(role, listen=..., connect=...)`` is one side's end of a teleop
link on a Zenoh session (``net/session.open_session``). It has the servo
side's interface of ``io.LinkIO`` (``take``, ``post``, ``kick``,
``silence``, ``status``, ``start``, ``stop``), so ``Leader`` and ``Follower``
take it where they take a UDP ``Link``:

    link = ZenohLink("follower", listen=("tcp/127.0.0.1:7447",))
    Follower(dev, link, clutch=0).attach()
    # another process or machine:
    link = ZenohLink("leader", connect=("tcp/127.0.0.1:7447",))
    Leader(dev, link).attach()

Keys (``<ns>`` = the namespace without its leading slash, default ``omni``)::

    hapticbridge/<domain>/teleop/<ns>/leader     the leader's state, one sample a tick
    hapticbridge/<domain>/teleop/<ns>/follower   the follower's state and feedback force

The servo tick never calls Zenoh, and no Python code of the link runs while a
tick runs. ``post()`` stores this tick's state as one tuple; the servo tap
``kick`` (run after the tick's output is written) releases a lock an I/O
thread waits on, and that thread, while the servo thread sleeps until its next
tick, encodes and publishes it, then reads the samples Zenoh's own threads
queued meanwhile (a ring of ``RX_RING`` in Rust, no Python callback: one
would take the GIL in the middle of ticks), checks each and swaps the newest
accepted state into a slot, an immutable tuple ``(n, state, sender session,
arrival time)``; ``take()`` compares ``n`` with the one it took last and
allocates nothing. Cost, as the UDP link's I/O thread: a sample is read after
the tick following its arrival, up to one period later. More than ``RX_RING``
samples between two reads (a stalled process): the oldest are dropped by the
ring, uncounted (only the newest state is acted on anyway).

Payload: one fixed little-endian struct, ``STATE_FORMAT``, 180 bytes::

    offset size field
    0      2    magic b"HZ"
    2      1    version (``VERSION``)
    3      1    kind: 1 = leader state, 2 = follower state
    4      8    session: the sender's session id (uint64, random, non-zero, new for every ZenohLink)
    12     8    seq: the sender's sample counter, from 1, +1 a sample (uint64)
    20     8    t_wall: sender's wall clock (``time.time()``) at publish (s)
    28     8    t_device: sender's device time of the tick (s)
    36     24   position (x, y, z) m, base frame of the SENDER's device
    60     32   orientation quaternion (x, y, z, w) of the stylus
    92     24   velocity (m/s)
    116    24   force (N): leader = force it rendered; follower = feedback force,
                 already mapped into the leader's frame and scaled
    140    8    energy_in (J): the sender's cumulative passivity INPUT energy (what the
                 receiving port's controller compares its own output with; follower: in
                 leader-equivalent units, see passivity.py)
    148    8    energy_out (J): the sender's cumulative OUTPUT energy (with both sides'
                 energy_in and energy_out either end knows the network's observed energy,
                 E_obs = ΣE_in − ΣE_out, the passivity observer of the whole channel)
    156    4    buttons (bitmask)
    160    4    flags (packet.FLAG_*)
    164    8    echo_seq: the newest seq the sender accepted from its peer (0: none)
    172    8    echo_age: seconds between accepting echo_seq and this publish

Every received sample goes through, in order (drops counted by reason, as the
UDP link's ``DROP_REASONS``; never acted on):

0. the key: exactly the peer's (``malformed``): a wildcard put overlapping it
   (``hapticbridge/**``) reaches the subscription, and Zenoh's access control
   (``command_subjects``) applies only to the keys its rules include;
1. size and magic (``malformed``), version (``bad_version``);
2. kind: the other side's (``wrong_kind``);
3. finite numbers, seq ≥ 1, session ≠ 0 (``malformed``);
4. the sender's session: the first one heard is taken; another one is taken
   only after the current one has been silent for ``session_timeout`` s (a
   restarted peer: the sides then reset the remote energy they hold); one
   that ended (was replaced) is never taken again (``foreign_session``); a
   second sender while the current one is live is ``foreign_session``;
5. the sequence window (as the UDP link's): a seq already accepted is
   ``replayed``; one older than the newest accepted is ``stale``.

Security: no MAC of ours. Off the machine the link is Zenoh's TLS with
mutual authentication (``tls/HOST:PORT`` endpoints and ``tls_ca``, ``tls_cert``,
``tls_key``), which also makes a replay of captured traffic impossible; the
checks above keep a restarted or duplicated publisher from confusing the
sides. ``net.session`` refuses a session that reaches off this machine over
anything else (``NetError``) unless ``insecure=True``; ``command_subjects``
(certificate common names) lets Zenoh's access control take the teleop keys'
samples only from those peers (``net.session.command_keys``). The UDP link
(link.py) stays for direct LAN use.
"""
from __future__ import annotations

import collections
import os
import struct
import threading
import time
from dataclasses import dataclass
from math import isfinite
from typing import Any, Callable, Optional, Sequence, Tuple, Union

from ..errors import PacketError
from .io import ServoSlot
from .link import DROP_REASONS, WINDOW, ReplayWindow  # noqa: F401  (WINDOW: the same window as Link's)
from .packet import KIND_FOLLOWER, KIND_LEADER, Packet

__all__ = ["ZenohLink", "ZenohState", "STATE_FORMAT", "STATE_SIZE", "VERSION", "MAGIC", "IO_MODES", "RX_RING",
           "teleop_key", "encode_state", "decode_state"]

MAGIC = b"HZ"
VERSION = 1
STATE_FORMAT = "<2sBBQQdd3d4d3d3dddIIQd"
_STATE = struct.Struct(STATE_FORMAT)
STATE_SIZE = _STATE.size
IO_MODES = ("auto", "thread", "tick")
ROLES = {"leader": KIND_LEADER, "follower": KIND_FOLLOWER}
_RING = 1024
#: received samples Zenoh queues between two reads of the I/O thread (the oldest dropped beyond)
RX_RING = 64
#: ended sender sessions remembered (their samples are never taken again)
_ENDED = 32
_FLOAT_FIELDS = slice(5, 22)     # t_wall .. energy_out in the unpacked tuple (echo_age: 25)
#: the received slot: (states taken so far, newest state, its sender session, arrival time)
_RxSlot = Tuple[int, Optional["ZenohState"], Optional[int], float]
_NO_RX: _RxSlot = (0, None, None, -float("inf"))


@dataclass(slots=True)
class ZenohState(Packet):
    """One received state (SI units; see the module doc for each field): a UDP ``Packet``'s
    fields (the attributes the sides read; ``version`` this wire's) and ``energy_out``."""

    version: int = VERSION
    energy_out: float = 0.0


def teleop_key(domain: int, namespace: str, role: str) -> str:
    """The key expression ``hapticbridge/<domain>/teleop/<ns>/<role>`` (role "leader" or "follower")."""
    if role not in ROLES:
        raise ValueError(f"role must be 'leader' or 'follower', got {role!r}")
    ns = namespace.strip("/")
    if not ns or any(c in ns for c in "*$#?") or "//" in ns:
        from ..net.session import NetError
        raise NetError(f"a teleop namespace looks like /omni (no wildcards, not empty), got {namespace!r}")
    return f"hapticbridge/{int(domain)}/teleop/{ns}/{role}"


def encode_state(kind: int, session: int, seq: int, t_wall: float, t_device: float,
                 position: Sequence[float], orientation: Sequence[float], velocity: Sequence[float],
                 force: Sequence[float], energy_in: float = 0.0, energy_out: float = 0.0,
                 buttons: int = 0, flags: int = 0, echo_seq: int = 0, echo_age: float = 0.0) -> bytes:
    """One payload (``STATE_FORMAT``): for tools, tests and other implementations."""
    p, o, v, f = position, orientation, velocity, force
    return _STATE.pack(MAGIC, VERSION, kind, session, seq, t_wall, t_device, p[0], p[1], p[2],
                       o[0], o[1], o[2], o[3], v[0], v[1], v[2], f[0], f[1], f[2],
                       energy_in, energy_out, buttons, flags, echo_seq, echo_age)


def decode_state(data: Union[bytes, bytearray, memoryview]) -> ZenohState:
    """Decode and check one payload; raises PacketError with the drop reason
    (``malformed`` or ``bad_version``; the kind is the caller's to check)."""
    n = len(data)
    if n != STATE_SIZE:
        raise PacketError("malformed", f"a zenoh teleop state is {STATE_SIZE} bytes, got {n}")
    if bytes(data[:2]) != MAGIC:
        raise PacketError("malformed", "bad magic: not a hapticbridge zenoh teleop state")
    if data[2] != VERSION:
        raise PacketError("bad_version", f"state version {data[2]}, this end speaks {VERSION}")
    f = _STATE.unpack_from(data, 0)
    if not all(isfinite(x) for x in f[_FLOAT_FIELDS]) or not isfinite(f[25]):
        raise PacketError("malformed", "the state carries a non-finite number")
    if f[4] < 1:
        raise PacketError("malformed", "sequence numbers start at 1")
    if f[3] == 0:
        raise PacketError("malformed", "session 0 is not a session")
    return ZenohState(kind=f[2], session=f[3], seq=f[4], t_wall=f[5], t_device=f[6],
                      position=f[7:10], orientation=f[10:14], velocity=f[14:17], force=f[17:20],
                      energy_in=f[20], energy_out=f[21], buttons=f[22], flags=f[23], echo_seq=f[24],
                      echo_age=f[25], version=f[1])


class ZenohLink(ServoSlot["ZenohState"], ReplayWindow):
    """One side of a teleop link over Zenoh, with the servo side's interface of ``LinkIO``.

    ``role``: "leader" (publishes leader states, takes follower states) or
    "follower". Reaching the network: ``options`` (a ``net.session.NetOptions``),
    or ``listen``/``connect`` endpoints, ``namespace``, ``domain``, ``zenoh_mode``
    (peer, client, router), ``tls_ca``/``tls_cert``/``tls_key``, ``config_file``,
    ``insecure``, ``command_subjects`` (see net/session.py) to build one; or an
    open ``session`` (then ``namespace``/``domain`` name the keys and the
    session stays the caller's). ``session_timeout`` (s): the silence of the
    current sender after which another sender session (a restarted peer) is
    taken. ``io``: "auto" or "thread" (an I/O thread publishes, woken by the
    tap ``kick``) or "tick" (``post`` publishes at once: lock-step devices only;
    it calls Zenoh inside the tick). ``idle_timeout`` (s): the I/O thread's
    longest wait. ``clock``: seconds for silence and round trips. Without an I/O
    thread, ``send(...)`` publishes a state and ``take()`` returns the newest one
    received: a plain client for other programs.
    """

    def __init__(self, role: str, *, options: Any = None, session: Any = None,
                 listen: Union[str, Sequence[str]] = (), connect: Union[str, Sequence[str]] = (),
                 namespace: Optional[str] = None, domain: Optional[int] = None, zenoh_mode: str = "peer",
                 tls_ca: Optional[str] = None, tls_cert: Optional[str] = None, tls_key: Optional[str] = None,
                 config_file: Optional[str] = None, insecure: bool = False,
                 command_subjects: Sequence[str] = (), session_timeout: float = 1.0, io: str = "auto",
                 idle_timeout: float = 0.002, clock: Callable[[], float] = time.monotonic) -> None:
        from ..net.session import NetOptions, endpoints, open_session
        if role not in ROLES:
            raise ValueError(f"role must be 'leader' or 'follower', got {role!r}")
        if io not in IO_MODES:
            raise ValueError(f"io must be one of {', '.join(IO_MODES)}, got {io!r}")
        for name, v in (("session_timeout", session_timeout), ("idle_timeout", idle_timeout)):
            if not (v > 0.0 and v < float("inf")):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        if options is None:
            kw: dict = dict(listen=endpoints([listen] if isinstance(listen, str) else listen),
                            connect=endpoints([connect] if isinstance(connect, str) else connect),
                            mode=zenoh_mode, tls_ca=tls_ca, tls_cert=tls_cert, tls_key=tls_key,
                            config_file=config_file, domain=domain, insecure=bool(insecure),
                            command_subjects=tuple(command_subjects))
            if namespace is not None:
                kw["namespace"] = namespace
            options = NetOptions.from_env(**kw)
        elif (listen or connect or any(v is not None for v in (tls_ca, tls_cert, tls_key, config_file))
              or insecure or command_subjects or zenoh_mode != "peer"):
            raise ValueError("give options=NetOptions(...) or the session keywords (listen, connect, tls_*, "
                             "config_file, insecure, command_subjects, zenoh_mode), not both")
        elif namespace is not None or domain is not None:
            options = options.with_(**{k: v for k, v in (("namespace", namespace), ("domain", domain))
                                       if v is not None})
        self.options = options
        self.role = role
        self.kind = ROLES[role]
        self.expect = KIND_FOLLOWER if self.kind == KIND_LEADER else KIND_LEADER
        other = "follower" if role == "leader" else "leader"
        self.key = teleop_key(options.domain, options.namespace, role)
        self.peer_key = teleop_key(options.domain, options.namespace, other)
        self.authenticated = bool(options.tls) if session is None else False
        self.mode = "tick" if io == "tick" else "thread"
        self.threaded = self.mode == "thread"
        self.wake = "tap"
        self.idle_timeout = float(idle_timeout)
        self.session_timeout = float(session_timeout)
        self._clock = clock
        self.clock = clock
        self.session_id = int.from_bytes(os.urandom(8), "little") or 1   # this end's sender session
        # counters: the UDP link's names (drop reasons that cannot happen here stay 0)
        self.counters: dict = {"sent": 0, "received": 0, "accepted": 0, "handshake": 0, "handshake_sent": 0}
        for r in DROP_REASONS:
            self.counters[r] = 0
        self.last_error: dict = {}
        self.sessions = 0                         # sender sessions taken so far
        self.remote_session: Optional[int] = None
        self._ended: collections.deque = collections.deque(maxlen=_ENDED)
        self.top = 0
        self.bitmap = 0
        self.latest: Optional[ZenohState] = None
        self.last_rtt: Optional[float] = None
        self.last_one_way_wall: Optional[float] = None
        self._heard = -float("inf")               # clock: last accepted sample (any thread)
        self._echo: Tuple[int, float] = (0, 0.0)  # (newest seq accepted, its arrival): for the echo
        self._sent_seq = [0] * _RING
        self._sent_t = [0.0] * _RING
        self.seq = 0
        self._buf = bytearray(STATE_SIZE)
        self._rx_lock = threading.Lock()          # poll()'s: the I/O thread's or a client's, never the tick's
        # the servo side's slots (as LinkIO's)
        self._rx: _RxSlot = _NO_RX
        self._taken = 0
        self._tx: Optional[Tuple[Any, ...]] = None
        self._sent: Optional[Tuple[Any, ...]] = None
        self.session: Optional[int] = None       # the sender session of the state last taken
        self.last_rx = -float("inf")
        self.polls = 0                            # I/O thread wakes
        self.error: Optional[BaseException] = None
        self._thread: Optional[threading.Thread] = None
        self._pump_on_take = True    # take() reads the waiting samples itself (no I/O thread)
        self._stop = False
        self._bell = threading.Lock()
        self._energy: Any = None                  # a passivity port: its energy_out goes out too
        self._closed = False
        # the network
        self._own_session = session is None
        self.zsession = open_session(options) if session is None else session
        try:
            import zenoh
            self._publisher = self.zsession.declare_publisher(
                self.key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME,
                express=True)
            self._subscriber = self.zsession.declare_subscriber(self.peer_key,
                                                                zenoh.handlers.RingChannel(RX_RING))
        except BaseException:
            self._close_session()
            raise

    # -- what the sides (leader.py, follower.py) ask of a link ----------------------------
    def servo_io(self, *, mode: str = "auto", lockstep: bool = False, passivity: Any = None) -> "ZenohLink":
        """The servo side of this link for a Leader or Follower: the link itself. ``mode``:
        "auto"/"thread" (an I/O thread publishes) or "tick" (``post`` publishes in the tick:
        lock-step only); ``passivity``: the side's passivity port, whose cumulative
        ``energy_out`` goes out beside ``energy_in``."""
        if mode not in IO_MODES:
            raise ValueError(f"mode must be one of {', '.join(IO_MODES)}, got {mode!r}")
        if mode != "auto":
            self.mode = mode
            self.threaded = mode == "thread"
        if self.mode == "tick" and not lockstep:
            raise ValueError("io='tick' publishes from inside the servo tick: for lock-step devices only "
                             "(a real-time servo thread never calls zenoh; use 'auto' or 'thread')")
        self._energy = passivity
        return self

    @property
    def address(self) -> Tuple[str, str]:
        """(this side's key, the endpoints) for display."""
        eps = self.options.listen + self.options.connect
        return self.key, ",".join(eps) or "-"

    @property
    def peer(self) -> Optional[str]:
        return self.peer_key

    @property
    def established(self) -> bool:
        """Whether a sender session of the peer has been taken."""
        return self.remote_session is not None

    def describe(self) -> str:
        """One line: the endpoints and the two keys."""
        o = self.options
        eps = ([f"listen {', '.join(o.listen)}"] if o.listen else []) + \
              ([f"connect {', '.join(o.connect)}"] if o.connect else [])
        tls = "mutual TLS" if o.tls else "no TLS"
        return (f"{'; '.join(eps) or 'no endpoint'} ({tls}), publishing {self.key}, "
                f"taking {self.peer_key}")

    # -- the servo tick's side (as LinkIO's) -------------------------------------------------
    def post(self, t, position, velocity, force, orientation, energy_in, buttons, flags) -> None:
        """Hand over this tick's state (SI units) to be published (servo thread)."""
        p, v, f, o = position, velocity, force, orientation
        src = self._energy
        tx = (t, p[0], p[1], p[2], v[0], v[1], v[2], f[0], f[1], f[2], o[0], o[1], o[2], o[3],
              energy_in, src.energy_out if src is not None else 0.0, buttons, flags)
        self._tx = tx
        if not self.threaded:
            self._send(tx)

    # -- publishing (the I/O thread, or the tick in "tick" mode) ----------------------------
    def _send(self, tx: Tuple[Any, ...]) -> None:
        self._sent = tx
        now = self._clock()
        self.seq += 1
        seq = self.seq
        i = seq % _RING
        self._sent_seq[i], self._sent_t[i] = seq, now
        echo_seq, echo_at = self._echo
        age = now - echo_at if echo_seq else 0.0
        # tx: (t, p xyz, v xyz, f xyz, o xyzw, energy_in, energy_out, buttons, flags)
        _STATE.pack_into(self._buf, 0, MAGIC, VERSION, self.kind, self.session_id, seq, time.time(),
                         float(tx[0]), tx[1], tx[2], tx[3], tx[10], tx[11], tx[12], tx[13],
                         tx[4], tx[5], tx[6], tx[7], tx[8], tx[9], float(tx[14]), float(tx[15]),
                         int(tx[16]), int(tx[17]), echo_seq, age)
        self._put(bytes(self._buf))
        self.counters["sent"] += 1

    def _put(self, payload: bytes) -> None:
        self._publisher.put(payload)

    def send(self, t_device: float, position: Sequence[float], velocity: Sequence[float] = (0.0, 0.0, 0.0),
             force: Sequence[float] = (0.0, 0.0, 0.0), *, orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
             energy_in: float = 0.0, energy_out: float = 0.0, buttons: int = 0, flags: int = 0) -> bool:
        """Publish one state now (applications and tools; not from a servo tick). True."""
        p, v, f, o = position, velocity, force, orientation
        self._send((t_device, p[0], p[1], p[2], v[0], v[1], v[2], f[0], f[1], f[2], o[0], o[1], o[2], o[3],
                    energy_in, energy_out, buttons, flags))
        return True

    # -- receiving (the I/O thread, or a client's thread) ---------------------------------
    def _drop(self, reason: str, detail: str) -> None:
        self.counters[reason] += 1
        self.last_error[reason] = detail

    def poll(self) -> Optional[ZenohState]:
        """Read the samples waiting in the subscription's ring, check each (the module doc's
        rules; drops counted) and return the newest accepted one of this poll, or None. The
        I/O thread calls it after each tick; a plain client (no I/O thread) calls it, or
        ``take()``, itself. ``latest`` keeps the newest ever accepted."""
        if self._closed:
            return None
        newest = None
        recv = self._subscriber.try_recv
        with self._rx_lock:
            now = self._clock()
            while True:
                sample = recv()
                if sample is None:
                    break
                try:
                    data = sample.payload.to_bytes()
                    key = str(sample.key_expr)
                except Exception as exc:  # noqa: BLE001 - a payload zenoh cannot hand over
                    self.counters["received"] += 1
                    self._drop("malformed", f"unreadable payload: {exc}")
                    continue
                if key != self.peer_key:    # a wildcard put overlapping it: no access control covers it
                    self.counters["received"] += 1
                    self._drop("malformed", f"published on {key!r}, not the peer's key {self.peer_key!r}")
                    continue
                st = self._receive(data, now)
                if st is not None:
                    newest = st
        return newest

    def _receive(self, data: bytes, now: float) -> Optional[ZenohState]:
        self.counters["received"] += 1
        try:
            st = decode_state(data)
        except PacketError as exc:
            self._drop(exc.reason, str(exc))
            return None
        if st.kind != self.expect:
            self._drop("wrong_kind", f"state kind {st.kind} on {self.peer_key}, expected {self.expect}")
            return None
        sid = st.session
        if sid != self.remote_session:
            if sid in self._ended:
                self._drop("foreign_session", f"session {sid:#x} has ended (a replay, a late sample?)")
                return None
            if self.remote_session is not None:
                if now - self._heard < self.session_timeout:
                    self._drop("foreign_session", f"session {sid:#x} beside the live {self.remote_session:#x}")
                    return None
                self._ended.append(self.remote_session)
            self.remote_session = sid       # the first sender, or a restarted one after silence
            self.top = self.bitmap = 0
            self.sessions += 1
        if not self._window(st.seq):
            return None
        self.counters["accepted"] += 1
        self._heard = now
        self._echo = (st.seq, now)
        self.latest = st
        self.last_one_way_wall = time.time() - st.t_wall
        e = st.echo_seq
        if e and self._sent_seq[e % _RING] == e:
            self.last_rtt = now - self._sent_t[e % _RING] - st.echo_age
        self._rx = (self._rx[0] + 1, st, sid, now)
        return st

    _pump = poll    # what take() calls without a running I/O thread (tick mode, a plain client)

    # -- the I/O thread -------------------------------------------------------------------
    def start(self) -> "ZenohLink":
        """Start the I/O thread (thread mode; a no-op in tick mode)."""
        if not self.threaded or self._thread is not None:
            return self
        if self._closed:
            raise RuntimeError("this ZenohLink is closed")
        self._start_io("hapticbridge-teleop-zenoh")
        self._pump_on_take = False
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the I/O thread (the subscription stays until ``close``). Idempotent."""
        if self._stop_io(timeout):
            self._pump_on_take = True

    def _run(self) -> None:
        acquire, timeout = self._bell.acquire, self.idle_timeout
        try:
            while not self._stop:
                acquire(True, timeout)
                if self._stop:
                    break
                self.polls += 1
                tx = self._tx
                if tx is not None and tx is not self._sent:
                    self._send(tx)
                self.poll()                 # what Zenoh queued since the last wake
        except BaseException as exc:  # noqa: BLE001 - kept for status(); the peer sees silence
            self.error = exc

    # -- status and closing ---------------------------------------------------------------
    @property
    def drops(self) -> dict:
        """Dropped samples by reason."""
        return {r: self.counters[r] for r in DROP_REASONS}

    def status(self) -> dict:
        """The I/O figures for display (any thread)."""
        lt = self.latest
        return {"io": self.mode, "io_polls": self.polls, "io_floods": 0, "kernel_dropped": None,
                "io_error": (f"{type(self.error).__name__}: {self.error}" if self.error else None),
                "link": "zenoh", "key": self.key, "peer_key": self.peer_key, "sessions": self.sessions,
                "remote_energy_in_J": lt.energy_in if lt is not None else 0.0,
                "remote_energy_out_J": lt.energy_out if lt is not None else 0.0,
                "one_way_wall_s": self.last_one_way_wall}

    def _close_session(self) -> None:
        if self._own_session:
            try:
                self.zsession.close()
            except Exception:  # noqa: BLE001 - closing what may already be gone
                pass

    def close(self) -> None:
        """Stop the I/O thread, undeclare the publisher and subscriber, close the session if it
        is this link's own. Idempotent."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        for ent in (self._subscriber, self._publisher):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._close_session()

    def __enter__(self) -> "ZenohLink":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<ZenohLink {self.role} {self.key} accepted={self.counters['accepted']}>"
