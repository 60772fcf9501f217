"""The CAN mapping of the firmware protocol: classic 8-byte frames, 11-bit IDs.

Arbitration ID = base + node (0..15) (PROTOCOL.md, section 6; the database is
firmware_protocol/omni.dbc). STATE travels as three frames (A, B, C), HELLO
as two, the rest as one; CAN carries seq mod 256 and t_us mod 2**24. Both the
host transport (transports/can.py) and the emulator's link (sim/links.py)
use this one mapping; neither packs a frame of its own.
"""
from __future__ import annotations

import struct
from typing import Optional

from ..errors import CommandError
from .messages import (BODY, CONFIG, FAULT, HEARTBEAT, Command, Config, Fault, GetInfo,
                       Heartbeat, Hello, Message, State, validate)

__all__ = ["CAN_BASE", "CAN_NODE_MASK", "CAN_LENGTH", "CAN_FROM_HOST", "CAN_FROM_DEVICE",
           "CAN_COMMAND", "can_encode", "can_encode_command", "CanDecoder"]

CAN_NODE_MASK = 0x0F
#: frame name → base arbitration ID; the device's node ID (0..15) is added
CAN_BASE = {
    "FAULT": 0x080,
    "COMMAND": 0x100,
    "STATE_A": 0x180,
    "STATE_B": 0x190,
    "STATE_C": 0x1A0,
    "CONFIG": 0x200,
    "CONFIG_ACK": 0x210,
    "HELLO_A": 0x580,
    "HELLO_B": 0x590,
    "GET_INFO": 0x600,
    "HEARTBEAT": 0x700,
    "HEARTBEAT_HOST": 0x710,
}
#: frame name → its data length (DLC); a frame of another length is refused
CAN_LENGTH = {"FAULT": 6, "COMMAND": 8, "STATE_A": 8, "STATE_B": 8, "STATE_C": 7, "CONFIG": 7,
              "CONFIG_ACK": 7, "HELLO_A": 8, "HELLO_B": 4, "GET_INFO": 0, "HEARTBEAT": 5,
              "HEARTBEAT_HOST": 5}
#: the frames a host sends (the rest a device sends): who may send what on a shared bus
CAN_FROM_HOST = frozenset({"COMMAND", "CONFIG", "HEARTBEAT_HOST", "GET_INFO"})
CAN_FROM_DEVICE = frozenset(CAN_BASE) - CAN_FROM_HOST
_CAN_NAME = {v: k for k, v in CAN_BASE.items()}
#: the CAN COMMAND frame layout (seq mod 256, ctl, motor1..3), for fast packing
CAN_COMMAND = _S_CMD = struct.Struct("<BBhhh")
_S_HELLO_A = struct.Struct("<BBBBI")
_S_HELLO_B = struct.Struct("<I")
_S_GIMBALS = struct.Struct("<HH")
_S_U16 = struct.Struct("<H")
_S_FAULT = BODY[FAULT]
_S_CONFIG = BODY[CONFIG]
_S_HEARTBEAT = BODY[HEARTBEAT]


def _i24(v: int) -> bytes:
    if not -0x800000 <= v <= 0x7FFFFF:
        raise CommandError(f"encoder count {v} does not fit the CAN mapping's int24")
    return (v & 0xFFFFFF).to_bytes(3, "little")


def _s24(b: bytes, i: int) -> int:
    v = b[i] | (b[i + 1] << 8) | (b[i + 2] << 16)
    return v - 0x1000000 if v & 0x800000 else v


def can_encode(msg: Message, node: int = 1, *,
               to_device: Optional[bool] = None) -> list[tuple[int, bytes]]:
    """The CAN frames ``[(arbitration_id, data bytes), …]`` carrying ``msg`` for ``node``.

    STATE takes three frames (A, B, C, in that order, each with the low byte of
    seq), HELLO two; the rest one. CONFIG and HEARTBEAT travel both ways and
    use different IDs: ``to_device`` picks (default: CONFIG to the device,
    HEARTBEAT from it). Wrapping fields: CAN carries seq mod 256 and t_us mod 2**24.
    """
    if not 0 <= node <= CAN_NODE_MASK:
        raise CommandError(f"CAN node ID must be 0..15, got {node!r}")
    validate(msg)
    if type(msg) is State:
        s = msg.seq & 0xFF
        a = bytes((s,)) + _i24(msg.enc1) + _i24(msg.enc2) + bytes((msg.buttons,))
        b = bytes((s,)) + _i24(msg.enc3) + _S_GIMBALS.pack(msg.gimbal1, msg.gimbal2)
        c = bytes((s,)) + _S_U16.pack(msg.gimbal3) + \
            (msg.t_us & 0xFFFFFF).to_bytes(3, "little") + bytes((msg.status,))
        return [(CAN_BASE["STATE_A"] + node, a), (CAN_BASE["STATE_B"] + node, b),
                (CAN_BASE["STATE_C"] + node, c)]
    if type(msg) is Command:
        data = _S_CMD.pack(msg.seq & 0xFF, (0x80 if msg.enable else 0) | msg.scale,
                           msg.motor1, msg.motor2, msg.motor3)
        return [(CAN_BASE["COMMAND"] + node, data)]
    if type(msg) is Hello:
        return [(CAN_BASE["HELLO_A"] + node, _S_HELLO_A.pack(msg.major, msg.minor, msg.model,
                                                            msg.capabilities, msg.counts_per_rev)),
                (CAN_BASE["HELLO_B"] + node, _S_HELLO_B.pack(msg.serial))]
    if type(msg) is Fault:
        return [(CAN_BASE["FAULT"] + node, _S_FAULT.pack(*msg))]
    if type(msg) is Config:
        name = "CONFIG" if to_device is None or to_device else "CONFIG_ACK"
        return [(CAN_BASE[name] + node, _S_CONFIG.pack(*msg))]
    if type(msg) is Heartbeat:
        name = "HEARTBEAT_HOST" if to_device else "HEARTBEAT"
        return [(CAN_BASE[name] + node, _S_HEARTBEAT.pack(*msg))]
    if type(msg) is GetInfo:
        return [(CAN_BASE["GET_INFO"] + node, b"")]
    raise CommandError(f"not a protocol message: {msg!r}")  # pragma: no cover


