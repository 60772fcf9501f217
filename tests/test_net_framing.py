"""net/framing: what a publisher process sends its serving process, parsed, never unpickled."""
from __future__ import annotations

import pickle

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapticbridge.net.framing import COMMAND_KEYS, decode, encode_command, encode_json


@settings(max_examples=200, deadline=None)
@given(what=st.sampled_from(COMMAND_KEYS), key=st.text(max_size=80), got=st.text(max_size=80),
       payload=st.binary(max_size=2000), seq=st.integers(0, 2**64 - 1))
def test_a_command_sample_comes_back_as_it_went(what, key, got, payload, seq):
    assert decode(encode_command(what, key, got, payload, seq)) == ("cmd", what, key, got, payload, seq)


def test_other_messages_are_json():
    assert decode(encode_json("ready", ["tcp/127.0.0.1:7447"], "abc")) == ("ready", ["tcp/127.0.0.1:7447"], "abc")
    assert decode(encode_json("query", 3, "stats")) == ("query", 3, "stats")


@pytest.mark.parametrize("data", [
    b"", b"X", b"C", b"C\x00", b"C" + bytes([99]) + bytes(12),           # an unknown command key
    b"C" + bytes([0]) + bytes(8) + bytes([10, 0, 0, 0]) + b"short",       # keys longer than the message
    b"J", b"J{", b"J{}", b"J[]", b"J[1]",
    pickle.dumps(("cmd", "servo_cf", "k", "k", b"", True)),                # a pickle is not a message
])
def test_anything_else_is_a_value_error(data):
    with pytest.raises(ValueError):
        decode(data)
