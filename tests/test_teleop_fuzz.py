"""Fuzzing the teleop packet parser, the handshake and the link: whatever arrives (random
bytes, mutated packets, packets and handshakes of other keys and of ended sessions,
reordering, duplicates, replays, restarts, silences), no packet that the peer did not make
with the current session's key is ever accepted, nothing is accepted twice, every datagram is
counted once, and a clean link recovers a session afterwards."""
from __future__ import annotations

import functools
import os

from hypothesis import HealthCheck, given, settings, strategies as st

from hapticbridge.teleop import DROP_REASONS, KIND_FOLLOWER, KIND_LEADER, Link, PacketCodec, PacketError
from hapticbridge.teleop import handshake as hs
from hapticbridge.teleop import packet as pk
from hapticbridge.teleop.link import MemoryEndpoint, memory_pair

KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))
Z3 = (0.0, 0.0, 0.0)
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _adds_up(link: Link) -> bool:
    c = link.counters
    return c["received"] == c["accepted"] + c["handshake"] + sum(c[r] for r in DROP_REASONS)


def _drain(ep) -> list:
    out = list(ep.inbox)
    ep.inbox.clear()
    return out


@functools.lru_cache(maxsize=None)
def _capture(key: bytes, ticks: int = 12) -> tuple:
    """Every datagram of a whole session between a leader and a follower with ``key``, both ways."""
    t = [0.0]
    a, b = memory_pair()
    leader = Link(a, kind=KIND_LEADER, peer=b.address, key=key, clock=lambda: t[0])
    follower = Link(b, kind=KIND_FOLLOWER, key=key, clock=lambda: t[0])
    out = []
    for i in range(ticks):
        t[0] = i * 0.001
        leader.send(t[0], (0.1 + i * 1e-4, 0.0, 0.0), Z3, Z3)
        out += [d for d, _ in b.inbox]
        follower.poll()
        follower.send(t[0], Z3, Z3, (0.0, 0.0, 1.0))
        out += [d for d, _ in a.inbox]
        leader.poll()
    assert follower.counters["accepted"] >= ticks - 2 and leader.counters["accepted"] >= ticks - 2
    return tuple(out)


def _valid_datagrams() -> list:
    c = PacketCodec(KEY)
    h = hs.HandshakeCodec(KEY)
    state = c.encode_packet(pk.Packet(kind=KIND_LEADER, session=7, seq=3, t_wall=1.0, t_device=0.5,
                                      position=(0.1, 0.2, 0.3), force=(0.5, 0.0, 1.0), energy_in=0.25,
                                      echo_seq=2, echo_age=0.001))
    return [(c, state), (h, h.hello(bytes(range(16)))), (h, h.reply(9, bytes(range(16)), bytes(range(16, 32))))]


# -- the decoders --------------------------------------------------------------------------
@FAST
@given(st.binary(max_size=300))
def test_random_bytes_are_refused_by_both_decoders_with_a_reason(data):
    for codec in (PacketCodec(KEY), hs.HandshakeCodec(KEY)):
        try:
            codec.decode(data)
        except PacketError as exc:
            assert exc.reason in DROP_REASONS
        else:
            raise AssertionError(f"random bytes decoded: {data!r}")


@FAST
@given(st.integers(0, 2), st.lists(st.tuples(st.integers(0, 199), st.integers(1, 255)), min_size=1, max_size=4),
       st.integers(-3, 3))
def test_a_mutated_valid_datagram_is_never_decoded(which, flips, resize):
    codec, good = _valid_datagrams()[which]
    data = bytearray(good)
    for pos, xor in flips:
        data[pos % len(data)] ^= xor
    if resize < 0:
        data = data[:resize]
    elif resize > 0:
        data += bytes(resize)
    if bytes(data) == good:
        return
    try:
        codec.decode(bytes(data))
    except PacketError as exc:
        assert exc.reason in DROP_REASONS
    else:
        raise AssertionError("a mutated datagram decoded")


