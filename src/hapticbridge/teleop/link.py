"""The teleop link: a handshake, then authenticated, replay-checked datagrams over UDP or in memory.

``Link`` turns states into packets (packet.py) and back, on an *endpoint*:
``UdpEndpoint`` (a non-blocking socket) or a ``memory_pair()`` of in-process
endpoints (lock-step tests).

Sessions (handshake.py): the leader sends a HELLO with a fresh nonce, the
follower answers with a REPLY carrying a session id and a fresh nonce of its
own, and both derive the session's keys from the pre-shared key and both
nonces (HKDF-SHA256). All of it happens inside ``send()`` and ``poll()``:
until a session is set up ``send()`` sends the HELLO instead (the leader, at
most every ``handshake_interval`` s; the follower nothing) and returns
False, and ``poll()`` answers and takes handshake datagrams itself. The
follower takes the session when the first state packet verifies under its
key; a listening follower then locks onto that sender. A leader that hears
nothing for ``session_timeout`` s starts a new handshake, still sending in
the old session until the REPLY comes (a restarted follower); a follower
answers a new HELLO from its peer at any time and from another address after
``session_timeout`` s of silence (a restarted leader), and switches when the
new session's first packet verifies. Nothing made under another session's
key, or replayed from one, is ever accepted. (A limit: a follower keeps at most
``MAX_PENDING`` answered handshakes, so recorded HELLOs replayed from many
source addresses faster than a round trip can keep a listening follower from
establishing a session for as long as they last; they never take one over,
and once a session is established its connected socket no longer hears them.)

Every received datagram goes through, in order:

1. the peer check: a link with a fixed peer drops datagrams from any other
   address; a listening link drops them while its peer is live
   (``foreign_peer``). On a ``UdpEndpoint`` the kernel does it first: the
   socket is connected to the peer (a fixed one from the start, a listening
   follower's once its session's first packet verifies, until
   ``session_timeout`` s of silence), so another address's datagrams are never
   queued, read or counted here (only those queued before the lock are);
2. size, magic, version (``malformed``, ``bad_version``);
3. the session: a state packet must carry the id of this link's session or
   of a handshake this follower answered (``foreign_session``); a REPLY must
   answer this leader's HELLO (``foreign_session``);
4. HMAC with that session's key (the pre-shared one for a handshake), finite
   numbers, fields (``unauthenticated``, ``malformed``);
5. the kind: a leader accepts follower packets and REPLYs, a follower leader
   packets and HELLOs (``wrong_kind``);
6. the sequence window: a seq already seen is ``replayed``; one older than
   the newest accepted is ``stale`` (reordered: the newer state already
   won). Only the newest packet of a poll is acted on.

``counters``: ``received`` = ``accepted`` (state packets) + ``handshake``
(authentic handshake datagrams, answered, taken or repeated) + the drops by
reason; ``sent`` (state packets) and ``handshake_sent``. Drops are never
acted on.

Security: ``bind`` defaults to 127.0.0.1; binding or sending to a
non-loopback address without a key raises ``TeleopSecurityError``. Without a
key a loopback link uses ``packet.LOOPBACK_KEY`` (integrity only), with the
same handshake.
"""
from __future__ import annotations

import collections
import errno
import ipaddress
import os
import socket
import struct
import sys
import time
from typing import Any, Callable, List, Optional, Sequence, Tuple

from ..errors import HapticBridgeError
from .handshake import HANDSHAKE_INTERVAL, HANDSHAKE_SIZE, KIND_HELLO, NONCE_SIZE, HandshakeCodec
from .impair import Impairment
from .packet import (KIND_FOLLOWER, KIND_LEADER, LOOPBACK_KEY, MAGIC, PACKET_SIZE, VERSION, Packet,
                     PacketCodec, PacketError)

__all__ = ["Link", "UdpEndpoint", "MemoryEndpoint", "memory_pair", "TeleopSecurityError",
           "DROP_REASONS", "parse_address", "is_loopback"]

DROP_REASONS = ("malformed", "bad_version", "unauthenticated", "foreign_peer", "wrong_kind",
                "foreign_session", "replayed", "stale")
WINDOW = 64
_RING = 1024
#: handshakes a follower keeps answered at once (the oldest is forgotten first)
MAX_PENDING = 8
_SESSION_ID = struct.Struct("<I")


