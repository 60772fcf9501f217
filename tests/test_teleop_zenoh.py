"""Teleoperation over Zenoh (teleop/zenoh_link.py): leader and follower on two real-time simulated
OMNIs linked by Zenoh on loopback; the payload, the drops, the refusals and the CLI pair.

Every session: multicast scouting off, ``tcp/127.0.0.1:<free port>`` endpoints, closed in
``finally``; every wait has a deadline and asserts what it waited for, never how fast."""
from __future__ import annotations

import contextlib

import itertools
import json
import math
import re
import signal
import struct
import subprocess
import sys
import threading
import time

import pytest

import hapticbridge as hb
from hapticbridge.net.session import NetError, NetOptions, free_port, open_session
from hapticbridge.sim.hand import RecordedHand
from hapticbridge.teleop import Follower, Leader, ZenohLink
from hapticbridge.teleop.environment import Wall, attach_wall
from hapticbridge.teleop.packet import FLAG_ENGAGED, FLAG_HOLDING, KIND_FOLLOWER, KIND_LEADER
from hapticbridge.teleop.zenoh_link import STATE_FORMAT, STATE_SIZE, decode_state, encode_state, teleop_key

DEADLINE = 20.0     # s: only a failing wait takes this long
#: s: the sides' link timeout where link loss is not what a test is about (a loaded 2-core
#: machine can hold a process off the CPU for longer than the default 50 ms)
LOOSE = 0.5
#: N/m and N: the follower's tracking stiffness and both devices' force clamp. After a stall a
#: real-time simulated arm catches up in one long step under the torque of the tick before: at the
#: model's nominal 700 N/m and 3.3 N a stall of a few tens of ms on a loaded machine threw the light
#: arm past the velocity guard (1 run in 5 at load 10); with these, 0 in 14. What is asserted
#: needs well under 1 N.
STIFFNESS = 300.0
MAX_FORCE = 1.5
_ns = itertools.count()


def _until(pred, timeout: float = DEADLINE) -> bool:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


def _endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def _namespace() -> str:
    return f"/zt{next(_ns)}"


def _dist(a, b) -> float:
    return math.dist(tuple(a), tuple(b))


class _Threads:
    """Wraps a ZenohLink method (``_put``: the one call into zenoh's publisher; ``poll``: the
    reading of the subscription and every check of a received sample): the threads it ran on."""

    def __init__(self, link: ZenohLink, name: str) -> None:
        self.threads: set = set()
        inner = getattr(link, name)

        def wrapped(*args):
            self.threads.add(threading.get_native_id())
            return inner(*args)
        setattr(link, name, wrapped)      # an instance attribute over the class's method


@pytest.fixture
def pair():
    """A follower link listening and a leader link connecting on one free loopback port, and two
    real-time simulated OMNIs (on_tick budget 100 ms: only a hung tick overruns, not one a
    loaded machine preempted; force clamp ``MAX_FORCE``)."""
    ep, ns = _endpoint(), _namespace()
    links, devs = [], []
    try:
        fl = ZenohLink("follower", listen=ep, namespace=ns, session_timeout=0.3)
        links.append(fl)
        ll = ZenohLink("leader", connect=ep, namespace=ns)
        links.append(ll)
        for _ in range(2):
            devs.append(hb.open("mock://?hand=none&tremor=0"))
        for d in devs:
            d.safety.user_budget_ns = 100_000_000
            d.safety.max_force = MAX_FORCE
            d.run(0.01)
        yield {"ep": ep, "ns": ns, "fl": fl, "ll": ll, "ldev": devs[0], "fdev": devs[1], "links": links}
    finally:
        for d in devs:
            d.close()
        for link in links:
            link.close()


def _attach(p, timeout=LOOSE, passivity=True):
    fol = Follower(p["fdev"], p["fl"], clutch=0, timeout=timeout, stiffness=STIFFNESS,
                   passivity=passivity).attach()
    lead = Leader(p["ldev"], p["ll"], timeout=timeout, passivity=passivity).attach()
    return fol, lead


def _why(p, fol, lead) -> str:
    return (f"faults {p['ldev'].fault!r} {p['fdev'].fault!r}; leader {lead.status()}; "
            f"follower {fol.status()}")


