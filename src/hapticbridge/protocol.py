"""The hapticbridge firmware protocol, host side: pure encode/decode, no I/O.

The spec is firmware_protocol/PROTOCOL.md; this module, the golden vectors
and the C codec implement it byte for byte. Serial framing: payload =
``msg_id (u8) ‖ body`` (little-endian), then CRC-16/CCITT-FALSE of the
payload (``binascii.crc_hqx(payload, 0xFFFF)``, appended little-endian),
COBS-encoded and terminated by one 0x00 byte. The CAN mapping packs the same
messages into classic 8-byte frames with arbitration ID = base + node.

Units are the wire's: encoder and gimbal counts, motor command counts
(``scale`` µN·m of joint torque per count), time in µs. Calibration turns
them into SI; nothing here knows about radians.
"""
from __future__ import annotations

import binascii
import struct
from collections import namedtuple
from typing import Iterable, Optional, Union

from cobs import cobs as _cobs

from .errors import CommandError, HapticBridgeError, TransportError

__all__ = [
    "PROTOCOL_MAJOR", "PROTOCOL_MINOR", "PROTOCOL_VERSION",
    "HELLO", "STATE", "COMMAND", "HEARTBEAT", "FAULT", "CONFIG", "GET_INFO",
    "Hello", "State", "Command", "Heartbeat", "Fault", "Config", "GetInfo", "Message",
    "MODEL_UNKNOWN", "MODEL_OMNI", "MODEL_TOUCH", "MODEL_NAMES",
    "CAP_GIMBAL", "CAP_BUTTONS", "CAP_INKWELL", "CAP_FAULT_INJECTION",
    "STATUS_MOTORS_ON", "STATUS_WATCHDOG", "STATUS_FAULT", "STATUS_BOOT", "STATUS_OVERRUN",
    "FAULT_WATCHDOG", "FAULT_OVERCURRENT", "FAULT_OVERTEMP", "FAULT_ENCODER",
    "FAULT_BAD_CONFIG", "FAULT_BAD_COMMAND", "FAULT_REBOOT", "FAULT_NAMES",
    "fault_text", "CONFIG_CLEAR_FAULT", "DEFAULT_RATE_HZ", "DEFAULT_WATCHDOG_US",
    "DEFAULT_TORQUE_SCALE",
    "MAX_FRAME", "crc16", "encode_payload", "decode_payload", "encode_frame", "decode_frame",
    "encode", "encode_state", "encode_command", "FrameError", "ProtocolVersionError",
    "check_version", "FrameDecoder",
    "CAN_BASE", "CAN_NODE_MASK", "CAN_COMMAND", "can_encode", "CanDecoder", "unwrap",
]

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0
PROTOCOL_VERSION = f"{PROTOCOL_MAJOR}.{PROTOCOL_MINOR}"

# -- message IDs --------------------------------------------------------------
HELLO = 0x01      # device → host: identity, sent at boot and on GET_INFO
STATE = 0x02      # device → host: one sample, streamed at the configured rate
COMMAND = 0x03    # host → device: motor command, feeds the watchdog
HEARTBEAT = 0x04  # both ways: the device echoes the host's counter
FAULT = 0x05      # device → host: a fault happened (code, detail)
CONFIG = 0x06     # host → device: rate, watchdog; the device echoes what it applied
GET_INFO = 0x07   # host → device: please send HELLO (empty body)

Hello = namedtuple("Hello", "major minor model capabilities counts_per_rev serial")
State = namedtuple("State", "seq t_us enc1 enc2 enc3 gimbal1 gimbal2 gimbal3 buttons status")
Command = namedtuple("Command", "seq motor1 motor2 motor3 scale enable")
Heartbeat = namedtuple("Heartbeat", "counter status")
Fault = namedtuple("Fault", "code detail")
Config = namedtuple("Config", "rate_hz watchdog_us flags")
GetInfo = namedtuple("GetInfo", "")
Message = Union[Hello, State, Command, Heartbeat, Fault, Config, GetInfo]

MODEL_UNKNOWN, MODEL_OMNI, MODEL_TOUCH = 0, 1, 2
MODEL_NAMES = {MODEL_UNKNOWN: "unknown", MODEL_OMNI: "OMNI", MODEL_TOUCH: "TOUCH"}

