"""The teleop handshake: fresh nonces from both ends, a key per session (HKDF-SHA256).

Every session starts with two 64-byte datagrams, authenticated with a key
derived from the pre-shared key (the *handshake key*, HKDF with
``HANDSHAKE_INFO``)::

    leader   → follower   HELLO  (leader nonce Nl)                resent every HANDSHAKE_INTERVAL s
    follower → leader     REPLY  (session id, Nl, follower nonce Nf)
    leader   → follower   the first state packet, under the session key

Both ends then derive, once, ``HKDF-SHA256(pre-shared key, salt = Nl || Nf,
info = SESSION_INFO)``: 64 bytes, the first 32 the key of the leader's state
packets, the last 32 that of the follower's (packet.py). The REPLY carries
the leader's nonce under the MAC, so the leader takes only the answer to its
own fresh HELLO; the follower takes a session only when a state packet
verifies under the key of a REPLY it made with a fresh nonce of its own: the
leader's proof that it holds the pre-shared key. A recorded handshake
replayed to a follower gets a new follower nonce, hence a new session key
that no recorded state packet verifies under: nothing of another session is
ever accepted, however long either end has been running, and nothing about
ended sessions has to be remembered.

Layout (little-endian, ``HANDSHAKE_FORMAT``), 64 bytes::

    offset size field
    0      2    magic b"HT"
    2      1    version (packet.VERSION)
    3      1    kind: 3 = HELLO, 4 = REPLY
    4      4    session id (uint32): the follower draws it, non-zero; 0 in a HELLO
    8      16   leader nonce
    24     16   follower nonce (zeros in a HELLO)
    40     8    reserved, zero
    48     16   HMAC-SHA256 over bytes 0..47 with the handshake key, truncated to 16 bytes

A HELLO is as long as its REPLY: answering one never amplifies traffic.

``cryptography`` (its HKDF) is imported when the first ``HandshakeCodec`` is
made, not at ``import hapticbridge``.
"""
from __future__ import annotations

import hashlib
import hmac
import struct

from .packet import MAC_SIZE, MAGIC, MIN_KEY_BYTES, VERSION, PacketError, verify_datagram

__all__ = ["KIND_HELLO", "KIND_REPLY", "HANDSHAKE_FORMAT", "HANDSHAKE_SIZE", "NONCE_SIZE",
           "HANDSHAKE_INTERVAL", "HANDSHAKE_INFO", "SESSION_INFO", "HandshakeCodec", "hkdf_sha256"]

KIND_HELLO = 3
KIND_REPLY = 4
NONCE_SIZE = 16
#: s: a leader resends its HELLO (the same nonce) this often until a REPLY comes;
#: a follower answers one (leader nonce, address) at most this often
HANDSHAKE_INTERVAL = 0.05
HANDSHAKE_INFO = b"hapticbridge teleop v%d handshake" % VERSION
SESSION_INFO = b"hapticbridge teleop v%d session: leader->follower, follower->leader" % VERSION
SESSION_KEY_SIZE = 32

BODY_FORMAT = "<2sBBI16s16s8x"
HANDSHAKE_FORMAT = BODY_FORMAT + f"{MAC_SIZE}s"
_BODY = struct.Struct(BODY_FORMAT)
BODY_SIZE = _BODY.size
HANDSHAKE_SIZE = BODY_SIZE + MAC_SIZE
_ZERO_NONCE = bytes(NONCE_SIZE)


def hkdf_sha256(key: bytes, salt: bytes, info: bytes, length: int) -> bytes:
    """HKDF-SHA256 (RFC 5869) of ``key`` from the ``cryptography`` package."""
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.kdf.hkdf import HKDF
    return HKDF(algorithm=hashes.SHA256(), length=length, salt=salt, info=info).derive(key)


class HandshakeCodec:
    """Make and verify HELLO and REPLY datagrams, and derive session keys, for one pre-shared key."""

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) < MIN_KEY_BYTES:
            raise ValueError(f"the teleop key must be at least {MIN_KEY_BYTES} bytes")
        self._key = bytes(key)
        self._mac_key = hkdf_sha256(self._key, b"", HANDSHAKE_INFO, 32)

    def _mac(self, body) -> bytes:
        return hmac.digest(self._mac_key, body, hashlib.sha256)[:MAC_SIZE]

    def _pack(self, kind: int, session: int, leader_nonce: bytes, follower_nonce: bytes) -> bytes:
        body = _BODY.pack(MAGIC, VERSION, kind, session, leader_nonce, follower_nonce)
        return body + self._mac(body)

    def hello(self, leader_nonce: bytes) -> bytes:
        """The leader's HELLO for its nonce (16 bytes)."""
        if len(leader_nonce) != NONCE_SIZE:
            raise ValueError(f"a nonce is {NONCE_SIZE} bytes")
        return self._pack(KIND_HELLO, 0, leader_nonce, _ZERO_NONCE)

    def reply(self, session: int, leader_nonce: bytes, follower_nonce: bytes) -> bytes:
        """The follower's REPLY: its session id (1..2³²−1), the leader's nonce and its own."""
        if not 0 < session < 1 << 32 or len(leader_nonce) != NONCE_SIZE or len(follower_nonce) != NONCE_SIZE:
            raise ValueError("a REPLY needs a session id in 1..2**32-1 and two 16-byte nonces")
        return self._pack(KIND_REPLY, session, leader_nonce, follower_nonce)

    def decode(self, data) -> tuple:
        """Verify one handshake datagram: (kind, session, leader nonce, follower nonce).

        Raises PacketError: ``malformed`` (size, magic, kind, fields),
        ``bad_version`` or ``unauthenticated`` (not made with this key)."""
        mv = verify_datagram(data, HANDSHAKE_SIZE, "handshake", self._mac)
        _, _, kind, session, nl, nf = _BODY.unpack_from(mv, 0)
        if kind == KIND_HELLO:
            if session != 0 or nf != _ZERO_NONCE:
                raise PacketError("malformed", "a HELLO carries no session id and no follower nonce")
        elif kind == KIND_REPLY:
            if session == 0:
                raise PacketError("malformed", "a REPLY carries a non-zero session id")
        else:
            raise PacketError("malformed", f"unknown handshake kind {kind}")
        if bytes(mv[40:48]) != bytes(8):
            raise PacketError("malformed", "the reserved bytes of a handshake are not zero")
        return kind, session, nl, nf

    def session_keys(self, leader_nonce: bytes, follower_nonce: bytes) -> tuple:
        """(key of the leader's packets, key of the follower's packets), 32 bytes each."""
        okm = hkdf_sha256(self._key, bytes(leader_nonce) + bytes(follower_nonce), SESSION_INFO,
                          2 * SESSION_KEY_SIZE)
        return okm[:SESSION_KEY_SIZE], okm[SESSION_KEY_SIZE:]
