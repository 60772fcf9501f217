"""rmw_zenoh's conventions (ROS 2 Jazzy line) and the bridge's CRTK topic table.

What a ROS 2 node on ``rmw_zenoh`` needs to see the bridge as one of its own:

- data key expressions ``<domain>/<topic without leading slash>/<DDS type>/<type hash>``
  (``topic_key``), with the REP-2016 type hash taken from rosbags' Jazzy typestore
  (``type_hash``; never typed by hand: a wrong hash and no ROS node ever matches);
- liveliness tokens under ``@ros2_lv`` for the node and for each publisher (``MP``) and
  subscription (``MS``) (``node_token``, ``entity_token``, ``parse_token``), with names
  mangled ``/`` -> ``%`` (``mangle``) and the compact QoS string (``qos_string``);
- the attachment of every sample: sequence number, source timestamp (ns) and the
  publisher's 16-byte gid in the zenoh-ext serialization (``encode_attachment``; the
  layout of today's Jazzy rmw_zenoh, which differs from the facts file's: see there).

Sources: the facts file (../shared/ros2-zenoh.md) and ros2/rmw_zenoh's own
``liveliness_utils.cpp`` / ``qos.cpp`` / ``attachment_helpers.cpp``. Where the
snapshot of rmw_zenoh at hand (October 2024, before its Zenoh 1.0 port) and the
Jazzy line differ, the Jazzy (Zenoh 1.x) behaviour is followed; each such place
says so below.

Nothing heavy at import: rosbags loads on the first ``type_hash`` call, zenoh on the
first ``decode_attachment`` call (both cached; encoding needs no zenoh).
"""
from __future__ import annotations

import functools
import operator
import os
import re
import struct
from typing import Any, Callable, Optional

from ..errors import HapticBridgeError

__all__ = [
    "BASE_FRAME", "JOINT_NAMES", "TOPICS", "ADMIN_SPACE", "DEFAULT_DEPTH", "Ros2Error",
    "dds_type_name", "type_hash", "topic_name", "topic_key", "mangle", "demangle",
    "node_token", "entity_token", "parse_token", "qos_string", "parse_qos",
    "encode_attachment", "attachment_encoder", "decode_attachment", "domain_from_env",
]

#: header.frame_id of every message the bridge publishes: the device's base frame
BASE_FRAME = "base"
#: the 3 actuated joints, in the order of measured_js / servo_jp
JOINT_NAMES = ("waist", "shoulder", "elbow")

#: CRTK topic (relative to the device namespace) -> (ROS 2 type, direction from the bridge)
TOPICS: dict[str, tuple[str, str]] = {
    # position q (rad, theta3 absolute as servo_jp), velocity qd (rad/s), effort: torque sent (N*m)
    "measured_js": ("sensor_msgs/msg/JointState", "out"),
    # tip (gimbal centre) position (m) + stylus orientation (x, y, z, w), base frame
    "measured_cp": ("geometry_msgs/msg/PoseStamped", "out"),
    # linear: tip velocity (m/s); angular: zeros (not estimated)
    "measured_cv": ("geometry_msgs/msg/TwistStamped", "out"),
    # force: tip force commanded after safety (N); torque zeros
    "measured_cf": ("geometry_msgs/msg/WrenchStamped", "out"),
    # buttons: [b0, b1] as 0/1 (int32); axes empty
    "buttons": ("sensor_msgs/msg/Joy", "out"),
    # data: JSON status (see docs/network.md)
    "operating_state": ("std_msgs/msg/String", "out"),
    # force (N) in BASE_FRAME; torque ignored
    "servo_cf": ("geometry_msgs/msg/WrenchStamped", "in"),
    # position (m) in BASE_FRAME; orientation ignored
    "servo_cp": ("geometry_msgs/msg/PoseStamped", "in"),
    # position: 3 joint angles (rad)
    "servo_jp": ("sensor_msgs/msg/JointState", "in"),
    # data: "free" | "hold" | "clear_fault"
    "state_command": ("std_msgs/msg/String", "in"),
}

