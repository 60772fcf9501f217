"""The teleop link: authenticated, replay-checked datagrams over UDP or in memory.

``Link`` turns states into packets (packet.py) and back, on an *endpoint*:
``UdpEndpoint`` (a non-blocking socket, polled from the servo tick) or a
``memory_pair()`` of in-process endpoints (lock-step tests). Every received
datagram goes through, in order:

1. the peer check: a link with a fixed peer drops datagrams from any other
   address; a listening link locks onto the first authenticated sender
   (``foreign_peer``);
2. size, magic, version, HMAC, finite numbers (``malformed``,
   ``bad_version``, ``unauthenticated``);
3. the kind: a leader accepts follower packets and vice versa (``wrong_kind``);
4. the session: the first accepted session id locks; another one is taken
   only after ``session_timeout`` of silence (a restarted peer), and an
   ended session is never taken back (a replay of it) (``foreign_session``);
5. the sequence window: a seq already seen is ``replayed``; one older than
   the newest accepted is ``stale`` (reordered: the newer state already
   won). Only the newest packet of a poll is acted on.

Every drop is counted by reason in ``counters`` and never acted on.

Security: ``bind`` defaults to 127.0.0.1; binding or sending to a
non-loopback address without a key raises ``TeleopSecurityError``. Without a
key a loopback link uses ``packet.LOOPBACK_KEY`` (integrity only).
"""
from __future__ import annotations

import collections
import errno
import ipaddress
import os
import socket
import time
from typing import Callable, Optional, Sequence

from ..errors import HapticBridgeError
from .impair import Impairment
from .packet import (KIND_FOLLOWER, KIND_LEADER, LOOPBACK_KEY, PACKET_SIZE, Packet, PacketCodec,
                     PacketError)

__all__ = ["Link", "UdpEndpoint", "MemoryEndpoint", "memory_pair", "TeleopSecurityError",
           "DROP_REASONS", "parse_address", "is_loopback"]

DROP_REASONS = ("malformed", "bad_version", "unauthenticated", "foreign_peer", "wrong_kind",
                "foreign_session", "replayed", "stale")
WINDOW = 64
_RING = 1024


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
class UdpEndpoint:
    """A non-blocking UDP socket bound to ``bind`` (host, port); port 0 picks one."""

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

    def send(self, data, addr: tuple) -> None:
        try:
            self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.send_errors += 1          # the kernel buffer is full: a lost datagram
        except OSError as exc:             # e.g. ECONNREFUSED from an earlier ICMP: the peer is down
            if exc.errno not in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                raise
            self.send_errors += 1

    def recv(self) -> list:
        out = []
        recvfrom = self.sock.recvfrom
        while True:
            try:
                data, addr = recvfrom(PACKET_SIZE + 64)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionRefusedError:  # ICMP from a previous send; nothing to read
                continue
            out.append((data, addr[:2]))

    def wait(self, timeout: float) -> bool:
        """Block up to ``timeout`` s for a datagram (tools; never on the servo path)."""
        import select
        r, _, _ = select.select([self.sock], [], [], timeout)
        return bool(r)

    def close(self) -> None:
        self.sock.close()


