"""The firmware protocol's messages: IDs, typed records, constants, validation.

Seven messages (firmware_protocol/PROTOCOL.md, section 3), each an ID
(:class:`MsgId`) and a typed record with the spec's fields. Units are the
wire's: encoder and gimbal counts, motor command counts (``scale`` µN·m of
joint torque per count), time in µs. Calibration turns them into SI.
"""
from __future__ import annotations

import struct
from enum import IntEnum
from typing import NamedTuple, Union

from ..errors import CommandError, HapticBridgeError, TransportError

__all__ = [
    "PROTOCOL_MAJOR", "PROTOCOL_MINOR", "PROTOCOL_VERSION", "MsgId",
    "HELLO", "STATE", "COMMAND", "HEARTBEAT", "FAULT", "CONFIG", "GET_INFO",
    "Hello", "State", "Command", "Heartbeat", "Fault", "Config", "GetInfo", "Message",
    "MODEL_UNKNOWN", "MODEL_OMNI", "MODEL_TOUCH", "MODEL_NAMES",
    "CAP_GIMBAL", "CAP_BUTTONS", "CAP_INKWELL", "CAP_FAULT_INJECTION",
    "STATUS_MOTORS_ON", "STATUS_WATCHDOG", "STATUS_FAULT", "STATUS_BOOT", "STATUS_OVERRUN",
    "FAULT_WATCHDOG", "FAULT_OVERCURRENT", "FAULT_OVERTEMP", "FAULT_ENCODER",
    "FAULT_BAD_CONFIG", "FAULT_BAD_COMMAND", "FAULT_REBOOT", "FAULT_NAMES",
    "fault_text", "CONFIG_CLEAR_FAULT", "DEFAULT_RATE_HZ", "DEFAULT_WATCHDOG_US",
    "DEFAULT_TORQUE_SCALE", "FrameError", "ProtocolVersionError", "check_version",
    "message_name",
]

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0
PROTOCOL_VERSION = f"{PROTOCOL_MAJOR}.{PROTOCOL_MINOR}"


class MsgId(IntEnum):
    """The message ID, the first byte of a serial payload."""

    HELLO = 0x01      # device → host: identity, sent at boot and on GET_INFO
    STATE = 0x02      # device → host: one sample, streamed at the configured rate
    COMMAND = 0x03    # host → device: motor command, feeds the watchdog
    HEARTBEAT = 0x04  # both ways: the device echoes the host's counter
    FAULT = 0x05      # device → host: a fault happened (code, detail)
    CONFIG = 0x06     # host → device: rate, watchdog; the device echoes what it applied
    GET_INFO = 0x07   # host → device: please send HELLO (empty body)


HELLO = MsgId.HELLO
STATE = MsgId.STATE
COMMAND = MsgId.COMMAND
HEARTBEAT = MsgId.HEARTBEAT
FAULT = MsgId.FAULT
CONFIG = MsgId.CONFIG
GET_INFO = MsgId.GET_INFO


class Hello(NamedTuple):
    """HELLO: the device's identity (protocol version, model code, CAP_* bits, counts/rev, serial)."""

    major: int
    minor: int
    model: int
    capabilities: int
    counts_per_rev: int
    serial: int


class State(NamedTuple):
    """STATE: one sample (seq, device time µs, encoder and gimbal counts, buttons, STATUS_* bits)."""

    seq: int
    t_us: int
    enc1: int
    enc2: int
    enc3: int
    gimbal1: int
    gimbal2: int
    gimbal3: int
    buttons: int
    status: int


class Command(NamedTuple):
    """COMMAND: motor counts (× ``scale`` µN·m of joint torque each) and the enable bit."""

    seq: int
    motor1: int
    motor2: int
    motor3: int
    scale: int
    enable: bool


class Heartbeat(NamedTuple):
    """HEARTBEAT: the host's counter, echoed by the device with its STATUS_* bits."""

    counter: int
    status: int