#: the hermetic key prefix of rmw_zenoh's graph (liveliness tokens)
ADMIN_SPACE = "@ros2_lv"
#: rmw_zenoh's own default history depth (qos.cpp): a depth equal to it is written as ""
DEFAULT_DEPTH = 42

_KINDS = ("NN", "MP", "MS", "SS", "SC")
# a ROS 2 name chunk: letters, digits, underscores (tilde/substitutions are rcl's business)
_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")
_TYPE_RE = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)/([a-z]+)/([A-Za-z_][A-Za-z0-9_]*)")
_DDS_RE = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)::([a-z]+)::dds_::([A-Za-z_][A-Za-z0-9_]*)_")
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


class Ros2Error(HapticBridgeError, ValueError):
    """A ROS 2 name, type, token, QoS string or sample attachment is malformed."""


# ---------------------------------------------------------------------------- names and types

def dds_type_name(ros_type: str) -> str:
    """``"geometry_msgs/msg/PoseStamped"`` -> ``"geometry_msgs::msg::dds_::PoseStamped_"``."""
    m = _TYPE_RE.fullmatch(ros_type) if isinstance(ros_type, str) else None
    if m is None:
        raise Ros2Error(f"not a ROS 2 type name (package/msg/Type): {ros_type!r}")
    return f"{m.group(1)}::{m.group(2)}::dds_::{m.group(3)}_"


@functools.lru_cache(maxsize=1)
def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore   # heavy (~0.1 s): only on first use
    return get_typestore(Stores.ROS2_JAZZY)


@functools.lru_cache(maxsize=None)
def type_hash(ros_type: str) -> str:
    """The REP-2016 type hash ``"RIHS01_<64 hex>"`` of a ROS 2 type, from rosbags'
    ``ROS2_JAZZY`` typestore (loaded on first call; results cached)."""
    dds_type_name(ros_type)                     # validates the shape
    store = _typestore()
    if ros_type not in store.types:
        raise Ros2Error(f"{ros_type!r} is not a type of the ROS 2 Jazzy typestore")
    return str(store.hash_rihs01(ros_type))


def _check_ns(namespace: str) -> str:
    if not isinstance(namespace, str):
        raise Ros2Error(f"a namespace is a string, not {type(namespace).__name__}")
    if namespace in ("", "/"):
        return ""
    if not namespace.startswith("/") or namespace.endswith("/") \
            or _NAME_RE.fullmatch(namespace[1:]) is None:
        raise Ros2Error(f"not a ROS 2 namespace (e.g. '/omni', letters, digits, '_', no '//' "
                        f"or trailing '/'): {namespace!r}")
    return namespace


def topic_name(namespace: str, topic: str) -> str:
    """The fully qualified topic name: ``("/omni", "measured_cp")`` -> ``"/omni/measured_cp"``
    (``""`` or ``"/"`` is the root namespace)."""
    ns = _check_ns(namespace)
    if not isinstance(topic, str) or _NAME_RE.fullmatch(topic) is None:
        raise Ros2Error(f"not a relative ROS 2 topic name (e.g. 'measured_cp'): {topic!r}")
    return f"{ns}/{topic}"


def _check_domain(domain: int) -> int:
    if isinstance(domain, bool) or not isinstance(domain, int) or domain < 0:
        raise Ros2Error(f"a ROS 2 domain id is a non-negative integer, not {domain!r}")
    return domain


def domain_from_env(default: int = 0) -> int:
    """The ROS 2 domain id from ``ROS_DOMAIN_ID`` (``default`` when unset or empty)."""
    raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not raw:
        return default
    try:
        return _check_domain(int(raw))
    except ValueError:
        raise Ros2Error(f"ROS_DOMAIN_ID must be a non-negative integer, not {raw!r}") from None


