"""net/cdr.py: the CRTK messages in CDR, checked against rosbags' own serializer (Jazzy typestore).

Every encoder's bytes equal rosbags' ``serialize_cdr`` of the same message and decode with
rosbags' ``deserialize_cdr``; the decoders read rosbags-made messages of other frames and
shapes; malformed input (random, truncated, NaN/inf) raises only CdrError."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hapticbridge.errors import HapticBridgeError
from hapticbridge.net import cdr
from hapticbridge.net.ros2 import BASE_FRAME, JOINT_NAMES

rosbags_typesys = pytest.importorskip("rosbags.typesys")

T_NS = 1_765_000_123_456_789_012        # a wall-clock stamp (ns)


@pytest.fixture(scope="module")
def ts():
    return rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)


def _header(ts, stamp_ns, frame=BASE_FRAME):
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame)


def _v3(ts, name, v):
    return ts.types[f"geometry_msgs/msg/{name}"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _pose(ts, stamp_ns, p, q, frame=BASE_FRAME):
    pose = ts.types["geometry_msgs/msg/Pose"](
        position=_v3(ts, "Point", p),
        orientation=ts.types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return ts.types["geometry_msgs/msg/PoseStamped"](header=_header(ts, stamp_ns, frame), pose=pose)


def _twist(ts, stamp_ns, a, b, frame=BASE_FRAME):
    return ts.types["geometry_msgs/msg/TwistStamped"](
        header=_header(ts, stamp_ns, frame), twist=ts.types["geometry_msgs/msg/Twist"](
            linear=_v3(ts, "Vector3", a), angular=_v3(ts, "Vector3", b)))


def _wrench(ts, stamp_ns, a, b, frame=BASE_FRAME):
    return ts.types["geometry_msgs/msg/WrenchStamped"](
        header=_header(ts, stamp_ns, frame), wrench=ts.types["geometry_msgs/msg/Wrench"](
            force=_v3(ts, "Vector3", a), torque=_v3(ts, "Vector3", b)))


def _js(ts, stamp_ns, names, pos, vel, eff, frame=BASE_FRAME):
    f = np.float64
    return ts.types["sensor_msgs/msg/JointState"](
        header=_header(ts, stamp_ns, frame), name=list(names), position=np.array(pos, dtype=f),
        velocity=np.array(vel, dtype=f), effort=np.array(eff, dtype=f))


def _joy(ts, stamp_ns, axes, buttons, frame=BASE_FRAME):
    return ts.types["sensor_msgs/msg/Joy"](
        header=_header(ts, stamp_ns, frame), axes=np.array(axes, dtype=np.float32),
        buttons=np.array(buttons, dtype=np.int32))


def _ser(ts, msg) -> bytes:
    return bytes(ts.serialize_cdr(msg, msg.__msgtype__))


def _de(ts, data, typename):
    return ts.deserialize_cdr(data, typename)


P, Q = (0.012, -0.034, 0.156), (0.1, -0.2, 0.3, math.sqrt(1 - 0.14))


# ---------------------------------------------------------------------------- encoders == rosbags

def test_stamp_splits_ns_into_sec_and_nanosec():
    assert cdr.stamp(T_NS) == (1_765_000_123, 456_789_012)
    assert cdr.stamp(0) == (0, 0)
    with pytest.raises(cdr.CdrError, match="int32"):
        cdr.stamp(1 << 62)


def test_pose_stamped_equals_rosbags_and_decodes_with_it(ts):
    b = cdr.encode_pose_stamped(T_NS, P, Q)
    assert b[:4] == b"\x00\x01\x00\x00" and isinstance(b, bytes)
    assert b == _ser(ts, _pose(ts, T_NS, P, Q))
    m = _de(ts, b, "geometry_msgs/msg/PoseStamped")
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (1_765_000_123, 456_789_012, "base")
    assert (m.pose.position.x, m.pose.position.y, m.pose.position.z) == P
    assert (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w) == Q


def test_twist_and_wrench_stamped_equal_rosbags(ts):
    lin, ang = (0.5, -0.25, 1e-3), (0.0, 0.0, 0.0)
    b = cdr.encode_twist_stamped(T_NS, lin, ang)
    assert b == _ser(ts, _twist(ts, T_NS, lin, ang))
    m = _de(ts, b, "geometry_msgs/msg/TwistStamped")
    assert (m.twist.linear.x, m.twist.linear.y, m.twist.linear.z) == lin
    f, tq = (1.5, -2.0, 3.25), (0.0, 0.0, 0.0)
    b = cdr.encode_wrench_stamped(T_NS, f, tq)
    assert b == _ser(ts, _wrench(ts, T_NS, f, tq))
    m = _de(ts, b, "geometry_msgs/msg/WrenchStamped")
    assert (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z) == f
    assert m.header.frame_id == BASE_FRAME


def test_joint_state_equals_rosbags_for_the_bridge_shape_and_others(ts):
    q, qd, tau = (0.1, -0.2, 1.3), (0.0, 0.5, -0.5), (0.01, 0.02, -0.03)
    b = cdr.encode_joint_state(T_NS, JOINT_NAMES, q, qd, tau)
    assert b == _ser(ts, _js(ts, T_NS, JOINT_NAMES, q, qd, tau))
    m = _de(ts, b, "sensor_msgs/msg/JointState")
    assert tuple(m.name) == JOINT_NAMES and tuple(m.position) == q and tuple(m.effort) == tau
    # a list of names, numpy values: the same bytes
    assert cdr.encode_joint_state(T_NS, list(JOINT_NAMES), np.array(q), np.array(qd), np.array(tau)) == b
    # other shapes (empty arrays, odd name lengths) compile and equal rosbags too
    for names, pos, vel, eff in [(("a", "bb", "ccc"), q, (), tau), ((), (), (), ()),
                                 (("j1",), (1.0,), (2.0,), ()), (JOINT_NAMES, q, (), ())]:
        assert cdr.encode_joint_state(T_NS, names, pos, vel, eff) == _ser(ts, _js(ts, T_NS, names, pos, vel, eff))


def test_joy_and_string_equal_rosbags(ts):
    b = cdr.encode_joy(T_NS, (), (1, 0))
    assert b == _ser(ts, _joy(ts, T_NS, (), (1, 0)))
    m = _de(ts, b, "sensor_msgs/msg/Joy")
    assert list(m.buttons) == [1, 0] and len(m.axes) == 0
    assert cdr.encode_joy(T_NS, (0.5, -1.0), (0, 1, 1)) == _ser(ts, _joy(ts, T_NS, (0.5, -1.0), (0, 1, 1)))
    for text in ("", "hold", '{"state": "ENABLED", "tick": 12}', "ünïcode ✓"):
        b = cdr.encode_string(text)
        assert b == _ser(ts, ts.types["std_msgs/msg/String"](data=text))
        assert _de(ts, b, "std_msgs/msg/String").data == text
        assert cdr.decode_string(b) == text


def test_encoders_refuse_what_cannot_be_encoded():
    with pytest.raises(cdr.CdrError, match="PoseStamped"):
        cdr.encode_pose_stamped(T_NS, (1.0, 2.0), Q)
    with pytest.raises(cdr.CdrError, match="WrenchStamped"):
        cdr.encode_wrench_stamped(T_NS, ("x", 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(cdr.CdrError, match="JointState"):
        cdr.encode_joint_state(T_NS, JOINT_NAMES, (0.0, 0.0), (), ())
    with pytest.raises(cdr.CdrError):
        cdr.encode_pose_stamped(1 << 62, P, Q)
    assert issubclass(cdr.CdrError, HapticBridgeError) and issubclass(cdr.CdrError, ValueError)


# ---------------------------------------------------------------------------- decoders

def test_decoders_read_our_own_messages_back():
    assert cdr.decode_pose_stamped(cdr.encode_pose_stamped(T_NS, P, Q)) == (T_NS, BASE_FRAME, P, Q)
    z = (0.0, 0.0, 0.0)
    assert cdr.decode_wrench_stamped(cdr.encode_wrench_stamped(T_NS, (1.0, 2.0, 3.0), z)) == \
        (T_NS, BASE_FRAME, (1.0, 2.0, 3.0), z)
    assert cdr.decode_twist_stamped(cdr.encode_twist_stamped(T_NS, (1.0, 2.0, 3.0), z)) == \
        (T_NS, BASE_FRAME, (1.0, 2.0, 3.0), z)
    js = cdr.decode_joint_state(cdr.encode_joint_state(T_NS, JOINT_NAMES, (1.0, 2.0, 3.0), z, z))
    assert js == (T_NS, BASE_FRAME, JOINT_NAMES, (1.0, 2.0, 3.0), z, z)
    assert cdr.decode_joy(cdr.encode_joy(T_NS, (), (0, 1))) == (T_NS, BASE_FRAME, (), (0, 1))


@pytest.mark.parametrize("frame", ["", "world", "omni/base_link", "a" * 200])
def test_decoders_accept_rosbags_messages_of_any_frame(ts, frame):
    t = 42_000_000_007
    assert cdr.decode_pose_stamped(_ser(ts, _pose(ts, t, P, Q, frame))) == (t, frame, P, Q)
    assert cdr.decode_wrench_stamped(_ser(ts, _wrench(ts, t, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), frame))) == \
        (t, frame, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    assert cdr.decode_twist_stamped(_ser(ts, _twist(ts, t, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), frame)))[1] == frame
    names = ("joint_a", "j2", "a_much_longer_joint_name", "x")
    pos = (0.5, -0.5, 1.0, 2.0)
    assert cdr.decode_joint_state(_ser(ts, _js(ts, t, names, pos, (), pos, frame))) == \
        (t, frame, names, pos, (), pos)
    assert cdr.decode_joy(_ser(ts, _joy(ts, t, (0.5, -0.25), (1, 0, 1), frame))) == \
        (t, frame, (0.5, -0.25), (1, 0, 1))


def test_decoders_refuse_nan_and_inf_in_an_incoming_command(ts):
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(cdr.CdrError, match="NaN or infinite"):
            cdr.decode_wrench_stamped(_ser(ts, _wrench(ts, T_NS, (1.0, bad, 0.0), (0.0, 0.0, 0.0))))
        with pytest.raises(cdr.CdrError, match="NaN or infinite"):
            cdr.decode_pose_stamped(_ser(ts, _pose(ts, T_NS, (bad, 0.0, 0.1), Q)))
        with pytest.raises(cdr.CdrError, match="NaN or infinite"):
            cdr.decode_joint_state(_ser(ts, _js(ts, T_NS, JOINT_NAMES, (0.0, 0.0, bad), (), ())))
        with pytest.raises(cdr.CdrError, match="NaN or infinite"):
            cdr.decode_joy(_ser(ts, _joy(ts, T_NS, (bad,), ())))


def test_decoders_refuse_malformed_messages_with_a_clear_message(ts):
    good = cdr.encode_wrench_stamped(T_NS, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    with pytest.raises(cdr.CdrError, match="truncated"):
        cdr.decode_wrench_stamped(good[:-1])
    with pytest.raises(cdr.CdrError, match="after the message's end"):
        cdr.decode_wrench_stamped(good + bytes(8))
    assert cdr.decode_wrench_stamped(good + bytes(3))[2] == (1.0, 2.0, 3.0)   # alignment padding
    with pytest.raises(cdr.CdrError, match="longer than"):     # LE bytes read as big endian
        cdr.decode_wrench_stamped(b"\x00\x00\x00\x00" + good[4:])
    with pytest.raises(cdr.CdrError, match="CDR encapsulation header"):
        cdr.decode_wrench_stamped(b"\x07\x01\x00\x00" + good[4:])
    with pytest.raises(cdr.CdrError, match="header"):
        cdr.decode_string(b"\x00\x01")
    with pytest.raises(cdr.CdrError, match="expected bytes"):
        cdr.decode_string(12)
    # nanosec >= 1e9
    bad = bytearray(good)
    struct.pack_into("<I", bad, 8, 1_000_000_000)
    with pytest.raises(cdr.CdrError, match="nanosec"):
        cdr.decode_wrench_stamped(bytes(bad))
    # frame_id without its NUL, longer than allowed, not UTF-8
    bad = bytearray(good)
    bad[20] = ord("x")          # the NUL after "base" (4 header + 8 stamp + 4 length + 4)
    with pytest.raises(cdr.CdrError, match="NUL"):
        cdr.decode_wrench_stamped(bytes(bad))
    with pytest.raises(cdr.CdrError, match="longer than"):
        cdr.decode_pose_stamped(_ser(ts, _pose(ts, T_NS, P, Q, "f" * (cdr.MAX_STRING + 1))))
    with pytest.raises(cdr.CdrError, match="UTF-8"):
        cdr.decode_string(b"\x00\x01\x00\x00" + struct.pack("<I", 3) + b"\xff\xfe\x00")
    # JointState: arrays that do not match the names, too many elements
    with pytest.raises(cdr.CdrError, match="3 values for 2 names"):
        cdr.decode_joint_state(_ser(ts, _js(ts, T_NS, ("a", "b"), (1.0, 2.0, 3.0), (), ())))
    many = tuple(f"j{i}" for i in range(cdr.MAX_ARRAY + 1))
    with pytest.raises(cdr.CdrError, match="more than"):
        cdr.decode_joint_state(_ser(ts, _js(ts, T_NS, many, (), (), ())))
    huge = bytearray(cdr.encode_joy(T_NS, (), ()))
    struct.pack_into("<I", huge, 4 + 20, 0xFFFFFFFF)       # the buttons count
    with pytest.raises(cdr.CdrError, match="more than"):
        cdr.decode_joy(bytes(huge))


def test_decoders_read_big_endian_cdr_as_rosbags_writes_it(ts):
    def be(msg):
        return bytes(ts.serialize_cdr(msg, msg.__msgtype__, little_endian=False))
    t = 42_000_000_007
    b = be(_pose(ts, t, P, Q, "world"))
    assert b[:4] == b"\x00\x00\x00\x00"
    assert cdr.decode_pose_stamped(b) == (t, "world", P, Q)
    assert cdr.decode_wrench_stamped(be(_wrench(ts, t, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0)))) == \
        (t, BASE_FRAME, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    assert cdr.decode_joint_state(be(_js(ts, t, ("a", "bb"), (1.0, 2.0), (), (3.0, 4.0)))) == \
        (t, BASE_FRAME, ("a", "bb"), (1.0, 2.0), (), (3.0, 4.0))
    assert cdr.decode_joy(be(_joy(ts, t, (0.5,), (1, 0)))) == (t, BASE_FRAME, (0.5,), (1, 0))
    assert cdr.decode_string(be(ts.types["std_msgs/msg/String"](data="hold"))) == "hold"


def test_decoders_take_zenoh_zbytes():
    zenoh = pytest.importorskip("zenoh")
    b = cdr.encode_pose_stamped(T_NS, P, Q)
    assert cdr.decode_pose_stamped(zenoh.ZBytes(b)) == (T_NS, BASE_FRAME, P, Q)


# ---------------------------------------------------------------------------- fuzz

_DECODERS = (cdr.decode_pose_stamped, cdr.decode_twist_stamped, cdr.decode_wrench_stamped,
             cdr.decode_joint_state, cdr.decode_joy, cdr.decode_string)
_SAMPLES = (
    cdr.encode_pose_stamped(T_NS, P, Q),
    cdr.encode_twist_stamped(T_NS, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0)),
    cdr.encode_wrench_stamped(T_NS, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0)),
    cdr.encode_joint_state(T_NS, JOINT_NAMES, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0)),
    cdr.encode_joy(T_NS, (0.5,), (1, 0)),
    cdr.encode_string('{"op": "hold"}'),
)


def _only_cdr_error(data: bytes) -> None:
    for decode in _DECODERS:
        try:
            decode(data)
        except cdr.CdrError:
            pass


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_random_bytes_raise_only_cdr_error(data):
    _only_cdr_error(data)
    _only_cdr_error(b"\x00\x01\x00\x00" + data)
    _only_cdr_error(b"\x00\x00\x00\x00" + data)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_SAMPLES), st.integers(0, 200), st.integers(0, 199), st.integers(0, 255))
def test_fuzz_truncated_and_flipped_messages_raise_only_cdr_error(sample, cut, where, value):
    _only_cdr_error(sample[:cut])
    flipped = bytearray(sample)
    flipped[where % len(flipped)] = value
    _only_cdr_error(bytes(flipped))


# ---------------------------------------------------------------------------- properties against rosbags

_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
_f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
_stamps = st.integers(0, (1 << 31) * 1_000_000_000 - 1)
_frames = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=40)
_names = st.lists(st.from_regex(r"[a-z_][a-z0-9_]{0,12}", fullmatch=True), max_size=6)


@settings(max_examples=40, deadline=None)
@given(t=_stamps, p=st.tuples(_finite, _finite, _finite), q=st.tuples(_finite, _finite, _finite, _finite),
       f=st.tuples(_finite, _finite, _finite))
def test_property_encoders_equal_rosbags(ts, t, p, q, f):
    assert cdr.encode_pose_stamped(t, p, q) == _ser(ts, _pose(ts, t, p, q))
    assert cdr.encode_wrench_stamped(t, f, p) == _ser(ts, _wrench(ts, t, f, p))
    assert cdr.encode_twist_stamped(t, p, f) == _ser(ts, _twist(ts, t, p, f))
    assert cdr.encode_joint_state(t, JOINT_NAMES, p, f, p) == _ser(ts, _js(ts, t, JOINT_NAMES, p, f, p))


@settings(max_examples=40, deadline=None)
@given(t=_stamps, frame=_frames, names=_names, data=st.data())
def test_property_decoders_read_any_rosbags_joint_state(ts, t, frame, names, data):
    n = len(names)
    arr = st.one_of(st.just(()), st.tuples(*[_finite] * n)) if n else st.just(())
    pos, vel, eff = data.draw(arr), data.draw(arr), data.draw(arr)
    b = _ser(ts, _js(ts, t, names, pos, vel, eff, frame))
    assert cdr.decode_joint_state(b) == (t, frame, tuple(names), pos, vel, eff)
    assert cdr.encode_joint_state(t, names, pos, vel, eff) == _ser(ts, _js(ts, t, names, pos, vel, eff))


@settings(max_examples=40, deadline=None)
@given(t=_stamps, frame=_frames, axes=st.lists(_f32, max_size=8),
       buttons=st.lists(st.integers(-(1 << 31), (1 << 31) - 1), max_size=8),
       p=st.tuples(_finite, _finite, _finite), q=st.tuples(_finite, _finite, _finite, _finite))
def test_property_decoders_read_rosbags_joy_and_poses_of_any_frame(ts, t, frame, axes, buttons, p, q):
    assert cdr.decode_joy(_ser(ts, _joy(ts, t, axes, buttons, frame))) == \
        (t, frame, tuple(axes), tuple(buttons))
    assert cdr.encode_joy(t, axes, buttons) == _ser(ts, _joy(ts, t, axes, buttons))
    assert cdr.decode_pose_stamped(_ser(ts, _pose(ts, t, p, q, frame))) == (t, frame, p, q)
    assert cdr.decode_wrench_stamped(_ser(ts, _wrench(ts, t, p, q[:3], frame))) == (t, frame, p, q[:3])