# capability bits (Hello.capabilities)
CAP_GIMBAL = 1 << 0
CAP_BUTTONS = 1 << 1
CAP_INKWELL = 1 << 2
CAP_FAULT_INJECTION = 1 << 7   # an emulator, not real hardware

# status bits (State.status, Heartbeat.status)
STATUS_MOTORS_ON = 1 << 0   # motors enabled and driven by the last command
STATUS_WATCHDOG = 1 << 1    # watchdog tripped: motors off until re-armed
STATUS_FAULT = 1 << 2       # another fault latched (see the FAULT message)
STATUS_BOOT = 1 << 3        # set from boot until the first CONFIG
STATUS_OVERRUN = 1 << 4     # the device missed a stream deadline since the last frame

# fault codes (Fault.code); detail meaning in PROTOCOL.md
FAULT_WATCHDOG = 1       # detail: µs since the last valid command
FAULT_OVERCURRENT = 2    # detail: motor index
FAULT_OVERTEMP = 3       # detail: motor index
FAULT_ENCODER = 4        # detail: joint index
FAULT_BAD_CONFIG = 5     # detail: the refused value
FAULT_BAD_COMMAND = 6    # detail: the refused scale
FAULT_REBOOT = 7         # detail: reset cause (device specific)
FAULT_NAMES = {FAULT_WATCHDOG: "watchdog", FAULT_OVERCURRENT: "overcurrent",
               FAULT_OVERTEMP: "overtemperature", FAULT_ENCODER: "encoder",
               FAULT_BAD_CONFIG: "bad configuration", FAULT_BAD_COMMAND: "bad command",
               FAULT_REBOOT: "reboot"}


def fault_text(code: int, detail: int) -> str:
    """What a FAULT(code, detail) means, in words ("overcurrent on motor 2")."""
    if code == FAULT_WATCHDOG:
        return f"watchdog ({detail} µs without a command)"
    if code in (FAULT_OVERCURRENT, FAULT_OVERTEMP):
        return f"{FAULT_NAMES[code]} on motor {detail}"
    if code == FAULT_ENCODER:
        return f"encoder fault on joint {detail}"
    if code == FAULT_BAD_CONFIG:
        return f"bad configuration (refused value {detail})"
    if code == FAULT_BAD_COMMAND:
        return f"bad command (refused torque scale {detail})"
    if code == FAULT_REBOOT:
        return f"reboot (reset cause {detail})"
    if code >= 0x100:
        return f"vendor fault 0x{code:04x} (detail {detail})"
    return f"unknown fault code {code} (detail {detail})"


CONFIG_CLEAR_FAULT = 1 << 0   # Config.flags: clear latched faults and re-arm the watchdog

DEFAULT_RATE_HZ = 1000
DEFAULT_WATCHDOG_US = 10_000
DEFAULT_TORQUE_SCALE = 20     # µN·m per count: ±32767 counts = ±0.655 N·m

#: longest encoded frame (COBS of the largest payload + CRC, plus delimiter) is 33 bytes;
#: anything longer between delimiters is garbage.
MAX_FRAME = 64
#: the longest valid frame without its delimiter: 1 + 28 + 2 bytes, +1 COBS code (C: HB_MAX_FRAME)
_MAX_ENCODED = 33

_STRUCTS = {
    HELLO: struct.Struct("<BBBBII"),
    STATE: struct.Struct("<IIiiiHHHBB"),
    COMMAND: struct.Struct("<IhhhB"),
    HEARTBEAT: struct.Struct("<IB"),
    FAULT: struct.Struct("<HI"),
    CONFIG: struct.Struct("<HIB"),
    GET_INFO: struct.Struct("<"),
}
_TYPES = {HELLO: Hello, STATE: State, COMMAND: Command, HEARTBEAT: Heartbeat,
          FAULT: Fault, CONFIG: Config, GET_INFO: GetInfo}
_IDS = {cls: mid for mid, cls in _TYPES.items()}
_NAMES = {HELLO: "HELLO", STATE: "STATE", COMMAND: "COMMAND", HEARTBEAT: "HEARTBEAT",
          FAULT: "FAULT", CONFIG: "CONFIG", GET_INFO: "GET_INFO"}
_BODY_LEN = {mid: s.size for mid, s in _STRUCTS.items()}

_crc = binascii.crc_hqx
_cobs_encode = _cobs.encode
_cobs_decode = _cobs.decode
_CobsError = _cobs.DecodeError