def topic_key(domain: int, topic_name: str, ros_type: str) -> str:
    """The data key expression of a topic:
    ``"0/omni/measured_cp/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_…"``."""
    _check_domain(domain)
    if not isinstance(topic_name, str) or not topic_name.startswith("/") \
            or _NAME_RE.fullmatch(topic_name[1:]) is None:
        raise Ros2Error(f"not a fully qualified ROS 2 topic name (e.g. '/omni/measured_cp'): "
                        f"{topic_name!r}")
    # rmw_zenoh strips the leading slash (TopicInfo: strip_slashes)
    return f"{domain}/{topic_name[1:]}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def mangle(name: str) -> str:
    """A name as one key chunk of a liveliness token: every ``/`` -> ``%``; the empty name
    (a root namespace, the default enclave) is ``%`` (a Zenoh key has no empty chunk)."""
    return name.replace("/", "%") if name else "%"


def demangle(chunk: str) -> str:
    """The inverse of ``mangle`` as rmw_zenoh does it: every ``%`` -> ``/`` (so ``%`` -> ``/``,
    the root namespace)."""
    return chunk.replace("%", "/")


# ---------------------------------------------------------------------------- QoS

# rmw_qos_profile enum values (rmw/types.h)
_RELIABILITY = {"1": "reliable", "2": "best_effort"}
_DURABILITY = {"1": "transient_local", "2": "volatile"}
_HISTORY = {"1": "keep_last", "2": "keep_all"}


def qos_string(*, best_effort: bool = False, depth: Optional[int] = None,
               transient_local: bool = False) -> str:
    """rmw_zenoh's compact QoS string of a publisher/subscription:
    ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>``,
    a field left empty where it equals rmw_zenoh's default (reliable, volatile, keep last,
    depth ``DEFAULT_DEPTH`` = 42, infinite durations, automatic liveliness).
    ``qos_string(best_effort=True, depth=5)`` -> ``"2::,5:,:,:,,"``.

    rmw_zenoh compares each field with its own defaults (qos.cpp) and writes the rmw enum
    value (reliability best effort 2, durability transient local 1) where they differ. The
    facts file says an empty depth means 10; rmw_zenoh's qos.cpp says 42 (and public tokens
    show ``::,10:,:,:,,`` for a depth-10 rclcpp publisher): the code is followed. The
    October 2024 rmw_zenoh snapshot at hand has transient local as its default durability;
    the Jazzy line's qos.cpp has volatile (and public tokens write transient local as ``1``,
    e.g. /rosout's ``:1:,1000:,:10,0:,,``): the Jazzy line is followed."""
    if depth is not None and (isinstance(depth, bool) or not isinstance(depth, int) or depth < 1):
        raise Ros2Error(f"a QoS history depth is a positive integer (or None: the default), not {depth!r}")
    rel = "2" if best_effort else ""
    dur = "1" if transient_local else ""
    dep = "" if depth is None or depth == DEFAULT_DEPTH else str(depth)
    return f"{rel}:{dur}:,{dep}:,:,:,,"


def parse_qos(qos: str) -> dict:
    """A QoS string back into its fields: ``reliability`` (``"reliable"``/``"best_effort"``),
    ``durability`` (``"volatile"``/``"transient_local"``), ``history`` (``"keep_last"``/
    ``"keep_all"``), ``depth``, ``deadline``/``lifespan``/``liveliness_lease`` as (s, ns) or
    None (infinite), ``liveliness`` (the rmw enum value, 1 = automatic). Defaults as
    rmw_zenoh's (see ``qos_string``)."""
    parts = qos.split(":") if isinstance(qos, str) else []
    if len(parts) != 6:
        raise Ros2Error(f"a QoS string has 6 ':'-separated fields, got {qos!r}")
    hist, dead, life, live = (p.split(",") for p in parts[2:])
    if len(hist) != 2 or len(dead) != 2 or len(life) != 2 or len(live) != 3:
        raise Ros2Error(f"malformed QoS string (history,depth : deadline s,ns : lifespan s,ns : "
                        f"liveliness,s,ns): {qos!r}")

    def num(s: str, what: str) -> Optional[int]:
        if s == "":
            return None
        if not s.isdigit():
            raise Ros2Error(f"QoS {what} must be a non-negative integer, got {s!r} in {qos!r}")
        return int(s)

    def enum(s: str, table: dict, default: str, what: str) -> str:
        if s == "":
            return default
        if s not in table:
            raise Ros2Error(f"unknown QoS {what} {s!r} in {qos!r}")
        return str(table[s])

    def duration(sec: str, nsec: str, what: str) -> Optional[tuple[int, int]]:
        s, n = num(sec, what + " s"), num(nsec, what + " ns")
        return None if s is None and n is None else (s or 0, n or 0)

    depth = num(hist[1], "depth")
    live_kind = num(live[0], "liveliness")
    return {
        "reliability": enum(parts[0], _RELIABILITY, "reliable", "reliability"),
        "durability": enum(parts[1], _DURABILITY, "volatile", "durability"),
        "history": enum(hist[0], _HISTORY, "keep_last", "history"),
        "depth": DEFAULT_DEPTH if depth is None else depth,
        "deadline": duration(dead[0], dead[1], "deadline"),
        "lifespan": duration(life[0], life[1], "lifespan"),
        "liveliness": 1 if live_kind is None else live_kind,
        "liveliness_lease": duration(live[1], live[2], "liveliness lease"),
    }