class TeleopSecurityError(HapticBridgeError, PermissionError):
    """The link refuses an unsafe configuration (a non-loopback address without a key)."""


def parse_address(text: str, default_host: str = "127.0.0.1") -> tuple:
    """``"HOST:PORT"``, ``":PORT"`` or ``"PORT"`` → (host, port); IPv6 as ``[::1]:PORT``."""
    s = str(text).strip()
    host, port = default_host, s
    if s.startswith("["):
        end = s.find("]")
        if end < 0 or s[end + 1:end + 2] != ":":
            raise ValueError(f"bad address {text!r}: use [IPv6]:PORT")
        host, port = s[1:end], s[end + 2:]
    elif ":" in s:
        host, port = s.rsplit(":", 1)
        host = host or default_host
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"bad address {text!r}: the port must be a number (HOST:PORT)") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"bad address {text!r}: port {p} is outside 0..65535")
    return host, p


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) resolves to loopback only."""
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            infos = socket.getaddrinfo(host, None)
        except OSError:
            return False
        return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


# -- endpoints ---------------------------------------------------------------------------
#: Linux's SO_MEMINFO (not in Python's socket module): the socket's memory counters, the last
#: of its 9 (SK_MEMINFO_DROPS) the datagrams dropped at its full receive buffer
_SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55 if sys.platform.startswith("linux") else None)


class UdpEndpoint:
    """A non-blocking UDP socket bound to ``bind`` (host, port); port 0 picks one.

    ``connect(peer)`` ties the socket to one remote address: the kernel then
    delivers only that address's datagrams to it (a datagram from any other
    address finds no socket and is dropped in the kernel, never queued, read
    or woken for; Linux answers it with an ICMP port unreachable, rate-limited).
    ``disconnect()`` unties it (any address is heard again)."""

    def __init__(self, bind: tuple = ("127.0.0.1", 0)) -> None:
        host, port = bind
        fam = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(fam, socket.SOCK_DGRAM)
        try:
            self.sock.setblocking(False)
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise
        self.address = self.sock.getsockname()[:2]
        self.send_errors = 0
        self.connected: Optional[tuple] = None   # the remote (host, port) the socket is tied to
        self.full = False                        # the last recv() stopped at max_datagrams

    def connect(self, peer: tuple) -> None:
        """Hear only ``peer`` (host, port) from now on (the kernel drops every other sender)."""
        self.sock.connect(tuple(peer)[:2])
        self.connected = tuple(self.sock.getpeername()[:2])

    def disconnect(self) -> None:
        """Hear every sender again: a connect with AF_UNSPEC, then the bound (host, port) again
        where the kernel gave up a port it picked (bound to port 0); a new socket on the same
        address where AF_UNSPEC is refused. Raises OSError if the port was taken meanwhile."""
        if self.connected is None:
            return
        if _unspec_connect(self.sock):
            if self.sock.getsockname()[1] != self.address[1]:
                # bound to port 0, the kernel's port is given up with the association: take it back
                self.sock.bind(self.address)
        else:
            old = self.sock
            new = socket.socket(old.family, socket.SOCK_DGRAM)
            new.setblocking(False)
            old.close()
            new.bind(self.address)
            self.sock = new
        self.connected = None

    def send(self, data, addr: tuple) -> None:
        try:
            if self.connected is not None and tuple(addr) == self.connected:
                try:
                    self.sock.send(data)
                except ConnectionRefusedError:
                    # an earlier datagram's ICMP port unreachable (a connected socket reports it
                    # once, in place of sending this one): the peer was down; try this one anew
                    self.sock.send(data)
            else:
                self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.send_errors += 1          # the kernel buffer is full: a lost datagram
        except OSError as exc:             # e.g. ECONNREFUSED from an earlier ICMP: the peer is down
            if exc.errno not in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                raise
            self.send_errors += 1

    def recv(self, max_datagrams: Optional[int] = None) -> list:
        """The waiting datagrams as (data, (host, port)), at most ``max_datagrams`` (None: all);
        ``full`` then says whether it stopped there (more may be waiting)."""
        out: List[Tuple[bytes, Tuple[Any, ...]]] = []
        recvfrom, size = self.sock.recvfrom, PACKET_SIZE + 64
        n = -1 if max_datagrams is None else int(max_datagrams)
        while len(out) != n:
            try:
                data, addr = recvfrom(size)
            except (BlockingIOError, InterruptedError):
                self.full = False
                return out
            except ConnectionRefusedError:  # ICMP from a previous send; nothing to read
                continue
            out.append((data, addr[:2]))
        self.full = True
        return out

    def kernel_drops(self) -> Optional[int]:
        """Datagrams the kernel dropped at this socket's full receive buffer (Linux), else None.
        (Datagrams a connected socket refuses are not among them: they never reach it.)"""
        if _SO_MEMINFO is None:
            return None
        try:
            info = self.sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 36)
        except OSError:
            return None
        return int.from_bytes(info[32:36], sys.byteorder) if len(info) >= 36 else None

    def wait(self, timeout: float) -> bool:
        """Block up to ``timeout`` s for a datagram (tools; never on the servo path)."""
        import select
        r, _, _ = select.select([self.sock], [], [], timeout)
        return bool(r)

    def close(self) -> None:
        self.sock.close()


def _unspec_connect(sock: socket.socket) -> bool:
    """Dissolve a UDP socket's association: connect() to an address of family AF_UNSPEC (POSIX;
    Python's connect() cannot express it). False where it is refused."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        addr = ctypes.create_string_buffer(32 if sock.family == socket.AF_INET6 else 16)
        # sa_family = AF_UNSPEC (0): the buffer is zeroed
        return libc.connect(sock.fileno(), addr, len(addr)) == 0 or ctypes.get_errno() == errno.EAFNOSUPPORT
    except (OSError, AttributeError):
        return False


