"""Teleop packets and the link: format, HMAC, every kind of bad datagram dropped and
counted, replay window, security refusals, keys, impairment, real UDP on loopback."""
from __future__ import annotations

import struct

import pytest

from hapticbridge.teleop import (DROP_REASONS, KIND_FOLLOWER, KIND_LEADER, Impairment, Link, Packet,
                                 PacketCodec, PacketError, TeleopClient, TeleopSecurityError, UdpEndpoint,
                                 load_key, memory_pair, open_link)
from hapticbridge.teleop import packet as pk

KEY = bytes(range(32))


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
    assert data[:2] == b"HT" and data[2] == pk.VERSION and data[3] == KIND_LEADER
    q = c.decode(data)
    assert q == p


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
    import hashlib
    import hmac
    return body + hmac.digest(key, body, hashlib.sha256)[:pk.MAC_SIZE]


def test_authenticated_but_invalid_content_is_malformed():
    c = PacketCodec(KEY)
    good = c.encode_packet(_pkt())
    body = bytearray(good[:pk.BODY_SIZE])
    struct.pack_into("<d", body, 32, float("nan"))                 # position x = NaN
    with pytest.raises(PacketError, match="non-finite") as ei:
        c.decode(_resigned(bytes(body)))
    assert ei.value.reason == "malformed"
    body = bytearray(good[:pk.BODY_SIZE])
    body[3] = 9                                                    # unknown kind
    assert pytest.raises(PacketError, c.decode, _resigned(bytes(body))).value.reason == "malformed"
    body = bytearray(good[:pk.BODY_SIZE])
    body[2] = pk.VERSION + 1
    assert pytest.raises(PacketError, c.decode, _resigned(bytes(body))).value.reason == "bad_version"


def _pair(**kw):
    a, b = memory_pair()
    leader = Link(a, kind=KIND_LEADER, peer=b.address, key=KEY, **kw)
    follower = Link(b, kind=KIND_FOLLOWER, key=KEY, **kw)
    return a, b, leader, follower


def test_every_bad_datagram_is_dropped_counted_and_never_acted_on():
    a, b, leader, follower = _pair()
    leader.send(0.0, (0.1, 0.0, 0.0), (0, 0, 0), (0, 0, 0))
    first = follower.poll()
    assert first is not None and first.position == (0.1, 0.0, 0.0)
    codec = PacketCodec(KEY)
    sess = leader.session
    good2 = codec.encode_packet(_pkt(seq=2, session=sess, position=(0.2, 0, 0)))
    bad = {
        "malformed": [b"garbage", good2[:100]],
        "unauthenticated": [PacketCodec(bytes(32)).encode_packet(_pkt(seq=5, session=sess, position=(9, 9, 9)))],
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
    assert d == {"malformed": 2, "bad_version": 0, "unauthenticated": 1, "foreign_peer": 1, "wrong_kind": 1,
                 "foreign_session": 1, "replayed": 2, "stale": 0}
    assert follower.latest.position == (0.2, 0.0, 0.0)
    assert set(d) == set(DROP_REASONS)


def test_reordered_and_duplicated_datagrams_only_the_newest_acts():
    a, b, leader, follower = _pair()
    datagrams = []
    for i in range(5):
        leader.send(i * 0.001, (i * 0.01, 0.0, 0.0), (0, 0, 0), (0, 0, 0))
        datagrams.append(b.inbox.pop()[0])
    for i in (0, 3, 1, 2, 3, 4, 4):
        b.inject(datagrams[i], a.address)
    pkt = follower.poll()
    assert pkt.seq == 5 and pkt.position[0] == pytest.approx(0.04)
    assert follower.drops["stale"] == 2 and follower.drops["replayed"] == 2
    assert follower.counters["accepted"] == 3


def test_a_window_older_packet_is_stale_and_a_restarted_peer_is_taken_after_silence():
    t = [0.0]
    a, b, leader, follower = _pair(clock=lambda: t[0], session_timeout=0.5)
    for i in range(100):
        leader.send(0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0))
    old = None
    for data, _ in list(b.inbox):
        old = old or data
    follower.poll()
    b.inject(old, a.address)                                       # seq 1, far outside the window
    follower.poll()
    assert follower.drops["stale"] == 1
    restarted = Link(a, kind=KIND_LEADER, peer=b.address, key=KEY, clock=lambda: t[0])
    restarted.send(0.0, (0.3, 0, 0), (0, 0, 0), (0, 0, 0))
    assert follower.poll() is None and follower.drops["foreign_session"] == 1
    t[0] = 1.0                                                     # the old session went silent
    restarted.send(0.0, (0.3, 0, 0), (0, 0, 0), (0, 0, 0))
    assert follower.poll().position == (0.3, 0.0, 0.0)
    # a recording of the ended session, replayed after the new one goes silent, is refused
    t[0] = 3.0
    b.inject(old, a.address)
    assert follower.poll() is None and follower.drops["foreign_session"] == 2
    assert follower.latest.position == (0.3, 0.0, 0.0)