# ---------------------------------------------------------------------------- liveliness tokens

def _check_id(value: Any, what: str) -> str:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise Ros2Error(f"a {what} is a non-negative integer, not {value!r}")
    return str(value)


def _check_zid(session_id: Any) -> str:
    zid = str(session_id)
    if not re.fullmatch(r"[0-9a-fA-F]{1,32}", zid):
        raise Ros2Error(f"a Zenoh session id is 1-32 hex digits (str(session.info.zid())), "
                        f"not {session_id!r}")
    return zid


def _check_node_name(node_name: str) -> str:
    if not isinstance(node_name, str) or re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", node_name) is None:
        raise Ros2Error(f"not a ROS 2 node name (letters, digits, '_'): {node_name!r}")
    return node_name


def _check_enclave(enclave: str) -> str:
    if not isinstance(enclave, str):
        raise Ros2Error(f"an enclave is a string, not {type(enclave).__name__}")
    return _check_ns(enclave)   # the same shape as a namespace ("" or "/": the default)


def node_token(domain: int, session_id: Any, node_id: int, namespace: str, node_name: str,
               enclave: str = "") -> str:
    """The liveliness token of a node:
    ``@ros2_lv/<domain>/<session id>/<node id>/<node id>/NN/<enclave>/<namespace>/<node name>``
    (names mangled; a node's entity id is its node id, as rmw_zenoh declares it)."""
    return "/".join((
        ADMIN_SPACE, str(_check_domain(domain)), _check_zid(session_id),
        _check_id(node_id, "node id"), _check_id(node_id, "node id"), "NN",
        mangle(_check_enclave(enclave)), mangle(_check_ns(namespace)),
        mangle(_check_node_name(node_name))))


def entity_token(domain: int, session_id: Any, node_id: int, entity_id: int, kind: str,
                 namespace: str, node_name: str, topic_name: str, ros_type: str, qos: str,
                 enclave: str = "") -> str:
    """The liveliness token of a publisher (``kind="MP"``) or subscription (``"MS"``):
    ``@ros2_lv/<domain>/<session id>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node name>/<topic>/<DDS type>/<type hash>/<qos>``;
    ``topic_name`` fully qualified (``/omni/measured_cp``), ``qos`` from ``qos_string``."""
    if kind not in ("MP", "MS"):
        raise Ros2Error(f"an entity token's kind is 'MP' (publisher) or 'MS' (subscription), not {kind!r}")
    if not isinstance(topic_name, str) or not topic_name.startswith("/") \
            or _NAME_RE.fullmatch(topic_name[1:]) is None:
        raise Ros2Error(f"not a fully qualified ROS 2 topic name: {topic_name!r}")
    parse_qos(qos)   # refuses a malformed QoS string before it reaches the graph
    return "/".join((
        ADMIN_SPACE, str(_check_domain(domain)), _check_zid(session_id),
        _check_id(node_id, "node id"), _check_id(entity_id, "entity id"), kind,
        mangle(_check_enclave(enclave)), mangle(_check_ns(namespace)),
        mangle(_check_node_name(node_name)), mangle(topic_name),
        dds_type_name(ros_type), type_hash(ros_type), qos))


