"""Recordings in ROS 2 form (profile="ros2"): the CRTK topics as ROS 2 CDR messages in an
MCAP file that rosbag2's MCAP storage, mcap-ros2-support and rosbags read."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import record
from hapticbridge.record import Recorder, RecordingError

TYPES = {"measured_js": "sensor_msgs/msg/JointState", "measured_cp": "geometry_msgs/msg/PoseStamped",
         "measured_cv": "geometry_msgs/msg/TwistStamped", "measured_cf": "geometry_msgs/msg/WrenchStamped",
         "buttons": "sensor_msgs/msg/Joy", "operating_state": "std_msgs/msg/String"}
TICKS = 400


@pytest.fixture(scope="module")
def typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def _raise(view):
    raise RuntimeError("a deliberate callback fault")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One lock-step run recorded twice at once: the default profile and the ros2 profile."""
    d = tmp_path_factory.mktemp("ros2rec")
    ros, default = d / "run-ros2.mcap", d / "run-default.mcap"
    with hb.open("mock://?realtime=0&hand=circle") as dev:
        dev.run(0.01)
        t = dev.time
        dev.simulator.hand.script_buttons([(t + 0.05, t + 0.15, 1), (t + 0.1, t + 0.2, 2)])
        dev.servo_cf([0.1, -0.2, 0.4])
        with dev.record(ros, profile="ros2") as rec, dev.record(default):
            dev.run(0.001 * (TICKS - 50))
            dev.on_tick(_raise)           # a latched fault: operating_state says so
            dev.run(0.001 * 50)
        assert dev.fault is not None
    assert rec.summary["saved"] == TICKS and rec.summary["dropped"] == 0
    return ros, default, record.load(default)


@pytest.mark.slow
def test_mcap_ros2_decoder_reads_every_topic_once_a_tick_with_the_device_values(run):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    path, _, ref = run
    got: dict = {k: [] for k in TYPES}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            rel = channel.topic.rsplit("/", 1)[1]
            assert channel.topic == "/omni/" + rel
            got[rel].append((message, msg))
    for rel, lst in got.items():
        assert len(lst) == TICKS, rel                          # one message per tick, every topic
        assert [m.sequence for m, _ in lst] == ref.tick.tolist()
        stamps = [d.header.stamp.sec * 10**9 + d.header.stamp.nanosec for _, d in lst] \
            if rel != "operating_state" else None
        log = np.array([m.log_time for m, _ in lst])
        if stamps is not None:
            assert stamps == log.tolist()                      # header.stamp = log time
            assert all(d.header.frame_id == "base" for _, d in lst)
        # log time advances by the device's own tick spacing (the default profile's too)
        np.testing.assert_allclose(np.diff(log), np.diff(ref.t) * 1e9, atol=1.0)
        np.testing.assert_array_equal(np.diff(log), np.diff(ref.log_time))
    js = [d for _, d in got["measured_js"]]
    assert all(list(d.name) == ["waist", "shoulder", "elbow"] for d in js)
    np.testing.assert_array_equal([d.position for d in js], ref.q)
    np.testing.assert_array_equal([d.velocity for d in js], ref.qd)
    np.testing.assert_array_equal([d.effort for d in js], ref.torque)
    cp = [d.pose for _, d in got["measured_cp"]]
    np.testing.assert_array_equal([[p.position.x, p.position.y, p.position.z] for p in cp], ref.position)
    np.testing.assert_array_equal([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                                   for p in cp], ref.orientation)
    cv = [d.twist for _, d in got["measured_cv"]]
    np.testing.assert_array_equal([[v.linear.x, v.linear.y, v.linear.z] for v in cv], ref.velocity)
    assert all((v.angular.x, v.angular.y, v.angular.z) == (0.0, 0.0, 0.0) for v in cv)
    cf = [d.wrench for _, d in got["measured_cf"]]
    np.testing.assert_array_equal([[w.force.x, w.force.y, w.force.z] for w in cf], ref.force)
    assert np.abs(ref.force).max() > 0.05                       # the commanded force is in it
    joy = [d for _, d in got["buttons"]]
    assert all(list(d.axes) == [] for d in joy)
    np.testing.assert_array_equal([d.buttons[0] + 2 * d.buttons[1] for d in joy], ref.buttons)
    assert set(ref.buttons.tolist()) == {0, 1, 2, 3}            # the scripted presses
    states = [json.loads(d.data) for _, d in got["operating_state"]]
    assert [s["tick"] for s in states] == ref.tick.tolist()
    assert [s["t"] for s in states] == ref.t.tolist()
    assert list(states[0]) == ["state", "mode", "fault", "commander", "message", "t", "tick"]
    faulted = ref.fault_code != 0
    assert 0 < faulted.sum() < TICKS
    assert [s["state"] for s in states] == ["FAULT" if f else "ENABLED" for f in faulted]
    assert {s["fault"] for s, f in zip(states, faulted) if f} == {"user_callback"}
    assert states[0]["mode"] == "cf" and states[0]["commander"] == "none"