def test_the_follower_tracks_the_leader_energy_terms_arrive_and_the_tick_never_calls_zenoh(pair):
    """Tracking with the passivity controllers off (their observers still count the energies
    that travel): on a loaded machine a stalled tick is a delay, and the follower's controller
    may then withhold part of a step until the leader's reported energy pays for it, which a
    leader at rest never does; that is passivity's trade, tested in lock-step elsewhere."""
    ldev, fdev, ll, fl = pair["ldev"], pair["fdev"], pair["ll"], pair["fl"]
    calls = [_Threads(link, name) for link in (ll, fl) for name in ("_put", "poll")]
    p0 = ldev.simulator.tip_position()
    moved = (p0[0] + 0.03, p0[1] + 0.01, p0[2])
    fol, lead = _attach(pair, passivity=False)
    assert fol.io is fl and lead.io is ll and fl.threaded and ll.threaded
    ldev.simulator.set_hand(RecordedHand([0.0, 0.3, 1.0], [p0, p0, moved]))
    try:
        def settled():
            lp, fp = ldev.state().position, fdev.state().position
            return (_dist(lp, p0) > 0.025 and fol.link_up and lead.link_up
                    and _dist(fp, fol.mapping.position(*lp)) < 0.005)   # joint friction: ~1.5 mm at rest
        assert _until(settled), (ldev.state().position, fdev.state().position, _why(pair, fol, lead))
        # the energy terms: each side holds the other's cumulative input energy as last reported
        assert _until(lambda: fol.passivity.remote_in > 0.0 and lead.passivity.remote_in > 0.0
                      and ll.latest.energy_out > 0.0 and fl.latest.energy_out >= 0.0)
        lst, fst = ll.latest, fl.latest
        assert 0.0 < fst.energy_in <= lead.passivity.energy_in      # a report never runs ahead
        assert 0.0 < lst.energy_out <= fol.passivity.energy_out and lst.flags & FLAG_ENGAGED
        st = fol.status()
        assert st["link"] == "zenoh" and st["accepted"] > 0 and st["remote_energy_in_J"] > 0.0
        assert lead.status()["rtt_s"] is not None and lead.status()["rtt_s"] >= 0.0
    finally:
        fol.detach()
        lead.detach()
    assert fdev.fault is None and ldev.fault is None
    # every publish and every read of the subscriptions ran on an I/O thread, none on a servo thread
    servo = {fdev.loop.native_id, ldev.loop.native_id}
    assert None not in servo and all(c.threads for c in calls)
    assert not set().union(*(c.threads for c in calls)) & servo
    for link in (ll, fl):
        assert sum(link.drops.values()) == 0, link.drops


def test_the_leader_feels_the_follower_contact_force_with_its_sign(pair):
    """A wall 15 mm along +x of the follower: the leader's hand moves 30 mm along +x, the
    follower stops at the wall and the leader is pushed back along -x, as the wall pushes.
    (A soft wall: after a stall the simulator catches up in one long tick, with the wall's
    force of the tick before.)"""
    ldev, fdev = pair["ldev"], pair["fdev"]
    p0, f0 = ldev.simulator.tip_position(), fdev.simulator.tip_position()
    wall = Wall((f0[0] + 0.015, f0[1], f0[2]), (-1.0, 0.0, 0.0), stiffness=800.0)
    attach_wall(fdev, wall)
    fol, lead = _attach(pair)
    ldev.simulator.set_hand(RecordedHand([0.0, 0.3, 1.5], [p0, p0, (p0[0] + 0.03, p0[1], p0[2])]))
    try:
        def pushed_back():    # at one moment: in contact, and the leader pushed along -x
            r, w = lead.rendered, wall.force_now
            return (w[0] < -0.3 and r[0] < -0.3 and abs(r[0]) > abs(r[2])
                    and fdev.state().position[0] < f0[0] + 0.025)     # the follower stopped at the wall
        assert _until(pushed_back), (wall.force_now, fdev.state().position, _why(pair, fol, lead))
    finally:
        fol.detach()
        lead.detach()
    assert fdev.fault is None and ldev.fault is None