def parse_token(key: str) -> dict:
    """A liveliness token's documented fields, unmangled: ``domain``, ``session_id``,
    ``node_id``, ``entity_id``, ``kind``, ``enclave``, ``namespace``, ``node_name`` (a root
    namespace or default enclave comes back as ``"/"``) and, for a publisher/subscription/
    service, ``topic``, ``type`` (the DDS type name), ``ros_type`` (``pkg/msg/Type``, when
    the DDS name has that shape), ``hash`` and ``qos`` (the QoS string). Raises Ros2Error."""
    parts = str(key).split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE:
        raise Ros2Error(f"not an rmw_zenoh liveliness token ({ADMIN_SPACE}/<domain>/<zid>/<nid>/"
                        f"<id>/<kind>/<enclave>/<namespace>/<name>…): {key!r}")
    if any(p == "" for p in parts):
        raise Ros2Error(f"a liveliness token has no empty chunk: {key!r}")
    kind = parts[5]
    if kind not in _KINDS:
        raise Ros2Error(f"unknown entity kind {kind!r} in token {key!r}")
    want = 9 if kind == "NN" else 13
    if len(parts) != want:
        raise Ros2Error(f"a {kind} token has {want} chunks, this one {len(parts)}: {key!r}")
    for i, what in ((1, "domain"), (3, "node id"), (4, "entity id")):
        if not parts[i].isdigit():
            raise Ros2Error(f"the {what} of a token is an integer, got {parts[i]!r} in {key!r}")
    out: dict = {
        "domain": int(parts[1]), "session_id": parts[2], "node_id": int(parts[3]),
        "entity_id": int(parts[4]), "kind": kind, "enclave": demangle(parts[6]),
        "namespace": demangle(parts[7]), "node_name": demangle(parts[8]),
    }
    if kind != "NN":
        m = _DDS_RE.fullmatch(parts[10])
        if not re.fullmatch(r"RIHS01_[0-9a-f]{64}", parts[11]):
            raise Ros2Error(f"not a RIHS01 type hash: {parts[11]!r} in {key!r}")
        parse_qos(parts[12])
        out.update(topic=demangle(parts[9]), type=parts[10],
                   ros_type=f"{m.group(1)}/{m.group(2)}/{m.group(3)}" if m else None,
                   hash=parts[11], qos=parts[12])
    return out


# ---------------------------------------------------------------------------- sample attachment
#
# rmw_zenoh has changed this layout several times, which is why it lives in one place (the
# October 2024 snapshot at hand predates Zenoh 1.0: a key/value map with decimal strings;
# not what any Jazzy release with Zenoh 1.x reads). With Zenoh 1.x:
# - Jazzy 0.2.0-0.2.3 (and the facts file): the zenoh-ext serialization of the strings and
#   values one after another: "sequence_number", int64, "source_timestamp", int64,
#   "source_gid", 16 bytes (77 bytes) -- ``labeled=True`` here;
# - Jazzy 0.2.4 on (April 2025, rmw_zenoh #605, the backport of rolling's #601 "Change
#   serialization format in attachment_helpers.cpp"), Kilted and rolling: the same values
#   without the key strings: int64, int64, the gid as a std::array<uint8_t, 16>, which
#   zenoh-cpp writes as a sequence (LEB128 length 16 + the bytes) (33 bytes).
# The facts file says the first; the package (today's Jazzy rmw_zenoh) says the second, and
# a current Jazzy subscriber refuses the first (it reads the "sequence_number" string as
# two int64 and then finds no 16-byte sequence). The package wins: the default is the
# current layout; ``labeled=True`` writes the old one for a Jazzy node older than 0.2.4;
# ``decode_attachment`` reads both (they differ in size).

_ATT_POSITIONAL_LEN = 33      # 8 + 8 + 1 + 16
_ATT_LABELED_LEN = 77         # 1+15 "sequence_number", 8, 1+16 "source_timestamp", 8, 1+10 "source_gid", 1+16


