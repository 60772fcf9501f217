"""net/ros2.py: rmw_zenoh's naming (Jazzy line) checked against rosbags' Jazzy typestore,
liveliness tokens that parse back into their fields, QoS strings, the sample attachment."""
from __future__ import annotations

import struct
import subprocess
import sys

import pytest

from hapticbridge.net import ros2

rosbags_typesys = pytest.importorskip("rosbags.typesys")

ZID = "aac3178e146ba6f1fc6e6a4085e77f21"


@pytest.fixture(scope="module")
def ts():
    return rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)


def test_the_crtk_table():
    assert ros2.BASE_FRAME == "base" and ros2.JOINT_NAMES == ("waist", "shoulder", "elbow")
    outs = {t for t, (_, d) in ros2.TOPICS.items() if d == "out"}
    ins = {t for t, (_, d) in ros2.TOPICS.items() if d == "in"}
    assert outs == {"measured_js", "measured_cp", "measured_cv", "measured_cf", "buttons", "operating_state"}
    assert ins == {"servo_cf", "servo_cp", "servo_jp", "state_command"}
    assert ros2.TOPICS["measured_cp"] == ("geometry_msgs/msg/PoseStamped", "out")
    assert ros2.TOPICS["servo_cf"] == ("geometry_msgs/msg/WrenchStamped", "in")


@pytest.mark.parametrize("topic", sorted(ros2.TOPICS))
def test_key_expression_and_type_hash_of_every_topic_equal_rosbags_jazzy(ts, topic):
    ros_type, _ = ros2.TOPICS[topic]
    pkg, sub, name = ros_type.split("/")
    assert ros2.type_hash(ros_type) == ts.hash_rihs01(ros_type)
    assert ros2.dds_type_name(ros_type) == f"{pkg}::{sub}::dds_::{name}_"
    full = ros2.topic_name("/omni", topic)
    assert full == f"/omni/{topic}"
    assert ros2.topic_key(0, full, ros_type) == \
        f"0/omni/{topic}/{pkg}::msg::dds_::{name}_/{ts.hash_rihs01(ros_type)}"
    assert ros2.topic_key(7, full, ros_type).startswith(f"7/omni/{topic}/")


def test_the_facts_files_pose_stamped_example():
    assert ros2.topic_key(0, "/omni/measured_cp", "geometry_msgs/msg/PoseStamped") == (
        "0/omni/measured_cp/geometry_msgs::msg::dds_::PoseStamped_/"
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8")


def test_names_and_types_are_validated():
    assert ros2.topic_name("", "chatter") == ros2.topic_name("/", "chatter") == "/chatter"
    assert ros2.topic_name("/lab/omni", "measured_cp") == "/lab/omni/measured_cp"
    for ns in ("omni", "/omni/", "//omni", "/om ni", "/omni*", 3):
        with pytest.raises(ros2.Ros2Error, match="namespace"):
            ros2.topic_name(ns, "measured_cp")
    for topic in ("", "/measured_cp", "a b", "x/**"):
        with pytest.raises(ros2.Ros2Error, match="topic"):
            ros2.topic_name("/omni", topic)
    for bad in ("PoseStamped", "geometry_msgs/PoseStamped", "geometry_msgs/msg/Pose Stamped"):
        with pytest.raises(ros2.Ros2Error, match="type"):
            ros2.dds_type_name(bad)
    with pytest.raises(ros2.Ros2Error, match="Jazzy typestore"):
        ros2.type_hash("nope_msgs/msg/Nothing")
    with pytest.raises(ros2.Ros2Error, match="domain"):
        ros2.topic_key(-1, "/omni/measured_cp", "geometry_msgs/msg/PoseStamped")
    with pytest.raises(ros2.Ros2Error, match="fully qualified"):
        ros2.topic_key(0, "omni/measured_cp", "geometry_msgs/msg/PoseStamped")
    assert issubclass(ros2.Ros2Error, ValueError)


def test_domain_from_env(monkeypatch):
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    assert ros2.domain_from_env() == 0
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert ros2.domain_from_env() == 42
    monkeypatch.setenv("ROS_DOMAIN_ID", "forty")
    with pytest.raises(ros2.Ros2Error, match="ROS_DOMAIN_ID"):
        ros2.domain_from_env()


def test_mangle():
    assert ros2.mangle("/omni/measured_cp") == "%omni%measured_cp"
    assert ros2.mangle("") == "%" and ros2.mangle("/") == "%"
    assert ros2.demangle("%omni%measured_cp") == "/omni/measured_cp"


# ---------------------------------------------------------------------------- QoS

def test_qos_strings():
    assert ros2.qos_string(best_effort=True, depth=5) == "2::,5:,:,:,,"      # the facts file's example
    assert ros2.qos_string() == "::,:,:,:,,"
    assert ros2.qos_string(depth=10) == "::,10:,:,:,,"                       # rclcpp's usual depth
    assert ros2.qos_string(depth=ros2.DEFAULT_DEPTH) == "::,:,:,:,,"         # rmw_zenoh's own default
    assert ros2.qos_string(transient_local=True, depth=1) == ":1:,1:,:,:,,"
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ros2.Ros2Error, match="depth"):
            ros2.qos_string(depth=bad)


