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

from . import can, messages, serial
from .can import *  # noqa: F401,F403
from .messages import *  # noqa: F401,F403
from .serial import *  # noqa: F401,F403

__all__: list[str] = []
__all__ += messages.__all__
__all__ += serial.__all__
__all__ += can.__all__
