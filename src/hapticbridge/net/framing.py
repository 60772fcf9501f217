"""The messages between a serving process and its publisher process (net/server.py,
net/publisher.py), one per datagram of their ``SOCK_SEQPACKET`` socket pair.

To the serving process nothing is pickled: the publisher faces the network, so what it
sends is data the serving process parses, never code it could be made to run. A command
sample is ``b"C"``, a header (``COMMAND``: the command key's index in ``COMMAND_KEYS``,
its number among those the servo thread may wait for (0: not one), the lengths of the two keys) and then the
key subscribed, the key as published and the payload, raw; anything else is ``b"J"``
and a JSON array (``["ready", endpoints, zid]``, ``["error", kind, text]``,
``["query", id, what]``, ``["fault?"]``). To the publisher (from the process that
started it) messages are pickled tuples.
"""
from __future__ import annotations

import json
import struct
from typing import Any

__all__ = ["COMMAND_KEYS", "encode_command", "encode_json", "decode"]

#: what a command sample was taken on (the serving process's handler of that name)
COMMAND_KEYS = ("servo_cf", "servo_cp", "servo_jp", "state_command", "command")
COMMAND = struct.Struct("<BQHH")
#: a published key longer than this is cut (it is only compared with the key subscribed)
KEY_MAX = 1024


def encode_command(what: str, key: str, got_key: str, payload: bytes, seq: int) -> bytes:
    """``seq``: the publisher's count of commands the servo thread may wait for, this one
    included (the ring's ``sent``), or 0 for one it must not wait for."""
    k, g = key.encode(), got_key.encode()[:KEY_MAX]
    return b"C" + COMMAND.pack(COMMAND_KEYS.index(what), seq, len(k), len(g)) + k + g + payload


def encode_json(*msg: Any) -> bytes:
    return b"J" + json.dumps(msg).encode()


def decode(data: bytes) -> tuple:
    """A message from the publisher as a tuple: ``("cmd", what, key, got_key, payload, seq)``
    or the JSON array's items. ValueError when it is neither."""
    kind = data[:1]
    if kind == b"C":
        if len(data) < 1 + COMMAND.size:
            raise ValueError("a command message shorter than its header")
        i, seq, nk, ng = COMMAND.unpack_from(data, 1)
        at = 1 + COMMAND.size
        if i >= len(COMMAND_KEYS) or len(data) < at + nk + ng:
            raise ValueError("a command message with a bad header")
        key = data[at:at + nk].decode("utf-8", "replace")
        got = data[at + nk:at + nk + ng].decode("utf-8", "replace")
        return ("cmd", COMMAND_KEYS[i], key, got, bytes(data[at + nk + ng:]), seq)
    if kind == b"J":
        msg = json.loads(data[1:].decode("utf-8"))
        if not isinstance(msg, list) or not msg or not isinstance(msg[0], str):
            raise ValueError("a JSON message that is not [kind, ...]")
        return tuple(msg)
    raise ValueError(f"an unknown message kind {kind!r}")