def test_qos_strings_parse_back():
    q = ros2.parse_qos("2::,5:,:,:,,")
    assert q["reliability"] == "best_effort" and q["depth"] == 5 and q["durability"] == "volatile"
    assert q["history"] == "keep_last" and q["deadline"] is None and q["liveliness"] == 1
    q = ros2.parse_qos(":1:,1000:,:10,0:,,")           # /rosout as rclcpp declares it
    assert q["durability"] == "transient_local" and q["depth"] == 1000 and q["lifespan"] == (10, 0)
    assert ros2.parse_qos("::,:,:,:,,")["depth"] == ros2.DEFAULT_DEPTH
    for bad in ("", "2::5:,:,:,,", "9::,5:,:,:,,", "::,x:,:,:,,", "::,5:,:,:,", "::,5:,:,:,,:"):
        with pytest.raises(ros2.Ros2Error):
            ros2.parse_qos(bad)


# ---------------------------------------------------------------------------- liveliness tokens

def test_node_token_layout_and_round_trip():
    key = ros2.node_token(0, ZID, 3, "/omni", "hapticbridge")
    assert key == f"@ros2_lv/0/{ZID}/3/3/NN/%/%omni/hapticbridge"
    assert ros2.parse_token(key) == {
        "domain": 0, "session_id": ZID, "node_id": 3, "entity_id": 3, "kind": "NN",
        "enclave": "/", "namespace": "/omni", "node_name": "hapticbridge"}


@pytest.mark.parametrize("ns,enclave", [("", ""), ("/", "/"), ("/lab/omni/left", ""),
                                        ("/omni", "/secure/enclave")])
def test_tokens_round_trip_with_slashes_and_empty_names(ns, enclave):
    node = ros2.node_token(12, ZID, 0, ns, "hb_node", enclave=enclave)
    f = ros2.parse_token(node)
    assert (f["domain"], f["node_id"], f["kind"], f["node_name"]) == (12, 0, "NN", "hb_node")
    # an empty namespace/enclave is the root "/": the same token either way
    assert f["namespace"] == (ns or "/") and f["enclave"] == (enclave or "/")
    assert ros2.node_token(12, ZID, 0, f["namespace"], f["node_name"], enclave=f["enclave"]) == node
    assert "//" not in node and node.count("/") == 8

    topic = ros2.topic_name(ns, "measured_cp")
    qos = ros2.qos_string(best_effort=True, depth=5)
    for kind in ("MP", "MS"):
        key = ros2.entity_token(12, ZID, 0, 17, kind, ns, "hb_node", topic,
                                "geometry_msgs/msg/PoseStamped", qos, enclave=enclave)
        f = ros2.parse_token(key)
        assert (f["kind"], f["entity_id"], f["topic"], f["qos"]) == (kind, 17, topic, qos)
        assert f["type"] == "geometry_msgs::msg::dds_::PoseStamped_"
        assert f["ros_type"] == "geometry_msgs/msg/PoseStamped"
        assert f["hash"] == ros2.type_hash("geometry_msgs/msg/PoseStamped")
        again = ros2.entity_token(f["domain"], f["session_id"], f["node_id"], f["entity_id"], f["kind"],
                                  f["namespace"], f["node_name"], f["topic"], f["ros_type"], f["qos"],
                                  enclave=f["enclave"])
        assert again == key and key.count("/") == 12 and "//" not in key


def test_entity_token_layout(ts):
    key = ros2.entity_token(0, ZID, 0, 10, "MP", "/omni", "hapticbridge", "/omni/measured_cp",
                            "geometry_msgs/msg/PoseStamped", "2::,5:,:,:,,")
    assert key == (f"@ros2_lv/0/{ZID}/0/10/MP/%/%omni/hapticbridge/%omni%measured_cp/"
                   f"geometry_msgs::msg::dds_::PoseStamped_/{ts.hash_rihs01('geometry_msgs/msg/PoseStamped')}"
                   f"/2::,5:,:,:,,")


