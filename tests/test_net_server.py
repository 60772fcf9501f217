"""dev.serve(): the CRTK topics on Zenoh as ROS 2 reads them, remote commands, the watchdog.

Loopback only (tcp/127.0.0.1, free ports, multicast scouting off: net.session's
defaults); every wait has a deadline; nothing asserts a rate or a latency. Payloads
are read and written with rosbags (the reference CDR), keys and tokens with net.ros2.
"""
from __future__ import annotations

import contextlib
import json
import math
import struct
import sys
import threading
import time
import tracemalloc

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge.errors import CommandError
from hapticbridge.net import ros2
from hapticbridge.net.ring import ROW, SharedTickRing
from hapticbridge.net.server import IN_TOPICS, OUT_TOPICS, native_key
from hapticbridge.net.session import NetError, NetOptions, free_port, open_session
from hapticbridge.recording.layout import SLOT_STRUCT

DEADLINE = 5.0
pytestmark = pytest.mark.slow      # each server runs a publisher process


@pytest.fixture(scope="module")
def typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def key(topic: str, ns: str = "/omni", domain: int = 0) -> str:
    return ros2.topic_key(domain, ros2.topic_name(ns, topic), ros2.TOPICS[topic][0])


def wait_for(cond, what: str, deadline: float = DEADLINE):
    end = time.monotonic() + deadline
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError(f"timed out after {deadline} s waiting for {what}")


class Collector:
    """A plain-zenoh subscriber keeping (sequence_number, source_timestamp, payload) of each sample."""

    def __init__(self, session, keyexpr: str) -> None:
        self.samples: list = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(keyexpr, self._on)

    def _on(self, sample) -> None:
        seq, ts, _gid = ros2.decode_attachment(sample.attachment)
        with self.lock:
            self.samples.append((seq, ts, bytes(sample.payload.to_bytes())))

    def snapshot(self) -> list:
        with self.lock:
            return list(self.samples)


@contextlib.contextmanager
def served(url: str = "mock://", *, start: bool = True, process: bool = False, **serve_kw):
    """A device serving on a free loopback port, and a client session connected to it."""
    port = free_port()
    dev = hb.open(url, process=process)
    client = None
    try:
        srv = dev.serve(listen=(f"tcp/127.0.0.1:{port}",), **serve_kw)
        client = open_session(NetOptions(connect=(f"tcp/127.0.0.1:{port}",)))
        if start:
            dev.start()
        yield dev, srv, client
    finally:
        if client is not None:
            client.close()
        dev.close()


def linked(client, topic: str = "measured_cp") -> Collector:
    """Subscribe ``topic`` and wait for its first sample (the link is up then)."""
    col = Collector(client, key(topic))
    wait_for(col.snapshot, f"the first {topic} sample")
    return col


def publisher(client, keyexpr: str):
    """A plain-zenoh publisher, once the server's subscriber matches it (a put then arrives)."""
    pub = client.declare_publisher(keyexpr)
    wait_for(lambda: pub.matching_status.matching, f"a subscriber on {keyexpr}")
    return pub


def gapless(seqs: list, step: int = 1) -> bool:
    return all(b - a == step for a, b in zip(seqs, seqs[1:]))


def test_measured_cp_every_sample_in_order_decoding_to_the_device_state(typestore):
    with served() as (dev, srv, client):
        cp = linked(client)
        wall0 = time.time()
        states = []
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            states.append(dev.state())
            time.sleep(0.1)
        tick_end = dev.state().tick
        wait_for(lambda: cp.snapshot()[-1][0] >= tick_end, "the samples up to the last state read")
        samples = cp.snapshot()
        seqs = [s[0] for s in samples]
        assert gapless(seqs), f"gaps in measured_cp sequence numbers: {sorted(set(range(seqs[0], seqs[-1])) - set(seqs))[:10]}"
        assert seqs[-1] - seqs[0] > 100
        by_tick = {s[0]: s for s in samples}
        checked = 0
        for st in states:
            if st.tick not in by_tick:
                continue
            seq, ts, payload = by_tick[st.tick]
            msg = typestore.deserialize_cdr(payload, "geometry_msgs/msg/PoseStamped")
            assert msg.header.frame_id == ros2.BASE_FRAME == "base"
            p, o = msg.pose.position, msg.pose.orientation
            assert (p.x, p.y, p.z) == tuple(st.position)            # m, exactly the state's floats
            quat = np.array((o.x, o.y, o.z, o.w))          # the same rotation (q and -q are one)
            assert np.allclose(quat, st.orientation, atol=1e-12) or np.allclose(-quat, st.orientation, atol=1e-12)
            assert 0.05 < math.hypot(p.x, p.y, p.z) < 0.5            # metres, not millimetres
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert stamp == ts                                        # header.stamp = source_timestamp
            assert abs(ts / 1e9 - wall0) < 60                         # the wall clock (time.time)
            checked += 1
        assert checked >= 5
        assert srv.status()["io_error"] is None