# -- the link --------------------------------------------------------------------------------
class _Harness:
    """A leader and a listening follower on memory endpoints, an attacker's address beside them,
    and the bookkeeping the invariants need: who made which datagram in which session."""

    TIMEOUT = 0.2

    def __init__(self) -> None:
        self.t = 0.0
        self.a, self.b = memory_pair()
        self.c = MemoryEndpoint(("mem", 3))                        # the attacker's
        self.c.network = self.a.network
        self.a.network[self.c.address] = self.c
        self.leader = self._link("leader")
        self.follower = self._link("follower")
        self.made = {"leader": {}, "follower": {}}                  # session -> datagrams made in it
        self.accepted = {"leader": set(), "follower": set()}       # by the current instance
        self.leader_sessions: set = set()                          # every session a leader set up
        # datagrams to replay: an ended session's, another key's, and this run's
        self.pools = {"ended": list(_capture(KEY)), "other_key": list(_capture(OTHER_KEY)), "live": []}
        self.held: list = []                                       # (to, data, addr) held back
        self.queued = {"leader": [], "follower": []}               # made, not yet delivered

    def _link(self, who: str) -> Link:
        clock = lambda: self.t                                     # noqa: E731
        if who == "leader":
            return Link(self.a, kind=KIND_LEADER, peer=self.b.address, key=KEY, clock=clock,
                        session_timeout=self.TIMEOUT)
        return Link(self.b, kind=KIND_FOLLOWER, key=KEY, clock=clock, session_timeout=self.TIMEOUT)

    def restart(self, who: str) -> None:
        setattr(self, who, self._link(who))
        self.accepted[who] = set()

    # what each side makes, recorded under the session it was made in
    def _collect(self, maker: str) -> None:
        link = getattr(self, maker)
        to = "follower" if maker == "leader" else "leader"
        ep = self.b if maker == "leader" else self.a
        for data, addr in _drain(ep):
            if len(data) == pk.PACKET_SIZE:
                self.made[maker].setdefault(link.session, set()).add(data)
            self.pools["live"].append(data)
            self.queued[to].append((data, addr))
        for data, addr in _drain(self.c):                          # answers to the attacker
            self.pools["live"].append(data)

    def pick(self, pool: str, kind: str, i: int, to: str) -> bytes:
        """A datagram of ``pool``; of ``kind`` ("handshake", "state" or "any"), one that ``to``
        takes (a HELLO or leader state for the follower, a REPLY or follower state for the leader)."""
        items = self.pools[pool] or self.pools["ended"]
        if kind != "any":
            size = hs.HANDSHAKE_SIZE if kind == "handshake" else pk.PACKET_SIZE
            want = {("handshake", "follower"): hs.KIND_HELLO, ("handshake", "leader"): hs.KIND_REPLY,
                    ("state", "follower"): KIND_LEADER, ("state", "leader"): KIND_FOLLOWER}[kind, to]
            items = ([d for d in items if len(d) == size and d[3] == want]
                     or [d for d in items if len(d) == size] or items)
        return items[i % len(items)]

    def _check(self, who: str) -> None:
        link = getattr(self, who)
        assert _adds_up(link), link.counters
        if self.leader.session is not None:
            self.leader_sessions.add(self.leader.session)
        if who == "follower" and link.session is not None:
            assert link.session in self.leader_sessions             # only a session a leader set up

    def deliver(self, to: str, data: bytes, addr: tuple) -> None:
        link = getattr(self, to)
        ep = self.a if to == "leader" else self.b
        assert not ep.inbox
        ep.inbox.append((data, addr))
        before = link.counters["accepted"]
        pkt = link.poll()
        maker = "follower" if to == "leader" else "leader"
        if link.counters["accepted"] > before:
            assert pkt is not None and link.latest is pkt
            assert data in self.made[maker].get(link.session, ()), \
                "accepted a datagram the peer did not make in this session"
            assert data not in self.accepted[to], "accepted the same datagram twice"
            self.accepted[to].add(data)
            assert pkt.session == link.session
        else:
            assert pkt is None
        self._collect(to)                                          # its answers, if any
        self._check(to)

    def send(self, who: str) -> None:
        link = getattr(self, who)
        if who == "leader":
            link.send(self.t, (0.1 + self.t * 1e-3, 0.0, 0.0), Z3, Z3)
        else:
            link.send(self.t, Z3, Z3, (0.0, 0.0, 1.0))
        if who == "leader" and link.session is not None:
            self.leader_sessions.add(link.session)
        self._collect(who)

    def flush(self, to: str, mode: str) -> None:
        items, self.queued[to] = self.queued[to], []
        for data, addr in items:
            if mode == "hold":
                self.held.append((to, data, addr))
            elif mode == "drop":
                continue
            else:
                self.deliver(to, data, addr)
                if mode == "duplicate":
                    self.deliver(to, data, addr)

    def tick(self, dt: float, mode: str) -> None:
        self.t += dt
        self.send("leader")
        self.flush("follower", mode)
        self.send("follower")
        self.flush("leader", mode)
        self.flush("follower", mode)                               # a follower's answers went the other way