class Fault(NamedTuple):
    """FAULT: a FAULT_* code and its detail (see :func:`fault_text`)."""

    code: int
    detail: int


class Config(NamedTuple):
    """CONFIG: stream rate (Hz), watchdog (µs, 0 = off), CONFIG_* flags; echoed as applied."""

    rate_hz: int
    watchdog_us: int
    flags: int


class GetInfo(NamedTuple):
    """GET_INFO: ask for a HELLO (no fields)."""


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

# -- bodies (little-endian); keyed by the plain int ID: the decoder looks up payload[0] ----
BODY: dict[int, struct.Struct] = {
    int(HELLO): struct.Struct("<BBBBII"),
    int(STATE): struct.Struct("<IIiiiHHHBB"),
    int(COMMAND): struct.Struct("<IhhhB"),
    int(HEARTBEAT): struct.Struct("<IB"),
    int(FAULT): struct.Struct("<HI"),
    int(CONFIG): struct.Struct("<HIB"),
    int(GET_INFO): struct.Struct("<"),
}
#: message ID → record class, and back
TYPES: dict[int, type[Message]] = {int(HELLO): Hello, int(STATE): State, int(COMMAND): Command,
                                   int(HEARTBEAT): Heartbeat, int(FAULT): Fault,
                                   int(CONFIG): Config, int(GET_INFO): GetInfo}
IDS: dict[type, MsgId] = {cls: MsgId(mid) for mid, cls in TYPES.items()}


class FrameError(HapticBridgeError, ValueError):
    """A frame is corrupt: bad COBS, CRC, length, unknown ID or value. ``kind`` says which."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class ProtocolVersionError(TransportError):
    """The device speaks an incompatible protocol major version."""


def check_version(hello: Hello) -> None:
    """Refuse a device whose protocol major differs from ours (clear error)."""
    if hello.major != PROTOCOL_MAJOR:
        raise ProtocolVersionError(
            f"the device speaks firmware protocol {hello.major}.{hello.minor}, this hapticbridge "
            f"speaks {PROTOCOL_VERSION}: major versions differ, refusing to drive the motors "
            f"(update the firmware or hapticbridge so that the majors match)")


def message_name(msg: Message) -> str:
    """The spec's name of a message (``"STATE"``, …)."""
    return IDS[type(msg)].name


# -- field validation (encode side) --------------------------------------------
_U32 = (0, 2**32 - 1)
_I32 = (-2**31, 2**31 - 1)
_I16 = (-32768, 32767)
_RANGES: dict[type, tuple[tuple[int, int], ...]] = {
    Hello: ((0, 255), (0, 255), (0, 255), (0, 255), (1, 2**32 - 1), _U32),
    State: (_U32, _U32, _I32, _I32, _I32, (0, 65535), (0, 65535), (0, 65535), (0, 255), (0, 255)),
    Command: (_U32, _I16, _I16, _I16, (1, 127), (0, 1)),
    Heartbeat: (_U32, (0, 255)),
    Fault: ((0, 65535), _U32),
    Config: ((1, 65535), _U32, (0, 255)),
    GetInfo: (),
}


def validate(msg: Message) -> None:
    """CommandError naming the field when a value is not an integer in the wire's range."""
    for name, value, (lo, hi) in zip(msg._fields, msg, _RANGES[type(msg)]):
        if isinstance(value, bool):
            value = int(value)
        if not isinstance(value, int):
            raise CommandError(f"{type(msg).__name__}.{name} must be an integer, got {value!r}")
        if not lo <= value <= hi:
            raise CommandError(f"{type(msg).__name__}.{name}={value} is outside [{lo}, {hi}]")


def body_values(msg: Message) -> tuple:
    """The values ``BODY[id].pack`` takes: the record's, COMMAND's scale and enable in one byte."""
    if type(msg) is Command:
        return (msg.seq, msg.motor1, msg.motor2, msg.motor3,
                (0x80 if msg.enable else 0) | msg.scale)
    return tuple(msg)