def test_the_other_topics_decode_to_the_same_tick(typestore):
    with served() as (dev, srv, client):
        cols = {t: Collector(client, key(t))
                for t in ("measured_js", "measured_cp", "measured_cv", "measured_cf", "buttons")}
        state = Collector(client, native_key(0, "/omni", "state"))
        linked(client)
        wait_for(lambda: all(c.snapshot() for c in cols.values()) and state.snapshot(), "every topic")
        st = dev.state()
        wait_for(lambda: all(c.snapshot()[-1][0] >= st.tick for c in cols.values())
                 and state.snapshot()[-1][0] >= st.tick, "the state's tick on every topic")
        at = {t: {s[0]: s[2] for s in c.snapshot()} for t, c in cols.items()}
        rows = {s[0]: s[2] for s in state.snapshot()}
        js = typestore.deserialize_cdr(at["measured_js"][st.tick], "sensor_msgs/msg/JointState")
        assert list(js.name) == list(ros2.JOINT_NAMES)
        assert tuple(js.position) == tuple(st.q) and tuple(js.velocity) == tuple(st.qd)
        assert tuple(js.effort) == tuple(st.torque)
        cv = typestore.deserialize_cdr(at["measured_cv"][st.tick], "geometry_msgs/msg/TwistStamped")
        assert (cv.twist.linear.x, cv.twist.linear.y, cv.twist.linear.z) == tuple(st.velocity)
        assert (cv.twist.angular.x, cv.twist.angular.y, cv.twist.angular.z) == (0.0, 0.0, 0.0)
        cf = typestore.deserialize_cdr(at["measured_cf"][st.tick], "geometry_msgs/msg/WrenchStamped")
        assert (cf.wrench.force.x, cf.wrench.force.y, cf.wrench.force.z) == tuple(st.force)
        joy = typestore.deserialize_cdr(at["buttons"][st.tick], "sensor_msgs/msg/Joy")
        assert list(joy.buttons) == [st.buttons & 1, (st.buttons >> 1) & 1] and len(joy.axes) == 0
        row = SLOT_STRUCT.unpack(rows[st.tick])           # the native stream: the ring record
        assert len(rows[st.tick]) == SLOT_STRUCT.size == 320
        assert row[0] == row[2] == st.tick and row[1] == st.t
        cp = typestore.deserialize_cdr(at["measured_cp"][st.tick], "geometry_msgs/msg/PoseStamped")
        o = cp.pose.orientation                           # filled in off the servo thread, the same
        assert row[ROW["orientation"]] == (o.x, o.y, o.z, o.w) and math.isclose(math.hypot(*row[ROW["orientation"]]), 1.0)
        assert row[ROW["position"]] == (cp.pose.position.x, cp.pose.position.y, cp.pose.position.z)
        assert abs(row[-1] - time.time()) < 60            # host_t: the serving host's wall clock


def test_decimation_and_rate(typestore):
    with served(decimation={"measured_cp": 5}, rate=250.0) as (dev, srv, client):
        state = Collector(client, native_key(0, "/omni", "state"))
        cp = linked(client)
        js = linked(client, "measured_js")
        wait_for(lambda: len(cp.snapshot()) > 20 and len(js.snapshot()) > 20 and len(state.snapshot()) > 20,
                 "a few decimated samples")
        # a CRTK topic's sequence_number counts its own messages (rmw_zenoh: a gap is a lost
        # message): the tick // n of every n-th tick; the native state stream's is the tick
        for col in (cp, js):                              # decimation 5; 1000 Hz / 250 Hz: every 4th
            assert gapless([s[0] for s in col.snapshot()])
        rows = [SLOT_STRUCT.unpack(s[2]) for s in state.snapshot()]
        assert all(s[0] == r[0] == r[2] and r[2] % 4 == 0 for s, r in zip(state.snapshot(), rows))
        assert gapless([s[0] for s in state.snapshot()], 4)
        stamps = [typestore.deserialize_cdr(s[2], "geometry_msgs/msg/PoseStamped").header.stamp
                  for s in cp.snapshot()[-3:]]
        assert len({(t.sec, t.nanosec) for t in stamps}) == 3


def test_the_root_namespace():
    with served(namespace="/") as (dev, srv, client):
        cp = Collector(client, key("measured_cp", ns="/"))
        state = Collector(client, "hapticbridge/0/state")
        wait_for(lambda: cp.snapshot() and state.snapshot(), "samples under the root namespace")
        assert key("measured_cp", ns="/").startswith("0/measured_cp/")


def test_bad_options_are_refused_before_anything_opens():
    with hb.open("mock://?realtime=0") as dev:
        with pytest.raises(CommandError, match="unknown topic 'measured_xx'"):
            dev.serve(decimation={"measured_xx": 2})
        with pytest.raises(CommandError, match="int >= 1"):
            dev.serve(decimation={"measured_cp": 0})
        with pytest.raises(CommandError, match="rate"):
            dev.serve(rate=float("nan"))
        with pytest.raises(CommandError, match="command_timeout"):
            dev.serve(command_timeout=-1.0)
        with pytest.raises(CommandError, match="sequence of endpoints"):
            dev.serve(listen="tcp/127.0.0.1:7447")
        with pytest.raises(NetError):      # plaintext off this machine: refused before it listens
            dev.serve(listen=(f"tcp/0.0.0.0:{free_port()}",))
        with pytest.raises(NetError, match="port-0 endpoint off this machine"):
            dev.serve(listen=("tcp/0.0.0.0:0",), insecure=True)
        with pytest.raises(NetError, match="command_subjects"):    # access control needs mutual TLS
            dev.serve(listen=(f"tcp/127.0.0.1:{free_port()}",), command_subjects=("commander",))
        assert dev.pipeline.taps == () and dev._servers == []


