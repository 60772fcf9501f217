"""Protobuf encoders for the three Foxglove schemas a recording writes
(foxglove.PoseInFrame, foxglove.FrameTransform, foxglove.JointStates), by
plain struct packing: several times faster than building the foxglove-sdk
message objects, byte-compatible with the schemas the sdk ships (the tests
decode them with protobuf against those schemas). Field numbers are those
of the foxglove schemas: Vector3 x,y,z = 1..3; Quaternion x,y,z,w = 1..4;
Pose position 1, orientation 2; PoseInFrame timestamp 1, frame_id 2, pose 3;
FrameTransform timestamp 1, parent 2, child 3, translation 4, rotation 5;
JointStates timestamp 1, joints 2; JointState name 1, position 2,
velocity 3, effort 5; Timestamp seconds 1, nanos 2.
"""
from __future__ import annotations

import struct
from typing import Sequence, Tuple

__all__ = ["timestamp", "pose_in_frame", "frame_transform", "joint_states", "JOINT_NAMES"]

JOINT_NAMES = ("waist", "shoulder", "elbow", "yaw", "pitch", "roll")


def _varint(v: int) -> bytes:
    out = bytearray()
    while v > 0x7F:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def _ld(tag: int, payload: bytes) -> bytes:
    return bytes((tag,)) + _varint(len(payload)) + payload


_sec_cache: Tuple[int, bytes] = (-1, b"")   # (second, its encoded field): one a second


def timestamp(log_time_ns: int) -> bytes:
    """The encoded ``timestamp = 1`` field (google.protobuf.Timestamp) of a log time (ns)."""
    global _sec_cache
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    cached = _sec_cache
    if sec != cached[0]:
        cached = _sec_cache = (sec, b"\x08" + _varint(sec))
    body = cached[1] + b"\x10" + _varint(nsec)
    return b"\x0a" + bytes((len(body),)) + body


# position + orientation, with the separator between them as an argument
_BODY = struct.Struct("<BdBdBd2sBdBdBdBd")
_POSE_HEAD = b"\x12\x04base" + b"\x1a" + bytes((2 + 27 + 2 + 36,)) + b"\x0a\x1b"
_POSE_SEP = b"\x12\x24"
_TF_HEAD = b"\x12\x04base\x1a\x06stylus\x22\x1b"
_TF_SEP = b"\x2a\x24"


def pose_in_frame(ts: bytes, p: Sequence[float], o: Sequence[float]) -> bytes:
    """foxglove.PoseInFrame in frame "base": ``ts`` from ``timestamp``; p (m), o (x, y, z, w)."""
    return ts + _POSE_HEAD + _BODY.pack(0x09, p[0], 0x11, p[1], 0x19, p[2], _POSE_SEP,
                                        0x09, o[0], 0x11, o[1], 0x19, o[2], 0x21, o[3])


def frame_transform(ts: bytes, p: Sequence[float], o: Sequence[float]) -> bytes:
    """foxglove.FrameTransform base → stylus: translation p (m), rotation o (x, y, z, w)."""
    return ts + _TF_HEAD + _BODY.pack(0x09, p[0], 0x11, p[1], 0x19, p[2], _TF_SEP,
                                      0x09, o[0], 0x11, o[1], 0x19, o[2], 0x21, o[3])


def _joint_head(name: str, nvalues: int) -> bytes:
    body_len = 2 + len(name) + 9 * nvalues
    return b"\x12" + _varint(body_len) + b"\x0a" + bytes((len(name),)) + name.encode()


_J_FMT = "<" + "".join(f"{len(_joint_head(n, 3))}sBdBdBd" for n in JOINT_NAMES[:3]) + \
    "".join(f"{len(_joint_head(n, 1))}sBd" for n in JOINT_NAMES[3:])
_JOINTS = struct.Struct(_J_FMT)
_HEADS = [_joint_head(n, 3) for n in JOINT_NAMES[:3]] + [_joint_head(n, 1) for n in JOINT_NAMES[3:]]


def joint_states(ts: bytes, q: Sequence[float], qd: Sequence[float], tau: Sequence[float],
                 gimbal: Sequence[float]) -> bytes:
    """foxglove.JointStates: waist, shoulder, elbow with position (rad), velocity
    (rad/s), effort (N·m); yaw, pitch, roll with position (rad)."""
    h = _HEADS
    return ts + _JOINTS.pack(h[0], 0x11, q[0], 0x19, qd[0], 0x29, tau[0],
                             h[1], 0x11, q[1], 0x19, qd[1], 0x29, tau[1],
                             h[2], 0x11, q[2], 0x19, qd[2], 0x29, tau[2],
                             h[3], 0x11, gimbal[0], h[4], 0x11, gimbal[1], h[5], 0x11, gimbal[2])
