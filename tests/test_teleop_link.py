"""Teleop packets and the link: format, HMAC, every kind of bad datagram dropped and
counted, the handshake and per-session keys (replays of ended sessions refused), replay
window, security refusals, keys, impairment, real UDP on loopback."""
from __future__ import annotations

import hashlib
import hmac
import select
import socket
import struct
import time

import pytest

from hapticbridge.teleop import (DROP_REASONS, KIND_FOLLOWER, KIND_LEADER, Impairment, Link, Packet,
                                 PacketCodec, PacketError, TeleopClient, TeleopSecurityError, UdpEndpoint,
                                 load_key, memory_pair, open_link)
from hapticbridge.teleop import handshake as hs
from hapticbridge.teleop import packet as pk
from hapticbridge.teleop.link import MemoryEndpoint

KEY = bytes(range(32))
OTHER_KEY = bytes(reversed(KEY))
Z3 = (0.0, 0.0, 0.0)


def _pkt(seq=1, session=7, kind=KIND_LEADER, **kw) -> Packet:
    base = dict(kind=kind, session=session, seq=seq, t_wall=1.0, t_device=0.5, position=(0.1, 0.2, 0.3),
                orientation=(0.0, 0.0, 0.0, 1.0), velocity=(0.01, 0.0, -0.02), force=(0.5, -0.25, 1.0),
                energy_in=0.125, buttons=3, flags=pk.FLAG_ENGAGED, echo_seq=4, echo_age=0.002)
    base.update(kw)
    return Packet(**base)


def test_round_trip_and_layout():
    c = PacketCodec(KEY)
    p = _pkt(seq=123456789012, session=0xDEADBEEF)
    data = c.encode_packet(p)
    assert len(data) == pk.PACKET_SIZE == struct.calcsize(pk.PACKET_FORMAT) == 184
    assert data[:2] == b"HT" and data[2] == pk.VERSION == 2 and data[3] == KIND_LEADER
    q = c.decode(data)
    assert q == p
    assert hs.HANDSHAKE_SIZE == struct.calcsize(hs.HANDSHAKE_FORMAT) == 64


@pytest.mark.parametrize("mutate, reason", [
    (lambda d: d[:-1], "malformed"),                               # short
    (lambda d: d + b"\0", "malformed"),                            # long
    (lambda d: b"XX" + d[2:], "malformed"),                        # magic
    (lambda d: d[:40] + bytes([d[40] ^ 1]) + d[41:], "unauthenticated"),  # a flipped bit
    (lambda d: d[:-1] + bytes([d[-1] ^ 0xFF]), "unauthenticated"),        # a forged MAC
])
def test_corrupt_datagrams_are_refused_with_a_reason(mutate, reason):
    c = PacketCodec(KEY)
    data = c.encode_packet(_pkt())
    with pytest.raises(PacketError) as ei:
        c.decode(mutate(data))
    assert ei.value.reason == reason


def _resigned(body: bytes, key=KEY) -> bytes:
    """A body with a valid MAC (an authenticated peer sending nonsense)."""
    return body + hmac.digest(key, body, hashlib.sha256)[:pk.MAC_SIZE]


def test_authenticated_but_invalid_content_is_malformed():
    c = PacketCodec(KEY)
    good = c.encode_packet(_pkt())
    body = bytearray(good[:pk.BODY_SIZE])
    body[3] = 9                                                    # unknown kind
    assert pytest.raises(PacketError, c.decode, _resigned(bytes(body))).value.reason == "malformed"
    body = bytearray(good[:pk.BODY_SIZE])
    body[2] = pk.VERSION + 1
    assert pytest.raises(PacketError, c.decode, _resigned(bytes(body))).value.reason == "bad_version"


#: every float field of the packet: (name, byte offset)
FLOAT_FIELDS = ([("t_wall", 16), ("t_device", 24)] + [(f"position[{i}]", 32 + 8 * i) for i in range(3)]
                + [(f"orientation[{i}]", 56 + 8 * i) for i in range(4)]
                + [(f"velocity[{i}]", 88 + 8 * i) for i in range(3)]
                + [(f"force[{i}]", 112 + 8 * i) for i in range(3)] + [("energy_in", 136), ("echo_age", 160)])


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("name, offset", FLOAT_FIELDS, ids=[f[0] for f in FLOAT_FIELDS])
def test_a_non_finite_number_in_any_float_field_is_malformed(name, offset, bad):
    """Only the position was tested: NaN in the force or the energy could be let through."""
    c = PacketCodec(KEY)
    body = bytearray(c.encode_packet(_pkt())[:pk.BODY_SIZE])
    struct.pack_into("<d", body, offset, bad)
    with pytest.raises(PacketError, match="non-finite") as ei:
        c.decode(_resigned(bytes(body)))
    assert ei.value.reason == "malformed"


def test_huge_finite_numbers_are_not_mistaken_for_non_finite_ones():
    c = PacketCodec(KEY)
    p = _pkt(position=(1.7e308, 1.7e308, 1.7e308), t_wall=1.7e308)        # their sum overflows
    assert c.decode(c.encode_packet(p)) == p