class FrameError(HapticBridgeError, ValueError):
    """A frame is corrupt: bad COBS, CRC, length, unknown ID or value. ``kind`` says which."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class ProtocolVersionError(TransportError):
    """The device speaks an incompatible protocol major version."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout)."""
    return _crc(data, 0xFFFF)


def check_version(hello: Hello) -> None:
    """Refuse a device whose protocol major differs from ours (clear error)."""
    if hello.major != PROTOCOL_MAJOR:
        raise ProtocolVersionError(
            f"the device speaks firmware protocol {hello.major}.{hello.minor}, this hapticbridge "
            f"speaks {PROTOCOL_VERSION}: major versions differ, refusing to drive the motors "
            f"(update the firmware or hapticbridge so that the majors match)")


# -- field validation (encode side) --------------------------------------------
_RANGES = {
    Hello: ((0, 255), (0, 255), (0, 255), (0, 255), (1, 2**32 - 1), (0, 2**32 - 1)),
    State: ((0, 2**32 - 1), (0, 2**32 - 1), (-2**31, 2**31 - 1), (-2**31, 2**31 - 1),
            (-2**31, 2**31 - 1), (0, 65535), (0, 65535), (0, 65535), (0, 255), (0, 255)),
    Command: ((0, 2**32 - 1), (-32768, 32767), (-32768, 32767), (-32768, 32767), (1, 127), (0, 1)),
    Heartbeat: ((0, 2**32 - 1), (0, 255)),
    Fault: ((0, 65535), (0, 2**32 - 1)),
    Config: ((1, 65535), (0, 2**32 - 1), (0, 255)),
    GetInfo: (),
}


def _validate(msg) -> None:
    for name, value, (lo, hi) in zip(msg._fields, msg, _RANGES[type(msg)]):
        if isinstance(value, bool):
            value = int(value)
        if not isinstance(value, int):
            raise CommandError(f"{type(msg).__name__}.{name} must be an integer, got {value!r}")
        if not lo <= value <= hi:
            raise CommandError(f"{type(msg).__name__}.{name}={value} is outside [{lo}, {hi}]")


def _body_values(msg) -> tuple:
    if type(msg) is Command:
        return (msg.seq, msg.motor1, msg.motor2, msg.motor3,
                (0x80 if msg.enable else 0) | msg.scale)
    return tuple(msg)


# -- serial framing ------------------------------------------------------------
def encode_payload(msg: Message) -> bytes:
    """The unframed payload ``msg_id ‖ body`` of a message (validated)."""
    try:
        mid = _IDS[type(msg)]
    except KeyError:
        raise CommandError(f"not a protocol message: {msg!r}") from None
    _validate(msg)
    return bytes((mid,)) + _STRUCTS[mid].pack(*_body_values(msg))


def _frame(payload: bytes) -> bytes:
    crc = _crc(payload, 0xFFFF)
    return _cobs_encode(payload + bytes((crc & 0xFF, crc >> 8))) + b"\x00"


def encode_frame(payload: bytes) -> bytes:
    """Frame a payload for the serial line: COBS(payload ‖ CRC16 LE) ‖ 0x00."""
    return _frame(bytes(payload))


def encode(msg: Message) -> bytes:
    """A message as the exact bytes on the serial line (frame with delimiter)."""
    return _frame(encode_payload(msg))


_STATE_PACK = _STRUCTS[STATE].pack
_COMMAND_PACK = _STRUCTS[COMMAND].pack


def encode_state(seq: int, t_us: int, enc1: int, enc2: int, enc3: int, g1: int, g2: int,
                 g3: int, buttons: int, status: int) -> bytes:
    """Fast path of ``encode(State(...))`` for emulators (wraps seq and t_us to 32 bits)."""
    try:
        payload = b"\x02" + _STATE_PACK(seq & 0xFFFFFFFF, t_us & 0xFFFFFFFF, enc1, enc2, enc3,
                                        g1, g2, g3, buttons, status)
    except struct.error as exc:
        raise CommandError(f"state field out of range: {exc}") from None
    return _frame(payload)