def can_encode_command(seq: int, m1: int, m2: int, m3: int, scale: int, enable: bool) -> bytes:
    """Fast path of ``can_encode(Command(...))``'s data for the servo tick; ints already in range."""
    return _S_CMD.pack(seq & 0xFF, (0x80 if enable else 0) | scale, m1, m2, m3)


class CanDecoder:
    """Turns CAN frames of one node into messages; reassembles STATE and HELLO.

    ``feed(arbitration_id, data)`` returns a message or None (frame of another
    node, a part of a multi-frame message, or corrupt: counted and dropped).
    ``seq`` of a reassembled STATE is the 8-bit wire value, ``t_us`` 24-bit:
    unwrap them with :func:`~hapticbridge.protocol.unwrap`. A STATE whose parts
    disagree on seq or arrive out of order is dropped (``incomplete``).
    """

    __slots__ = ("node", "frames", "errors", "length_errors", "unknown_ids", "value_errors",
                 "incomplete", "other_nodes", "last", "_a", "_b", "_hello_a")

    def __init__(self, node: int = 1) -> None:
        if not 0 <= node <= CAN_NODE_MASK:
            raise CommandError(f"CAN node ID must be 0..15, got {node!r}")
        self.node = node
        self.frames = self.errors = self.length_errors = self.unknown_ids = 0
        self.value_errors = self.incomplete = self.other_nodes = 0
        self._a: Optional[bytes] = None
        self._b: Optional[bytes] = None
        self._hello_a: Optional[tuple[int, int, int, int, int]] = None
        #: the CAN frame name of the last frame of this node ("CONFIG" vs "CONFIG_ACK", …)
        self.last = ""

    def counters(self) -> dict[str, int]:
        """Frames decoded and refused, by kind; frames of other nodes."""
        return {k: getattr(self, k) for k in ("frames", "errors", "length_errors", "unknown_ids",
                                              "value_errors", "incomplete", "other_nodes")}

    def _bad(self, kind: str) -> None:
        self.errors += 1
        setattr(self, kind, getattr(self, kind) + 1)

    def feed(self, arbitration_id: int, data: bytes) -> Optional[Message]:
        """The message this frame completes, or None (see the class docstring)."""
        if arbitration_id & CAN_NODE_MASK != self.node:
            self.other_nodes += 1
            return None
        name = _CAN_NAME.get(arbitration_id & ~CAN_NODE_MASK)
        if name is None:
            self._bad("unknown_ids")
            return None
        if len(data) != CAN_LENGTH[name]:
            self._bad("length_errors")
            return None
        self.last = name
        if name == "STATE_A":
            if self._a is not None:
                self._bad("incomplete")
            self._a, self._b = bytes(data), None
            return None
        if name == "STATE_B":
            if self._a is None or self._a[0] != data[0]:
                self._a = None
                self._bad("incomplete")
                return None
            self._b = bytes(data)
            return None
        if name == "STATE_C":
            a, b = self._a, self._b
            self._a = self._b = None
            if a is None or b is None or b[0] != data[0]:
                self._bad("incomplete")
                return None
            g1, g2 = _S_GIMBALS.unpack_from(b, 4)
            g3 = data[1] | (data[2] << 8)
            t = data[3] | (data[4] << 8) | (data[5] << 16)
            self.frames += 1
            return State(data[0], t, _s24(a, 1), _s24(a, 4), _s24(b, 1), g1, g2, g3, a[7], data[6])
        if name == "COMMAND":
            seq, ctl, m1, m2, m3 = _S_CMD.unpack(data)
            if not ctl & 0x7F:
                self._bad("value_errors")
                return None
            self.frames += 1
            return Command(seq, m1, m2, m3, ctl & 0x7F, bool(ctl & 0x80))
        if name == "HELLO_A":
            self._hello_a = _S_HELLO_A.unpack(data)
            return None
        if name == "HELLO_B":
            h, self._hello_a = self._hello_a, None
            if h is None:
                self._bad("incomplete")
                return None
            self.frames += 1
            return Hello(*h, _S_HELLO_B.unpack(data)[0])
        if name in ("CONFIG", "CONFIG_ACK"):
            cfg = Config._make(_S_CONFIG.unpack(data))
            if cfg.rate_hz == 0:
                self._bad("value_errors")
                return None
            self.frames += 1
            return cfg
        self.frames += 1
        if name in ("HEARTBEAT", "HEARTBEAT_HOST"):
            return Heartbeat._make(_S_HEARTBEAT.unpack(data))
        if name == "FAULT":
            return Fault._make(_S_FAULT.unpack(data))
        return GetInfo()