class MemoryEndpoint:
    """One end of an in-process datagram pipe (see ``memory_pair``)."""

    def __init__(self, address: tuple) -> None:
        self.address = address
        self.inbox: collections.deque = collections.deque()
        self.peer: Optional["MemoryEndpoint"] = None
        self.send_errors = 0
        self.network: dict = {}
        self.full = False

    def send(self, data, addr: tuple) -> None:
        target = self.network.get(tuple(addr))
        if target is None:
            self.send_errors += 1
            return
        target.inbox.append((bytes(data), self.address))

    def recv(self, max_datagrams: Optional[int] = None) -> list:
        """The waiting datagrams, at most ``max_datagrams`` (None: all); ``full`` as UdpEndpoint's."""
        inbox = self.inbox
        if max_datagrams is None or len(inbox) <= max_datagrams:
            out = list(inbox)
            inbox.clear()
            self.full = max_datagrams is not None and len(out) == max_datagrams
            return out
        out = [inbox.popleft() for _ in range(max_datagrams)]
        self.full = True
        return out

    def inject(self, data, addr: tuple) -> None:
        """Deliver a datagram as if it came from ``addr`` (tests: forged, foreign, corrupt)."""
        self.inbox.append((bytes(data), tuple(addr)))

    def close(self) -> None:
        self.network.pop(self.address, None)


def memory_pair() -> tuple:
    """Two connected in-process endpoints, addresses ("mem", 1) and ("mem", 2)."""
    net: dict = {}
    a, b = MemoryEndpoint(("mem", 1)), MemoryEndpoint(("mem", 2))
    for e in (a, b):
        e.network = net
        net[e.address] = e
    return a, b


# -- the link ----------------------------------------------------------------------------
class _Pending:
    """A handshake a follower answered: its REPLY, and the session keys once a packet needs them."""

    __slots__ = ("session", "leader_nonce", "follower_nonce", "addr", "reply", "replied_at", "rx", "tx")

    def __init__(self, session: int, leader_nonce: bytes, follower_nonce: bytes, addr: tuple,
                 reply: bytes) -> None:
        self.session, self.leader_nonce, self.follower_nonce = session, leader_nonce, follower_nonce
        self.addr, self.reply = addr, reply
        self.replied_at = -float("inf")
        self.rx: Optional[PacketCodec] = None
        self.tx: Optional[PacketCodec] = None