_targets = st.sampled_from(["leader", "follower"])
_sources = st.sampled_from(["peer", "peer", "attacker"])
_pools = st.sampled_from(["ended", "other_key", "live", "live"])
_kinds = st.sampled_from(["any", "handshake", "state"])
_tick = st.tuples(st.just("tick"), st.sampled_from([0.001, 0.01, 0.06, 0.25]),
                 st.sampled_from(["now", "now", "hold", "drop", "duplicate"]))
_ops = st.one_of(
    _tick, _tick, _tick,
    st.tuples(st.just("release"), st.integers(0, 10 ** 6)),
    st.tuples(st.just("replay"), _pools, _kinds, st.integers(0, 10 ** 6), _targets, _sources),
    st.tuples(st.just("mutate"), _pools, _kinds, st.integers(0, 10 ** 6), st.integers(0, 199),
              st.integers(1, 255), _targets),
    st.tuples(st.just("random"), st.binary(max_size=200), _targets),
    st.tuples(st.just("forge"), st.sampled_from(["hello", "reply", "state_long_term_key", "state_other_key",
                                                 "state_random_key"]), _targets),
    st.tuples(st.just("replay_all"), st.sampled_from(["ended", "other_key"]), _targets, _sources,
              st.booleans()),
    st.tuples(st.just("restart"), _targets),
    st.tuples(st.just("silence"), st.sampled_from([0.1, 0.3, 2.0])),
)


def _address(h: _Harness, to: str, source: str) -> tuple:
    if source == "attacker":
        return h.c.address
    return h.b.address if to == "leader" else h.a.address


def _forge(h: _Harness, what: str, to: str) -> bytes:
    nonce = os.urandom(16)
    if what == "hello":
        return hs.HandshakeCodec(OTHER_KEY).hello(nonce)
    if what == "reply":
        nl = h.leader._hs_nonce or nonce                          # even one to the leader's own nonce
        return hs.HandshakeCodec(OTHER_KEY).reply(1234, nl, nonce)
    link = getattr(h, to)
    key = {"state_long_term_key": KEY, "state_other_key": OTHER_KEY, "state_random_key": os.urandom(32)}[what]
    kind = KIND_LEADER if to == "follower" else KIND_FOLLOWER
    session = link.session or next(iter(link._pending), 1)
    return PacketCodec(key).encode_packet(pk.Packet(kind=kind, session=session, seq=10 ** 6, t_wall=0.0,
                                                    t_device=0.0, position=(9.0, 9.0, 9.0)))


@SLOW
@given(st.lists(_ops, min_size=3, max_size=40))
def test_no_packet_not_made_with_the_session_key_is_ever_accepted(ops):
    h = _Harness()
    for op in ops:
        kind = op[0]
        if kind == "tick":
            h.tick(op[1], op[2])
        elif kind == "release":
            if h.held:
                to, data, addr = h.held.pop(op[1] % len(h.held))
                h.deliver(to, data, addr)
        elif kind == "replay":
            _, pool, sel, i, to, source = op
            h.deliver(to, h.pick(pool, sel, i, to), _address(h, to, source))
        elif kind == "replay_all":                                 # a whole capture, as an attacker would
            _, pool, to, source, backwards = op
            for data in (reversed(h.pools[pool]) if backwards else h.pools[pool]):
                h.deliver(to, data, _address(h, to, source))
        elif kind == "mutate":
            _, pool, sel, i, pos, xor, to = op
            data = bytearray(h.pick(pool, sel, i, to))
            data[pos % len(data)] ^= xor
            h.deliver(to, bytes(data), _address(h, to, "peer"))
        elif kind == "random":
            h.deliver(op[2], op[1], _address(h, op[2], "peer"))
        elif kind == "forge":
            h.deliver(op[2], _forge(h, op[1], op[2]), _address(h, op[2], "peer"))
        elif kind == "restart":
            h.restart(op[1])
        elif kind == "silence":
            h.t += op[1]
    # whatever came before, a clean link sets up a session and carries fresh states
    h.held.clear()
    sent_before = h.leader.counters["sent"]
    for _ in range(200):
        h.tick(0.01, "now")
        if (h.leader.established and h.leader.session == h.follower.session
                and h.follower.latest is not None and h.follower.latest.seq > sent_before
                and h.follower.latest.session == h.leader.session):
            break
    else:
        raise AssertionError(f"no session after a clean second: {h.leader!r} {h.follower!r}")
