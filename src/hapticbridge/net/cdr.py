"""The CRTK messages in CDR (little endian, encapsulation header ``00 01 00 00``).

Encoders are fast and fixed-layout: one precompiled ``struct.Struct`` per message
shape (frame_id ``BASE_FRAME``; the JointState of ``JOINT_NAMES`` with 3 values each;
other shapes compile once and are cached), byte-identical to rosbags'
``Typestore.serialize_cdr`` of the same message (tests/test_net_cdr.py checks).

Decoders read what any ROS 2 node sends (any frame_id, any array length within
bounds; big-endian CDR too, as rosbags writes it) and validate it: the header, the size (a truncated message, more than 3 bytes
of trailing padding), string lengths (``MAX_STRING``) and their NUL, array lengths
(``MAX_ARRAY``; JointState arrays as long as its names), finite numbers, nanosec
< 1e9. Anything else raises ``CdrError`` with what is wrong and where.

CDR alignment is relative to the byte after the 4-byte header: a 4-byte field on a
multiple of 4, a float64 on a multiple of 8 (an empty float64 array: its count only).
"""
from __future__ import annotations

import math
import struct
from typing import Any, Iterable, Sequence

from ..errors import HapticBridgeError
from .ros2 import BASE_FRAME, JOINT_NAMES

__all__ = [
    "CdrError", "HEADER", "MAX_STRING", "MAX_TEXT", "MAX_ARRAY", "stamp",
    "encode_pose_stamped", "decode_pose_stamped", "encode_twist_stamped", "decode_twist_stamped",
    "encode_wrench_stamped", "decode_wrench_stamped", "encode_joint_state", "decode_joint_state",
    "encode_joy", "decode_joy", "encode_string", "decode_string",
]

#: the CDR encapsulation header: representation CDR_LE, options 0
HEADER = b"\x00\x01\x00\x00"
#: longest frame_id / joint name a decoder accepts (bytes, without the NUL)
MAX_STRING = 256
#: longest std_msgs/String data a decoder accepts (bytes)
MAX_TEXT = 65536
#: longest array (names, positions, axes, buttons) a decoder accepts
MAX_ARRAY = 64

_NS = 1_000_000_000
_INT32_MIN, _INT32_MAX = -(1 << 31), (1 << 31) - 1
_FRAME = BASE_FRAME.encode()
_FLEN = len(_FRAME) + 1
_isfinite = math.isfinite


class CdrError(HapticBridgeError, ValueError):
    """A CDR message is malformed (truncated, misaligned, a bad length, NaN/inf…) or a
    value cannot be encoded."""