_EXT: list = []     # zenoh.ext once loaded (decode_attachment's ZBytes and z_deserialize)


@functools.lru_cache(maxsize=1)
def _zext() -> Any:
    import zenoh
    import zenoh.ext
    _EXT[:] = [zenoh.ext]
    return zenoh, zenoh.ext


# The two layouts as precompiled structs: exactly the bytes zenoh-ext's z_serialize gives
# (an int64: 8 bytes LE; a string or a buffer: its LEB128 length, one byte here, then the
# bytes), tested byte-equal to z_serialize. The constant parts (the gid with its length, the
# key strings) are one "s" field each, so a publisher packs its attachment in one call.
_ATT_POSITIONAL = struct.Struct("<qq17s")          # seq, ts, b"\x10" + gid
_ATT_LABELED = struct.Struct("<16sq17sq28s")        # "sequence_number", seq, "source_timestamp", ts, "source_gid" gid
_KEY_SEQ = b"\x0fsequence_number"
_KEY_TS = b"\x10source_timestamp"
_KEY_GID = b"\x0asource_gid"


_ATT_TYPES: list = []     # ZBytes, the two tuple types, z_deserialize: looked up once


def _load_attachment_types() -> None:
    zenoh, ext = _zext()
    generic: Any = tuple
    _ATT_TYPES[:] = [zenoh.ZBytes, generic[ext.Int64, ext.Int64, bytes],
                     generic[str, ext.Int64, str, ext.Int64, str, bytes], ext.z_deserialize]