@pytest.mark.slow
def test_channels_schemas_and_metadata_are_what_rosbag2_reads(run, typestore):
    from mcap.reader import make_reader
    from rosbags.rosbag2.metadata import parse_qos
    from ruamel.yaml import YAML
    path, _, _ = run
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    schemas = summary.schemas
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {"/omni/" + k for k in TYPES}
    for rel, ros_type in TYPES.items():
        ch = channels["/omni/" + rel]
        sch = schemas[ch.schema_id]
        assert ch.message_encoding == "cdr"
        assert sch.name == ros_type and sch.encoding == "ros2msg"
        # the complete definition (dependent types after 80 '=' and MSG: lines), from the typestore
        assert sch.data.decode() == typestore.generate_msgdef(ros_type, ros_version=2)[0]
        assert ch.metadata["topic_type_hash"] == typestore.hash_rihs01(ros_type)
        (qos,) = parse_qos(ch.metadata["offered_qos_profiles"])
        assert (qos.reliability.name, qos.durability.name, qos.history.name) == ("RELIABLE", "VOLATILE",
                                                                                 "KEEP_LAST")
        assert summary.statistics.channel_message_counts[ch.id] == TICKS
    assert "MSG: std_msgs/Header" in schemas[channels["/omni/measured_cp"].schema_id].data.decode()
    bag = YAML(typ="safe").load(metadata["rosbag2"]["serialized_metadata"])
    assert bag["version"] == 9 and bag["storage_identifier"] == "mcap" and bag["ros_distro"] == "jazzy"
    assert bag["message_count"] == TICKS * len(TYPES)
    assert bag["starting_time"]["nanoseconds_since_epoch"] == summary.statistics.message_start_time
    assert bag["duration"]["nanoseconds"] == (summary.statistics.message_end_time
                                              - summary.statistics.message_start_time)
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in bag["topics_with_message_count"]} == \
        {"/omni/" + k: TICKS for k in TYPES}
    for name in ("device", "model", "calibration", "hapticbridge_ros2", "servo_timing", "recording"):
        assert name in metadata, name


@pytest.mark.slow
def test_rosbags_reads_the_file_as_a_rosbag2(run):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    path, _, ref = run
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {"/omni/" + k: TICKS for k in TYPES}
        assert {c.topic: c.msgtype for c in reader.connections} == {"/omni/" + k: v for k, v in TYPES.items()}
        cp = [c for c in reader.connections if c.topic == "/omni/measured_cp"]
        poses = [reader.deserialize(raw, c.msgtype).pose.position for c, _, raw in reader.messages(cp)]
    np.testing.assert_array_equal([[p.x, p.y, p.z] for p in poses], ref.position)


@pytest.mark.slow
def test_load_gives_the_default_profiles_columns(run):
    path, _, ref = run
    rec = record.load(path)
    assert len(rec) == TICKS and not rec.truncated and not rec.damaged and rec.gaps == 0
    for name in ("t", "tick", "q", "qd", "position", "velocity", "orientation", "force", "torque",
                 "buttons", "fault_code", "mode_code"):
        np.testing.assert_array_equal(getattr(rec, name), getattr(ref, name), name)
    np.testing.assert_array_equal(np.diff(rec.log_time), np.diff(ref.log_time))
    assert rec.sequence.tolist() == ref.tick.tolist()
    assert np.all(np.diff(rec.host_t) > 0)            # the host's clock at each tick (publish time)
    for name in ("raw", "raw_gimbal", "gimbal"):       # not carried by the ROS 2 topics
        assert np.isnan(getattr(rec, name)).all(), name
    assert (rec.seq == -1).all() and (rec.status == -1).all()
    assert rec.metadata["hapticbridge_ros2"]["namespace"] == "/omni"
    assert rec.metadata["device"]["url"] == "mock://?realtime=0&hand=circle"


