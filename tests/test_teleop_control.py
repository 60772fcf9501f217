"""Bilateral teleoperation on two lock-step simulated OMNIs: tracking, force feedback,
passivity under 0-200 ms round-trip delay (and the instability without it), link
loss and recovery, the clutch, the mapping."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hapticbridge.sim.hand import RecordedHand
from hapticbridge.teleop import FollowerPassivity, LeaderPassivity, WorkspaceMapping
from hapticbridge.teleop.demo import TeleopRig, run_demo

SECONDS = 4.0


@pytest.fixture(scope="module")
def press_runs():
    """The press-into-a-wall demo at 0, 50, 200 ms round trip (passivity on) and 200 ms off."""
    out = {}
    for key, delay, pas in (("0", 0.0, True), ("50", 0.05, True), ("200", 0.2, True), ("200off", 0.2, False)):
        out[key] = run_demo(seconds=SECONDS, delay=delay, passivity=pas, series=True)
    return out


def _late(run, t_from=2.5):
    s = run["series"]
    t = s["t"] - s["t"][0]
    return s, t >= t_from


def _vz_rms(run, t_from=2.5):
    s, late = _late(run, t_from)
    vz = np.gradient(s["leader"][:, 2], 1e-3)
    return float(np.sqrt(np.mean(vz[late] ** 2)))


@pytest.mark.parametrize("key", ["0", "50", "200"])
def test_passivity_keeps_the_network_passive_and_the_contact_steady(press_runs, key):
    r = press_runs[key]
    assert r["faults"] == [None, None]
    # the network never puts out more energy than was put in (within rounding)
    assert r["network_energy_min_J"] >= -1e-6
    # the hand rests on the wall: most ticks are in contact, no bouncing off
    assert r["contact_fraction"] > 0.85
    # no growing oscillation: the leader's vertical speed late in the run stays small
    assert _vz_rms(r) < 0.1
    s, late = _late(r)
    assert np.max(np.abs(s["leader"][late, 2] - s["leader"][late, 2].mean())) < 0.01


@pytest.mark.parametrize("key, tol", [("0", 0.1), ("50", 0.2), ("200", 0.3)])
def test_the_wall_force_comes_back_to_the_hand(press_runs, key, tol):
    s, late = _late(press_runs[key])
    felt = s["rendered"][late, 2].mean()
    wall = s["wall"][late, 2].mean()
    assert wall > 1.0                                   # the follower really presses the wall
    assert felt > 0.5                                   # pushed back out of the wall (+z)
    assert abs(felt - wall) < tol * wall


def test_tracking_in_free_motion_degrades_with_delay_only_by_the_delay(press_runs):
    assert press_runs["0"]["tracking_rms_mm"] < 2.0
    for key in ("50", "200"):
        # against the leader as it was one one-way delay earlier, the error stays small
        assert press_runs[key]["tracking_rms_delay_compensated_mm"] < 2.0
    assert press_runs["200"]["tracking_rms_mm"] > press_runs["0"]["tracking_rms_mm"]


def test_without_passivity_200ms_delay_is_unstable(press_runs):
    off, on = press_runs["200off"], press_runs["200"]
    # the delayed channel generates energy ...
    assert off["network_energy_min_J"] < -0.5
    # ... that shows as violent motion: far worse tracking and a shaking hand (or a tripped guard)
    assert off["tracking_rms_mm"] > 5 * on["tracking_rms_mm"]
    assert _vz_rms(off) > 2 * _vz_rms(on) or off["faults"] != [None, None]
    assert off["contact_fraction"] < on["contact_fraction"]


def test_free_space_circle_tracking_at_zero_delay():
    r = run_demo(seconds=2.0, path="circle", radius=0.03, freq=1.0)
    assert r["tracking_rms_mm"] < 2.0
    assert r["faults"] == [None, None]


def test_link_loss_holds_the_follower_fades_the_force_and_resumes_without_a_jump():
    with TeleopRig(delay=0.0, seed=3) as rig:
        p0 = rig.leader_p0
        # press into the wall, stay there
        rig.leader_sim.set_hand(RecordedHand([0.0, 0.2, 1.0], [p0, p0, (p0[0], p0[1], p0[2] - 0.02)]))
        rig.run(1.5)
        assert rig.leader.rendered[2] > 0.8 and rig.leader.link_up
        ref_before = list(rig.follower.reference)
        # cut both directions
        rig.leader_link.impairment.loss = rig.follower_link.impairment.loss = 1.0
        rig.run(0.045)
        assert rig.follower.link_up and rig.leader.link_up         # not yet: 50 ms silence by default
        rig.run(0.01)
        assert not rig.follower.link_up and not rig.leader.link_up
        forces, refs, tips = [], [], []
        for _ in range(150):
            rig.step()
            forces.append(math.dist(rig.leader.rendered, (0, 0, 0)))
            refs.append(list(rig.follower.reference))
            tips.append(rig.follower_sim.tip_position())
        # the follower's tip stays put (nothing fed forward while holding)
        assert np.max(np.linalg.norm(np.asarray(tips) - tips[0], axis=1)) < 0.001
        # the leader's force fades to zero (no step: at most dt/fade of it per tick)
        assert forces[-1] == 0.0
        steps = np.abs(np.diff([forces[0]] + forces))
        assert steps.max() < 0.1
        # the follower holds its reference while the link is down
        assert np.max(np.linalg.norm(np.asarray(refs) - ref_before, axis=1)) < 0.002
        assert rig.follower.link_losses == 1 and rig.leader.link_losses == 1
        # the hand moves on while the link is down; then packets return
        rig.leader_link.impairment.loss = rig.follower_link.impairment.loss = 0.0
        hold = list(rig.follower.reference)
        refs, forces = [], []
        for _ in range(400):
            rig.step()
            refs.append(list(rig.follower.reference))
            forces.append(math.dist(rig.leader.rendered, (0, 0, 0)))
        assert rig.follower.link_up and rig.leader.link_up
        jumps = np.linalg.norm(np.diff(np.asarray([hold] + refs), axis=0), axis=1)
        assert jumps.max() < 0.0005                                 # < 0.5 mm per tick: no jump
        assert np.abs(np.diff(forces)).max() < 0.15                 # the force ramps back in
        # the hand went on pressing into nothing while the link was down; after re-anchoring
        # the same hand rests against the wall again, with some force
        assert forces[-1] > 0.3
        assert rig.leader_dev.fault is None and rig.follower_dev.fault is None


def test_clutch_release_repositions_and_reengages_without_a_jump():
    with TeleopRig(wall=None, clutch=1, seed=5) as rig:
        x, y, z = rig.leader_p0
        f0 = rig.follower_p0
        path = [(0.0, (x, y, z)), (0.5, (x, y, z)), (1.0, (x + 0.02, y, z)),     # engaged: +20 mm
                (1.3, (x + 0.02, y, z)), (1.8, (x - 0.01, y, z)),               # open: back 30 mm
                (2.1, (x - 0.01, y, z)), (2.6, (x + 0.01, y, z)), (3.0, (x + 0.01, y, z))]  # engaged: +20 mm
        hand = RecordedHand([t for t, _ in path], [p for _, p in path])
        hand.script_buttons([(0.0, 1.15, 1), (1.95, 10.0, 1)])
        rig.leader_sim.set_hand(hand)
        refs, engaged_dx = [], 0.0
        prev_lx = rig.leader_sim.tip_position()[0]
        for i in range(3500):
            rig.step()
            refs.append(list(rig.follower.reference))
            lx = rig.leader_sim.tip_position()[0]
            if rig.follower.clutch.engaged:
                engaged_dx += lx - prev_lx
            prev_lx = lx
            if i == 1100:
                at_release = rig.follower_sim.tip_position()
                assert rig.follower.clutch.engaged
            if i == 1900:
                assert not rig.follower.clutch.engaged
                # the follower held while the leader went back 30 mm
                assert math.dist(rig.follower_sim.tip_position(), at_release) < 0.002
        refs = np.asarray(refs)
        jumps = np.linalg.norm(np.diff(refs, axis=0), axis=1)
        assert jumps[1940:2000].max() < 0.0002                      # re-engaging moves nothing
        assert jumps.max() < 0.002
        assert rig.follower.clutch.engagements == 2
        # the follower moved by the leader's motion while engaged (about +40 mm), not by its
        # net motion (+10 mm): the 30 mm back while open were a reposition
        dx = rig.follower_sim.tip_position()[0] - f0[0]
        assert engaged_dx > 0.03
        assert dx == pytest.approx(engaged_dx, abs=0.002)
        lx = rig.leader_sim.tip_position()[0] - x
        assert lx == pytest.approx(0.01, abs=0.004)


def test_mapping_scales_and_rotates_leader_motion():
    yaw = math.pi / 2
    m = WorkspaceMapping(scale=0.5, rotation=(0.0, 0.0, yaw))
    with TeleopRig(wall=None, mapping=m, seed=7) as rig:
        x, y, z = rig.leader_p0
        rig.leader_sim.set_hand(RecordedHand([0.0, 0.3, 1.0, 1.8], [(x, y, z), (x, y, z), (x + 0.03, y, z),
                                                                     (x + 0.03, y, z)]))
        rig.run(1.8)
        d = np.subtract(rig.follower_sim.tip_position(), rig.follower_p0)
        # +30 mm in leader x → +15 mm along the follower's y (rotated 90° about z)
        assert d[1] == pytest.approx(0.015, abs=0.002)
        assert abs(d[0]) < 0.002 and abs(d[2]) < 0.002
    # forces go back through Rᵀ and force_scale
    m = WorkspaceMapping(scale=2.0, rotation=(0.0, 0.0, yaw), force_scale=0.5)
    assert np.allclose(m.force(0.0, 1.0, 0.0), (0.5, 0.0, 0.0))
    assert m.power_gain == pytest.approx(0.25)
    for bad in (dict(scale=0), dict(scale=float("nan")), dict(offset=(0, 0)), dict(force_scale=-1),
                dict(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), dict(rotation=[[2, 0, 0], [0, 1, 0], [0, 0, 1]])):
        with pytest.raises(ValueError):
            WorkspaceMapping(**bad)


def test_passivity_controllers_on_their_own():
    # leader: the network wants to push the hand along its motion with nothing paid in
    pc = LeaderPassivity(True, max_damping=5.0)
    f = pc.step(1.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.001)
    assert f[0] <= 0.0 + 1e-12 and pc.energy_out <= 1e-15          # its own output cancelled
    pc.update_remote(1e-3)                                          # the follower reports 1 mJ in
    for _ in range(5):
        assert pc.step(1.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.001)[0] == pytest.approx(1.0)
    assert pc.energy_out == pytest.approx(5e-4)
    off = LeaderPassivity(False)
    assert off.step(1.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.001) == (1.0, 0.0, 0.0) and off.energy_out > 0
    # follower: a step into a force is shortened to what the leader has paid for
    fp = FollowerPassivity(True, gain=1.0)
    d = fp.step(0.001, 0.0, 0.0, 2.0, 0.0, 0.0)                    # would put out 2 mJ
    assert d[0] == pytest.approx(0.0) and fp.energy_out == 0.0
    fp.update_remote(1e-3)
    d = fp.step(0.001, 0.0, 0.0, 2.0, 0.0, 0.0)
    assert d[0] == pytest.approx(0.0005) and fp.energy_out == pytest.approx(1e-3)
    d = fp.step(-0.001, 0.002, 0.0, 2.0, 0.0, 0.0)                 # backing off and sideways: free
    assert d == (-0.001, 0.002, 0.0) and fp.energy_in == pytest.approx(2e-3)
    fp.update_remote(float("nan"))
    fp.update_remote(0.0)                                           # sums never go back
    assert fp.remote_in == pytest.approx(1e-3)


def test_jitter_loss_reordering_and_duplicates_keep_it_passive():
    r = run_demo(seconds=3.0, delay=0.2, jitter=0.02, loss=0.1, seed=4)
    assert r["faults"] == [None, None]
    assert r["network_energy_min_J"] >= -1e-6
    assert r["contact_fraction"] > 0.8
    # reordered datagrams were dropped as stale, not acted on
    assert r["drops"]["stale"] > 100 and r["drops"]["follower_stale"] > 100
    with TeleopRig(delay=0.1, jitter=0.01, reorder=0.1, duplicate=0.2, seed=5) as rig:
        p0 = rig.leader_p0
        rig.leader_sim.set_hand(RecordedHand([0.0, 0.2, 1.0], [p0, p0, (p0[0], p0[1], p0[2] - 0.02)]))
        rig.run(1.5)
        felt = []
        for _ in range(500):
            rig.step()
            felt.append(rig.leader.rendered[2])
        assert rig.follower_link.drops["replayed"] > 100            # the duplicates
        assert rig.leader_dev.fault is None and rig.follower_dev.fault is None
        # pressing, force felt: on average over the last 0.5 s (under jitter and reordering it
        # dips to ~0 now and then, so one tick's value depends on the draw of the impairment)
        assert np.mean(felt) > 0.5


def test_sides_refuse_bad_configuration():
    import hapticbridge as hb
    from hapticbridge.teleop import KIND_FOLLOWER, KIND_LEADER, Follower, Leader, Link, memory_pair
    a, b = memory_pair()
    with hb.open("mock://?realtime=0") as dev:
        dev.run(0.002)
        lead_link, fol_link = Link(a, kind=KIND_LEADER, peer=b.address), Link(b, kind=KIND_FOLLOWER)
        with pytest.raises(ValueError, match="leader-kind"):
            Leader(dev, fol_link)
        with pytest.raises(ValueError, match="follower-kind"):
            Follower(dev, lead_link)
        with pytest.raises(ValueError, match="timeout"):
            Leader(dev, lead_link, timeout=0.0)
        with pytest.raises(ValueError, match="feedback"):
            Follower(dev, fol_link, feedback="sensor")
        with pytest.raises(ValueError, match="stiffness"):
            Follower(dev, fol_link, stiffness=1e6)
        with pytest.raises(ValueError, match="filter_hz"):
            Leader(dev, lead_link, filter_hz=float("nan"))


# -- the network I/O off the servo thread (real-time devices, loopback UDP) --------------------
import os
import subprocess
import sys
import threading
import time

from hapticbridge.teleop import DROP_REASONS, Follower, Leader, open_link


def _until(pred, timeout: float = 30.0, step=None) -> bool:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            return False
        (step or (lambda: time.sleep(0.02)))()
    return True


class _Calls:
    """Wraps a Link method (an instance attribute over the class's): the thread of every call,
    and optionally a delay (s) in each, as a slow network stack or a loaded machine makes it."""

    def __init__(self, link, name: str, delay: float = 0.0) -> None:
        self.threads: set = set()
        self.n = 0
        inner = getattr(link, name)

        def call(*a, **k):
            self.threads.add(threading.get_native_id())
            self.n += 1
            if delay:
                time.sleep(delay)
            return inner(*a, **k)
        setattr(link, name, call)


_FLOODER = """
import os, socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
junk = [b"HT\\x01\\x01" + os.urandom(180) for _ in range(8)] + [b"HT" + os.urandom(20), b"x"]
for i in range(int(sys.argv[2])):
    s.sendto(junk[i % len(junk)], ("127.0.0.1", int(sys.argv[1])))
"""


@pytest.fixture
def udp_pair():
    """A leader and a follower on two real-time simulated OMNIs over keyed loopback UDP;
    the on_tick budget raised to 10 ms, so only a tick that does slow work overruns it."""
    import hapticbridge as hb
    key = os.urandom(32)
    fl = open_link("follower", listen="127.0.0.1:0", key=key)
    ll = open_link("leader", peer=fl.address, key=key)
    ldev, fdev = hb.open("mock://?hand=circle"), hb.open("mock://?hand=none")
    try:
        for d in (ldev, fdev):
            d.safety.user_budget_ns = 10_000_000
            d.run(0.01)
        yield ldev, fdev, ll, fl
    finally:
        for d in (ldev, fdev):
            d.close()
        ll.close()
        fl.close()


def test_the_servo_tick_never_calls_the_link_and_a_slow_network_stack_costs_it_nothing(udp_pair):
    """On a UDP link with devices on their own clocks, an I/O thread polls and sends: the tick
    only swaps slots. Every Link.poll and Link.send is made by that thread, even when each
    takes 20 ms (done in the tick, 5 such in a row latch an on_tick overrun)."""
    ldev, fdev, ll, fl = udp_pair
    calls = {name: _Calls(fl, name, delay=0.02 if name == "poll" else 0.0) for name in ("poll", "send")}
    lcalls = {name: _Calls(ll, name) for name in ("poll", "send")}
    fol = Follower(fdev, fl, clutch=0)
    lead = Leader(ldev, ll)
    assert fol.io.mode == "thread" and lead.io.mode == "thread"
    fol.attach()
    lead.attach()
    try:
        assert _until(lambda: fol.status()["accepted"] > 5 and lead.status()["accepted"] > 5)
        t0 = fdev.state().tick
        assert _until(lambda: fdev.state().tick > t0 + 20)
    finally:
        fol.detach()
        lead.detach()
    assert fdev.fault is None and ldev.fault is None
    assert fdev.stats()["user_overruns"] == 0
    servo = {fdev.loop.native_id, ldev.loop.native_id}
    assert None not in servo
    for c in list(calls.values()) + list(lcalls.values()):
        assert c.n > 0 and not (c.threads & servo)
    # in lock-step the tick pumps the same slots itself (deterministic runs)
    with TeleopRig(udp=True) as rig:
        assert rig.follower.io.mode == "tick" and rig.leader.io.mode == "tick"
        rig.run(0.1)
        assert rig.follower.status()["accepted"] > 50


@pytest.mark.slow
def test_a_flood_of_garbage_is_dropped_and_counted_off_the_servo_thread():
    """A burst of datagrams (the right size and magic, a wrong MAC; short junk) at a follower
    waiting for its leader: no fault, every datagram is read and dropped (never accepted) or
    dropped by the kernel at the full socket buffer and counted, none on the servo thread;
    then a leader gets through as if nothing had happened."""
    import hapticbridge as hb
    key = os.urandom(32)
    fl = open_link("follower", listen="127.0.0.1:0", key=key)
    polls = _Calls(fl, "poll")
    fol = lead = ll = None
    with hb.open("mock://?hand=none") as fdev:
        fdev.safety.user_budget_ns = 10_000_000
        try:
            fol = Follower(fdev, fl, clutch=0).attach()
            assert _until(lambda: fol.io.polls > 0)
            before = fol.status()
            n = 20000         # from another process, as fast as it can (here it would share the GIL)
            subprocess.run([sys.executable, "-c", _FLOODER, str(fl.address[1]), str(n)], check=True, timeout=60)
            k0 = before["kernel_dropped"]

            def counted():
                st = fol.status()
                read = st["received"] - before["received"]
                return read + (st["kernel_dropped"] - k0) == n if k0 is not None else read > 0
            assert _until(counted)
            st = fol.status()
            assert st["accepted"] == 0 and (k0 is None or st["kernel_dropped"] > k0)
            assert fdev.fault is None and fdev.stats()["user_overruns"] == 0
            servo = fdev.loop.native_id
            with hb.open("mock://?hand=circle") as ldev:
                ldev.run(0.01)
                ll = open_link("leader", peer=fl.address, key=key)
                lead = Leader(ldev, ll).attach()
                assert _until(lambda: fol.status()["accepted"] > 5)
                lead.detach()
        finally:
            if fol is not None:
                fol.detach()
            for link in (fl, ll):
                if link is not None:
                    link.close()
        assert polls.n > 0 and servo not in polls.threads


@pytest.mark.slow
def test_a_flood_from_another_port_after_the_lock_is_refused_by_the_kernel(udp_pair):
    """Once the sides have each other, their sockets are connected to the peer: a flood from
    another local port (wrong MACs, junk) at both is dropped by the kernel before it is queued
    or wakes the I/O thread. Not one datagram is read or counted by either Link (nor dropped at
    a full buffer), the states still flow, no fault."""
    ldev, fdev, ll, fl = udp_pair
    fl.session_timeout = ll.session_timeout = 600.0       # load cannot end the session meanwhile
    fol = Follower(fdev, fl, clutch=0).attach()
    lead = Leader(ldev, ll).attach()
    try:
        assert _until(lambda: fol.status()["accepted"] > 5 and lead.status()["accepted"] > 5)
        assert fl.tied == ll.address and ll.tied == fl.address
        before = {"follower": fol.status(), "leader": lead.status()}
        for link in (fl, ll):
            subprocess.run([sys.executable, "-c", _FLOODER, str(link.address[1]), "5000"], check=True, timeout=60)
        acc = {"follower": before["follower"]["accepted"], "leader": before["leader"]["accepted"]}
        assert _until(lambda: fol.status()["accepted"] > acc["follower"] + 5
                      and lead.status()["accepted"] > acc["leader"] + 5)
    finally:
        lead.detach()
        fol.detach()
    assert fdev.fault is None and ldev.fault is None
    for name, side in (("follower", fol), ("leader", lead)):
        b, a = before[name], side.status()
        # every datagram ever read is an accepted state, a handshake or a counted drop (read after
        # detach: the I/O thread stopped, the counters agree; ``before`` may be taken mid-poll), and
        # no drop happened during the flood: not one flood datagram was read
        assert a["received"] == a["accepted"] + a["handshake"] + sum(a[r] for r in DROP_REASONS), name
        assert all(a[r] == b[r] for r in DROP_REASONS), name
        assert a["kernel_dropped"] in (None, b["kernel_dropped"]), name