def test_a_silent_leader_makes_the_follower_hold_and_a_restarted_one_is_taken(pair):
    """As over UDP: after ``timeout`` s of silence the follower's clutch opens (it holds where it
    is); a leader restarted (a new sender session) is taken after ``session_timeout`` s of
    silence, with its energy counted from zero; a silent follower fades the leader's force out."""
    ldev, fdev, ll, fl = pair["ldev"], pair["fdev"], pair["ll"], pair["fl"]
    fol, lead = _attach(pair, timeout=0.2)
    try:
        assert _until(lambda: fol.link_up and fol.clutch.engaged and lead.link_up
                      and fol.status()["accepted"] > 100), _why(pair, fol, lead)
        assert fl.sessions == 1 and fl.remote_session == ll.session_id
        lead.detach()
        ll.close()                                   # the leader process is gone
        losses = fol.link_losses
        assert _until(lambda: not fol.link_up)
        assert fol.io.silence() > fol.timeout        # the same timeout semantics as the UDP follower
        assert fol.link_losses == losses + 1 and not fol.clutch.engaged
        assert _until(lambda: fl._tx is not None and fl._tx[-1] & FLAG_HOLDING)   # it says so
        ref = list(fol.reference)
        t0 = fdev.state().t
        assert _until(lambda: fdev.state().t > t0 + 0.3)
        assert _dist(fol.reference, ref) < 1e-9                   # it holds its reference ...
        assert _dist(fdev.state().position, ref) < 0.002          # ... and the tip is there
        # a new leader process: a new sender session, taken once the old one has been silent
        ll2 = ZenohLink("leader", connect=pair["ep"], namespace=pair["ns"])
        pair["links"].append(ll2)
        assert ll2.session_id != ll.session_id
        lead2 = Leader(ldev, ll2, timeout=0.2).attach()
        try:
            assert _until(lambda: fol.link_up and fl.remote_session == ll2.session_id), _why(pair, fol, lead2)
            assert fl.sessions == 2      # (its first samples, within session_timeout of the old
                                         # one's last, were foreign_session: a second live sender)
            assert _until(lambda: lead2.link_up and lead2.level == 1.0), _why(pair, fol, lead2)
            # the follower goes silent: the leader's force fades to zero
            fol.detach()
            fl.close()
            losses = lead2.link_losses
            assert _until(lambda: not lead2.link_up and lead2.level == 0.0 and lead2.rendered == [0.0] * 3)
            assert lead2.link_losses == losses + 1
        finally:
            lead2.detach()
    finally:
        fol.detach()
        lead.detach()
    assert fdev.fault is None and ldev.fault is None


@contextlib.contextmanager
def plain_leader():
    """A follower ZenohLink listening on a free loopback port and a plain zenoh session
    publishing on the leader's key, linked (the follower's subscription is known): yields
    (follower, session, publisher, namespace)."""
    ep, ns = _endpoint(), _namespace()
    fl = ZenohLink("follower", listen=ep, namespace=ns, session_timeout=0.3)
    s = None
    try:
        s = open_session(NetOptions(connect=(ep,)))
        pub = s.declare_publisher(teleop_key(0, ns, "leader"))
        assert _until(lambda: pub.matching_status)
        yield fl, s, pub, ns
    finally:
        if s is not None:
            s.close()
        fl.close()