def test_round_trip_time_from_echoes_without_shared_clocks():
    t = [0.0]
    a, b, leader, follower = _pair(clock=lambda: t[0])
    leader.send(0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0))
    t[0] = 0.030
    follower.poll()
    t[0] = 0.035                                                   # the follower answers 5 ms later
    follower.send(0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0))
    t[0] = 0.070
    leader.poll()
    assert leader.last_rtt == pytest.approx(0.065)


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


def test_keys_must_match_between_the_ends():
    a, b = memory_pair()
    leader = Link(a, kind=KIND_LEADER, peer=b.address, key=KEY)
    follower = Link(b, kind=KIND_FOLLOWER, key=bytes(reversed(KEY)))
    leader.send(0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert follower.poll() is None and follower.drops["unauthenticated"] == 1


def test_udp_loopback_both_ways_with_clients():
    with TeleopClient("follower", listen="127.0.0.1:0", key=KEY) as fol, \
            TeleopClient("leader", listen="127.0.0.1:0", peer=fol.address, key=KEY) as lead:
        assert fol.send(0.0, (0, 0, 0)) is False                   # no leader known yet
        assert lead.send(0.001, (0.1, 0.2, 0.3), buttons=1)
        got = fol.wait(2.0)
        assert got is not None and got.position == (0.1, 0.2, 0.3) and got.buttons == 1
        assert fol.send(0.002, (0.0, 0.0, 0.1), force=(0, 0, 1.5), flags=pk.FLAG_ENGAGED)
        back = lead.wait(2.0)
        assert back.force == (0.0, 0.0, 1.5) and back.echo_seq == 1
        assert lead.link.last_rtt is not None and lead.link.last_rtt >= 0.0
        # a third party with the right key but another address is refused by the locked follower
        with TeleopClient("leader", listen="127.0.0.1:0", peer=fol.address, key=KEY) as intruder:
            intruder.send(0.0, (9, 9, 9))
            import time
            deadline = time.monotonic() + 2.0
            while fol.counters["foreign_peer"] == 0 and time.monotonic() < deadline:
                fol.link.endpoint.wait(0.05)
                fol.receive()
            assert fol.counters["foreign_peer"] == 1
            assert fol.latest.position == (0.1, 0.2, 0.3)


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


def test_impaired_link_counts_duplicates_and_reordering():
    t = [0.0]
    a, b = memory_pair()
    leader = Link(a, kind=KIND_LEADER, peer=b.address, key=KEY, clock=lambda: t[0],
                  impairment=Impairment(delay=0.005, jitter=0.004, duplicate=0.3, seed=1))
    follower = Link(b, kind=KIND_FOLLOWER, key=KEY, clock=lambda: t[0])
    seqs = []
    for i in range(500):
        t[0] = i * 0.001
        leader.send(t[0], (i * 1e-4, 0, 0), (0, 0, 0), (0, 0, 0))
        p = follower.poll()
        if p is not None:
            seqs.append(p.seq)
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)   # acted on in order, once each
    assert follower.drops["replayed"] > 50 and follower.drops["stale"] > 10