# -- links over memory endpoints ----------------------------------------------------------
def _pair(key=KEY, fkey=None, **kw):
    a, b = memory_pair()
    leader = Link(a, kind=KIND_LEADER, peer=b.address, key=key, **kw)
    follower = Link(b, kind=KIND_FOLLOWER, key=key if fkey is None else fkey, **kw)
    return a, b, leader, follower


def _exchange(leader, follower, position=(0.1, 0.0, 0.0)):
    """One lock-step round: the leader sends, the follower takes and answers, the leader takes."""
    leader.send(0.0, position, Z3, Z3)
    got = follower.poll()
    follower.send(0.0, Z3, Z3, Z3)
    leader.poll()
    return got


def _connect(leader, follower, position=(0.1, 0.0, 0.0)):
    """Handshake and the first state packet; returns the follower's first accepted packet."""
    for _ in range(3):
        got = _exchange(leader, follower, position)
        if got is not None:
            return got
    raise AssertionError(f"no session: {leader!r} {follower!r}")


def _adds_up(link) -> bool:
    c = link.counters
    return c["received"] == c["accepted"] + c["handshake"] + sum(c[r] for r in DROP_REASONS)


def test_the_handshake_sets_up_a_session_inside_send_and_poll():
    a, b, leader, follower = _pair()
    assert not leader.established and leader.handshake_state == "waiting"
    assert leader.send(0.0, (0.1, 0, 0), Z3, Z3) is False          # the HELLO instead
    assert leader.handshake_state == "handshaking" and len(b.inbox) == 1
    assert len(b.inbox[0][0]) == hs.HANDSHAKE_SIZE
    assert leader.send(0.0, (0.1, 0, 0), Z3, Z3) is False and len(b.inbox) == 1   # rate-limited
    assert follower.poll() is None and follower.handshake_state == "answered"
    assert follower.send(0.0, Z3, Z3, Z3) is False                 # no session yet: nothing sent
    assert follower.peer is None                                   # not locked by a handshake alone
    assert leader.poll() is None and leader.established            # the REPLY
    assert leader.send(0.0, (0.1, 0, 0), Z3, Z3) is True
    first = follower.poll()                                        # the first state packet confirms
    assert first is not None and first.position == (0.1, 0.0, 0.0)
    assert follower.established and follower.peer == a.address
    assert leader.session == follower.session == follower.remote_session == first.session != 0
    assert follower.send(0.0, Z3, Z3, Z3) is True
    assert leader.poll().kind == KIND_FOLLOWER
    for link in (leader, follower):
        assert link.counters["handshake"] == 1 and link.counters["handshake_sent"] == 1
        assert _adds_up(link) and link.drops == dict.fromkeys(DROP_REASONS, 0)


def test_session_keys_are_hkdf_of_the_shared_key_and_both_nonces_and_differ_per_session():
    t = [0.0]
    a, b, leader, follower = _pair(clock=lambda: t[0])
    _connect(leader, follower)
    nl, nf = leader._nonces
    assert follower._nonces == (nl, nf) and nl != nf and len(nl) == len(nf) == hs.NONCE_SIZE
    okm = hs.hkdf_sha256(KEY, nl + nf, hs.SESSION_INFO, 64)
    keys1 = (leader._tx._key, leader._rx._key)
    assert keys1 == (okm[:32], okm[32:]) == (follower._rx._key, follower._tx._key)
    assert keys1[0] != keys1[1] and KEY not in keys1
    s1 = leader.session
    leader.send(0.0, (0.1, 0, 0), Z3, Z3)
    old = b.inbox.pop()[0]                                         # a packet of session 1, not yet seen
    # a new leader on the same address: a new handshake, new nonces, new keys
    leader2 = Link(a, kind=KIND_LEADER, peer=b.address, key=KEY, clock=lambda: t[0])
    _connect(leader2, follower, (0.2, 0, 0))
    assert leader2.session == follower.session != s1 and follower.sessions == 2
    keys2 = (leader2._tx._key, leader2._rx._key)
    assert set(keys2).isdisjoint(keys1) and leader2._nonces != (nl, nf)
    # session 1's packet verifies under neither: as it is, or re-labelled with session 2's id
    before = follower.counters["accepted"]
    b.inbox.clear()
    b.inject(old, a.address)
    b.inject(old[:4] + struct.pack("<I", follower.session) + old[8:], a.address)
    assert follower.poll() is None and follower.counters["accepted"] == before
    assert follower.drops["foreign_session"] == 1 and follower.drops["unauthenticated"] == 1


def test_a_handshake_with_the_wrong_shared_key_never_establishes():
    t = [0.0]
    a, b, leader, follower = _pair(fkey=OTHER_KEY, clock=lambda: t[0])
    for i in range(300):
        t[0] = i * 0.01
        _exchange(leader, follower)
    assert not leader.established and not follower.established
    assert follower.counters["accepted"] == 0 and follower.latest is None and follower.peer is None
    assert leader.counters["received"] == 0 and leader.counters["sent"] == 0
    hellos = leader.counters["handshake_sent"]
    assert hellos >= 30 and follower.drops["unauthenticated"] == hellos   # every HELLO refused
    assert follower.counters["handshake_sent"] == 0                         # and none answered
    assert _adds_up(follower)