def test_stale_replayed_and_foreign_samples_from_a_plain_publisher_are_dropped_and_counted():
    with plain_leader() as (fl, s, pub, ns):

        def state(session, seq, *, kind=KIND_LEADER, x=0.0, energy=0.0, energy_out=0.0):
            return encode_state(kind, session, seq, time.time(), seq * 1e-3, (x, 0.0, 0.0), (0, 0, 0, 1),
                                (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), energy, energy_out, 0, FLAG_ENGAGED)

        sent = 0

        def send(*payloads):
            nonlocal sent
            for p in payloads:
                pub.put(p)
            sent += len(payloads)
            assert _until(lambda: fl.poll() is None and fl.counters["received"] == sent), (fl.counters, sent)

        A, B = 0xA, 0xB
        send(state(A, 1), state(A, 2), state(A, 3, x=0.3, energy=0.5, energy_out=0.25))
        got = fl.take()
        assert got is not None and got.seq == 3 and got.position[0] == 0.3 and fl.session == A
        assert got.energy_in == 0.5 and got.energy_out == 0.25
        assert fl.take() is None                              # taken once
        send(state(A, 2), state(A, 5), state(A, 4), state(A, 5), state(A, 1))
        assert fl.take().seq == 5
        send(state(A, 200), state(A, 100))                    # older than the 64-sample window
        send(state(B, 1))                                     # a second sender while A is live
        bad = bytearray(state(A, 300))
        bad[2] = 9
        nan = bytearray(state(A, 301))
        struct.pack_into("<d", nan, 140, float("nan"))        # energy_in
        send(b"junk", state(A, 302)[:100], bytes(nan), state(A, 0), bytes(bad),
             state(A, 303, kind=KIND_FOLLOWER))
        c = fl.counters
        assert (c["accepted"], c["replayed"], c["stale"], c["foreign_session"]) == (5, 3, 2, 1), c
        assert (c["malformed"], c["bad_version"], c["wrong_kind"]) == (4, 1, 1), c
        assert c["received"] == sent == 17
        assert fl.take().seq == 200 and fl.take() is None     # nothing dropped was acted on
        # A goes silent: a restarted leader (session B) is taken from seq 1, and A never again
        t_silent = time.monotonic()
        assert _until(lambda: time.monotonic() - t_silent > 0.35)
        send(state(B, 1, x=0.7))
        assert fl.take().position[0] == 0.7 and fl.session == B and fl.sessions == 2
        send(state(A, 400))
        assert fl.counters["foreign_session"] == 2 and "ended" in fl.last_error["foreign_session"]
        assert fl.take() is None


def test_over_mutual_tls_and_only_from_the_named_certificate(tmp_path):
    """Security is Zenoh's: a follower on a tls/ endpoint takes a leader that proves a certificate
    of the CA; with command_subjects, Zenoh's access control lets only that certificate's common
    name publish leader states to it (the follower's own states still reach the leader)."""
    from netcerts import make_pki
    pki = make_pki(tmp_path)
    srv, cli = pki.server, pki.client
    links = []

    def side(role, ep, leaf, **kw):
        link = ZenohLink(role, namespace=ns, tls_ca=pki.ca, tls_cert=leaf.cert, tls_key=leaf.key,
                         **({"listen": ep} if role == "follower" else {"connect": ep}), **kw)
        links.append(link)
        return link

    def exchange(ll, fl):      # plain clients: send a state, read what came (no I/O threads)
        ll.send(0.0, (0.1, 0.2, 0.3), energy_in=0.1)
        fl.send(0.0, (0.0, 0.0, 0.0), force=(0.0, 0.0, 1.0))
        time.sleep(0.002)
        ll.poll()
        fl.poll()

    try:
        ns = _namespace()
        ep = f"tls/127.0.0.1:{free_port()}"
        fl = side("follower", ep, srv, command_subjects=(cli.common_name,))
        ll = side("leader", ep, cli)
        assert fl.authenticated and ll.authenticated
        assert _until(lambda: exchange(ll, fl) or (fl.counters["accepted"] > 5 and ll.counters["accepted"] > 5))
        assert fl.latest.position == (0.1, 0.2, 0.3) and ll.latest.force == (0.0, 0.0, 1.0)
        # a follower that names another certificate: the client's leader states never get in
        ns = _namespace()
        ep2 = f"tls/127.0.0.1:{free_port()}"
        fl2 = side("follower", ep2, srv, command_subjects=("somebody-else",))
        ll2 = side("leader", ep2, cli)
        assert _until(lambda: exchange(ll2, fl2) or ll2.counters["accepted"] > 20)   # the link is up
        for _ in range(20):
            exchange(ll2, fl2)
        assert ll2.counters["sent"] > 40 and fl2.counters["received"] == 0
    finally:
        for link in links:
            link.close()


