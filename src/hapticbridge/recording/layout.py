"""The layout of one recorded tick: ring slot, protobuf message, schema.

One tick is 39 numbers. In the shared-memory ring they sit as a packed
little-endian C struct (``SLOT_STRUCT``, one ``pack_into`` per tick). In the
MCAP file each tick is one ``hapticbridge.OmniState`` protobuf message. Every
field is fixed width (double, sfixed64, fixed32, packed repeated double), so
the protobuf encoding of every message has the same length and layout: the
writer encodes a whole batch with numpy and the reader decodes a whole file
with ``np.frombuffer``, while any protobuf reader (Foxglove, mcap-protobuf,
protoc) decodes the same bytes from the schema stored in the file.

Units (SI, base frame of the device model): see ``FIELDS``.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

__all__ = ["Field", "FIELDS", "SLOT_STRUCT", "SLOT_DTYPE", "SLOT_SIZE", "PROTO_DTYPE",
           "PROTO_SIZE", "STATE_SCHEMA_NAME", "state_schema", "encode_states",
           "decode_states", "STATE_PROTO_TEXT"]


@dataclass(frozen=True)
class Field:
    """One recorded quantity: ``n`` values of ``kind`` ("f8", "i8", "u4")."""

    name: str
    number: int      # protobuf field number
    n: int
    kind: str
    unit: str
    doc: str


#: every recorded quantity, in ring and message order
FIELDS: tuple[Field, ...] = (
    Field("t", 1, 1, "f8", "s", "device time"),
    Field("tick", 2, 1, "i8", "", "servo tick number (as DeviceState.tick)"),
    Field("seq", 3, 1, "i8", "", "transport sequence number (-1: none)"),
    Field("raw", 4, 3, "f8", "transport units", "raw joint readings (counts or vendor rad)"),
    Field("raw_gimbal", 5, 3, "f8", "transport units", "raw gimbal readings (counts or vendor rad)"),
    Field("q", 6, 3, "f8", "rad", "filtered joint angles θ1..θ3"),
    Field("qd", 7, 3, "f8", "rad/s", "filtered joint velocities"),
    Field("position", 8, 3, "f8", "m", "tip (gimbal centre) position, base frame"),
    Field("velocity", 9, 3, "f8", "m/s", "tip velocity, base frame"),
    Field("gimbal", 10, 3, "f8", "rad", "gimbal yaw, pitch, roll (model convention)"),
    Field("orientation", 11, 4, "f8", "", "stylus orientation quaternion x, y, z, w (base frame)"),
    Field("buttons", 12, 1, "u4", "", "button bitmask"),
    Field("force", 13, 3, "f8", "N", "tip force commanded after safety, base frame"),
    Field("torque", 14, 3, "f8", "N·m", "joint torques sent"),
    Field("fault_code", 15, 1, "u4", "", "latched fault code (0: none)"),
    Field("mode_code", 16, 1, "u4", "", "controller mode code"),
    Field("status", 17, 1, "u4", "", "transport/firmware status flags of the sample (0: fine)"),
    Field("host_t", 18, 1, "f8", "s", "host monotonic clock (perf_counter) when the tick was recorded"),
)

# -- the ring slot: index + every field, native 8-byte little-endian ---------
_SLOT_CODES = {"f8": "d", "i8": "q", "u4": "q"}
SLOT_STRUCT = struct.Struct("<q" + "".join(_SLOT_CODES[f.kind] * f.n for f in FIELDS))
SLOT_SIZE = SLOT_STRUCT.size
SLOT_DTYPE = np.dtype([("index", "<i8")] + [
    (f.name, "<f8" if f.kind == "f8" else "<i8", (f.n,) if f.n > 1 else ()) for f in FIELDS])
assert SLOT_DTYPE.itemsize == SLOT_SIZE


# -- protobuf --------------------------------------------------------------------
def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


_WIRE = {"f8": 1, "i8": 1, "u4": 5}           # 64-bit, 64-bit, 32-bit
_NP = {"f8": "<f8", "i8": "<i8", "u4": "<u4"}
_PB_TYPE = {"f8": 1, "i8": 16, "u4": 7}       # TYPE_DOUBLE, TYPE_SFIXED64, TYPE_FIXED32


def _proto_layout():
    names, formats, offsets, consts = [], [], [], {}
    off = 0
    for f in FIELDS:
        if f.n == 1:
            tag = _varint(f.number << 3 | _WIRE[f.kind])
        else:  # packed repeated: tag, byte length, values
            tag = _varint(f.number << 3 | 2) + _varint(8 * f.n)
        for i, b in enumerate(tag):
            nm = f"_tag{f.number}_{i}"
            names.append(nm); formats.append("u1"); offsets.append(off); consts[nm] = b
            off += 1
        names.append(f.name)
        formats.append((_NP[f.kind], (f.n,)) if f.n > 1 else _NP[f.kind])
        offsets.append(off)
        off += np.dtype(_NP[f.kind]).itemsize * f.n
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off})
    return dt, consts


PROTO_DTYPE, _TAG_BYTES = _proto_layout()
PROTO_SIZE = PROTO_DTYPE.itemsize
STATE_SCHEMA_NAME = "hapticbridge.OmniState"

STATE_PROTO_TEXT = "syntax = \"proto3\";\npackage hapticbridge;\n// one servo tick; SI units, base frame\nmessage OmniState {\n" + "".join(
    f"  {'repeated ' if f.n > 1 else ''}{ {'f8': 'double', 'i8': 'sfixed64', 'u4': 'fixed32'}[f.kind]} "
    f"{f.name} = {f.number};  // {f.doc}{' (' + f.unit + ')' if f.unit else ''}\n" for f in FIELDS) + "}\n"


def _ld(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _vi(number: int, value: int) -> bytes:
    return _varint(number << 3) + _varint(value)


def state_schema() -> bytes:
    """The serialized ``google.protobuf.FileDescriptorSet`` of OmniState (MCAP schema data)."""
    fields = b""
    for f in FIELDS:
        fields += _ld(2, _ld(1, f.name.encode()) + _vi(3, f.number) + _vi(4, 3 if f.n > 1 else 1)
                      + _vi(5, _PB_TYPE[f.kind]) + _ld(10, f.name.encode()))
    message = _ld(1, b"OmniState") + fields
    file = (_ld(1, b"hapticbridge/omni_state.proto") + _ld(2, b"hapticbridge")
            + _ld(4, message) + _ld(12, b"proto3"))
    return _ld(1, file)


def encode_states(slots: np.ndarray) -> np.ndarray:
    """Ring slots (SLOT_DTYPE array) → protobuf messages (PROTO_DTYPE array, one row a message)."""
    out = np.empty(len(slots), dtype=PROTO_DTYPE)
    for nm, b in _TAG_BYTES.items():
        out[nm] = b
    for f in FIELDS:
        out[f.name] = slots[f.name]
    return out


def decode_states(blob: bytes | memoryview, count: int) -> np.ndarray:
    """``count`` concatenated OmniState messages as written by this module →
    PROTO_DTYPE array. Raises ValueError if the bytes are not in that layout."""
    arr = np.frombuffer(blob, dtype=PROTO_DTYPE, count=count)
    for nm, b in _TAG_BYTES.items():
        if not np.all(arr[nm] == b):
            raise ValueError("OmniState messages not in the fixed layout (field tags differ)")
    return arr