def test_a_public_rmw_zenoh_token_parses():
    # a talker's publisher as rmw_zenoh (Jazzy) declares it
    key = ("@ros2_lv/0/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/"
           "std_msgs::msg::dds_::String_/"
           "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
    f = ros2.parse_token(key)
    assert f["topic"] == "/chatter" and f["namespace"] == "/" and f["node_name"] == "talker"
    assert f["ros_type"] == "std_msgs/msg/String" and f["hash"] == ros2.type_hash("std_msgs/msg/String")
    assert ros2.parse_qos(f["qos"])["depth"] == 7


def test_zenoh_accepts_every_key_and_token_as_a_key_expression():
    zenoh = pytest.importorskip("zenoh")
    qos = ros2.qos_string(best_effort=True, depth=5)
    for ns in ("", "/omni", "/lab/left/omni"):
        zenoh.KeyExpr(ros2.node_token(0, ZID, 0, ns, "hapticbridge", enclave="/lab"))
        for topic, (ros_type, direction) in ros2.TOPICS.items():
            full = ros2.topic_name(ns, topic)
            zenoh.KeyExpr(ros2.topic_key(0, full, ros_type))
            kind = "MP" if direction == "out" else "MS"
            zenoh.KeyExpr(ros2.entity_token(0, ZID, 0, 5, kind, ns, "hapticbridge", full, ros_type, qos))


def test_service_tokens_of_other_nodes_parse():
    # what a ROS 2 graph also holds: every node's parameter services (kind SS)
    key = (f"@ros2_lv/0/{ZID}/0/3/SS/%/%/talker/%talker%get_parameters/"
           "rcl_interfaces::srv::dds_::GetParameters_/RIHS01_" + "0" * 64 + "/::,:,:,:,,")
    f = ros2.parse_token(key)
    assert f["kind"] == "SS" and f["topic"] == "/talker/get_parameters"
    assert f["ros_type"] == "rcl_interfaces/srv/GetParameters"


def test_tokens_refuse_bad_fields():
    with pytest.raises(ros2.Ros2Error, match="kind"):
        ros2.entity_token(0, ZID, 0, 1, "NN", "/omni", "hb", "/omni/x", "std_msgs/msg/String", "::,:,:,:,,")
    with pytest.raises(ros2.Ros2Error, match="node name"):
        ros2.node_token(0, ZID, 0, "/omni", "hb/x")
    with pytest.raises(ros2.Ros2Error, match="session id"):
        ros2.node_token(0, "not-hex", 0, "/omni", "hb")
    with pytest.raises(ros2.Ros2Error, match="node id"):
        ros2.node_token(0, ZID, -1, "/omni", "hb")
    with pytest.raises(ros2.Ros2Error, match="QoS"):
        ros2.entity_token(0, ZID, 0, 1, "MP", "/omni", "hb", "/omni/x", "std_msgs/msg/String", "reliable")
    good = ros2.entity_token(0, ZID, 0, 1, "MS", "/omni", "hb", "/omni/x", "std_msgs/msg/String", "::,:,:,:,,")
    parts = good.split("/")
    for bad in ("", "@ros2_lv/0", good.replace("@ros2_lv", "@other"), good + "/extra",
                "/".join(parts[:5] + ["XX"] + parts[6:]), "/".join(parts[:3] + ["a"] + parts[4:]),
                "/".join(parts[:11] + ["RIHS01_nothex"] + parts[12:]), good.replace("/%omni/", "//")):
        with pytest.raises(ros2.Ros2Error):
            ros2.parse_token(bad)


# ---------------------------------------------------------------------------- attachment

GID = bytes(range(0xA0, 0xB0))


@pytest.mark.parametrize("labeled", [False, True])
def test_attachment_round_trip(labeled):
    for seq, t in ((0, 0), (1, 1_765_000_000_123_456_789), ((1 << 63) - 1, -(1 << 63))):
        assert ros2.decode_attachment(ros2.encode_attachment(seq, t, GID, labeled=labeled)) == (seq, t, GID)
    zenoh = pytest.importorskip("zenoh")
    a = ros2.encode_attachment(5, 6, GID, labeled=labeled)
    assert isinstance(a, bytes)
    assert ros2.decode_attachment(zenoh.ZBytes(a)) == (5, 6, GID)
    np = pytest.importorskip("numpy")
    assert ros2.decode_attachment(ros2.encode_attachment(np.int64(5), np.uint64(6), bytearray(GID),
                                                         labeled=labeled)) == (5, 6, GID)


def test_attachment_byte_layout_of_todays_jazzy():
    """rmw_zenoh on Jazzy from 0.2.4 (rmw_zenoh #605, the backport of #601), Kilted, rolling:
    int64, int64, then the gid as zenoh-cpp writes a std::array<uint8_t, 16> (a sequence:
    LEB128 length 16 + bytes). The facts file describes the older labeled layout (below); the
    package wins, so this is the default."""
    a = ros2.encode_attachment(1234, 5678, GID)
    assert a == struct.pack("<qq", 1234, 5678) + b"\x10" + GID
    assert len(a) == 33


def test_attachment_byte_layout_of_the_facts_file_jazzy_before_0_2_4():
    # zenoh-ext: a string is its LEB128 length + UTF-8; an int64 is 8 bytes LE; a buffer is length + bytes
    a = ros2.encode_attachment(1234, 5678, GID, labeled=True)
    expected = (b"\x0f" + b"sequence_number" + struct.pack("<q", 1234)
                + b"\x10" + b"source_timestamp" + struct.pack("<q", 5678)
                + b"\x0a" + b"source_gid" + b"\x10" + GID)
    assert a == expected
    assert a.startswith(b"\x0fsequence_number") and len(a) == 77


def test_attachment_is_byte_equal_to_zenoh_ext_for_random_values():
    """The precompiled struct layouts (no zenoh-ext per sample) give exactly z_serialize's bytes,
    through encode_attachment and a publisher's cached attachment_encoder alike."""
    import random
    ext = pytest.importorskip("zenoh.ext")
    rnd = random.Random(16)
    edges = [0, 1, -1, (1 << 63) - 1, -(1 << 63), 127, 128, 1 << 32]
    for i in range(300):
        seq = edges[i] if i < len(edges) else rnd.randint(-(1 << 63), (1 << 63) - 1)
        ts = edges[-1 - i] if i < len(edges) else rnd.randint(-(1 << 63), (1 << 63) - 1)
        gid = bytes(rnd.getrandbits(8) for _ in range(16))
        positional = ext.z_serialize((ext.Int64(seq), ext.Int64(ts), gid)).to_bytes()
        labeled = ext.z_serialize(("sequence_number", ext.Int64(seq), "source_timestamp",
                                   ext.Int64(ts), "source_gid", gid)).to_bytes()
        assert ros2.encode_attachment(seq, ts, gid) == positional
        assert ros2.encode_attachment(seq, ts, gid, labeled=True) == labeled
        assert ros2.attachment_encoder(gid)(seq, ts) == positional
        assert ros2.attachment_encoder(bytearray(gid), labeled=True)(seq, ts) == labeled


def test_attachment_encoder_refuses_a_bad_gid_once():
    with pytest.raises(ros2.Ros2Error, match="source_gid"):
        ros2.attachment_encoder(b"short")
    with pytest.raises(ros2.Ros2Error, match="source_gid"):
        ros2.attachment_encoder("not bytes")   # type: ignore[arg-type]


def test_attachment_refuses_bad_values_and_bytes():
    with pytest.raises(ros2.Ros2Error, match="source_gid"):
        ros2.encode_attachment(1, 2, b"short")
    with pytest.raises(ros2.Ros2Error, match="int64"):
        ros2.encode_attachment(1 << 63, 2, GID)
    with pytest.raises(ros2.Ros2Error, match="int64"):
        ros2.encode_attachment(1, 2.5, GID)         # not quietly 2
    with pytest.raises(ros2.Ros2Error, match="int64"):
        ros2.encode_attachment(True, 2, GID)
    for labeled in (False, True):
        good = ros2.encode_attachment(1, 2, GID, labeled=labeled)
        for bad in (b"", good[:-1], good + b"\x00", good.replace(b"\x10" + GID, b"\x04" + GID[:4])):
            with pytest.raises(ros2.Ros2Error):
                ros2.decode_attachment(bad)
    labeled = ros2.encode_attachment(1, 2, GID, labeled=True)
    with pytest.raises(ros2.Ros2Error, match="keys"):
        ros2.decode_attachment(labeled.replace(b"source_gid", b"source_gie"))
    with pytest.raises(ros2.Ros2Error, match="malformed"):
        ros2.decode_attachment(labeled.replace(b"\x0fsequence", b"\x0f\xff\xfequence"))   # not UTF-8
    with pytest.raises(ros2.Ros2Error, match="no attachment"):
        ros2.decode_attachment(None)
    with pytest.raises(ros2.Ros2Error, match="bytes"):
        ros2.decode_attachment(12.5)


@pytest.mark.slow
def test_importing_ros2_and_cdr_loads_neither_rosbags_nor_zenoh():
    code = ("import sys; import hapticbridge.net.ros2, hapticbridge.net.cdr; "
            "print(sorted(m for m in ('rosbags', 'zenoh', 'numpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "rosbags" not in out.stdout and "zenoh" not in out.stdout