def _as_int(value: Any, what: str) -> int:
    if isinstance(value, bool):
        raise Ros2Error(f"{what} must be an int64, not {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        raise Ros2Error(f"{what} must be an int64, not {value!r}") from None


def encode_attachment(seq: int, source_timestamp_ns: int, gid: bytes, *, labeled: bool = False) -> bytes:
    """The attachment rmw_zenoh puts on every sample, in the zenoh-ext serialization:
    int64 ``seq``, int64 ``source_timestamp_ns`` (wall clock, ns), the publisher's 16-byte
    ``gid`` (length-prefixed), one after another: the layout of rmw_zenoh on Jazzy from 0.2.4
    (and Kilted, rolling). ``labeled=True``: each value preceded by its name
    (``"sequence_number"``, ``"source_timestamp"``, ``"source_gid"``), the layout of Jazzy
    0.2.0-0.2.3 that the facts file describes.

    A ROS 2 subscriber on rmw_zenoh reads ``seq`` as the publisher's (the ``gid``'s) message
    counter: a jump of k > 1 counts k - 1 lost messages (a MESSAGE_LOST event; ``ros2 topic
    echo`` prints "A message was lost"), so on a ROS topic it counts that topic's messages.

    THE one place this layout lives (rmw_zenoh has changed it before; ``attachment_encoder``
    packs the same structs). The binding's tuple serialization is its elements concatenated
    (no count): exactly "one after another"; it is written here with precompiled structs,
    no zenoh-ext per call, tested byte-equal to ``zenoh.ext.z_serialize``."""
    # exact integers (an Int64(2.5) would quietly be 2; numpy integers are fine), int64 range,
    # 16 bytes: cheap checks, this runs for every sample the server publishes
    if type(seq) is not int:
        seq = _as_int(seq, "sequence_number")
    if type(source_timestamp_ns) is not int:
        source_timestamp_ns = _as_int(source_timestamp_ns, "source_timestamp (ns)")
    if not _INT64_MIN <= seq <= _INT64_MAX:
        raise Ros2Error(f"sequence_number must be an int64, not {seq!r}")
    if not _INT64_MIN <= source_timestamp_ns <= _INT64_MAX:
        raise Ros2Error(f"source_timestamp must be an int64 (ns), not {source_timestamp_ns!r}")
    tail = b"\x10" + _check_gid(gid)
    if labeled:
        return _ATT_LABELED.pack(_KEY_SEQ, seq, _KEY_TS, source_timestamp_ns, _KEY_GID + tail)
    return _ATT_POSITIONAL.pack(seq, source_timestamp_ns, tail)


def _check_gid(gid: Any) -> bytes:
    if type(gid) is not bytes:
        if not isinstance(gid, (bytearray, memoryview)):
            raise Ros2Error(f"source_gid is 16 bytes, not {gid!r}")
        gid = bytes(gid)
    if len(gid) != 16:
        raise Ros2Error(f"source_gid is 16 bytes, not {gid!r}")
    return gid


def attachment_encoder(gid: bytes, *, labeled: bool = False) -> Callable[[int, int], bytes]:
    """``encode(seq, source_timestamp_ns) -> bytes``: ``encode_attachment`` for one publisher's
    ``gid`` (checked here, once), its constant parts packed in advance: one ``struct`` call per
    sample (no zenoh-ext). The values must be ints in the int64 range (a ``struct.error``
    otherwise); ``encode_attachment`` checks them and names the field."""
    tail = b"\x10" + _check_gid(gid)
    if labeled:
        pack_l, ks, kt, kg = _ATT_LABELED.pack, _KEY_SEQ, _KEY_TS, _KEY_GID + tail

        def encode_labeled(seq: int, source_timestamp_ns: int) -> bytes:
            return pack_l(ks, seq, kt, source_timestamp_ns, kg)
        return encode_labeled
    pack = _ATT_POSITIONAL.pack

    def encode(seq: int, source_timestamp_ns: int) -> bytes:
        return pack(seq, source_timestamp_ns, tail)
    return encode


def decode_attachment(data: Any) -> tuple[int, int, bytes]:
    """``(sequence_number, source_timestamp_ns, gid)`` from a sample attachment (``bytes`` or
    ``zenoh.ZBytes``) in either layout ``encode_attachment`` writes; Ros2Error otherwise."""
    if not _ATT_TYPES:
        _load_attachment_types()
    zbytes_type, positional, labeled_type, z_deserialize = _ATT_TYPES
    if type(data) is not zbytes_type:
        if data is None:
            raise Ros2Error("the sample has no attachment (rmw_zenoh puts sequence_number, "
                            "source_timestamp, source_gid on every sample)")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise Ros2Error(f"a sample attachment is bytes, not {type(data).__name__}")
        data = zbytes_type(bytes(data))
    # z_deserialize ignores trailing bytes: each layout has one size, checked first
    size = len(data)
    if size == _ATT_POSITIONAL_LEN:
        try:
            seq, ts, gid = z_deserialize(positional, data)
        except Exception as exc:   # noqa: BLE001 - ZDeserializeError and the like
            raise Ros2Error(f"malformed sample attachment ({exc}): expected the zenoh-ext "
                            f"serialization of int64 sequence_number, int64 source_timestamp, "
                            f"16-byte source_gid") from None
    elif size == _ATT_LABELED_LEN:
        try:
            k1, seq, k2, ts, k3, gid = z_deserialize(labeled_type, data)
        except Exception as exc:   # noqa: BLE001 - ZDeserializeError, bad UTF-8 ...
            raise Ros2Error(f"malformed sample attachment ({exc}): expected the zenoh-ext "
                            f"serialization of 'sequence_number', int64, 'source_timestamp', "
                            f"int64, 'source_gid', 16 bytes") from None
        if (k1, k2, k3) != ("sequence_number", "source_timestamp", "source_gid"):
            raise Ros2Error(f"sample attachment keys {(k1, k2, k3)!r}, expected "
                            f"('sequence_number', 'source_timestamp', 'source_gid')")
    else:
        raise Ros2Error(f"a sample attachment is {_ATT_POSITIONAL_LEN} bytes (int64 sequence_number, "
                        f"int64 source_timestamp, 16-byte source_gid) or {_ATT_LABELED_LEN} (the same "
                        f"with their names, rmw_zenoh Jazzy < 0.2.4); this one is {size}")
    if len(gid) != 16:
        raise Ros2Error(f"source_gid in the attachment is {len(gid)} bytes, expected 16")
    return int(seq), int(ts), gid