def _slots(n, start_tick=5000):
    from hapticbridge.recording.layout import SLOT_DTYPE
    slots = np.zeros(n, SLOT_DTYPE)
    rng = np.random.default_rng(1)
    slots["t"] = 10.0 + np.arange(n) * 1e-3
    slots["tick"] = start_tick + np.arange(n)
    slots["host_t"] = 100.0 + np.arange(n) * 1.1e-3
    for name in ("q", "qd", "position", "velocity", "force", "torque"):
        slots[name] = rng.normal(size=(n, 3))
    slots["orientation"] = rng.normal(size=(n, 4))
    slots["buttons"] = np.arange(n) % 4
    slots["fault_code"] = np.arange(n) % 12          # 11: a code without a name
    slots["mode_code"] = np.arange(n) % 6
    return slots


def _chunked(path, slots, per_chunk):
    """A ros2-profile file of ``slots`` written by the sink alone, a chunk every ``per_chunk``
    ticks; the byte offsets where its chunks end."""
    from mcap.reader import make_reader

    from hapticbridge.recording.ros2 import Ros2Sink
    sink = Ros2Sink(path, epoch_ns=1_700_000_000_000_000_000, t0=10.0, host_t0=100.0, compression="none")
    for i in range(0, len(slots), per_chunk):
        sink.write_batch(slots[i:i + per_chunk])
        sink.flush()
    sink.close({"recording": {"ticks_saved": len(slots)}})
    with open(path, "rb") as f:
        return [c.chunk_start_offset + c.chunk_length for c in make_reader(f).get_summary().chunk_indexes]


def test_a_truncated_file_loads_its_whole_chunks(tmp_path):
    slots = _slots(250)
    path = tmp_path / "s.mcap"
    ends = _chunked(path, slots, 50)
    assert len(ends) == 5
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: (ends[2] + ends[3]) // 2])     # a killed writer, in chunk 4
    rec = record.load(cut)
    assert rec.truncated and len(rec) == 150
    np.testing.assert_array_equal(rec.position, slots["position"][:150])
    np.testing.assert_array_equal(rec.tick, slots["tick"][:150])


