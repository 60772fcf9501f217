"""Serial framing of the firmware protocol: COBS, CRC-16, the streaming decoder.

payload = ``msg_id (u8) ‖ body`` (little-endian), then CRC-16/CCITT-FALSE of
the payload (``binascii.crc_hqx(payload, 0xFFFF)``, appended little-endian),
COBS-encoded and terminated by one 0x00 byte (PROTOCOL.md, section 2).
"""
from __future__ import annotations

import binascii
import struct
from typing import Iterable, Optional, Union

from cobs import cobs as _cobs

from ..errors import CommandError
from .messages import (BODY, COMMAND, CONFIG, IDS, STATE, TYPES, Command, FrameError, Message,
                       MsgId, body_values, validate)

__all__ = ["MAX_FRAME", "crc16", "encode_payload", "decode_payload", "encode_frame",
           "decode_frame", "encode", "encode_state", "encode_command", "FrameDecoder",
           "unwrap", "iter_frames"]

#: longest encoded frame (COBS of the largest payload + CRC, plus delimiter) is 33 bytes;
#: anything longer between delimiters is garbage.
MAX_FRAME = 64
#: the longest valid frame without its delimiter: 1 + 28 + 2 bytes, +1 COBS code (C: HB_MAX_FRAME)
_MAX_ENCODED = 33

_crc = binascii.crc_hqx
_cobs_encode = _cobs.encode
_cobs_decode = _cobs.decode
_CobsError = _cobs.DecodeError
# the decoder's hot path compares plain ints and calls the records' _make directly; it calls
# BODY.get through a name bound here (a method call on an imported name would bind a new
# method object per call: CPython compiles it as an attribute load, not a method call)
_COMMAND = int(COMMAND)
_CONFIG = int(CONFIG)
_MAKE = {mid: cls._make for mid, cls in TYPES.items()}
_body_struct = BODY.get
_ID = {cls: int(mid) for cls, mid in IDS.items()}    # record class → plain int ID (encode side)


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout)."""
    return _crc(data, 0xFFFF)


def encode_payload(msg: Message) -> bytes:
    """The unframed payload ``msg_id ‖ body`` of a message (validated)."""
    try:
        mid = _ID[type(msg)]
    except KeyError:
        raise CommandError(f"not a protocol message: {msg!r}") from None
    validate(msg)
    return bytes((mid,)) + BODY[mid].pack(*body_values(msg))


def _frame(payload: bytes) -> bytes:
    crc = _crc(payload, 0xFFFF)
    return _cobs_encode(payload + bytes((crc & 0xFF, crc >> 8))) + b"\x00"


def encode_frame(payload: bytes) -> bytes:
    """Frame a payload for the serial line: COBS(payload ‖ CRC16 LE) ‖ 0x00."""
    return _frame(bytes(payload))


def encode(msg: Message) -> bytes:
    """A message as the exact bytes on the serial line (frame with delimiter)."""
    return _frame(encode_payload(msg))


_STATE_PACK = BODY[STATE].pack
_COMMAND_PACK = BODY[COMMAND].pack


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
    st = _body_struct(mid)
    if st is None:
        raise FrameError("unknown", f"unknown message ID 0x{mid:02x}")
    if len(payload) - 1 != st.size:
        raise FrameError("length", f"{MsgId(mid).name} body is {len(payload) - 1} bytes, "
                                   f"expected {st.size}")
    values = st.unpack_from(payload, 1)
    if mid == _COMMAND:
        ctl = values[4]
        if not ctl & 0x7F:
            raise FrameError("value", "COMMAND with torque scale 0")
        return Command(values[0], values[1], values[2], values[3], ctl & 0x7F, bool(ctl & 0x80))
    if mid == _CONFIG and values[0] == 0:
        raise FrameError("value", "CONFIG with stream rate 0 Hz")
    return _MAKE[mid](values)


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

    def counters(self) -> dict[str, int]:
        """The counters as a dict (frames decoded, errors by kind, bytes dropped)."""
        return {k: getattr(self, k) for k in self.__slots__ if k != "_buf"}

    def feed(self, data: Union[bytes, bytearray, memoryview]) -> list[Message]:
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

    def _decode(self, chunk: bytes) -> Optional[Message]:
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


def iter_frames(messages: Iterable[Message]) -> bytes:
    """All messages framed back to back (handy for tests and captures)."""
    return b"".join(encode(m) for m in messages)