def test_every_bad_datagram_is_dropped_counted_and_never_acted_on():
    a, b, leader, follower = _pair()
    first = _connect(leader, follower)
    assert first.position == (0.1, 0.0, 0.0)
    codec = leader._tx                                             # the session's leader key
    sess = leader.session
    good2 = codec.encode_packet(_pkt(seq=2, session=sess, position=(0.2, 0, 0)))
    v1 = bytearray(good2)
    v1[2] = 1                                                      # the format before the handshake
    bad = {
        "malformed": [b"garbage", good2[:100], b"XX" + bytes(62)],
        "bad_version": [bytes(v1)],
        "unauthenticated": [PacketCodec(bytes(32)).encode_packet(_pkt(seq=5, session=sess, position=(9, 9, 9))),
                            PacketCodec(KEY).encode_packet(_pkt(seq=5, session=sess, position=(9, 9, 9)))],
        "wrong_kind": [codec.encode_packet(_pkt(seq=6, session=sess, kind=KIND_FOLLOWER, position=(9, 9, 9)))],
        "foreign_session": [codec.encode_packet(_pkt(seq=50, session=sess ^ 1, position=(9, 9, 9)))],
    }
    for reason, items in bad.items():
        for d in items:
            b.inject(d, a.address)
    b.inject(good2, ("mem", 99))                                   # a valid packet, another address
    assert follower.poll() is None
    assert follower.latest is first                                # nothing acted on
    b.inject(good2, a.address)
    assert follower.poll().position == (0.2, 0.0, 0.0)
    b.inject(good2, a.address)                                     # the same again: a replay
    b.inject(codec.encode_packet(_pkt(seq=1, session=sess, position=(9, 9, 9))), a.address)  # old seq, seen
    assert follower.poll() is None
    d = follower.drops
    assert d == {"malformed": 3, "bad_version": 1, "unauthenticated": 2, "foreign_peer": 1, "wrong_kind": 1,
                 "foreign_session": 1, "replayed": 2, "stale": 0}
    assert follower.latest.position == (0.2, 0.0, 0.0)
    assert set(d) == set(DROP_REASONS) and _adds_up(follower)


@pytest.mark.parametrize("field", ["force", "energy_in"])
def test_nan_force_or_energy_from_the_authenticated_peer_is_dropped_as_malformed(field):
    a, b, leader, follower = _pair()
    first = _connect(leader, follower)
    value = (0.0, float("nan"), 0.0) if field == "force" else float("nan")
    bad = leader._tx.encode_packet(_pkt(seq=2, session=leader.session, **{field: value}))
    b.inject(bad, a.address)
    assert follower.poll() is None and follower.latest is first
    assert follower.drops["malformed"] == 1 and "non-finite" in follower.last_error["malformed"]


def test_hello_reply_and_state_packets_are_refused_by_the_wrong_side():
    a, b, leader, follower = _pair()
    _connect(leader, follower)
    codec = hs.HandshakeCodec(KEY)
    a.inject(codec.hello(bytes(16)), b.address)                    # a HELLO reflected to the leader
    b.inject(codec.reply(5, bytes(16), bytes(16)), a.address)     # a REPLY to the follower
    assert leader.poll() is None and follower.poll() is None
    assert leader.drops["wrong_kind"] == 1 and follower.drops["wrong_kind"] == 1
    # a REPLY made with the right key, but to a HELLO this leader never sent
    a.inject(codec.reply(5, bytes(16), bytes(16)), b.address)
    a.inject(hs.HandshakeCodec(OTHER_KEY).reply(5, leader._nonces[0], bytes(16)), b.address)
    leader.poll()
    assert leader.drops["foreign_session"] == 1 and leader.drops["unauthenticated"] == 1
    assert leader.session == follower.session


def test_authenticated_but_invalid_handshakes_are_malformed():
    codec = hs.HandshakeCodec(KEY)

    def signed(kind, session, nl, nf, reserved=bytes(8)):
        body = struct.pack("<2sBBI16s16s", pk.MAGIC, pk.VERSION, kind, session, nl, nf) + reserved
        return body + hmac.digest(codec._mac_key, body, hashlib.sha256)[:pk.MAC_SIZE]

    n = bytes(range(16))
    assert codec.decode(signed(hs.KIND_HELLO, 0, n, bytes(16))) == (hs.KIND_HELLO, 0, n, bytes(16))
    for bad in (signed(hs.KIND_HELLO, 5, n, bytes(16)),            # a HELLO with a session id
                signed(hs.KIND_HELLO, 0, n, n),                     # ... with a follower nonce
                signed(hs.KIND_REPLY, 0, n, n),                     # a REPLY without a session id
                signed(9, 1, n, n),                                 # an unknown kind
                signed(hs.KIND_REPLY, 1, n, n, reserved=b"\1" + bytes(7))):
        assert pytest.raises(PacketError, codec.decode, bad).value.reason == "malformed"
    # the handshake key is derived from the shared key: a MAC with the shared key itself fails
    body = signed(hs.KIND_HELLO, 0, n, bytes(16))[:48]
    assert pytest.raises(PacketError, codec.decode, _resigned(body)).value.reason == "unauthenticated"
    assert pytest.raises(ValueError, hs.HandshakeCodec, b"short")