def test_recover_keeps_the_ros2_profile(tmp_path):
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    slots = _slots(250)
    path = tmp_path / "s.mcap"
    ends = _chunked(path, slots, 50)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: (ends[2] + ends[3]) // 2])
    out = record.recover(cut)
    assert out["truncated"]
    with open(out["output"], "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        assert set(reader.get_summary().statistics.channel_message_counts.values()) == {150}
    rec = record.load(out["output"])
    assert not rec.truncated and len(rec) == 150
    np.testing.assert_array_equal(rec.force, slots["force"][:150])
    with AnyReader([Path(out["output"])], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        assert {c.msgcount for c in r.connections} == {150}


@pytest.mark.slow
def test_namespace_and_process_mode(tmp_path):
    path = tmp_path / "ns.mcap"
    with hb.open("mock://?realtime=0", process=True) as dev:
        with dev.record(path, profile="ros2", namespace="/arm/left"):
            dev.run(0.05)
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert topics == {"/arm/left/" + k for k in TYPES}
    rec = record.load(path)
    assert len(rec) == 50 and rec.metadata["hapticbridge_ros2"]["namespace"] == "/arm/left"


def test_refused_options(tmp_path):
    with hb.open("mock://?realtime=0") as dev:
        with pytest.raises(ValueError, match="profile must be one of default, ros2"):
            Recorder(dev, tmp_path / "a.mcap", profile="ros1")
        with pytest.raises(ValueError, match="namespace applies to profile='ros2'"):
            Recorder(dev, tmp_path / "a.mcap", namespace="/omni")
        for bad in ("omni", "/omni/", "/a//b", "/9x", 7):
            with pytest.raises(ValueError, match="namespace"):
                dev.record(tmp_path / "a.mcap", profile="ros2", namespace=bad)
    assert not (tmp_path / "a.mcap").exists()


def test_a_ros2_bag_of_another_writer_is_refused_by_name(tmp_path):
    from mcap_ros2.writer import Writer
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef("std_msgs/msg/String", "string data")
        w.write_message("/chatter", schema, {"data": "hello"}, log_time=1, publish_time=1)
        w.finish()
    with pytest.raises(RecordingError, match="not a hapticbridge ros2 recording"):
        record.load(path)


def test_sink_round_trip_of_buttons_faults_and_modes(tmp_path):
    """The sink alone (no writer process): every button mask, fault and mode code survives;
    log time = epoch + device time since t0, host_t back from the publish time."""
    from hapticbridge.recording.ros2 import Ros2Sink
    n = 64
    slots = _slots(n)
    sink = Ros2Sink(tmp_path / "s.mcap", epoch_ns=1_700_000_000_000_000_000, t0=10.0, host_t0=100.0,
                    namespace="/")
    sink.write_batch(slots[:40])
    sink.flush()
    sink.write_batch(slots[40:])
    sink.close({"recording": {"ticks_saved": n}})
    rec = record.load(tmp_path / "s.mcap")
    for name in ("t", "tick", "q", "qd", "position", "velocity", "orientation", "force", "torque",
                 "buttons", "fault_code", "mode_code"):
        np.testing.assert_array_equal(getattr(rec, name), slots[name], name)
    assert rec.log_time.tolist() == (1_700_000_000_000_000_000 + np.arange(n) * 1_000_000).tolist()
    np.testing.assert_allclose(rec.host_t, slots["host_t"], atol=1e-9)
    assert rec.metadata["recording"]["ticks_saved"] == n
    assert rec.metadata["hapticbridge_ros2"]["topics"]["measured_cp"] == "/measured_cp"

@pytest.mark.slow
def test_cli_record_profile_ros2_writes_a_file_the_readers_accept(tmp_path, capsys):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from hapticbridge.cli import main
    path = tmp_path / "cli.mcap"
    assert main(["record", "mock://?realtime=0", "--profile", "ros2", "--namespace", "/touch",
                 "-o", str(path), "--seconds", "0.1", "--quiet"]) == 0
    assert "100 ticks" in capsys.readouterr().out
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        topics = [c.topic for _s, c, _m, _d in reader.iter_decoded_messages()]
    assert {t: topics.count(t) for t in set(topics)} == {"/touch/" + k: 100 for k in TYPES}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        assert sum(c.msgcount for c in r.connections) == 100 * len(TYPES)
    assert len(record.load(path)) == 100
    # the namespace is the ros2 profile's; a bad one is refused before the device opens
    assert main(["record", "mock://?realtime=0", "--namespace", "/touch", "-o", str(tmp_path / "b.mcap"),
                 "--seconds", "0.01", "--quiet"]) == 2
    assert main(["record", "mock://?realtime=0", "--profile", "ros2", "--namespace", "touch/",
                 "-o", str(tmp_path / "b.mcap"), "--seconds", "0.01", "--quiet"]) == 2
    assert "not a ROS 2 namespace" in capsys.readouterr().err
    assert not (tmp_path / "b.mcap").exists()



@pytest.mark.slow
def test_cli_records_a_remote_device_in_ros2_form(tmp_path, capsys):
    """`hapticbridge record zenoh:/omni?connect=... --profile ros2`: a device served on a free
    loopback port, recorded from the received stream."""
    from hapticbridge import kinematics as kin
    from hapticbridge.cli import main
    from hapticbridge.net.session import free_port
    port = free_port()
    path = tmp_path / "remote.mcap"
    dev = hb.open("mock://?hand=circle&seed=3")
    try:
        dev.serve(listen=(f"tcp/127.0.0.1:{port}",))
        dev.start()
        assert main(["record", f"zenoh:/omni?connect=tcp/127.0.0.1:{port}", "--profile", "ros2",
                     "-o", str(path), "--seconds", "0.2", "--quiet"]) == 0
    finally:
        dev.close()
    assert "ticks" in capsys.readouterr().out
    rec = record.load(path)
    assert len(rec) > 0 and np.all(np.diff(rec.tick) > 0) and np.all(np.diff(rec.t) > 0)
    np.testing.assert_allclose(rec.position, [kin.fk(q) for q in rec.q], atol=1e-12)
    assert rec.metadata["device"]["transport"] == "zenoh"


def test_replay_refuses_a_ros2_recording_by_name(tmp_path):
    """A ros2-profile file has no raw readings: replay says so instead of feeding NaN angles."""
    path = tmp_path / "s.mcap"
    _chunked(path, _slots(20), 20)
    with pytest.raises(hb.TransportError, match="ROS 2 form recording .* no raw readings"):
        hb.open(f"replay:{path}?realtime=0")



def _foreign(path, typestore, js_frame="base", buttons=(1, 0, 1)):
    """Two ticks of the six topics written by mcap-ros2-support's own encoder (not net/cdr),
    marked as a hapticbridge ros2 recording: what load reads message by message."""
    from mcap_ros2.writer import Writer

    def hdr(ns, frame="base"):
        return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": frame}

    with open(path, "wb") as f:
        w = Writer(f)
        w.add_metadata("hapticbridge_ros2", {"profile": '"ros2"', "namespace": '"/omni"',
                                             "epoch_ns": str(10**18), "host_t0": "0.0"})
        sch = {rel: w.register_msgdef(t, typestore.generate_msgdef(t, ros_version=2)[0]) for rel, t in TYPES.items()}
        for k in range(2):
            ns = 10**18 + k * 10**6
            v = [0.1 * (k + 1), 0.2, 0.3]
            msgs = {"measured_js": {"header": hdr(ns, js_frame), "name": ["waist", "shoulder", "elbow"],
                                    "position": v, "velocity": v, "effort": v},
                    "measured_cp": {"header": hdr(ns), "pose": {"position": dict(zip("xyz", v)),
                                                                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0,
                                                                                "w": 1.0}}},
                    "measured_cv": {"header": hdr(ns), "twist": {"linear": dict(zip("xyz", v)),
                                                                 "angular": dict(zip("xyz", v))}},
                    "measured_cf": {"header": hdr(ns), "wrench": {"force": dict(zip("xyz", v)),
                                                                  "torque": dict(zip("xyz", v))}},
                    "buttons": {"header": hdr(ns), "axes": [], "buttons": list(buttons)},
                    "operating_state": {"data": json.dumps({"state": "ENABLED", "mode": "free", "fault": None,
                                                            "t": 0.001 * k, "tick": 7 + k})}}
            for rel, m in msgs.items():
                w.write_message("/omni/" + rel, sch[rel], m, log_time=ns, publish_time=ns, sequence=7 + k)
        w.finish()


def test_another_writers_messages_load_message_by_message(tmp_path, typestore):
    path = tmp_path / "f.mcap"
    _foreign(path, typestore)
    rec = record.load(path)
    assert rec.tick.tolist() == [7, 8] and rec.t.tolist() == [0.0, 0.001]
    np.testing.assert_array_equal(rec.q, [[0.1, 0.2, 0.3], [0.2, 0.2, 0.3]])
    np.testing.assert_array_equal(rec.orientation, [[0, 0, 0, 1]] * 2)
    assert rec.buttons.tolist() == [5, 5]            # three buttons: 1, 0, 1


def test_a_message_in_another_frame_is_refused_by_name(tmp_path, typestore):
    path = tmp_path / "w.mcap"
    _foreign(path, typestore, js_frame="world")
    with pytest.raises(RecordingError, match="measured_js has frame_id 'world', expected 'base'"):
        record.load(path)


@pytest.mark.slow
def test_a_full_disk_stops_with_an_error_and_counts_what_the_file_holds(tmp_path):
    path = tmp_path / "full.mcap"
    with hb.open("mock://?realtime=0") as dev:
        rec = dev.record(path, profile="ros2", max_file_bytes=2_000_000, compression="none")
        rec.start()
        try:
            for _ in range(100):                  # 10 s of ticks: ~7 MB uncompressed
                dev.run(0.1)
                if rec.poll().get("error"):
                    break
        finally:
            with pytest.raises(RecordingError, match="file size limit reached"):
                rec.stop()
    assert rec.summary["status"] == "error" and 0 < rec.summary["saved"] < rec.summary["ticks"]
    got = record.load(path)
    assert got.truncated and len(got) == rec.summary["saved"] and got.gaps == 0