def encode_command(seq: int, m1: int, m2: int, m3: int, scale: int, enable: bool) -> bytes:
    """Fast path of ``encode(Command(...))`` for the servo tick; ints already in range."""
    if not 1 <= scale <= 127:
        raise CommandError(f"torque scale must be 1..127 µN·m per count, got {scale!r}")
    try:
        payload = b"\x03" + _COMMAND_PACK(seq & 0xFFFFFFFF, m1, m2, m3,
                                          (0x80 if enable else 0) | scale)
    except struct.error as exc:
        raise CommandError(f"motor command out of range (int16 counts): {exc}") from None
    return _frame(payload)


def decode_payload(payload: bytes) -> Message:
    """A message from its unframed payload; FrameError if the ID, length or a value is wrong."""
    if not payload:
        raise FrameError("length", "empty payload")
    mid = payload[0]
    st = _STRUCTS.get(mid)
    if st is None:
        raise FrameError("unknown", f"unknown message ID 0x{mid:02x}")
    if len(payload) - 1 != st.size:
        raise FrameError("length", f"{_NAMES[mid]} body is {len(payload) - 1} bytes, "
                                   f"expected {st.size}")
    values = st.unpack_from(payload, 1)
    if mid == COMMAND:
        ctl = values[4]
        if not ctl & 0x7F:
            raise FrameError("value", "COMMAND with torque scale 0")
        return Command(values[0], values[1], values[2], values[3], ctl & 0x7F, bool(ctl & 0x80))
    if mid == CONFIG and values[0] == 0:
        raise FrameError("value", "CONFIG with stream rate 0 Hz")
    return _TYPES[mid]._make(values)


def decode_frame(frame: bytes) -> Message:
    """Decode one frame (with or without its trailing 0x00); FrameError when corrupt."""
    data = bytes(frame)
    if data.endswith(b"\x00"):
        data = data[:-1]
    if len(data) > _MAX_ENCODED:
        raise FrameError("length", f"frame of {len(data)} bytes is longer than any message")
    if b"\x00" in data:
        raise FrameError("cobs", "a zero byte inside a COBS frame")
    try:
        raw = _cobs_decode(data)
    except _CobsError as exc:
        raise FrameError("cobs", f"bad COBS encoding: {exc}") from None
    if len(raw) < 3:
        raise FrameError("length", f"frame of {len(raw)} bytes is shorter than ID + CRC")
    crc = raw[-2] | (raw[-1] << 8)
    payload = raw[:-2]
    if _crc(payload, 0xFFFF) != crc:
        raise FrameError("crc", "CRC mismatch")
    return decode_payload(payload)


class FrameDecoder:
    """Streaming decoder for the serial line: feed any bytes, get whole messages.

    Never raises on bad input: corrupt frames are counted (``errors`` and one
    counter per kind) and dropped, and decoding resynchronises at the next
    0x00 delimiter. A run longer than ``MAX_FRAME`` without a delimiter is
    discarded as garbage (``oversize``).
    """

    __slots__ = ("_buf", "frames", "errors", "crc_errors", "cobs_errors", "length_errors",
                 "unknown_ids", "value_errors", "oversize", "dropped_bytes")

    def __init__(self) -> None:
        self._buf = b""
        self.frames = 0
        self.errors = 0
        self.crc_errors = 0
        self.cobs_errors = 0
        self.length_errors = 0
        self.unknown_ids = 0
        self.value_errors = 0
        self.oversize = 0
        self.dropped_bytes = 0

    def reset(self) -> None:
        """Forget a partial frame (after a reconnect)."""
        self._buf = b""

    def counters(self) -> dict:
        """The counters as a dict (frames decoded, errors by kind, bytes dropped)."""
        return {k: getattr(self, k) for k in self.__slots__ if k != "_buf"}

    def feed(self, data: bytes) -> list:
        """Decode every complete frame in ``self._buf + data``; keep the partial tail."""
        buf = self._buf + data if self._buf else (data if type(data) is bytes else bytes(data))
        n = len(buf)
        if n > 1 and buf[-1] == 0 and buf.find(b"\x00") == n - 1:   # exactly one frame: the usual case
            self._buf = b""
            msg = self._decode(buf[:-1])
            return [msg] if msg is not None else []
        out = []
        start = 0
        find = buf.find
        while True:
            end = find(b"\x00", start)
            if end < 0:
                break
            if end > start:
                msg = self._decode(buf[start:end])
                if msg is not None:
                    out.append(msg)
            start = end + 1
        tail = buf[start:]
        if len(tail) > MAX_FRAME:
            self.oversize += 1
            self.errors += 1
            self.dropped_bytes += len(tail)
            tail = b""
        self._buf = tail
        return out

    def _decode(self, chunk: bytes):
        if len(chunk) > MAX_FRAME:
            self.oversize += 1
            self._drop(chunk)
            return None
        try:
            raw = _cobs_decode(chunk)
        except _CobsError:
            self.cobs_errors += 1
            self._drop(chunk)
            return None
        n = len(raw)
        if n < 3:
            self.length_errors += 1
            self._drop(chunk)
            return None
        payload = raw[:-2]
        if _crc(payload, 0xFFFF) != raw[-2] | (raw[-1] << 8):
            self.crc_errors += 1
            self._drop(chunk)
            return None
        try:
            msg = decode_payload(payload)
        except FrameError as exc:
            if exc.kind == "unknown":
                self.unknown_ids += 1
            elif exc.kind == "length":
                self.length_errors += 1
            else:
                self.value_errors += 1
            self._drop(chunk)
            return None
        self.frames += 1
        return msg

    def _drop(self, chunk: bytes) -> None:
        self.errors += 1
        self.dropped_bytes += len(chunk) + 1