def test_reordered_and_duplicated_datagrams_only_the_newest_acts():
    a, b, leader, follower = _pair()
    _connect(leader, follower, (0.0, 0.0, 0.0))
    datagrams = []
    for i in range(1, 6):
        leader.send(i * 0.001, (i * 0.01, 0.0, 0.0), Z3, Z3)
        datagrams.append(b.inbox.pop()[0])
    for i in (0, 3, 1, 2, 3, 4, 4):
        b.inject(datagrams[i], a.address)
    pkt = follower.poll()
    assert pkt.seq == 6 and pkt.position[0] == pytest.approx(0.05)
    assert follower.drops["stale"] == 2 and follower.drops["replayed"] == 2
    assert follower.counters["accepted"] == 1 + 3


def test_a_window_older_packet_is_stale():
    t = [0.0]
    a, b, leader, follower = _pair(clock=lambda: t[0], session_timeout=0.5)
    _connect(leader, follower)
    for i in range(100):
        leader.send(0.0, Z3, Z3, Z3)
    old = b.inbox[0][0]
    follower.poll()
    b.inject(old, a.address)                                       # far outside the window
    follower.poll()
    assert follower.drops["stale"] == 1


def test_a_restarted_follower_is_taken_after_silence():
    """The leader keeps sending in its session, which the new follower cannot verify; after
    ``session_timeout`` of silence it starts a new handshake, and the session resumes."""
    t = [0.0]
    a, b, leader, follower = _pair(clock=lambda: t[0], session_timeout=0.5)
    _connect(leader, follower)
    s1 = leader.session
    follower.close()
    b2 = MemoryEndpoint(b.address)                                 # a new process on the same address
    b2.network = a.network
    a.network[b.address] = b2
    restarted = Link(b2, kind=KIND_FOLLOWER, key=KEY, clock=lambda: t[0])
    for i in range(40):                                            # 0.4 s: the old session goes on
        t[0] += 0.01
        assert _exchange(leader, restarted) is None
    assert restarted.counters["accepted"] == 0 and restarted.drops["foreign_session"] == 40
    assert leader.session == s1 and leader.handshake_state == "established"
    for i in range(30):                                            # past 0.5 s of silence
        t[0] += 0.01
        got = _exchange(leader, restarted, (0.3, 0, 0))
        if got is not None:
            break
    assert got is not None and got.position == (0.3, 0.0, 0.0)
    assert leader.session == restarted.session != s1 and leader.sessions == 2
    assert _exchange(leader, restarted) is not None and leader.latest.session == leader.session
    assert _adds_up(leader) and _adds_up(restarted)


def test_a_restarted_leader_is_taken_at_once_on_its_address_and_after_silence_on_another():
    t = [0.0]
    a, b, leader, follower = _pair(clock=lambda: t[0], session_timeout=0.5)
    _connect(leader, follower)
    s1 = follower.session
    # the same address (a new process on the same port): its handshake proves the key, taken at once
    again = Link(a, kind=KIND_LEADER, peer=b.address, key=KEY, clock=lambda: t[0])
    assert _connect(again, follower, (0.2, 0, 0)).position == (0.2, 0.0, 0.0)
    s2 = follower.session
    assert s2 != s1 and follower.sessions == 2
    leader.send(0.0, (9, 9, 9), Z3, Z3)                            # the old one's session is over
    assert follower.poll() is None and follower.drops["foreign_session"] == 1
    # another address: refused while the peer is live, taken after session_timeout of its silence
    c = MemoryEndpoint(("mem", 3))
    c.network = a.network
    a.network[c.address] = c
    other = Link(c, kind=KIND_LEADER, peer=b.address, key=KEY, clock=lambda: t[0])
    t[0] += 0.1
    for _ in range(3):
        assert _exchange(other, follower) is None
    assert follower.drops["foreign_peer"] >= 1 and not other.established and follower.session == s2
    t[0] += 0.6                                                    # the peer has gone quiet
    for _ in range(5):
        t[0] += 0.06                                               # HELLOs are resent at 50 ms
        if _exchange(other, follower, (0.4, 0, 0)) is not None:
            break
    assert follower.session == other.session != s2 and follower.peer == c.address
    assert follower.latest.position == (0.4, 0.0, 0.0)