class ReplayWindow:
    """The sequence/replay window of a receiving side (``Link``, ``zenoh_link.ZenohLink``):
    ``top`` is the newest accepted seq, bit i of ``bitmap`` says seq ``top - i`` was accepted
    (``WINDOW`` seqs); a refused seq is counted through the side's ``_drop``."""

    top: int
    bitmap: int

    def _drop(self, reason: str, detail: str) -> None:
        raise NotImplementedError

    def _window(self, seq: int) -> bool:
        """Whether ``seq`` is new: slide the window to it, or count it replayed/stale."""
        top = self.top
        if seq > top:
            shift = seq - top
            self.bitmap = ((self.bitmap << shift) | 1) & ((1 << WINDOW) - 1) if shift < WINDOW else 1
            self.top = seq
            return True
        d = top - seq
        if d < WINDOW and (self.bitmap >> d) & 1:
            self._drop("replayed", f"seq {seq} was already accepted")
        elif d >= WINDOW:
            self._drop("stale", f"seq {seq} is older than the replay window (newest {top})")
        else:
            self.bitmap |= 1 << d
            self._drop("stale", f"seq {seq} arrived after the newer {top}")
        return False


class Link(ReplayWindow):
    """One side of a teleop link.

    ``kind``: what this side sends (``KIND_LEADER`` or ``KIND_FOLLOWER``); it
    accepts the other kind. The leader starts every session's handshake (it
    needs a ``peer``); a follower answers. ``peer``: the remote (host, port),
    or None to listen and lock onto the first leader that completes a
    handshake. ``key``: the pre-shared key (bytes) or None (loopback only).
    ``clock``: seconds for silence, echo, handshake resends and impairment
    (default ``time.monotonic``; lock-step: the device time).
    ``impairment``: an Impairment applied to what this side sends.
    ``session_timeout`` (s): the silence after which a leader starts a new
    handshake and a listening follower answers another address.
    ``handshake_interval`` (s): how often a HELLO is resent until answered.
    """

    def __init__(self, endpoint, *, kind: int, peer: Optional[tuple] = None, key: Optional[bytes] = None,
                 clock: Callable[[], float] = time.monotonic, impairment: Optional[Impairment] = None,
                 session_timeout: float = 1.0, handshake_interval: float = HANDSHAKE_INTERVAL) -> None:
        if kind not in (KIND_LEADER, KIND_FOLLOWER):
            raise ValueError(f"kind must be KIND_LEADER or KIND_FOLLOWER, got {kind!r}")
        for name, v in (("session_timeout", session_timeout), ("handshake_interval", handshake_interval)):
            if not (v > 0.0 and v < float("inf")):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        self.endpoint = endpoint
        self.kind = kind
        self.expect = KIND_FOLLOWER if kind == KIND_LEADER else KIND_LEADER
        self.peer = tuple(peer) if peer is not None else None
        self.fixed_peer = peer is not None
        if key is None:
            for host in [endpoint.address[0]] + ([self.peer[0]] if self.peer else []):
                if isinstance(endpoint, UdpEndpoint) and not is_loopback(str(host)):
                    raise TeleopSecurityError(
                        f"refusing a teleop link on the non-loopback address {host!r} without a key: "
                        f"set $HAPTICBRIDGE_TELEOP_KEY or pass a key file")
            key = LOOPBACK_KEY
        self.authenticated = key is not LOOPBACK_KEY
        self.handshake = HandshakeCodec(key)     # checks the key; imports cryptography's HKDF here
        self.clock = clock
        self.impairment = impairment
        self.session_timeout = float(session_timeout)
        self.handshake_interval = float(handshake_interval)
        self.seq = 0
        self.counters = {"sent": 0, "received": 0, "accepted": 0, "handshake": 0, "handshake_sent": 0}
        for r in DROP_REASONS:
            self.counters[r] = 0
        self.last_error: dict = {}
        self.sessions = 0                        # sessions set up so far
        # the session: its id (the same both ways), its keys (one codec a direction)
        self.session: Optional[int] = None
        self.remote_session: Optional[int] = None   # == session (kept for the sides and callers)
        self._tx: Optional[PacketCodec] = None
        self._rx: Optional[PacketCodec] = None
        self._nonces: tuple = (None, None)       # (leader nonce, follower nonce) of the session
        self._heard = -float("inf")              # link clock: session set up, or last accepted packet
        # leader: the handshake under way
        self._hs_nonce: Optional[bytes] = None
        self._hello: Optional[bytes] = None
        self._hello_at = -float("inf")
        # follower: the handshakes answered, by session id and by (leader nonce, address)
        self._pending: dict = {}
        self._by_hello: dict = {}
        self._offpeer: list = []                 # (due, data, addr): replies to a not-yet peer
        # receive state
        self.top = 0                    # newest accepted seq
        self.bitmap = 0                 # bit i: seq top - i was accepted
        self.last_rx: float = -float("inf")
        self.latest: Optional[Packet] = None
        self.echo_seq = 0
        self._echo_at = 0.0
        # round trip from echoes: send time of each own seq (a ring)
        self._sent_seq = [0] * _RING
        self._sent_t = [0.0] * _RING
        self.last_rtt: Optional[float] = None
        self.last_one_way_wall: Optional[float] = None
        if self.peer is not None:              # fixed_peer
            self._tie(self.peer)               # only the peer's datagrams reach this socket

    # -- the socket's peer ---------------------------------------------------------------
    @property
    def tied(self) -> Optional[tuple]:
        """The remote address the endpoint's socket is connected to (only its datagrams reach
        this link: the kernel drops the rest), or None."""
        return getattr(self.endpoint, "connected", None)

    def _tie(self, addr: tuple) -> None:
        connect = getattr(self.endpoint, "connect", None)
        if connect is None or self.tied == addr:
            return
        try:
            connect(addr)
        except OSError as exc:          # e.g. a name that does not resolve: the peer check still filters
            self.last_error["connect"] = f"could not connect the socket to {addr}: {exc}"

    def _untie(self) -> None:
        """A listening link whose session went silent: hear any address again (a restarted leader
        may come from a new one)."""
        disconnect = getattr(self.endpoint, "disconnect", None)
        if disconnect is not None:
            disconnect()

    # -- the session ---------------------------------------------------------------------
    @property
    def established(self) -> bool:
        """Whether a session is set up (states flow)."""
        return self.session is not None

    @property
    def handshake_state(self) -> str:
        """``"established"``, ``"rekeying"`` (a leader's new handshake under way beside the
        session), ``"handshaking"`` (a leader waiting for a REPLY), ``"answered"`` (a follower
        waiting for the first packet of a handshake it answered) or ``"waiting"``."""
        if self.session is not None:
            return "rekeying" if self._hs_nonce is not None else "established"
        if self.kind == KIND_LEADER:
            return "handshaking" if self._hs_nonce is not None else "waiting"
        return "answered" if self._pending else "waiting"

    def _set_session(self, session: int, leader_nonce: bytes, follower_nonce: bytes, tx: PacketCodec,
                     rx: PacketCodec, now: float) -> None:
        self.session = self.remote_session = session
        self._tx, self._rx = tx, rx
        self._nonces = (leader_nonce, follower_nonce)
        self._heard = now
        self.top, self.bitmap = 0, 0
        self.echo_seq, self._echo_at = 0, now
        self.sessions += 1

    def _hello_due(self, now: float, peer: tuple) -> None:
        """Leader: start a handshake if none is under way; (re)send its HELLO to ``peer`` when due."""
        if self._hs_nonce is None or self._hello is None:   # both set and cleared together
            self._hs_nonce = os.urandom(NONCE_SIZE)
            self._hello = self.handshake.hello(self._hs_nonce)
            self._hello_at = -float("inf")
        if now - self._hello_at >= self.handshake_interval:
            self._hello_at = now
            self._send_handshake(self._hello, peer, now)

    def _send_handshake(self, data: bytes, addr: tuple, now: float) -> None:
        """Through the impairment to the peer; to another address delayed by its delay only."""
        self.counters["handshake_sent"] += 1
        imp = self.impairment
        if imp is None:
            self.endpoint.send(data, addr)
        elif addr == self.peer:
            imp.submit(data, now)
            self.flush(now)
        elif imp.delay:
            self._offpeer.append((now + imp.delay, data, addr))
        else:
            self.endpoint.send(data, addr)

    def wait_established(self, timeout: float) -> bool:
        """Block up to ``timeout`` s (wall clock) for a session, handshaking as needed (tools and
        clients on a UdpEndpoint; never on the servo path). A follower needs the leader's
        first packet: it stays in ``latest``."""
        end = time.monotonic() + timeout
        wait = getattr(self.endpoint, "wait", None)
        while not self.established:
            if self.kind == KIND_LEADER and self.peer is not None:
                self._hello_due(self.clock(), self.peer)
            self.poll()
            if self.established:
                break
            left = end - time.monotonic()
            if left <= 0:
                return False
            if wait is not None:
                wait(min(left, self.handshake_interval / 5))
        return True

    # -- sending -------------------------------------------------------------------------
    def send(self, t_device: float, position: Sequence[float], velocity: Sequence[float],
             force: Sequence[float], *, orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
             energy_in: float = 0.0, buttons: int = 0, flags: int = 0) -> bool:
        """Send one state (SI units). Returns False when there is no session (or peer) yet: a
        leader then sends its HELLO (at most every ``handshake_interval`` s) instead."""
        now = self.clock()
        self.flush(now)
        if self.peer is None:
            return False
        if self.kind == KIND_LEADER and (self.session is None or self._hs_nonce is not None
                                         or now - self._heard > self.session_timeout):
            self._hello_due(now, self.peer)   # the first handshake, or a new one after silence
        codec, session = self._tx, self.session   # set together by _set_session
        if codec is None or session is None:
            return False
        self.seq += 1
        seq = self.seq
        i = seq % _RING
        self._sent_seq[i], self._sent_t[i] = seq, now
        age = now - self._echo_at if self.echo_seq else 0.0
        p, o, v, f = position, orientation, velocity, force
        data = codec.encode(self.kind, session, seq, time.monotonic(), float(t_device),
                            p[0], p[1], p[2], o[0], o[1], o[2], o[3], v[0], v[1], v[2],
                            f[0], f[1], f[2], float(energy_in), int(buttons), int(flags),
                            self.echo_seq, age)
        self.counters["sent"] += 1
        if self.impairment is not None:
            self.impairment.submit(data, now)
            self.flush(now)
        else:
            self.endpoint.send(data, self.peer)
        return True

    def flush(self, now: Optional[float] = None) -> None:
        """Send the impaired datagrams whose time has come."""
        off = self._offpeer
        if off:
            now = self.clock() if now is None else now
            due = [x for x in off if x[0] <= now + 1e-12]
            if due:
                off[:] = [x for x in off if x[0] > now + 1e-12]
                for _, data, addr in due:
                    self.endpoint.send(data, addr)
        imp = self.impairment
        if imp is None or self.peer is None or not len(imp):
            return
        for data in imp.due(self.clock() if now is None else now):
            self.endpoint.send(data, self.peer)

    # -- receiving -----------------------------------------------------------------------
    def _drop(self, reason: str, detail: str) -> None:
        self.counters[reason] += 1
        self.last_error[reason] = detail

    def poll(self, max_datagrams: Optional[int] = None) -> Optional[Packet]:
        """Read the waiting datagrams (at most ``max_datagrams``; None: all); returns the newest
        accepted packet of this poll, or None. ``latest`` keeps the newest ever accepted.
        Handshake datagrams are answered and taken here. A listening link whose peer has been
        silent for ``session_timeout`` s unties its socket from that peer first."""
        now = self.clock()
        self.flush(now)
        if not self.fixed_peer and now - self.last_rx >= self.session_timeout and self.tied is not None:
            self._untie()
        newest = None
        for data, addr in self.endpoint.recv(max_datagrams):
            self.counters["received"] += 1
            addr = tuple(addr)
            if (self.peer is not None and addr != self.peer
                    and (self.fixed_peer or now - self.last_rx < self.session_timeout)):
                self._drop("foreign_peer", f"datagram from {addr}, the peer is {self.peer}")
                continue
            n = len(data)
            if n == PACKET_SIZE:
                pkt = self._on_state(data, addr, now)
                if pkt is not None:
                    newest = pkt
            elif n == HANDSHAKE_SIZE:
                self._on_handshake(data, addr, now)
            else:
                self._drop("malformed", f"a teleop datagram is {PACKET_SIZE} or {HANDSHAKE_SIZE} bytes, got {n}")
        return newest

    def _on_state(self, data, addr: tuple, now: float) -> Optional[Packet]:
        sid = _SESSION_ID.unpack_from(data, 4)[0]
        pend = None
        codec = self._rx
        if sid != self.session or codec is None:   # else the usual case: decode() checks magic, version
            if data[:2] != MAGIC:
                self._drop("malformed", "bad magic: not a hapticbridge teleop packet")
                return None
            if data[2] != VERSION:
                self._drop("bad_version", f"packet version {data[2]}, this end speaks {VERSION}")
                return None
            pend = self._pending.get(sid)
            if pend is None:
                self._drop("foreign_session", f"session {sid:#x} is not this link's (an ended one, a replay?)")
                return None
            if pend.rx is None:        # the first packet of this handshake: derive its keys once
                k_leader, k_follower = self.handshake.session_keys(pend.leader_nonce, pend.follower_nonce)
                pend.rx, pend.tx = PacketCodec(k_leader), PacketCodec(k_follower)
            codec = pend.rx
        try:
            pkt = codec.decode(data)
        except PacketError as exc:
            self._drop(exc.reason, str(exc))
            return None
        if pkt.kind != self.expect:
            self._drop("wrong_kind", f"packet kind {pkt.kind}, expected {self.expect}")
            return None
        if pend is not None:           # the leader proved it holds the key: the new session
            self._set_session(pend.session, pend.leader_nonce, pend.follower_nonce, pend.tx, pend.rx, now)
            self._pending.clear()
            self._by_hello.clear()
        if not self._window(pkt.seq):
            return None
        if not self.fixed_peer:
            self.peer = addr                       # lock onto this sender
            if self.tied != addr:
                self._tie(addr)                    # the kernel drops everyone else's datagrams
        self.counters["accepted"] += 1
        self.last_rx = self._heard = now
        self.echo_seq, self._echo_at = pkt.seq, now
        self.latest = pkt
        self.last_one_way_wall = time.monotonic() - pkt.t_wall
        e = pkt.echo_seq
        if e and self._sent_seq[e % _RING] == e:
            self.last_rtt = now - self._sent_t[e % _RING] - pkt.echo_age
        return pkt

    def _on_handshake(self, data, addr: tuple, now: float) -> None:
        try:
            kind, sid, nl, nf = self.handshake.decode(data)
        except PacketError as exc:
            self._drop(exc.reason, str(exc))
            return
        if kind == KIND_HELLO:
            if self.kind != KIND_FOLLOWER:
                self._drop("wrong_kind", "a HELLO reached a leader")
                return
            self.counters["handshake"] += 1
            if nl == self._nonces[0]:
                return                 # a late copy of this session's HELLO: answered already
            pend = self._by_hello.get((nl, addr))
            if pend is None:           # a new handshake: a fresh nonce, a session id of its own
                while True:
                    sid = int.from_bytes(os.urandom(4), "little")
                    if sid and sid != self.session and sid not in self._pending:
                        break
                nf = os.urandom(NONCE_SIZE)
                pend = _Pending(sid, nl, nf, addr, self.handshake.reply(sid, nl, nf))
                self._pending[sid] = pend
                self._by_hello[(nl, addr)] = pend
                if len(self._pending) > MAX_PENDING:
                    old = self._pending.pop(next(iter(self._pending)))
                    self._by_hello.pop((old.leader_nonce, old.addr), None)
            if now - pend.replied_at >= self.handshake_interval:
                pend.replied_at = now
                self._send_handshake(pend.reply, addr, now)
            return
        if self.kind != KIND_LEADER:   # a REPLY
            self._drop("wrong_kind", "a REPLY reached a follower")
            return
        if self._hs_nonce is not None and nl == self._hs_nonce:
            self.counters["handshake"] += 1
            k_leader, k_follower = self.handshake.session_keys(nl, nf)
            self._hs_nonce = self._hello = None
            self._set_session(sid, nl, nf, PacketCodec(k_leader), PacketCodec(k_follower), now)
        elif nl == self._nonces[0] and sid == self.session:
            self.counters["handshake"] += 1          # a copy of the REPLY that set up this session
        else:
            self._drop("foreign_session", "a REPLY to another HELLO (an ended handshake, a replay?)")

    # -- status --------------------------------------------------------------------------
    def silence(self) -> float:
        """Seconds (link clock) since the last accepted packet; inf before the first."""
        return self.clock() - self.last_rx

    @property
    def drops(self) -> dict:
        """Dropped datagrams by reason."""
        return {r: self.counters[r] for r in DROP_REASONS}

    @property
    def address(self) -> tuple:
        return self.endpoint.address

    def close(self) -> None:
        self.endpoint.close()

    def __repr__(self) -> str:
        side = "leader" if self.kind == KIND_LEADER else "follower"
        return (f"<Link {side} {self.address} → {self.peer} {self.handshake_state} "
                f"accepted={self.counters['accepted']}>")