def wrench(typestore, force, frame: str = "base") -> bytes:
    M = typestore.types
    V = M["geometry_msgs/msg/Vector3"]
    ns = time.time_ns()
    hdr = M["std_msgs/msg/Header"](stamp=M["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                   frame_id=frame)
    msg = M["geometry_msgs/msg/WrenchStamped"](header=hdr, wrench=M["geometry_msgs/msg/Wrench"](
        force=V(*map(float, force)), torque=V(0.0, 0.0, 0.0)))
    return bytes(typestore.serialize_cdr(msg, "geometry_msgs/msg/WrenchStamped"))


def test_a_wrench_on_servo_cf_moves_the_device_as_a_local_servo_cf(typestore):
    force = (1.5, 0.0, 0.0)
    url = "mock://?hand=none&realtime=0"
    with hb.open(url) as local:                      # the reference: servo_cf called here
        p0 = local.measured_cp()
        local.servo_cf(force)
        local.run(0.3)
        moved_local = local.measured_cp() - p0
        cf_local = local.measured_cf()
    with served(url, start=False, command_timeout=30.0) as (dev, srv, client):
        cf = Collector(client, key("measured_cf"))
        pub = publisher(client, key("servo_cf"))
        p0 = dev.measured_cp()
        pub.put(wrench(typestore, force))
        wait_for(lambda: dev.state().mode == "cf", "the remote servo_cf applied")
        assert srv.status()["commands"] == 1 and srv.status()["commander"] == "remote"
        dev.run(0.3)                                  # lock-step: the same ticks as the local run
        assert np.array_equal(dev.measured_cp() - p0, moved_local)
        assert np.array_equal(dev.measured_cf(), cf_local) and dev.state().force.tolist() == list(force)
        assert moved_local[0] > 0.01                  # it did move, along +x
        last = dev.state().tick

        def seen():
            got = [s for s in cf.snapshot() if s[0] == last]
            return got[0] if got else None
        sample = wait_for(seen, "measured_cf of the last tick")
        msg = typestore.deserialize_cdr(sample[2], "geometry_msgs/msg/WrenchStamped")
        assert (msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z) == force


def test_silence_ramps_the_force_to_zero_and_operating_state_says_so(typestore):
    with served("mock://?hand=none") as (dev, srv, client):
        states = Collector(client, key("operating_state"))
        wait_for(states.snapshot, "operating_state")
        pub = client.declare_publisher(key("servo_cf"))

        def applied():
            pub.put(wrench(typestore, (0.0, 0.0, 1.0)))
            time.sleep(0.005)
            return dev.measured_cf()[2] == 1.0
        wait_for(applied, "the force applied")
        # silence: the watchdog ramps the force to zero, then free
        wait_for(lambda: dev.state().mode == "free" and not dev.measured_cf().any(), "the force zeroed")
        assert srv.status()["commander"] == "silent"

        def says_silent():
            for _seq, _ts, payload in reversed(states.snapshot()):
                doc = json.loads(typestore.deserialize_cdr(payload, "std_msgs/msg/String").data)
                return doc if doc["commander"] == "silent" and doc["mode"] == "free" else None
        doc = wait_for(says_silent, "operating_state commander silent, mode free")   # cf while ramping
        assert doc["state"] == "ENABLED" and doc["mode"] == "free" and doc["fault"] is None
        assert "silent" in doc["message"] and "ramped to zero" in doc["message"]
        # a new command resumes
        wait_for(applied, "the force applied again")
        assert srv.status()["commander"] == "remote" and srv.status()["message"] is None


def test_a_remote_force_is_clamped_as_a_local_one(typestore):
    with served("mock://?realtime=0", start=False, command_timeout=30.0) as (dev, srv, client):
        publisher(client, key("servo_cf")).put(wrench(typestore, (50.0, 0.0, 0.0)))
        wait_for(lambda: dev.state().mode == "cf", "the remote servo_cf applied")
        dev.run(0.002)
        assert math.isclose(float(np.linalg.norm(dev.measured_cf())), dev.limits.max_force)


def joint_state(typestore, q, names=ros2.JOINT_NAMES) -> bytes:
    M = typestore.types
    hdr = M["std_msgs/msg/Header"](stamp=M["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="")
    msg = M["sensor_msgs/msg/JointState"](header=hdr, name=list(names), position=np.array(q, float),
                                          velocity=np.array([], float), effort=np.array([], float))
    return bytes(typestore.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def test_silent_cp_and_jp_streams_have_their_gains_ramped_down_then_free(typestore):
    """servo_cp (native, stiffness 200 N/m) and servo_jp (CRTK JointState, names reordered):
    after the timeout the gains fall through values between the commanded ones and 0, then free."""
    with served("mock://", ramp=0.25) as (dev, srv, client):
        linked(client)
        native = publisher(client, native_key(0, "/omni", "command"))
        native.put(json.dumps({"op": "servo_cp", "args": [list(dev.measured_cp())],
                               "kwargs": {"stiffness": 200.0, "damping": 2.0}, "n": 1}).encode())
        wait_for(lambda: dev.state().mode == "cp", "servo_cp applied")
        seen = set()

        def ramped_then_free():
            cmd = dev.controller.command
            if cmd.mode.label == "cp":
                seen.add(cmd.kx)
            return dev.state().mode == "free"
        wait_for(ramped_then_free, "the cp stream ramped down and freed")
        assert any(0.0 < k < 200.0 for k in seen) and srv.status()["last_command_error"] is None
        q = list(dev.measured_js())
        publisher(client, key("servo_jp")).put(joint_state(typestore, [q[2], q[0], q[1]],
                                                           names=("elbow", "waist", "shoulder")))
        wait_for(lambda: dev.state().mode == "jp", "servo_jp applied")
        jp = dev.controller.command
        assert (jp.q1, jp.q2, jp.q3) == tuple(q)                     # by name, not by order
        kp0, seen = jp.k1, set()

        def jp_ramped_then_free():
            cmd = dev.controller.command
            if cmd.mode.label == "jp":
                seen.add(cmd.k1)
            return dev.state().mode == "free"
        wait_for(jp_ramped_then_free, "the jp stream ramped down and freed")
        assert any(0.0 < k < kp0 for k in seen) and srv.status()["last_command_error"] is None
        assert srv.status()["commander"] == "silent" and srv.status()["command_errors"] == 0


def test_a_local_command_after_the_remote_went_quiet_is_left_alone(typestore):
    with served("mock://?hand=none") as (dev, srv, client):
        linked(client)
        publisher(client, key("servo_cf")).put(wrench(typestore, (0.0, 0.0, 0.8)))
        wait_for(lambda: dev.measured_cf()[2] == 0.8, "the remote force applied")
        dev.servo_cf((0.0, 0.0, 0.3))                # the application takes over locally
        wait_for(lambda: srv.status()["commander"] != "remote", "the watchdog noticing the silence")
        time.sleep(0.1)                              # past timeout + ramp
        assert dev.state().mode == "cf" and dev.measured_cf()[2] == 0.3   # not ramped, not freed
        assert srv.status()["commander"] == "none" and "locally" in srv.status()["message"]


def test_ros2dds_keys_for_zenoh_bridge_ros2dds(typestore):
    with served(ros2dds=True) as (dev, srv, client):
        plain = Collector(client, "omni/measured_cp")          # the bridge's key: no domain, type, hash
        wait_for(lambda: len(plain.snapshot()) > 10, "samples on the plain key")
        seqs = [s[0] for s in plain.snapshot()]
        assert gapless(seqs)
        msg = typestore.deserialize_cdr(plain.snapshot()[-1][2], "geometry_msgs/msg/PoseStamped")
        assert msg.header.frame_id == "base"
        publisher(client, "omni/servo_cf").put(wrench(typestore, (0.0, 0.0, 0.4)))
        wait_for(lambda: dev.measured_cf().tolist() == [0.0, 0.0, 0.4], "servo_cf on the plain key applied")
        assert srv.status()["commands"] == 1


def test_operating_state_is_the_heartbeat_of_a_device_without_ticks(typestore):
    """A served device that does not tick (lock-step, not run) still says what it is, every 100 ms."""
    with served("mock://?realtime=0", start=False) as (dev, srv, client):
        states = Collector(client, key("operating_state"))
        wait_for(lambda: len(states.snapshot()) >= 3, "operating_state repeated without ticks")
        docs = [json.loads(typestore.deserialize_cdr(p, "std_msgs/msg/String").data) for _s, _t, p in states.snapshot()]
        assert docs[-1]["state"] == "ENABLED" and docs[-1]["mode"] == "free" and docs[-1]["tick"] == 0
        seqs = [s[0] for s in states.snapshot()]
        assert gapless(seqs) and dev.state().tick == 0


def test_bad_payloads_are_counted_and_ignored(typestore):
    with served() as (dev, srv, client):
        linked(client)
        pubs = {t: publisher(client, key(t)) for t in ("servo_cf", "servo_cp", "servo_jp", "state_command")}
        native = publisher(client, native_key(0, "/omni", "command"))
        bad = [(pubs["servo_cf"], b"\x00\x01\x00\x00garbage"),
               (pubs["servo_cf"], wrench(typestore, (float("nan"), 0.0, 0.0))),
               (pubs["servo_cf"], wrench(typestore, (1.0, 0.0, 0.0), frame="world")),
               (pubs["servo_cp"], b""),
               (pubs["servo_jp"], b"\x00\x01\x00\x00"),
               (pubs["state_command"], bytes(typestore.serialize_cdr(
                   typestore.types["std_msgs/msg/String"](data="explode"), "std_msgs/msg/String"))),
               (native, b"{not json"),
               (native, json.dumps({"op": "close", "args": []}).encode()),
               (native, json.dumps({"op": "servo_cp", "args": [[9.0, 9.0, 9.0]]}).encode()),   # unreachable
               (native, json.dumps({"op": "servo_cf", "args": [[1, 2]]}).encode())]
        for pub, payload in bad:
            pub.put(payload)
        wait_for(lambda: srv.status()["command_errors"] >= len(bad), "every bad message counted")
        st = srv.status()
        assert st["command_errors"] == len(bad) and st["commands"] == 0 and st["commander"] == "none"
        assert st["last_command_error"] and st["io_error"] is None
        assert dev.state().mode == "free" and not dev.measured_cf().any()
        # the server still works: a good native command is applied
        native.put(json.dumps({"op": "servo_cp", "args": [list(dev.measured_cp())],
                               "kwargs": {"stiffness": 100.0}, "n": 1}).encode())
        wait_for(lambda: dev.state().mode == "cp", "the good command applied")
        assert srv.status()["commands"] == 1
        # a refusal's text is kept short, however long what caused it (a 60 kB op name)
        native.put(json.dumps({"op": "x" * 60000, "args": []}).encode())
        wait_for(lambda: srv.status()["command_errors"] == len(bad) + 1, "the long one refused")
        assert 0 < len(srv.status()["last_command_error"]) <= 300
        # a put on a wildcard overlapping the command key: refused, and no tick waits for it
        sent = srv.ring.sent
        client.put("hapticbridge/0/omni/*", json.dumps({"op": "free", "args": [], "n": 9}).encode())
        wait_for(lambda: srv.status()["command_errors"] == len(bad) + 2, "the wildcard put refused")
        assert srv.ring.sent == sent and "not the command key" in srv.status()["last_command_error"]


def test_a_latched_fault_shows_in_operating_state_and_refuses_commands(typestore):
    with served() as (dev, srv, client):
        states = Collector(client, key("operating_state"))
        linked(client)

        def boom(view):
            raise RuntimeError("test fault")
        dev.on_tick(boom)
        wait_for(lambda: dev.fault, "the fault latched")

        def faulted():
            for _seq, _ts, payload in reversed(states.snapshot()):
                doc = json.loads(typestore.deserialize_cdr(payload, "std_msgs/msg/String").data)
                return doc if doc["state"] == "FAULT" else None
        doc = wait_for(faulted, "operating_state FAULT")
        assert "test fault" in doc["fault"] and doc["fault"] == dev.fault
        publisher(client, key("servo_cf")).put(wrench(typestore, (0.5, 0.0, 0.0)))
        wait_for(lambda: srv.status()["command_errors"] == 1, "the refused command counted")
        assert "FaultError" in srv.status()["last_command_error"] and not dev.measured_cf().any()
        # state_command: clear_fault, hold, free (the device's own methods)
        dev.on_tick(None)
        states_pub = publisher(client, key("state_command"))

        def text(word: str) -> bytes:
            return bytes(typestore.serialize_cdr(typestore.types["std_msgs/msg/String"](data=word),
                                                 "std_msgs/msg/String"))
        states_pub.put(text("clear_fault"))
        wait_for(lambda: dev.fault is None, "the fault cleared remotely")
        wait_for(lambda: any(json.loads(typestore.deserialize_cdr(p, "std_msgs/msg/String").data)["state"]
                             == "ENABLED" for _s, _t, p in states.snapshot()[-3:]), "operating_state ENABLED")
        states_pub.put(text("hold"))
        wait_for(lambda: dev.state().mode == "hold", "hold")
        states_pub.put(text("free"))
        wait_for(lambda: dev.state().mode == "free", "free")
        assert srv.status()["commands"] == 3 and srv.status()["command_errors"] == 1


def test_queryables_info_and_stats():
    with served(command_timeout=0.08) as (dev, srv, client):
        linked(client)
        replies = list(client.get(native_key(0, "/omni", "info"), timeout=DEADLINE))
        info = json.loads(replies[0].ok.payload.to_string())
        assert info["model"] == "OMNI" and info["info"]["transport"] == "mock"
        assert info["limits"]["max_force"] == dev.limits.max_force
        assert info["period"] == 0.001 and info["clock"] == "host" and info["command_timeout"] == 0.08
        assert info["url"] == "mock://" and info["version"] == hb.__version__
        replies = list(client.get(native_key(0, "/omni", "stats"), timeout=DEADLINE))
        stats = json.loads(replies[0].ok.payload.to_string())
        assert stats["serve"]["published"] > 0 and stats["serve"]["endpoints"] == list(srv.endpoints)
        assert stats["fault"] is None and stats["clock"] == "host"


def test_liveliness_tokens_of_the_node_publishers_and_subscriptions():
    with served(start=False, node_name="omni_bridge") as (dev, srv, client):
        zid = srv.zid

        def tokens():
            found = [ros2.parse_token(str(r.ok.key_expr))
                     for r in client.liveliness().get("@ros2_lv/**", timeout=2.0) if r.ok is not None]
            mine = [t for t in found if t["session_id"] == zid]
            return mine if len(mine) == 1 + len(OUT_TOPICS) + len(IN_TOPICS) else None
        toks = wait_for(tokens, "the liveliness tokens")
        nodes = [t for t in toks if t["kind"] == "NN"]
        assert len(nodes) == 1 and nodes[0]["node_name"] == "omni_bridge" and nodes[0]["namespace"] == "/omni"
        pubs = {t["topic"]: t for t in toks if t["kind"] == "MP"}
        subs = {t["topic"]: t for t in toks if t["kind"] == "MS"}
        assert set(pubs) == {f"/omni/{t}" for t in OUT_TOPICS}
        assert set(subs) == {f"/omni/{t}" for t in IN_TOPICS}
        for topic, t in list(pubs.items()) + list(subs.items()):
            ros_type = ros2.TOPICS[topic.rsplit("/", 1)[1]][0]
            assert t["ros_type"] == ros_type and t["hash"] == ros2.type_hash(ros_type)
            assert t["node_name"] == "omni_bridge" and t["namespace"] == "/omni" and t["domain"] == 0
        assert len({t["entity_id"] for t in toks if t["kind"] != "NN"}) == len(OUT_TOPICS) + len(IN_TOPICS)
        srv.close()
        srv.close()                                   # idempotent

        def gone():
            return not [r for r in client.liveliness().get("@ros2_lv/**", timeout=1.0)
                        if r.ok is not None and zid in str(r.ok.key_expr)]
        wait_for(gone, "the tokens undeclared")
        assert srv.status()["closed"] and dev.pipeline.taps == ()


def test_one_server_per_namespace_and_domain_on_a_device():
    with hb.open("mock://?realtime=0") as dev:
        first = dev.serve(listen=(f"tcp/127.0.0.1:{free_port()}",))
        with pytest.raises(CommandError, match="already served as /omni in domain 0"):
            dev.serve(listen=(f"tcp/127.0.0.1:{free_port()}",))
        with dev.serve(listen=(f"tcp/127.0.0.1:{free_port()}",), namespace="/omni2") as second:
            assert len(dev.pipeline.taps) == 2 and second.namespace == "/omni2"
        first.close()
        dev.serve(listen=(f"tcp/127.0.0.1:{free_port()}",)).close()     # free again once closed
        assert dev._servers == [] and dev.pipeline.taps == ()


def test_port_zero_tells_the_real_port_and_closes_with_the_device():
    dev = hb.open("mock://")
    try:
        srv = dev.serve(listen=("tcp/127.0.0.1:0",))
        (ep,) = srv.endpoints
        assert ep.startswith("tcp/127.0.0.1:") and int(ep.rsplit(":", 1)[1]) > 0
        client = open_session(NetOptions(connect=srv.endpoints))
        try:
            dev.start()
            linked(client)
        finally:
            client.close()
    finally:
        dev.close()
    assert srv.closed and srv.status()["closed"]


def test_a_zenoh_config_file_with_a_port_zero_router_listener(tmp_path):
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:0"] } }\n')
    with hb.open("mock://") as dev, dev.serve(zenoh_config=str(cfg)) as srv:
        (ep,) = srv.endpoints
        assert ep.startswith("tcp/127.0.0.1:") and not ep.endswith(":0")
        client = open_session(NetOptions(connect=srv.endpoints))
        try:
            dev.start()
            linked(client)
        finally:
            client.close()


def test_the_tap_allocates_nothing_that_outlives_it():
    """The servo thread's share of serving: one pack_into into the preallocated ring (the
    server's: in shared memory), and the head."""
    with hb.open("mock://?realtime=0") as dev:
        dev.run(0.01)
        view = dev.pipeline.observer
        base = view.tick
        for orientation in (True, False):         # the server's tap leaves the quaternion out
            ring = SharedTickRing(64)
            tap = ring.make_tap(orientation)
            for i in range(100):                  # warm up (the quaternion cache, the ints)
                tap(view)
            blocks = sys.getallocatedblocks()
            tracemalloc.start()
            try:
                before = tracemalloc.take_snapshot()
                for i in range(5000):
                    tap(view)
                after = tracemalloc.take_snapshot()
            finally:
                tracemalloc.stop()
            grown = sum(d.size_diff for d in after.compare_to(before, "filename")
                        if d.traceback[0].filename.endswith(("net/ring.py", "pipeline.py", "view.py")))
            assert grown <= 0, after.compare_to(before, "lineno")[:5]
            assert sys.getallocatedblocks() - blocks < 200
            row = ring.read(base)                 # the same view each call: the same tick's row
            assert row is not None and SLOT_STRUCT.unpack(row)[0] == base
            assert ring.head == base + 1 and ring.first == base
            assert math.isnan(SLOT_STRUCT.unpack(row)[ROW["orientation"].start]) != orientation
            ring.close()


def test_the_servo_thread_never_calls_zenoh():
    """Every call the servo thread makes while serving (a profile hook on that thread only):
    the tap's pack_into, never a zenoh function, method or module, nor the stylus quaternion."""
    import zenoh
    import zenoh.ext
    zenoh_types = {v for m in (zenoh, zenoh.ext) for v in vars(m).values() if isinstance(v, type)}
    zenoh_files = (zenoh.__file__.rsplit("/", 1)[0],)
    seen: dict = {"zenoh": [], "pack_into": 0, "quaternion": 0}

    def is_zenoh(fn) -> bool:
        owner = getattr(fn, "__self__", None)
        return (owner is zenoh or owner is zenoh.ext or type(owner) in zenoh_types
                or (isinstance(owner, type) and owner in zenoh_types)
                or str(getattr(fn, "__module__", "")).startswith("zenoh"))

    def profile(frame, event, arg):
        if event == "c_call":
            if is_zenoh(arg):
                seen["zenoh"].append(repr(arg))
            elif getattr(arg, "__name__", "") == "pack_into":
                seen["pack_into"] += 1
        elif event == "call":
            if frame.f_code.co_filename.startswith(zenoh_files):
                seen["zenoh"].append(frame.f_code.co_name)
            elif frame.f_code.co_name == "stylus_quaternion_continuous":
                seen["quaternion"] += 1

    with served(start=False) as (dev, srv, client):
        cp = Collector(client, key("measured_cp"))
        threading.setprofile(profile)        # threads started from now on: the servo thread
        try:
            dev.start()
        finally:
            threading.setprofile(None)
        wait_for(lambda: len(cp.snapshot()) > 50, "samples published while the servo thread is profiled",
                 deadline=10.0)
        dev.stop()
        assert srv.status()["io_error"] is None
    assert seen["pack_into"] > 50                 # the tap ran, profiled
    assert seen["zenoh"] == []
    assert seen["quaternion"] == 0          # the orientation is the I/O thread's work


def test_taps_and_so_the_wake_up_run_once_the_output_is_written():
    """The tap wakes the I/O thread: after the tick's transport.write, so the woken thread
    taking the GIL never delays a command's write (add_tap: 'after every tick, the output written')."""
    with hb.open("mock://?realtime=0") as dev:
        order = []
        write = dev.transport.write

        def spy(cmd):
            order.append("write")
            write(cmd)
        dev.transport.write = spy
        dev.add_tap(lambda view: order.append("tap"))
        dev.run(0.003)
        assert order == ["write", "tap"] * 3


def test_inputs_run_after_the_read_and_before_the_controller():
    """pipeline.add_input: called each tick on the servo thread once the sample is read, before
    the controller runs, so a command it sets is this tick's output (then written, then taps)."""
    with hb.open("mock://?realtime=0&hand=none") as dev:
        order: list = []
        write = dev.transport.write

        def spy(cmd):
            order.append("write")
            write(cmd)
        dev.transport.write = spy
        ticks = []

        def take():
            order.append("input")
            if len(ticks) == 2:
                dev.servo_cf([0.0, 0.0, 0.6])
            ticks.append(1)
        dev.pipeline.add_input(take)
        dev.add_tap(lambda view: order.append("tap"))
        forces = []
        for _ in range(3):
            dev.run(0.001)
            forces.append(dev.state().force[2])
        assert order == ["input", "write", "tap"] * 3
        assert forces[:2] == [0.0, 0.0] and forces[2] == pytest.approx(0.6)
        dev.pipeline.remove_input(take)
        dev.run(0.002)
        assert len(ticks) == 3


def test_a_remote_command_in_flight_is_waited_for_so_the_next_tick_applies_it():
    """A command the publisher process has sent but the command thread has not applied yet (here
    one held up) holds the next tick until it is (up to srv.handoff s): that tick applies it."""
    with served("mock://?realtime=0&hand=none", start=False) as (dev, srv, client):
        dev.run(0.002)
        slow = srv._handlers["command"]
        gate = threading.Event()

        def slowly(payload):      # fault injection: a command thread held up until the gate opens
            gate.wait(DEADLINE)
            slow(payload)
        pub = publisher(client, native_key(0, "/omni", "command"))
        assert not srv.status()["handoff"]             # nobody commands: the tick does not check
        pub.put(native("servo_cf", [[0.0, 0.0, 0.3]], 1))       # a first command: the wait installed
        wait_for(lambda: srv.status()["commands"] == 1, "the first command applied")
        assert srv.status()["handoff"]
        srv._handlers["command"] = slowly
        srv.handoff = 30.0
        pub.put(native("servo_cf", [[0.0, 0.0, 0.7]], 2))
        wait_for(lambda: srv.ring.sent == 2, "the command sent to the serving process")
        assert srv.status()["commands"] == 1           # still on its way (held at the gate)
        threading.Timer(0.05, gate.set).start()        # opens while the tick below waits
        dev.run(0.001)                                 # one tick: it waits for the command
        assert dev.state().force[2] == pytest.approx(0.7) and srv.status()["commands"] == 2
        st = srv.status()
        assert st["handoff_waits"] >= 1 and st["handoff_timeouts"] == 0
        waits = st["handoff_waits"]
        pub.put(native("servo_cf", [[0.0, 0.0, 0.7]], 2))      # a keepalive repeat: not waited for
        wait_for(lambda: srv.status()["repeats"] == 1, "the repeat handled")
        assert srv.ring.sent == 2
        dev.run(0.005)
        assert srv.status()["handoff_waits"] == waits
        srv.input_idle = 0.05                          # no command for that long: the wait removed
        wait_for(lambda: not srv.status()["handoff"], "the wait removed")


def test_a_command_that_never_comes_is_waited_for_once():
    """``sent`` counted but nothing arrives (a lost message): one tick waits up to srv.handoff,
    the next ones do not wait for the same command again, and the next command that comes is
    not held up by the lost one."""
    with served("mock://?realtime=0&hand=none", start=False) as (dev, srv, client):
        pub = publisher(client, native_key(0, "/omni", "command"))
        pub.put(native("servo_cf", [[0.0, 0.0, 0.3]], 1))       # the wait installed
        wait_for(lambda: srv.status()["handoff"] and srv.status()["commands"] == 1 and srv.ring.sent == 1,
                 "a first command, sent and applied")
        srv.handoff = 0.01
        dev.run(0.002)
        before = srv.status()
        srv.ring.count_sent()
        dev.run(0.02)
        st = srv.status()
        assert st["handoff_waits"] == before["handoff_waits"] + 1
        assert st["handoff_timeouts"] == before["handoff_timeouts"] + 1 and st["commands"] == 1
        # the next command carries its number: the two sides agree again, nothing waits in vain
        pub.put(native("servo_cf", [[0.0, 0.0, 0.4]], 2))
        wait_for(lambda: srv.status()["commands"] == 2, "the next command applied")
        dev.run(0.02)
        assert srv.status()["handoff_timeouts"] == st["handoff_timeouts"]


def test_close_under_a_command_stream_leaves_no_input_behind():
    """close() while a remote commander streams (each command installs the servo thread's
    wait if it is not there): afterwards nothing of the server runs in the tick."""
    with served("mock://?hand=none") as (dev, srv, client):
        pub = publisher(client, native_key(0, "/omni", "command"))
        stop = threading.Event()

        def stream():
            n = 0
            while not stop.is_set():
                n += 1
                pub.put(native("servo_cf", [[0.0, 0.0, 0.2]], n))
                time.sleep(0.0005)
        t = threading.Thread(target=stream, daemon=True)
        t.start()
        try:
            wait_for(lambda: srv.status()["handoff"], "the wait installed")
            srv.close()
            errors = dev.stats()["errors"]
            dev.run(0.05)
            assert dev.pipeline.inputs == () and dev.pipeline.taps == ()
            assert dev.stats()["errors"] == errors
        finally:
            stop.set()
            t.join(DEADLINE)


def test_close_publishes_or_counts_every_tick_in_the_ring():
    """A lock-step burst, closed at once: each tick is published or counted dropped."""
    with hb.open("mock://?realtime=0") as dev:
        srv = dev.serve(listen=(f"tcp/127.0.0.1:{free_port()}",))
        dev.run(1.0)                                # 1000 ticks back to back, faster than the I/O
        ticks = dev.state().tick
        srv.close()
        st = srv.status()
        assert st["rows"] + st["dropped"] == ticks and st["rows"] > 0
        assert st["published"] >= 6 * st["rows"]     # five CRTK topics and the native state a row


def test_the_ring_counts_what_it_overwrote():
    with hb.open("mock://?realtime=0") as dev:
        ring = SharedTickRing(16)
        tap = ring.make_tap()
        dev.add_tap(tap)
        dev.run(0.04)                                 # 40 ticks into 16 rows
        assert ring.head == dev.state().tick + 1       # the row of tick n is n's (TickView.tick)
        newest = ring.head - 1
        assert ring.read(newest) is not None and ring.read(newest - 16) is None
        assert SLOT_STRUCT.unpack(ring.read(newest))[2] == newest
        dev.remove_tap(tap)
        ring.close()



def test_read_filled_is_read_with_its_orientation_filled_in():
    """The publisher's read: the row's bytes with the stylus quaternion of its joint and gimbal
    angles spliced in (continuous from row to row), the values as unpacked; an overwritten row
    is None."""
    from hapticbridge.stylus import stylus_quaternion_continuous
    o, q, g = ROW["orientation"], ROW["q"].start, ROW["gimbal"].start
    with hb.open("mock://?realtime=0") as dev:
        ring = SharedTickRing(64)
        tap = ring.make_tap(orientation=False)
        dev.add_tap(tap)
        dev.servo_cf([0.3, -0.2, 0.1])
        dev.run(0.05)
        dev.remove_tap(tap)
        newest = ring.head - 1
        a, b = [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]
        for n in range(newest - 40, newest + 1):
            row = ring.read(n)
            want_v = SLOT_STRUCT.unpack(row)
            stylus_quaternion_continuous(a, *want_v[q:q + 3], *want_v[g:g + 3], dev.model)
            want_raw = row[:8 * o.start] + struct.pack("<4d", *a) + row[8 * o.stop:]
            got = ring.read_filled(n, b, dev.model)
            assert got is not None
            raw, v = got
            assert raw == want_raw and b == a
            assert v[:o.start] == want_v[:o.start]
            assert math.isclose(sum(x * x for x in b), 1.0)
        assert ring.read_filled(newest - 64, b, dev.model) is None
        assert ring.read_filled(newest + 1, b, dev.model) is None
        ring.close()


@pytest.mark.slow
def test_process_device_serves_from_its_servo_process(typestore):
    with served(process=True) as (dev, srv, client):
        cp = linked(client)
        wait_for(lambda: len(cp.snapshot()) > 200, "a few hundred samples")
        seqs = [s[0] for s in cp.snapshot()]
        assert gapless(seqs)
        msg = typestore.deserialize_cdr(cp.snapshot()[-1][2], "geometry_msgs/msg/PoseStamped")
        assert msg.header.frame_id == "base" and 0.05 < msg.pose.position.x < 0.5
        st = srv.status()
        assert st["published"] > 0 and st["io_error"] is None
        publisher(client, key("servo_cf")).put(wrench(typestore, (0.0, 0.0, 0.5)))
        wait_for(lambda: srv.status()["commands"] == 1, "the command taken in the servo process")
        dev.close()
        assert srv.closed
        srv.close()


# -- the native stream's keepalive repeats (the same n), the I/O thread's death, the commander --
def native(op: str, args: list, n: int) -> bytes:
    return json.dumps({"op": op, "args": args, "kwargs": {}, "n": n}).encode()


def stays(cond, what: str, seconds: float = 0.2, during=None) -> None:
    """``cond()`` holds for ``seconds`` (``during()`` called each round, e.g. a repeat sent)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if during is not None:
            during()
        assert cond(), what
        time.sleep(0.005)


@contextlib.contextmanager
def remote_force():
    """A served, running device, and a remote device (hb.open("zenoh:...")) whose servo_cf
    (0.5 N, kept alive by its keepalive) the device applies."""
    port = free_port()
    with hb.open("mock://?hand=none") as dev:
        dev.start()
        srv = dev.serve(listen=(f"tcp/127.0.0.1:{port}",))
        with hb.open(f"zenoh:/omni?connect=tcp/127.0.0.1:{port}") as r:
            r.servo_cf([0.0, 0.0, 0.5])
            wait_for(lambda: dev.controller.mode == "cf", "the remote force applied")
            yield dev, srv, r


def test_a_local_free_after_a_remote_stream_with_keepalive_stays_free():
    with remote_force() as (dev, srv, r):
        dev.free()                           # the local operator stops it
        stays(lambda: dev.controller.mode == "free", "the local free stays (repeats not re-applied)")
        assert srv.status()["repeats_ignored"] > 0 and srv.status()["commands"] == 1
        wait_for(lambda: srv.status()["commander"] == "none", "commander none")
        r.servo_cf([0.0, 0.0, 0.4])          # a new command (a new n) takes it again
        wait_for(lambda: dev.controller.mode == "cf", "the new remote command applied")


def test_a_repeat_after_the_watchdog_ramped_the_stream_down_does_not_bring_the_force_back():
    with served("mock://?hand=none") as (dev, srv, client):
        pub = publisher(client, native_key(0, "/omni", "command"))
        msg = native("servo_cf", [[0.0, 0.0, 0.8]], 7)
        pub.put(msg)
        wait_for(lambda: dev.controller.mode == "cf", "the remote force applied")
        # the link goes quiet: ramped down, then free
        wait_for(lambda: dev.controller.mode == "free" and srv.status()["commander"] == "silent",
                 "the watchdog's free")
        # the link comes back: the keepalive repeats the same command (the same n)
        stays(lambda: dev.controller.mode == "free", "the device stays free", during=lambda: pub.put(msg))
        assert srv.status()["repeats_ignored"] > 0 and srv.status()["commander"] == "silent"
        pub.put(native("servo_cf", [[0.0, 0.0, 0.8]], 8))     # a new n resumes
        wait_for(lambda: dev.controller.mode == "cf", "the new command applied")
        assert srv.status()["commander"] == "remote"


def test_a_publisher_process_that_dies_frees_the_device_and_says_so():
    """The publisher process killed under a remote force: the serving process sees its socket
    end, frees the device (the remote commander can no longer be heard, nor its silence timed)
    and says why in status(); a later local command works."""
    import os
    import signal
    with served("mock://?hand=none") as (dev, srv, client):
        pub = publisher(client, native_key(0, "/omni", "command"))
        pub.put(native("servo_cf", [[0.0, 0.0, 0.8]], 1))
        wait_for(lambda: dev.controller.mode == "cf", "the remote force applied")
        pid = srv.status()["publisher_pid"]
        assert pid and pid != os.getpid()
        os.kill(pid, signal.SIGKILL)             # fault injection: the publisher process dies
        wait_for(lambda: srv.status()["io_error"], "the publisher's death seen")
        wait_for(lambda: dev.controller.mode == "free", "the device freed")
        st = srv.status()
        assert "publisher process exited with code -9" in st["io_error"]
        assert st["commander"] == "none" and "serving failed" in st["message"]
        wait_for(lambda: np.allclose(dev.state().force, 0.0, atol=1e-9), "no force any more")
        dev.servo_cf([0.0, 0.0, 0.5])           # the device itself is fine
        wait_for(lambda: dev.controller.mode == "cf", "a local command after it")
        srv.close()
        assert srv.status()["closed"] and dev.pipeline.taps == ()


def test_a_paused_publisher_process_does_not_hold_up_the_watchdog():
    """The publisher process stopped (SIGSTOP) under a remote force: nothing more comes, and the
    serving process's watchdog ramps the force down and frees the device all the same (its
    messages to the paused publisher never block it); the publisher resumes, close ends it."""
    import os
    import signal
    with served("mock://?hand=none") as (dev, srv, client):
        pub = publisher(client, native_key(0, "/omni", "command"))
        pub.put(native("servo_cf", [[0.0, 0.0, 0.8]], 1))
        wait_for(lambda: dev.controller.mode == "cf", "the remote force applied")
        pid = srv.status()["publisher_pid"]
        os.kill(pid, signal.SIGSTOP)
        try:
            wait_for(lambda: dev.controller.mode == "free", "the silent stream freed")
            assert srv.status()["commander"] == "silent" or "silent" in (srv.status()["message"] or "")
        finally:
            os.kill(pid, signal.SIGCONT)
        srv.close()
        assert srv.status()["closed"] and srv.status()["io_error"] is None


def test_the_commander_is_none_after_a_remote_free():
    with served("mock://?hand=none") as (dev, srv, client):
        pub = publisher(client, native_key(0, "/omni", "command"))
        pub.put(native("servo_cf", [[0.0, 0.0, 0.5]], 1))
        wait_for(lambda: srv.status()["commander"] == "remote", "commander remote")
        pub.put(native("free", [], 2))
        wait_for(lambda: srv.status()["commands"] == 2, "the free applied")
        assert srv.status()["commander"] == "none" and dev.controller.mode == "free"


def test_the_remote_stops_its_keepalive_once_the_server_ended_the_stream():
    with remote_force() as (dev, srv, r):
        with r._cmd_lock:         # the keepalive held up (a link gap): the watchdog frees
            wait_for(lambda: srv.status()["commander"] == "silent" and dev.controller.mode == "free",
                     "the watchdog's free")
            wait_for(lambda: r._opstate.get("commander") == "silent", "the remote told")
        wait_for(lambda: r._active is None, "the keepalive stopped")
        stays(lambda: dev.controller.mode == "free", "the device stays free")


def test_a_native_repeat_does_not_keep_a_crtk_stream_that_replaced_it_alive(typestore):
    with served("mock://?hand=none") as (dev, srv, client):
        pub = publisher(client, native_key(0, "/omni", "command"))
        msg = native("servo_cf", [[0.0, 0.0, 0.8]], 3)
        pub.put(msg)
        wait_for(lambda: dev.controller.mode == "cf", "the native force applied")
        publisher(client, key("servo_cf")).put(wrench(typestore, (0.0, 0.0, 0.5)))
        wait_for(lambda: dev.controller.command.fz == 0.5, "the CRTK force applied")

        def repeat_until_freed():
            pub.put(msg)             # the old native stream's keepalive goes on
            time.sleep(0.005)
            return dev.controller.mode == "free"
        wait_for(repeat_until_freed, "the silent CRTK stream ramped down and freed")