def stamp(ns: int) -> tuple[int, int]:
    """A time in ns -> ``builtin_interfaces/Time`` ``(sec, nanosec)`` (sec an int32)."""
    sec, nsec = divmod(int(ns), _NS)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise CdrError(f"time {ns} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return sec, nsec


# ---------------------------------------------------------------------------- layout compiler

def _compile(fields: Iterable[tuple[str, int]]) -> struct.Struct:
    """A struct for the payload after HEADER: ``fields`` is a sequence of (code, count)
    with code ``i``/``I``/``f`` (4-byte aligned), ``d`` (8-byte aligned) or ``s`` (count
    bytes, unaligned); padding inserted as CDR aligns. The header is the leading ``4s``."""
    fmt, off = ["<4s"], 0
    for code, count in fields:
        if count == 0:
            continue
        size = 1 if code == "s" else struct.calcsize("<" + code)
        align = size if code != "s" else 1
        pad = -off % align
        if pad:
            fmt.append(f"{pad}x")
            off += pad
        fmt.append(f"{count}{code}")
        off += size * count
    return struct.Struct("".join(fmt))


def _header_fields(frame_len: int) -> list[tuple[str, int]]:
    # stamp sec (int32), nanosec (uint32), frame_id: uint32 length incl. NUL, bytes + NUL
    return [("i", 1), ("I", 1), ("I", 1), ("s", frame_len + 1)]


def _string_seq_fields(names: Sequence[bytes]) -> list[tuple[str, int]]:
    out = [("I", 1)]
    for n in names:
        out += [("I", 1), ("s", len(n) + 1)]
    return out


_POSE = _compile(_header_fields(len(_FRAME)) + [("d", 7)])
_SIX = _compile(_header_fields(len(_FRAME)) + [("d", 6)])      # TwistStamped, WrenchStamped


def _js_struct(names: tuple[bytes, ...], npos: int, nvel: int, neff: int) -> struct.Struct:
    return _compile(_header_fields(len(_FRAME)) + _string_seq_fields(names)
                    + [("I", 1), ("d", npos), ("I", 1), ("d", nvel), ("I", 1), ("d", neff)])


_JN = tuple(n.encode() for n in JOINT_NAMES)
_JL = tuple(len(n) + 1 for n in _JN)
_JS3 = _js_struct(_JN, 3, 3, 3)
_JS_CACHE: dict = {}
_JOY_CACHE: dict = {}
_CACHE_MAX = 64


# ---------------------------------------------------------------------------- encoders

def encode_pose_stamped(stamp_ns: int, p3: Sequence[float], quat_xyzw4: Sequence[float]) -> bytes:
    """geometry_msgs/PoseStamped: position (m) ``p3``, orientation ``quat_xyzw4`` (x, y, z, w),
    frame BASE_FRAME, stamp ``stamp_ns`` (ns)."""
    sec, nsec = divmod(stamp_ns, _NS)
    try:
        return _POSE.pack(HEADER, sec, nsec, _FLEN, _FRAME, p3[0], p3[1], p3[2],
                          quat_xyzw4[0], quat_xyzw4[1], quat_xyzw4[2], quat_xyzw4[3])
    except (struct.error, TypeError, IndexError) as exc:
        raise CdrError(f"cannot encode PoseStamped: {exc}") from None


def _encode_six(kind: str, stamp_ns: int, a3: Sequence[float], b3: Sequence[float]) -> bytes:
    """A stamped pair of 3-vectors in BASE_FRAME (TwistStamped and WrenchStamped share the layout)."""
    sec, nsec = divmod(stamp_ns, _NS)
    try:
        return _SIX.pack(HEADER, sec, nsec, _FLEN, _FRAME, a3[0], a3[1], a3[2], b3[0], b3[1], b3[2])
    except (struct.error, TypeError, IndexError) as exc:
        raise CdrError(f"cannot encode {kind}: {exc}") from None


def encode_twist_stamped(stamp_ns: int, lin3: Sequence[float], ang3: Sequence[float]) -> bytes:
    """geometry_msgs/TwistStamped: linear (m/s) and angular (rad/s) velocity, frame BASE_FRAME."""
    return _encode_six("TwistStamped", stamp_ns, lin3, ang3)


def encode_wrench_stamped(stamp_ns: int, force3: Sequence[float], torque3: Sequence[float]) -> bytes:
    """geometry_msgs/WrenchStamped: force (N) and torque (N*m), frame BASE_FRAME."""
    return _encode_six("WrenchStamped", stamp_ns, force3, torque3)


def encode_joint_state(stamp_ns: int, names: Sequence[str], position: Sequence[float],
                       velocity: Sequence[float], effort: Sequence[float]) -> bytes:
    """sensor_msgs/JointState: joint ``names``, ``position`` (rad), ``velocity`` (rad/s),
    ``effort`` (N*m), frame BASE_FRAME. The bridge's shape (JOINT_NAMES, 3 values each) is
    precompiled; any other shape compiles once and is cached."""
    sec, nsec = divmod(stamp_ns, _NS)
    try:
        if (names is JOINT_NAMES or tuple(names) == JOINT_NAMES) \
                and len(position) == 3 and len(velocity) == 3 and len(effort) == 3:
            return _JS3.pack(HEADER, sec, nsec, _FLEN, _FRAME,
                             3, _JL[0], _JN[0], _JL[1], _JN[1], _JL[2], _JN[2],
                             3, position[0], position[1], position[2],
                             3, velocity[0], velocity[1], velocity[2],
                             3, effort[0], effort[1], effort[2])
        bnames = tuple(n.encode() for n in names)
        for field, arr in (("position", position), ("velocity", velocity), ("effort", effort)):
            if len(arr) and len(arr) != len(bnames):
                raise CdrError(f"cannot encode JointState: {field} has {len(arr)} values for "
                               f"{len(bnames)} names (empty or one per name)")
        key = (bnames, len(position), len(velocity), len(effort))
        s = _JS_CACHE.get(key)
        if s is None:
            if len(_JS_CACHE) >= _CACHE_MAX:
                _JS_CACHE.clear()
            s = _JS_CACHE[key] = _js_struct(*key)
        args: list[Any] = [HEADER, sec, nsec, _FLEN, _FRAME, len(bnames)]
        for n in bnames:
            args += (len(n) + 1, n)
        for arr in (position, velocity, effort):
            args.append(len(arr))
            args.extend(arr)
        return s.pack(*args)
    except (struct.error, TypeError, IndexError, AttributeError) as exc:
        raise CdrError(f"cannot encode JointState: {exc}") from None


def encode_joy(stamp_ns: int, axes: Sequence[float], buttons: Sequence[int]) -> bytes:
    """sensor_msgs/Joy: ``axes`` (float32) and ``buttons`` (int32, 0/1), frame BASE_FRAME."""
    sec, nsec = divmod(stamp_ns, _NS)
    try:
        key = (len(axes), len(buttons))
        s = _JOY_CACHE.get(key)
        if s is None:
            if len(_JOY_CACHE) >= _CACHE_MAX:
                _JOY_CACHE.clear()
            s = _JOY_CACHE[key] = _compile(_header_fields(len(_FRAME)) + [
                ("I", 1), ("f", key[0]), ("I", 1), ("i", key[1])])
        return s.pack(HEADER, sec, nsec, _FLEN, _FRAME, key[0], *axes, key[1], *buttons)
    except (struct.error, TypeError) as exc:
        raise CdrError(f"cannot encode Joy: {exc}") from None


def encode_string(text: str) -> bytes:
    """std_msgs/String ``data`` (UTF-8)."""
    try:
        b = text.encode()
    except (AttributeError, UnicodeError) as exc:
        raise CdrError(f"cannot encode String: {exc}") from None
    return HEADER + struct.pack("<I", len(b) + 1) + b + b"\0"


# ---------------------------------------------------------------------------- decoders

# (little, big endian): the representation identifier's second byte is 1 for CDR_LE, 0 for CDR_BE
_U32 = (struct.Struct(">I"), struct.Struct("<I"))
_STAMP = (struct.Struct(">iI"), struct.Struct("<iI"))
_ENDIAN = (">", "<")
_ARRAYS: dict = {}     # (little endian, n, code) -> struct.Struct (n <= MAX_ARRAY: bounded)


def _payload(data: Any, what: str) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        to_bytes = getattr(data, "to_bytes", None)      # zenoh.ZBytes
        if to_bytes is None or isinstance(data, int):
            raise CdrError(f"{what}: expected bytes, got {type(data).__name__}")
        data = to_bytes()
    data = bytes(data)
    if len(data) < 4:
        raise CdrError(f"{what}: {len(data)} bytes, shorter than the 4-byte CDR header")
    if data[0] != 0 or data[1] not in (0, 1):
        raise CdrError(f"{what}: not a CDR encapsulation header ({data[:4].hex(' ')}; "
                       f"expected 00 01 00 00, or 00 00 00 00 for big endian)")
    return data


class _Reader:
    """Reads a CDR payload; offsets are absolute, alignment relative to byte 4."""

    __slots__ = ("data", "pos", "what", "le")

    def __init__(self, data: bytes, what: str) -> None:
        self.data, self.pos, self.what = data, 4, what
        self.le = data[1]          # 1: little endian (what ROS 2 sends), 0: big endian

    def _need(self, n: int, field: str) -> None:
        if self.pos + n > len(self.data):
            raise CdrError(f"{self.what}: truncated: {field} needs {n} bytes at offset "
                           f"{self.pos}, the message has {len(self.data)}")

    def align(self, n: int) -> None:
        self.pos += -(self.pos - 4) % n

    def u32(self, field: str) -> int:
        self.align(4)
        self._need(4, field)
        (v,) = _U32[self.le].unpack_from(self.data, self.pos)
        self.pos += 4
        return int(v)

    def stamp(self) -> int:
        self._need(8, "header.stamp")
        sec, nsec = _STAMP[self.le].unpack_from(self.data, self.pos)
        self.pos += 8
        if nsec >= _NS:
            raise CdrError(f"{self.what}: header.stamp.nanosec {nsec} is not below 1e9")
        return int(sec) * _NS + int(nsec)

    def string(self, field: str, limit: int = MAX_STRING) -> str:
        n = self.u32(field + " length")
        if n == 0:          # some writers send an empty string as length 0
            return ""
        if n - 1 > limit:
            raise CdrError(f"{self.what}: {field} is {n - 1} bytes, longer than the {limit} allowed")
        self._need(n, field)
        raw = self.data[self.pos:self.pos + n]
        self.pos += n
        if raw[-1] != 0:
            raise CdrError(f"{self.what}: {field} is not NUL-terminated")
        try:
            return raw[:-1].decode()
        except UnicodeDecodeError as exc:
            raise CdrError(f"{self.what}: {field} is not UTF-8 ({exc.reason})") from None

    def count(self, field: str) -> int:
        n = self.u32(field + " length")
        if n > MAX_ARRAY:
            raise CdrError(f"{self.what}: {field} has {n} elements, more than the {MAX_ARRAY} allowed")
        return n

    def array(self, code: str, n: int, field: str) -> tuple:
        if n == 0:
            return ()
        size = 8 if code == "d" else 4
        self.align(size)
        self._need(n * size, field)
        key = (self.le, n, code)
        st = _ARRAYS.get(key)
        if st is None:
            st = _ARRAYS[key] = struct.Struct(f"{_ENDIAN[self.le]}{n}{code}")
        vals = st.unpack_from(self.data, self.pos)
        self.pos += n * size
        if code != "i" and not all(map(_isfinite, vals)):
            raise CdrError(f"{self.what}: {field} has a NaN or infinite value: {list(vals)}")
        return tuple(vals)

    def end(self) -> None:
        extra = len(self.data) - self.pos
        if extra > 3:
            raise CdrError(f"{self.what}: {extra} bytes after the message's end "
                           f"(at most 3 of padding allowed)")


def _header(r: _Reader) -> tuple[int, str]:
    t = r.stamp()
    return t, r.string("header.frame_id")


def decode_pose_stamped(data: Any) -> tuple[int, str, tuple, tuple]:
    """geometry_msgs/PoseStamped -> ``(stamp_ns, frame_id, position (3), quat xyzw (4))``."""
    r = _Reader(_payload(data, "PoseStamped"), "PoseStamped")
    t, frame = _header(r)
    v = r.array("d", 7, "pose")
    r.end()
    return t, frame, v[:3], v[3:]


def _decode_six(data: Any, what: str, a: str, b: str) -> tuple[int, str, tuple, tuple]:
    r = _Reader(_payload(data, what), what)
    t, frame = _header(r)
    v = r.array("d", 6, f"{a}/{b}")
    r.end()
    return t, frame, v[:3], v[3:]


def decode_twist_stamped(data: Any) -> tuple[int, str, tuple, tuple]:
    """geometry_msgs/TwistStamped -> ``(stamp_ns, frame_id, linear (3), angular (3))``."""
    return _decode_six(data, "TwistStamped", "linear", "angular")


def decode_wrench_stamped(data: Any) -> tuple[int, str, tuple, tuple]:
    """geometry_msgs/WrenchStamped -> ``(stamp_ns, frame_id, force (3), torque (3))``."""
    return _decode_six(data, "WrenchStamped", "force", "torque")


def decode_joint_state(data: Any) -> tuple[int, str, tuple, tuple, tuple, tuple]:
    """sensor_msgs/JointState -> ``(stamp_ns, frame_id, names, position, velocity, effort)``;
    a non-empty position/velocity/effort must have one value per name (when names are given)."""
    r = _Reader(_payload(data, "JointState"), "JointState")
    t, frame = _header(r)
    n = r.count("name")
    names = tuple(r.string(f"name[{i}]") for i in range(n))
    arrays = []
    for field in ("position", "velocity", "effort"):
        k = r.count(field)
        if k and names and k != len(names):
            raise CdrError(f"JointState: {field} has {k} values for {len(names)} names")
        arrays.append(r.array("d", k, field))
    r.end()
    return t, frame, names, arrays[0], arrays[1], arrays[2]


def decode_joy(data: Any) -> tuple[int, str, tuple, tuple]:
    """sensor_msgs/Joy -> ``(stamp_ns, frame_id, axes (float32s), buttons (int32s))``."""
    r = _Reader(_payload(data, "Joy"), "Joy")
    t, frame = _header(r)
    axes = r.array("f", r.count("axes"), "axes")
    buttons = r.array("i", r.count("buttons"), "buttons")
    r.end()
    return t, frame, axes, buttons


def decode_string(data: Any) -> str:
    """std_msgs/String -> its ``data`` (UTF-8, at most MAX_TEXT bytes)."""
    r = _Reader(_payload(data, "String"), "String")
    s = r.string("data", MAX_TEXT)
    r.end()
    return s