def unwrap(previous: int, raw: int, bits: int) -> int:
    """Extend a ``bits``-wide wrapping counter ``raw`` to the full count nearest ``previous``."""
    span = 1 << bits
    half = span >> 1
    delta = (raw - previous) % span
    if delta >= half:
        delta -= span
    return previous + delta


# -- CAN mapping (classic 8-byte frames, 11-bit IDs, base + node) ----------------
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
_CAN_NAME = {v: k for k, v in CAN_BASE.items()}
_U8 = struct.Struct("<B")
#: the CAN COMMAND frame layout (seq mod 256, ctl, motor1..3), for fast packing
CAN_COMMAND = _S_CMD = struct.Struct("<BBhhh")
_S_HELLO_A = struct.Struct("<BBBBI")
_S_HELLO_B = struct.Struct("<I")


def _i24(v: int) -> bytes:
    if not -0x800000 <= v <= 0x7FFFFF:
        raise CommandError(f"encoder count {v} does not fit the CAN mapping's int24")
    return (v & 0xFFFFFF).to_bytes(3, "little")


def _s24(b: bytes, i: int) -> int:
    v = b[i] | (b[i + 1] << 8) | (b[i + 2] << 16)
    return v - 0x1000000 if v & 0x800000 else v


def can_encode(msg: Message, node: int = 1, *, to_device: Optional[bool] = None) -> list:
    """The CAN frames ``[(arbitration_id, data bytes), …]`` carrying ``msg`` for ``node``.

    STATE takes three frames (A, B, C, in that order, each with the low byte of
    seq), HELLO two; the rest one. CONFIG and HEARTBEAT travel both ways and
    use different IDs: ``to_device`` picks (default: CONFIG to the device,
    HEARTBEAT from it). Wrapping fields: CAN carries seq mod 256 and t_us mod 2**24.
    """
    if not 0 <= node <= CAN_NODE_MASK:
        raise CommandError(f"CAN node ID must be 0..15, got {node!r}")
    _validate(msg)
    t = type(msg)
    if t is State:
        s = msg.seq & 0xFF
        a = bytes((s,)) + _i24(msg.enc1) + _i24(msg.enc2) + bytes((msg.buttons,))
        b = bytes((s,)) + _i24(msg.enc3) + struct.pack("<HH", msg.gimbal1, msg.gimbal2)
        c = bytes((s,)) + struct.pack("<H", msg.gimbal3) + \
            (msg.t_us & 0xFFFFFF).to_bytes(3, "little") + bytes((msg.status,))
        return [(CAN_BASE["STATE_A"] + node, a), (CAN_BASE["STATE_B"] + node, b),
                (CAN_BASE["STATE_C"] + node, c)]
    if t is Command:
        data = _S_CMD.pack(msg.seq & 0xFF, (0x80 if msg.enable else 0) | msg.scale,
                           msg.motor1, msg.motor2, msg.motor3)
        return [(CAN_BASE["COMMAND"] + node, data)]
    if t is Hello:
        return [(CAN_BASE["HELLO_A"] + node, _S_HELLO_A.pack(msg.major, msg.minor, msg.model,
                                                            msg.capabilities, msg.counts_per_rev)),
                (CAN_BASE["HELLO_B"] + node, _S_HELLO_B.pack(msg.serial))]
    if t is Fault:
        return [(CAN_BASE["FAULT"] + node, _STRUCTS[FAULT].pack(*msg))]
    if t is Config:
        name = "CONFIG" if to_device is None or to_device else "CONFIG_ACK"
        return [(CAN_BASE[name] + node, _STRUCTS[CONFIG].pack(*msg))]
    if t is Heartbeat:
        name = "HEARTBEAT_HOST" if to_device else "HEARTBEAT"
        return [(CAN_BASE[name] + node, _STRUCTS[HEARTBEAT].pack(*msg))]
    if t is GetInfo:
        return [(CAN_BASE["GET_INFO"] + node, b"")]
    raise CommandError(f"not a protocol message: {msg!r}")  # pragma: no cover