def test_links_on_a_session_of_the_caller_leave_it_open():
    """Both sides on one (caller's) session: Zenoh delivers a session's own samples to its own
    subscribers, so the two exchange states; closing the links leaves the session open."""
    ns = _namespace()
    s = open_session(NetOptions(namespace=ns))
    try:
        with pytest.raises(ValueError, match="not both"):
            ZenohLink("leader", options=NetOptions(), connect=_endpoint())
        ll = ZenohLink("leader", session=s, namespace=ns)
        fl = ZenohLink("follower", session=s, namespace=ns)
        try:
            def exchange():
                ll.send(1.0, (0.1, 0.0, 0.0), energy_in=0.2, energy_out=0.1)
                fl.send(1.0, (0.0, 0.1, 0.0), force=(0.0, 0.0, -1.0), energy_in=0.05)
                time.sleep(0.002)
                ll.poll()
                fl.poll()
                return fl.counters["accepted"] > 0 and ll.counters["accepted"] > 0
            assert _until(exchange)
            assert fl.latest.energy_in == 0.2 and fl.latest.energy_out == 0.1 and ll.latest.force[2] == -1.0
        finally:
            ll.close()
            fl.close()
        assert not s.is_closed()
    finally:
        s.close()


def test_the_payload_is_the_documented_little_endian_struct():
    data = encode_state(KIND_FOLLOWER, 0x1122334455667788, 7, 12.5, 3.25, (0.1, 0.2, 0.3), (0.0, 0.0, 0.6, 0.8),
                        (1.0, 2.0, 3.0), (-4.0, 5.0, -6.0), 0.75, 0.5, 3, 5, 6, 0.001)
    assert len(data) == STATE_SIZE == 180 and STATE_FORMAT.startswith("<")
    assert data[:4] == b"HZ\x01\x02"
    u = struct.unpack_from
    assert u("<QQdd", data, 4) == (0x1122334455667788, 7, 12.5, 3.25)
    assert u("<3d", data, 36) == (0.1, 0.2, 0.3) and u("<4d", data, 60) == (0.0, 0.0, 0.6, 0.8)
    assert u("<3d", data, 92) == (1.0, 2.0, 3.0) and u("<3d", data, 116) == (-4.0, 5.0, -6.0)
    assert u("<ddIIQd", data, 140) == (0.75, 0.5, 3, 5, 6, 0.001)
    st = decode_state(data)
    assert (st.kind, st.seq, st.position, st.energy_in, st.energy_out, st.buttons, st.flags) == \
        (KIND_FOLLOWER, 7, (0.1, 0.2, 0.3), 0.75, 0.5, 3, 5)
    assert teleop_key(3, "/lab/omni", "leader") == "hapticbridge/3/teleop/lab/omni/leader"


def test_refusals():
    # plaintext off this machine: refused by net.session before anything is opened
    with pytest.raises(NetError, match="without mutual TLS"):
        ZenohLink("leader", connect="tcp/192.0.2.1:7447")       # TEST-NET: never contacted
    with pytest.raises(NetError, match="without mutual TLS"):
        ZenohLink("follower", listen="tcp/0.0.0.0:7447")
    with pytest.raises(NetError):
        ZenohLink("follower", listen=_endpoint(), namespace="/a*b")
    with pytest.raises(ValueError):
        ZenohLink("observer", listen=_endpoint())
    with pytest.raises(ValueError):
        ZenohLink("leader", connect=_endpoint(), io="fast")
    link = ZenohLink("follower", listen=_endpoint(), namespace=_namespace())
    try:
        with hb.open("mock://?realtime=0") as dev:
            with pytest.raises(ValueError, match="leader-kind"):
                Leader(dev, link)
        with hb.open("mock://?hand=none") as dev:        # a real-time servo thread never calls zenoh
            with pytest.raises(ValueError, match="lock-step"):
                Follower(dev, link, io="tick")
    finally:
        link.close()


