"""The hapticbridge firmware protocol, host side: pure encode/decode, no I/O.

The spec is firmware_protocol/PROTOCOL.md; this package, the golden vectors
and the C codec implement it byte for byte:

- ``messages``: message IDs (:class:`MsgId`), typed records (:class:`State`,
  :class:`Command`, …), status, capability and fault constants, validation;
- ``serial``: the serial framing (COBS ‖ CRC-16 ‖ 0x00) and :class:`FrameDecoder`;
- ``can``: the CAN mapping (8-byte frames, arbitration ID = base + node) and
  :class:`CanDecoder`, shared by the host transport and the emulator.

Units are the wire's: encoder and gimbal counts, motor command counts
(``scale`` µN·m of joint torque per count), time in µs. Calibration turns
them into SI; nothing here knows about radians. Every name is importable from
``hapticbridge.protocol`` itself (``from hapticbridge import protocol as P``).
"""
from __future__ import annotations

from .can import (CAN_BASE, CAN_COMMAND, CAN_FROM_DEVICE, CAN_FROM_HOST, CAN_LENGTH,
                  CAN_NODE_MASK, CanDecoder, can_encode, can_encode_command)
from .messages import (CAP_BUTTONS, CAP_FAULT_INJECTION, CAP_GIMBAL, CAP_INKWELL, COMMAND,
                       CONFIG, CONFIG_CLEAR_FAULT, DEFAULT_RATE_HZ, DEFAULT_TORQUE_SCALE,
                       DEFAULT_WATCHDOG_US, FAULT, FAULT_BAD_COMMAND, FAULT_BAD_CONFIG,
                       FAULT_ENCODER, FAULT_NAMES, FAULT_OVERCURRENT, FAULT_OVERTEMP,
                       FAULT_REBOOT, FAULT_WATCHDOG, GET_INFO, HEARTBEAT, HELLO, MODEL_NAMES,
                       MODEL_OMNI, MODEL_TOUCH, MODEL_UNKNOWN, PROTOCOL_MAJOR, PROTOCOL_MINOR,
                       PROTOCOL_VERSION, STATE, STATUS_BOOT, STATUS_FAULT, STATUS_MOTORS_ON,
                       STATUS_OVERRUN, STATUS_WATCHDOG, Command, Config, Fault, FrameError,
                       GetInfo, Heartbeat, Hello, Message, MsgId, ProtocolVersionError, State,
                       check_version, fault_text, message_name)
from .serial import (MAX_FRAME, FrameDecoder, crc16, decode_frame, decode_payload, encode,
                     encode_command, encode_frame, encode_payload, encode_state, iter_frames,
                     unwrap)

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
    "DEFAULT_TORQUE_SCALE",
    "MAX_FRAME", "crc16", "encode_payload", "decode_payload", "encode_frame", "decode_frame",
    "encode", "encode_state", "encode_command", "FrameError", "ProtocolVersionError",
    "check_version", "FrameDecoder", "unwrap", "message_name", "iter_frames",
    "CAN_BASE", "CAN_NODE_MASK", "CAN_LENGTH", "CAN_FROM_HOST", "CAN_FROM_DEVICE", "CAN_COMMAND",
    "can_encode", "can_encode_command", "CanDecoder",
]