def test_round_trip_time_from_echoes_without_shared_clocks():
    t = [0.0]
    a, b, leader, follower = _pair(clock=lambda: t[0])
    _connect(leader, follower)
    leader.send(0.0, Z3, Z3, Z3)
    seq = leader.seq
    t[0] = 0.030
    follower.poll()
    t[0] = 0.035                                                   # the follower answers 5 ms later
    follower.send(0.0, Z3, Z3, Z3)
    t[0] = 0.070
    assert leader.poll().echo_seq == seq
    assert leader.last_rtt == pytest.approx(0.065)


# -- a capture of an ended session, replayed over UDP --------------------------------------
class _Tap:
    """A UDP relay on 127.0.0.1 between a leader and a follower that records every datagram."""

    def __init__(self, follower_address: tuple) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.follower = tuple(follower_address)
        self.leader = None
        self.to_follower: list = []
        self.to_leader: list = []

    def pump(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(4096)
            except BlockingIOError:
                return
            if addr == self.follower:
                self.to_leader.append(data)
                if self.leader is not None:
                    self.sock.sendto(data, self.leader)
            else:
                self.leader = addr
                self.to_follower.append(data)
                self.sock.sendto(data, self.follower)

    def close(self) -> None:
        self.sock.close()


def _wait(*socks, timeout=0.002) -> None:
    select.select(list(socks), [], [], timeout)


def _udp_connect(leader: Link, follower: Link, position=(0.1, 0.0, 0.0)) -> None:
    """Handshake and a first state over loopback UDP, both links polled by this thread."""
    deadline = time.monotonic() + 10.0
    while follower.latest is None and time.monotonic() < deadline:
        leader.send(0.0, position, Z3, Z3)
        _wait(follower.endpoint.sock)
        follower.poll()
        _wait(leader.endpoint.sock, timeout=0.0005)
        leader.poll()
    assert leader.established and follower.established


def _capture_a_session(states: int = 60):
    """A leader and a follower on loopback UDP through a tap: what the tap recorded."""
    follower = Link(UdpEndpoint(), kind=KIND_FOLLOWER, key=KEY)
    tap = _Tap(follower.address)
    leader = Link(UdpEndpoint(), kind=KIND_LEADER, peer=tap.address, key=KEY)
    try:
        deadline = time.monotonic() + 20.0
        i = 0
        while (follower.counters["accepted"] < states or leader.counters["accepted"] < 1) \
                and time.monotonic() < deadline:
            i += 1
            leader.send(i * 0.001, (0.1 + 1e-4 * i, 0.0, 0.05), Z3, Z3)
            tap.pump()
            follower.poll()
            follower.send(i * 0.001, (0.1, 0.0, 0.05), Z3, (0.0, 0.0, 1.0))
            tap.pump()
            leader.poll()
            _wait(tap.sock, follower.endpoint.sock, leader.endpoint.sock, timeout=0.0005)
        assert follower.counters["accepted"] >= states and leader.counters["accepted"] >= 1
    finally:
        leader.close()
        follower.close()
        tap.close()
    return tap


@pytest.fixture(scope="module")
def capture():
    return _capture_a_session()


def _replay(datagrams, target: Link, rounds: int = 1) -> socket.socket:
    """Send ``datagrams`` to ``target`` from an attacker's socket, polling it, until it has
    received all of them (loopback UDP loses nothing at this pace)."""
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    expected = target.counters["received"]
    for _ in range(rounds):
        for d in datagrams:
            attacker.sendto(d, target.address)
            expected += 1
            target.poll()
    deadline = time.monotonic() + 10.0
    while target.counters["received"] < expected and time.monotonic() < deadline:
        _wait(target.endpoint.sock)
        target.poll()
    assert target.counters["received"] == expected
    return attacker


def _from_another_port(datagrams, target: Link, leader: Link, position=(0.3, 0.0, 0.0)) -> socket.socket:
    """Send ``datagrams`` to ``target`` from another local port, then one state from ``leader``
    (its peer); poll ``target`` until that state is accepted (the others were sent first)."""
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    try:
        for d in datagrams:
            other.sendto(d, target.address)
        accepted = target.counters["accepted"]
        assert leader.send(0.0, position, Z3, Z3)
        deadline = time.monotonic() + 10.0
        while target.counters["accepted"] == accepted and time.monotonic() < deadline:
            _wait(target.endpoint.sock)
            target.poll()
        assert target.counters["accepted"] == accepted + 1
        target.poll()                                    # nothing else is waiting either
    finally:
        other.close()


def test_the_socket_is_connected_to_the_peer_so_other_ports_never_reach_the_link():
    """A flood needs no reading once a side has its peer: the leader's socket is connected to its
    fixed peer from the start, a listening follower's to its leader once the session's first packet
    verifies. Datagrams from another local port (forged states, HELLOs, junk) are then refused
    by the kernel: neither received nor dropped by the Link, while the peer's still arrive."""
    follower = Link(UdpEndpoint(), kind=KIND_FOLLOWER, key=KEY, session_timeout=600.0)
    leader = Link(UdpEndpoint(), kind=KIND_LEADER, peer=follower.address, key=KEY)
    try:
        assert leader.tied == follower.address                      # a fixed peer: from the start
        assert follower.tied is None                                # listening: anyone may handshake
        _udp_connect(leader, follower)
        assert follower.tied == leader.address == follower.peer
        junk = ([b"HT\x01\x01" + bytes(180)] * 50 + [b"x" * 7] * 10
                + [hs.HandshakeCodec(KEY).hello(b"\x01" * hs.NONCE_SIZE)] * 5)
        before = dict(follower.counters)
        _from_another_port(junk, follower, leader)
        c = follower.counters
        assert c["received"] == before["received"] + 1 and c["accepted"] == before["accepted"] + 1
        assert {r: c[r] for r in DROP_REASONS} == {r: before[r] for r in DROP_REASONS}
        assert c["handshake"] == before["handshake"] and c["handshake_sent"] == before["handshake_sent"]
        assert _adds_up(follower)
        # the fixed-peer leader likewise: a forged follower packet from another port never arrives
        lbefore = dict(leader.counters)
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other.bind(("127.0.0.1", 0))
        for _ in range(20):
            other.sendto(b"HT\x01\x02" + bytes(180), leader.address)
        other.close()
        assert follower.send(0.0, (0.1, 0.0, 0.0), Z3, Z3)
        deadline = time.monotonic() + 10.0
        while leader.counters["accepted"] == lbefore["accepted"] and time.monotonic() < deadline:
            _wait(leader.endpoint.sock)
            leader.poll()
        leader.poll()
        assert leader.counters["received"] == lbefore["received"] + 1
        assert leader.counters["accepted"] == lbefore["accepted"] + 1 and _adds_up(leader)
    finally:
        leader.close()
        follower.close()


def test_after_session_timeout_of_silence_a_follower_hears_a_new_address_again():
    """A restarted leader may come from a new port: while the session is live its HELLOs are
    refused by the kernel (the socket is connected to the old leader); after ``session_timeout``
    (link clock) of silence the follower disconnects, answers, and ties itself to the new one."""
    now = [0.0]
    follower = Link(UdpEndpoint(), kind=KIND_FOLLOWER, key=KEY, session_timeout=1.0, clock=lambda: now[0])
    old = Link(UdpEndpoint(), kind=KIND_LEADER, peer=follower.address, key=KEY, clock=lambda: now[0])
    new = Link(UdpEndpoint(), kind=KIND_LEADER, peer=follower.address, key=KEY, clock=lambda: now[0])
    try:
        _udp_connect(old, follower, (0.1, 0.0, 0.0))
        assert follower.tied == old.address
        session, received = follower.session, follower.counters["received"]
        now[0] = 0.5                                                 # the old one live: refused
        new.send(0.5, (0.2, 0.0, 0.0), Z3, Z3)                       # its HELLO
        _from_another_port([], follower, old, (0.15, 0.0, 0.0))      # a state of the old peer after it
        assert follower.counters["received"] == received + 1 and follower.drops["foreign_peer"] == 0
        assert follower.session == session and not new.established
        now[0] = 2.0                                                 # 1.5 s of silence
        follower.poll()
        assert follower.tied is None
        deadline = time.monotonic() + 10.0
        while follower.latest.position != (0.2, 0.0, 0.0) and time.monotonic() < deadline:
            new.send(2.0, (0.2, 0.0, 0.0), Z3, Z3)                   # its HELLO again, then states
            _wait(follower.endpoint.sock)
            follower.poll()
            _wait(new.endpoint.sock, timeout=0.0005)
            new.poll()
        assert follower.latest.position == (0.2, 0.0, 0.0) and follower.session != session
        assert follower.peer == follower.tied == new.address
        assert _adds_up(follower)
    finally:
        for link in (old, new, follower):
            link.close()


@pytest.mark.parametrize("uptime", [0.0, 0.5, 3600.0])
def test_a_captured_session_replayed_to_a_fresh_follower_is_never_accepted(capture, uptime):
    """1130 of 1390 packets of an ended session were accepted by a fresh follower, which moved
    and locked onto the attacker's socket. Its handshake included, nothing is taken now."""
    hellos = [d for d in capture.to_follower if len(d) == hs.HANDSHAKE_SIZE]
    assert hellos and len(capture.to_follower) - len(hellos) >= 60
    t0 = time.monotonic()
    fresh = Link(UdpEndpoint(), kind=KIND_FOLLOWER, key=KEY, clock=lambda: time.monotonic() - t0 + uptime)
    try:
        # what the leader sent, then everything the tap saw both ways, twice over
        attacker = _replay(capture.to_follower, fresh)
        attacker.close()
        attacker = _replay(capture.to_follower + capture.to_leader, fresh, rounds=2)
        c = fresh.counters
        assert c["accepted"] == 0 and fresh.latest is None
        assert not fresh.established and fresh.peer is None        # not locked onto the attacker
        assert _adds_up(fresh)
        # it answered the replayed HELLO with a nonce of its own: a session no capture verifies in
        attacker.setblocking(False)
        answers = []
        while True:
            try:
                answers.append(attacker.recv(4096))
            except BlockingIOError:
                break
        attacker.close()
        codec = hs.HandshakeCodec(KEY)
        old = [codec.decode(d) for d in capture.to_leader if len(d) == hs.HANDSHAKE_SIZE]
        new = [codec.decode(d) for d in answers]
        assert new and old and {n[2] for n in new} == {o[2] for o in old}    # the captured HELLO's nonce
        assert {n[3] for n in new}.isdisjoint(o[3] for o in old)             # a fresh follower nonce
        assert {n[1] for n in new}.isdisjoint(o[1] for o in old)             # another session id
    finally:
        fresh.close()


def test_a_captured_session_replayed_beside_a_live_one_changes_nothing(capture):
    follower = Link(UdpEndpoint(), kind=KIND_FOLLOWER, key=KEY, session_timeout=600.0)
    leader = Link(UdpEndpoint(), kind=KIND_LEADER, peer=follower.address, key=KEY)
    try:
        _udp_connect(leader, follower, (0.2, 0.0, 0.0))
        assert follower.established and follower.latest.position == (0.2, 0.0, 0.0)
        accepted, session, peer = follower.counters["accepted"], follower.session, follower.peer
        received = follower.counters["received"]
        _from_another_port(capture.to_follower, follower, leader)
        assert follower.counters["accepted"] == accepted + 1 and follower.latest.position == (0.3, 0.0, 0.0)
        assert follower.session == session and follower.peer == peer == leader.address
        # another address while the peer is live: the connected socket never even got them
        assert follower.counters["received"] == received + 1 and follower.drops["foreign_peer"] == 0
        assert _adds_up(follower)
    finally:
        leader.close()
        follower.close()


def test_a_captured_reply_does_not_set_up_a_fresh_leader(capture):
    replies = [d for d in capture.to_leader if len(d) == hs.HANDSHAKE_SIZE]
    assert replies
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    leader = Link(UdpEndpoint(), kind=KIND_LEADER, peer=sock.getsockname(), key=KEY)
    try:
        leader.send(0.0, Z3, Z3, Z3)                               # its own HELLO, a fresh nonce
        for d in replies + capture.to_leader:
            sock.sendto(d, leader.address)
        deadline = time.monotonic() + 10.0
        while leader.counters["received"] < len(replies) + len(capture.to_leader) and time.monotonic() < deadline:
            _wait(leader.endpoint.sock)
            leader.poll()
        assert not leader.established and leader.counters["accepted"] == 0
        assert leader.drops["foreign_session"] == leader.counters["received"]
    finally:
        leader.close()
        sock.close()


# -- security, keys, clients ---------------------------------------------------------------
def test_security_refusals_and_keys(tmp_path, monkeypatch):
    with pytest.raises(TeleopSecurityError, match="without a key"):
        open_link("follower", listen="0.0.0.0:0", key=None, key_file=None)
    with pytest.raises(TeleopSecurityError):
        open_link("leader", peer="192.0.2.1:47000", key=None)
    ep = UdpEndpoint(("127.0.0.1", 0))
    with pytest.raises(TeleopSecurityError):
        Link(ep, kind=KIND_LEADER, peer=("192.0.2.1", 9), key=None)
    ep.close()
    with pytest.raises(ValueError, match="needs a peer"):
        open_link("leader", key=KEY)
    f = tmp_path / "key"
    f.write_text(KEY.hex() + "\n")
    assert load_key(f) == KEY
    f.write_text("short")
    with pytest.raises(ValueError, match="at least 16"):
        load_key(f)
    with pytest.raises(ValueError, match="cannot read"):
        load_key(tmp_path / "missing")
    monkeypatch.setenv(pk.KEY_ENV, "a passphrase of some length")
    assert load_key() == b"a passphrase of some length"
    monkeypatch.delenv(pk.KEY_ENV)
    assert load_key() is None
    # a keyed link on a non-loopback bind is allowed
    link = open_link("follower", listen="0.0.0.0:0", key=KEY)
    assert link.authenticated
    link.close()


def test_loopback_without_a_key_runs_the_same_handshake_with_the_loopback_key():
    a, b = memory_pair()
    leader, follower = Link(a, kind=KIND_LEADER, peer=b.address), Link(b, kind=KIND_FOLLOWER)
    assert not leader.authenticated
    assert _connect(leader, follower) is not None
    nl, nf = leader._nonces
    assert leader._tx._key == hs.hkdf_sha256(pk.LOOPBACK_KEY, nl + nf, hs.SESSION_INFO, 64)[:32]
    keyed = Link(MemoryEndpoint(("mem", 5)), kind=KIND_FOLLOWER, key=KEY)
    keyed.endpoint.inject(hs.HandshakeCodec(pk.LOOPBACK_KEY).hello(bytes(16)), a.address)
    keyed.poll()
    assert keyed.drops["unauthenticated"] == 1                      # the loopback key is not a key


@pytest.mark.slow
def test_importing_the_package_does_not_import_cryptography():
    import subprocess
    import sys
    code = ("import sys, hapticbridge, hapticbridge.teleop; "
            "assert 'cryptography' not in sys.modules, 'imported at import time'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_udp_loopback_both_ways_with_clients():
    with TeleopClient("follower", listen="127.0.0.1:0", key=KEY) as fol, \
            TeleopClient("leader", listen="127.0.0.1:0", peer=fol.address, key=KEY) as lead:
        assert fol.send(0.0, (0, 0, 0)) is False                   # no leader known yet
        assert lead.send(0.0, (0, 0, 0)) is False                  # no session yet: the HELLO went
        import threading
        done = []
        th = threading.Thread(target=lambda: done.append(fol.connect(10.0)))   # the follower's end
        th.start()
        assert lead.connect(10.0)                                  # the follower's REPLY came back ...
        assert lead.send(0.001, (0.1, 0.2, 0.3), buttons=1)
        th.join(10.0)
        assert done == [True] and fol.established                  # ... and the first state set it up
        got = fol.latest
        assert got is not None and got.position == (0.1, 0.2, 0.3) and got.buttons == 1
        assert fol.link.session == lead.link.session
        assert fol.send(0.002, (0.0, 0.0, 0.1), force=(0, 0, 1.5), flags=pk.FLAG_ENGAGED)
        back = lead.wait(5.0)
        assert back.force == (0.0, 0.0, 1.5) and back.echo_seq == lead.link.seq
        assert lead.link.last_rtt is not None and lead.link.last_rtt >= 0.0
        # a third party with the right key but another address is refused by the locked follower
        # (while its leader is live: within session_timeout, made long so load cannot age it)
        fol.link.session_timeout = 600.0
        # (its socket is connected to the leader: the kernel refuses the intruder's datagrams)
        with TeleopClient("leader", listen="127.0.0.1:0", peer=fol.address, key=KEY) as intruder:
            intruder.send(0.0, (9, 9, 9))                          # its HELLO
            received, accepted = fol.counters["received"], fol.counters["accepted"]
            deadline = time.monotonic() + 5.0
            while fol.counters["accepted"] < accepted + 3 and time.monotonic() < deadline:
                lead.send(0.003, (0.1, 0.2, 0.3))                  # the peer stays live
                fol.link.endpoint.wait(0.05)
                fol.receive()
            assert fol.counters["accepted"] == accepted + 3 == fol.counters["received"] - received + accepted
            assert fol.counters["foreign_peer"] == 0 and fol.counters["handshake_sent"] == 1   # unanswered
            assert fol.latest.position == (0.1, 0.2, 0.3) and fol.link.peer == lead.address


def test_impairment_is_exact_and_deterministic_in_virtual_time():
    imp = Impairment(delay=0.1)
    imp.submit(b"a", 0.0)
    imp.submit(b"b", 0.001)
    assert imp.due(0.0999) == [] and imp.due(0.1) == [b"a"] and imp.due(0.2) == [b"b"]

    def run(seed):
        imp = Impairment(delay=0.01, jitter=0.005, loss=0.2, reorder=0.1, duplicate=0.1, seed=seed)
        out = []
        for i in range(2000):
            imp.submit(i.to_bytes(2, "little"), i * 0.001)
            out += [int.from_bytes(d, "little") for d in imp.due(i * 0.001)]
        out += [int.from_bytes(d, "little") for d in imp.due(1e9)]
        return imp, out

    imp1, out1 = run(3)
    _, out2 = run(3)
    _, out3 = run(4)
    assert out1 == out2 and out1 != out3
    assert 0.15 < imp1.dropped / 2000 < 0.25
    assert imp1.duplicated > 100 and len(out1) == 2000 - imp1.dropped + imp1.duplicated
    assert any(b < a for a, b in zip(out1, out1[1:]))            # some overtook others
    with pytest.raises(ValueError):
        Impairment(loss=1.5)
    with pytest.raises(ValueError):
        Impairment(delay=float("nan"))


def test_impaired_link_counts_duplicates_and_reordering_and_the_handshake_survives_loss():
    t = [0.0]
    a, b = memory_pair()
    leader = Link(a, kind=KIND_LEADER, peer=b.address, key=KEY, clock=lambda: t[0],
                  impairment=Impairment(delay=0.005, jitter=0.004, duplicate=0.3, loss=0.3, seed=1))
    follower = Link(b, kind=KIND_FOLLOWER, key=KEY, clock=lambda: t[0],
                    impairment=Impairment(delay=0.005, loss=0.3, seed=2))
    seqs = []
    for i in range(2000):
        t[0] = i * 0.001
        leader.send(t[0], (i * 1e-4, 0, 0), Z3, Z3)
        p = follower.poll()
        if p is not None:
            seqs.append(p.seq)
        follower.send(t[0], Z3, Z3, Z3)
        leader.poll()
    assert leader.established and follower.established and leader.session == follower.session
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)   # acted on in order, once each
    assert follower.drops["replayed"] > 50 and follower.drops["stale"] > 10
    assert _adds_up(leader) and _adds_up(follower)
