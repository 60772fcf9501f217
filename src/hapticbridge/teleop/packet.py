"""The teleoperation packet: one fixed-size binary datagram, authenticated with its session's key.

Layout (little-endian, ``struct`` format ``PACKET_FORMAT``), 184 bytes::

    offset size field
    0      2    magic b"HT"
    2      1    version (``VERSION``; other versions are dropped as ``bad_version``)
    3      1    kind: 1 = leader state, 2 = follower state (3, 4: the handshake, handshake.py)
    4      4    session: the id of the session the handshake set up (uint32, non-zero)
    8      8    seq: sender's packet counter, from 1, +1 a packet (uint64)
    16     8    t_wall: sender's monotonic clock at send (s, float64)
    24     8    t_device: sender's device time at the sample (s)
    32     24   position (x, y, z) m, base frame of the SENDER's device
    56     32   orientation quaternion (x, y, z, w) of the stylus (leader; follower: its own or 0,0,0,1)
    88     24   velocity (m/s)
    112    24   force (N): leader = force it rendered; follower = feedback force
                 for the leader, already mapped into the leader's frame and scaled
    136    8    energy_in (J): the sender's cumulative passivity input energy
                 (follower: in leader-equivalent units, see passivity.py)
    144    4    buttons (bitmask)
    148    4    flags (FLAG_*)
    152    8    echo_seq: the newest seq the sender accepted from its peer (0: none)
    160    8    echo_age: seconds between accepting echo_seq and this send
    168    16   HMAC-SHA256 over bytes 0..167, truncated to 16 bytes, with the
                 SESSION key of the sender's direction (handshake.py), never the pre-shared key

Every float field must be finite (``malformed`` otherwise).

Round-trip time without synchronised clocks: the receiver of an echo knows
when it sent ``echo_seq``; RTT = now − sent(echo_seq) − echo_age.

Keys: a pre-shared key of at least 16 bytes, from a file or the environment
variable ``HAPTICBRIDGE_TELEOP_KEY`` (hex if it parses as hex, else the raw
text). See ``load_key``. The link (link.py) derives a key per session from
it and fresh nonces of both ends (handshake.py); a ``PacketCodec`` holds one
such key.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import struct
from dataclasses import dataclass
from math import isfinite
from pathlib import Path
from typing import Callable, Optional, Tuple, Union

from ..errors import PacketError

__all__ = ["VERSION", "MAGIC", "KIND_LEADER", "KIND_FOLLOWER", "PACKET_FORMAT", "PACKET_SIZE",
           "MAC_SIZE", "FLAG_ENGAGED", "FLAG_HOLDING", "FLAG_PASSIVITY", "KEY_ENV", "MIN_KEY_BYTES",
           "LOOPBACK_KEY", "Packet", "PacketCodec", "PacketError", "load_key", "verify_datagram"]

#: 2: per-session keys from a handshake (1: the pre-shared key itself, replayable across sessions)
VERSION = 2
MAGIC = b"HT"
KIND_LEADER = 1
KIND_FOLLOWER = 2
KINDS = (KIND_LEADER, KIND_FOLLOWER)

#: the follower tracks the leader (clutch engaged and link up)
FLAG_ENGAGED = 1
#: the follower holds its position (link lost or clutch open)
FLAG_HOLDING = 2
#: the sender runs its passivity controller
FLAG_PASSIVITY = 4

BODY_FORMAT = "<2sBBIQdd3d4d3d3ddIIQd"
MAC_SIZE = 16
PACKET_FORMAT = BODY_FORMAT + f"{MAC_SIZE}s"
_BODY = struct.Struct(BODY_FORMAT)
BODY_SIZE = _BODY.size
PACKET_SIZE = BODY_SIZE + MAC_SIZE

KEY_ENV = "HAPTICBRIDGE_TELEOP_KEY"
MIN_KEY_BYTES = 16
#: the key a loopback-only link uses when none is given: integrity against
#: corrupt datagrams, NOT authentication (anyone on the host knows it)
LOOPBACK_KEY = b"hapticbridge-teleop-loopback-only"


def verify_datagram(data: Union[bytes, bytearray, memoryview], size: int, what: str,
                    mac: Callable[[memoryview], bytes]) -> memoryview:
    """Check a datagram's size (bytes), magic, version and trailing MAC (``mac`` of the body);
    return a view of it. ``what`` names it in the messages ("packet", "handshake").
    Raises PacketError ``malformed``, ``bad_version`` or ``unauthenticated``."""
    n = len(data)
    if n != size:
        raise PacketError("malformed", f"a teleop {what} is {size} bytes, got {n}")
    mv = memoryview(data)
    if bytes(mv[:2]) != MAGIC:
        raise PacketError("malformed", f"bad magic: not a hapticbridge teleop {what}")
    if mv[2] != VERSION:
        raise PacketError("bad_version", f"{what} version {mv[2]}, this end speaks {VERSION}")
    body = size - MAC_SIZE
    if not hmac.compare_digest(mac(mv[:body]), bytes(mv[body:])):
        raise PacketError("unauthenticated", f"the {what}'s HMAC does not match the key")
    return mv


@dataclass(slots=True)
class Packet:
    """One decoded packet (SI units; see the module doc for each field)."""

    kind: int
    session: int
    seq: int
    t_wall: float
    t_device: float
    position: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: Tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    velocity: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    force: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    energy_in: float = 0.0
    buttons: int = 0
    flags: int = 0
    echo_seq: int = 0
    echo_age: float = 0.0
    version: int = VERSION


class PacketCodec:
    """Encode and verify packets with one key (a link's: one session's key of
    one direction). ``encode`` writes into a preallocated buffer and returns
    it (valid until the next ``encode``)."""

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) < MIN_KEY_BYTES:
            raise ValueError(f"the teleop key must be at least {MIN_KEY_BYTES} bytes")
        self._key = bytes(key)
        self._buf = bytearray(PACKET_SIZE)
        self._view = memoryview(self._buf)

    def _mac(self, body) -> bytes:
        return hmac.digest(self._key, body, hashlib.sha256)[:MAC_SIZE]

    def encode(self, kind: int, session: int, seq: int, t_wall: float, t_device: float,
               px: float, py: float, pz: float, ox: float, oy: float, oz: float, ow: float,
               vx: float, vy: float, vz: float, fx: float, fy: float, fz: float,
               energy_in: float, buttons: int, flags: int, echo_seq: int, echo_age: float) -> bytearray:
        """Pack one packet and its MAC (plain floats in, the shared buffer out)."""
        buf, view = self._buf, self._view
        _BODY.pack_into(buf, 0, MAGIC, VERSION, kind, session, seq, t_wall, t_device,
                        px, py, pz, ox, oy, oz, ow, vx, vy, vz, fx, fy, fz,
                        energy_in, buttons, flags, echo_seq, echo_age)
        buf[BODY_SIZE:] = self._mac(view[:BODY_SIZE])
        return buf

    def encode_packet(self, p: Packet) -> bytes:
        """Encode a Packet (convenience; tests and tools)."""
        return bytes(self.encode(p.kind, p.session, p.seq, p.t_wall, p.t_device, *p.position,
                                 *p.orientation, *p.velocity, *p.force, p.energy_in, p.buttons,
                                 p.flags, p.echo_seq, p.echo_age))

    def decode(self, data: Union[bytes, bytearray, memoryview]) -> Packet:
        """Verify and decode one datagram; raises PacketError with a reason:
        ``malformed`` (size, magic, non-finite values, unknown kind),
        ``bad_version`` or ``unauthenticated`` (the MAC does not match)."""
        mv = verify_datagram(data, PACKET_SIZE, "packet", self._mac)
        f = _BODY.unpack_from(mv, 0)
        kind = f[2]
        if kind not in KINDS:
            raise PacketError("malformed", f"unknown packet kind {kind}")
        floats = f[5:21] + (f[24],)
        if not isfinite(sum(floats)) and not all(isfinite(x) for x in floats):   # exact: NaN, ±inf
            raise PacketError("malformed", "the packet carries a non-finite number")
        if f[4] < 1:
            raise PacketError("malformed", "sequence numbers start at 1")
        return Packet(kind=kind, session=f[3], seq=f[4], t_wall=f[5], t_device=f[6],
                      position=f[7:10], orientation=f[10:14], velocity=f[14:17], force=f[17:20],
                      energy_in=f[20], buttons=f[21], flags=f[22], echo_seq=f[23], echo_age=f[24],
                      version=f[1])


def _parse_key(text: Union[str, bytes], where: str) -> bytes:
    raw = text.encode() if isinstance(text, str) else bytes(text)
    raw = raw.strip()
    try:
        key = bytes.fromhex(raw.decode("ascii"))
    except (ValueError, UnicodeDecodeError):
        key = raw
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"the teleop key from {where} is {len(key)} bytes; at least {MIN_KEY_BYTES} "
                         f"are needed (e.g. `python -c \"import secrets; print(secrets.token_hex(32))\"`)")
    return key


def load_key(path: Optional[Union[str, os.PathLike]] = None, *, env: str = KEY_ENV,
             environ: Optional[dict] = None) -> Optional[bytes]:
    """The pre-shared key: from the file at ``path`` if given, else from the
    environment variable ``env``; None when neither is set. Hex text is
    decoded; other text is used as bytes. Shorter than 16 bytes: ValueError."""
    if path is not None:
        p = Path(path)
        try:
            data = p.read_bytes()
        except OSError as exc:
            raise ValueError(f"cannot read the teleop key file {str(p)!r}: {exc.strerror}") from None
        return _parse_key(data, f"the file {str(p)!r}")
    value = (os.environ if environ is None else environ).get(env)
    if value is None or value == "":
        return None
    return _parse_key(value, f"${env}")