_CAN_LEN = {"FAULT": 6, "COMMAND": 8, "STATE_A": 8, "STATE_B": 8, "STATE_C": 7, "CONFIG": 7,
            "CONFIG_ACK": 7, "HELLO_A": 8, "HELLO_B": 4, "GET_INFO": 0, "HEARTBEAT": 5,
            "HEARTBEAT_HOST": 5}


class CanDecoder:
    """Turns CAN frames of one node into messages; reassembles STATE and HELLO.

    ``feed(arbitration_id, data)`` returns a message or None (frame of another
    node, a part of a multi-frame message, or corrupt: counted and dropped).
    ``seq`` of a reassembled STATE is the 8-bit wire value, ``t_us`` 24-bit:
    unwrap them with :func:`unwrap`. A STATE whose parts disagree on seq or
    arrive out of order is dropped (``incomplete``).
    """

    __slots__ = ("node", "frames", "errors", "length_errors", "unknown_ids", "value_errors",
                 "incomplete", "other_nodes", "last", "_a", "_b", "_hello_a")

    def __init__(self, node: int = 1) -> None:
        if not 0 <= node <= CAN_NODE_MASK:
            raise CommandError(f"CAN node ID must be 0..15, got {node!r}")
        self.node = node
        self.frames = self.errors = self.length_errors = self.unknown_ids = 0
        self.value_errors = self.incomplete = self.other_nodes = 0
        self._a = None
        self._b = None
        self._hello_a = None
        #: the CAN frame name of the last frame of this node ("CONFIG" vs "CONFIG_ACK", …)
        self.last = ""

    def counters(self) -> dict:
        return {k: getattr(self, k) for k in ("frames", "errors", "length_errors", "unknown_ids",
                                              "value_errors", "incomplete", "other_nodes")}

    def _bad(self, kind: str) -> None:
        self.errors += 1
        setattr(self, kind, getattr(self, kind) + 1)

    def feed(self, arbitration_id: int, data: bytes):
        if arbitration_id & CAN_NODE_MASK != self.node:
            self.other_nodes += 1
            return None
        name = _CAN_NAME.get(arbitration_id & ~CAN_NODE_MASK)
        if name is None:
            self._bad("unknown_ids")
            return None
        if len(data) != _CAN_LEN[name]:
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
            g1, g2 = struct.unpack_from("<HH", b, 4)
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
            a, self._hello_a = self._hello_a, None
            if a is None:
                self._bad("incomplete")
                return None
            self.frames += 1
            return Hello(*a, _S_HELLO_B.unpack(data)[0])
        if name in ("CONFIG", "CONFIG_ACK"):
            cfg = Config._make(_STRUCTS[CONFIG].unpack(data))
            if cfg.rate_hz == 0:
                self._bad("value_errors")
                return None
            self.frames += 1
            return cfg
        self.frames += 1
        if name in ("HEARTBEAT", "HEARTBEAT_HOST"):
            return Heartbeat._make(_STRUCTS[HEARTBEAT].unpack(data))
        if name == "FAULT":
            return Fault._make(_STRUCTS[FAULT].unpack(data))
        return GetInfo()


def message_name(msg: Message) -> str:
    """The spec's name of a message (``"STATE"``, …)."""
    return _NAMES[_IDS[type(msg)]]


def iter_frames(messages: Iterable[Message]) -> bytes:
    """All messages framed back to back (handy for tests and captures)."""
    return b"".join(encode(m) for m in messages)