class MemoryEndpoint:
    """One end of an in-process datagram pipe (see ``memory_pair``)."""

    def __init__(self, address: tuple) -> None:
        self.address = address
        self.inbox: collections.deque = collections.deque()
        self.peer: Optional["MemoryEndpoint"] = None
        self.send_errors = 0
        self.network: dict = {}

    def send(self, data, addr: tuple) -> None:
        target = self.network.get(tuple(addr))
        if target is None:
            self.send_errors += 1
            return
        target.inbox.append((bytes(data), self.address))

    def recv(self) -> list:
        out = list(self.inbox)
        self.inbox.clear()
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
class Link:
    """One side of a teleop link.

    ``kind``: what this side sends (``KIND_LEADER`` or ``KIND_FOLLOWER``); it
    accepts the other kind. ``peer``: the remote (host, port), or None to
    listen and lock onto the first authenticated sender. ``key``: the
    pre-shared key (bytes) or None (loopback only). ``clock``: seconds for
    silence, echo and impairment (default ``time.monotonic``; lock-step:
    the device time). ``impairment``: an Impairment applied to what this side sends.
    """

    def __init__(self, endpoint, *, kind: int, peer: Optional[tuple] = None, key: Optional[bytes] = None,
                 clock: Callable[[], float] = time.monotonic, impairment: Optional[Impairment] = None,
                 session_timeout: float = 1.0, session: Optional[int] = None) -> None:
        if kind not in (KIND_LEADER, KIND_FOLLOWER):
            raise ValueError(f"kind must be KIND_LEADER or KIND_FOLLOWER, got {kind!r}")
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
        self.codec = PacketCodec(key)
        self.clock = clock
        self.impairment = impairment
        self.session_timeout = float(session_timeout)
        self.session = session if session is not None else (int.from_bytes(os.urandom(4), "little") or 1)
        self.seq = 0
        self.counters = {"sent": 0, "received": 0, "accepted": 0}
        for r in DROP_REASONS:
            self.counters[r] = 0
        self.last_error: dict = {}
        # receive state
        self.remote_session: Optional[int] = None
        self._retired: collections.deque = collections.deque(maxlen=64)   # ended sessions, never again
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

    # -- sending -------------------------------------------------------------------------
    def send(self, t_device: float, position: Sequence[float], velocity: Sequence[float],
             force: Sequence[float], *, orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
             energy_in: float = 0.0, buttons: int = 0, flags: int = 0) -> bool:
        """Send one state (SI units). Returns False when there is no peer yet."""
        now = self.clock()
        self.flush(now)
        if self.peer is None:
            return False
        self.seq += 1
        seq = self.seq
        i = seq % _RING
        self._sent_seq[i], self._sent_t[i] = seq, now
        age = now - self._echo_at if self.echo_seq else 0.0
        p, o, v, f = position, orientation, velocity, force
        data = self.codec.encode(self.kind, self.session, seq, time.monotonic(), float(t_device),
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
        imp = self.impairment
        if imp is None or self.peer is None or not len(imp):
            return
        for data in imp.due(self.clock() if now is None else now):
            self.endpoint.send(data, self.peer)

    # -- receiving -----------------------------------------------------------------------
    def _drop(self, reason: str, detail: str) -> None:
        self.counters[reason] += 1
        self.last_error[reason] = detail

    def poll(self) -> Optional[Packet]:
        """Read every waiting datagram; returns the newest accepted packet of
        this poll, or None. ``latest`` keeps the newest ever accepted."""
        now = self.clock()
        self.flush(now)
        newest = None
        for data, addr in self.endpoint.recv():
            self.counters["received"] += 1
            if (self.peer is not None and tuple(addr) != self.peer
                    and (self.fixed_peer or now - self.last_rx < self.session_timeout)):
                self._drop("foreign_peer", f"datagram from {addr}, the peer is {self.peer}")
                continue
            try:
                pkt = self.codec.decode(data)
            except PacketError as exc:
                self._drop(exc.reason, str(exc))
                continue
            if pkt.kind != self.expect:
                self._drop("wrong_kind", f"packet kind {pkt.kind}, expected {self.expect}")
                continue
            if pkt.session != self.remote_session:
                if self.remote_session is not None and now - self.last_rx < self.session_timeout:
                    self._drop("foreign_session", f"session {pkt.session:#x} while {self.remote_session:#x} is live")
                    continue
                if pkt.session in self._retired:
                    self._drop("foreign_session", f"session {pkt.session:#x} has ended (a replay?)")
                    continue
                if self.remote_session is not None:
                    self._retired.append(self.remote_session)
                self.remote_session = pkt.session        # first contact or a restarted peer
                self.top, self.bitmap = 0, 0
            if not self._window(pkt.seq):
                continue
            if self.peer is None or not self.fixed_peer:
                self.peer = tuple(addr)                   # lock onto this sender
            self.counters["accepted"] += 1
            self.last_rx = now
            self.echo_seq, self._echo_at = pkt.seq, now
            self.latest = newest = pkt
            self.last_one_way_wall = time.monotonic() - pkt.t_wall
            e = pkt.echo_seq
            if e and self._sent_seq[e % _RING] == e:
                self.last_rtt = now - self._sent_t[e % _RING] - pkt.echo_age
        return newest

    def _window(self, seq: int) -> bool:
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
        return f"<Link {side} {self.address} → {self.peer} accepted={self.counters['accepted']}>"