def test_cli_refuses_the_other_links_options(capsys):
    from hapticbridge.cli import main
    url = "mock://?realtime=0"
    cases = [(["teleop", "leader", url, "--link", "zenoh"], "needs --listen or --connect"),
             (["teleop", "follower", url, "--connect", _endpoint()], "not an option of --link udp"),
             (["teleop", "leader", url, "--link", "zenoh", "--connect", _endpoint(), "--key-file", "k"],
              "not an option of --link zenoh"),
             (["teleop", "follower", url, "--link", "zenoh", "--listen", "tcp/0.0.0.0:7447"], "without mutual TLS"),
             (["teleop", "leader", url], "needs a peer")]
    for argv, text in cases:
        assert main(argv + ["--seconds", "0.1"]) == 2, argv
        assert text in capsys.readouterr().err, argv


@pytest.mark.slow
def test_importing_the_teleop_package_does_not_import_zenoh():
    code = "import sys, hapticbridge.teleop; assert 'zenoh' not in sys.modules, 'zenoh'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


@pytest.mark.slow
def test_leader_and_follower_processes_over_zenoh():
    """``teleop follower --link zenoh --listen`` and ``teleop leader --link zenoh --connect``: traffic
    both ways, a summary each (the leader's human one, the follower's JSON), exit 0 (the leader
    after --seconds, the follower on SIGTERM).
    Softer gains and a longer link timeout than the defaults, as in the tests above: what a
    loaded machine does to two real-time simulated arms is not the subject here."""
    from cli_helpers import kill_group, run_cli, spawn, stop, wait_for
    ep = _endpoint()
    fol = spawn(["teleop", "follower", "mock://?hand=none", "--link", "zenoh", "--listen", ep,
                 "--clutch-button", "0", "--stiffness", str(STIFFNESS), "--timeout", "500",
                 "--quiet", "--json"])
    try:
        wait_for(fol, "teleop follower over zenoh")
        lead = run_cli(["teleop", "leader", "mock://?hand=circle", "--link", "zenoh", "--connect", ep,
                        "--max-force", str(MAX_FORCE), "--timeout", "500", "--seconds", "1.0"])
        out, err = stop(fol, signal.SIGTERM)
    finally:
        kill_group(fol)
    assert lead.returncode == 0, lead.stderr
    assert fol.returncode == 0, err
    assert "teleop leader over zenoh" in lead.stderr
    assert any(ln.startswith("link ") for ln in lead.stderr.splitlines())   # the status line
    m = re.fullmatch(r"sent (\d+), accepted (\d+), dropped none, link losses \d+, "
                     r"passivity dissipated [0-9.]+ J\n", lead.stdout)
    assert m, lead.stdout
    l_sent, l_accepted = int(m.group(1)), int(m.group(2))
    fs = json.loads(out)
    assert fs["link"] == "zenoh" and fs["fault"] is None
    assert l_accepted > 0 and fs["accepted"] > 0                   # both ways
    assert fs["accepted"] <= l_sent and l_accepted <= fs["sent"]
    assert sum(fs[k] for k in ("malformed", "bad_version", "wrong_kind", "foreign_session",
                               "replayed", "stale")) == 0
    assert "Traceback" not in err + lead.stderr


@pytest.mark.parametrize("wild", ["hapticbridge/0/teleop/{ns}/*", "hapticbridge/**", "**"])
def test_a_wildcard_key_leader_state_is_dropped_not_followed(wild):
    """A put on a wildcard key overlapping the leader's (which command_subjects' access control
    does not cover) reaches the follower's subscription: dropped as malformed, never taken."""
    with plain_leader() as (fl, s, pub, ns):
        wpub = s.declare_publisher(wild.format(ns=ns.strip("/")))
        payload = encode_state(KIND_LEADER, 0xA, 1, time.time(), 1e-3, (0.3, 0.0, 0.0), (0, 0, 0, 1),
                               (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0, 0, FLAG_ENGAGED)

        def polled():
            wpub.put(payload)
            fl.poll()
            return fl.counters["malformed"] >= 3

        assert _until(polled), fl.counters
        assert fl.counters["accepted"] == 0 and fl.take() is None and fl.session is None
        assert "not the peer's key" in fl.last_error["malformed"]
        pub.put(payload)                                      # the exact key still works
        assert _until(lambda: fl.poll() is not None or fl.counters["accepted"] == 1), fl.counters
