"""Fuzzing the decoders: bad bytes are counted and dropped, never raised, never a command."""
from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hapticbridge import protocol as P

u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-2**31, 2**31 - 1)
u16 = st.integers(0, 65535)
u8 = st.integers(0, 255)
i16 = st.integers(-32768, 32767)
i24 = st.integers(-2**23, 2**23 - 1)

messages = st.one_of(
    st.builds(P.State, u32, u32, i32, i32, i32, u16, u16, u16, u8, u8),
    st.builds(P.Command, u32, i16, i16, i16, st.integers(1, 127), st.booleans()),
    st.builds(P.Hello, u8, u8, u8, u8, st.integers(1, 2**32 - 1), u32),
    st.builds(P.Heartbeat, u32, u8),
    st.builds(P.Fault, u16, u32),
    st.builds(P.Config, st.integers(1, 65535), u32, u8),
    st.just(P.GetInfo()),
)
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FAST
@given(messages)
def test_every_message_round_trips(msg):
    assert P.decode_frame(P.encode(msg)) == msg


@FAST
@given(st.binary(max_size=400))
def test_random_bytes_never_raise_and_are_accounted(data):
    dec = P.FrameDecoder()
    out = dec.feed(data)
    # a random frame that passes CRC is possible but must then be a well-formed message
    assert all(type(m) in (P.State, P.Command, P.Hello, P.Heartbeat, P.Fault, P.Config, P.GetInfo)
               for m in out)
    assert dec.frames == len(out)


@FAST
@given(st.lists(messages, min_size=1, max_size=8), st.binary(max_size=80), st.data())
def test_garbage_between_frames_costs_at_most_the_touched_frame(msgs, garbage, data):
    # garbage, then a delimiter: every following frame must come through intact
    dec = P.FrameDecoder()
    stream = garbage + b"\x00" + b"".join(P.encode(m) for m in msgs)
    cut = data.draw(st.integers(0, len(stream)))
    out = dec.feed(stream[:cut]) + dec.feed(stream[cut:])
    assert out[-len(msgs):] == msgs


def _cobs_code_positions(frame: bytes) -> set:
    pos, i = set(), 0
    while i < len(frame) - 1:
        pos.add(i)
        i += frame[i]
    return pos


@FAST
@given(messages, st.data())
def test_corrupted_or_truncated_frames_are_dropped(msg, data):
    good = P.encode(msg)
    frame = bytearray(good)
    mode = data.draw(st.sampled_from(["flip", "truncate", "insert", "delete"]))
    i = data.draw(st.integers(0, len(frame) - 2))
    if mode == "flip":
        frame[i] ^= data.draw(st.integers(1, 255))
    elif mode == "truncate":
        del frame[i:-1]
    elif mode == "insert":
        frame.insert(i, data.draw(st.integers(1, 255)))
    else:
        del frame[i]
    dec = P.FrameDecoder()
    follower = P.Heartbeat(7, 0)
    out = dec.feed(bytes(frame) + P.encode(follower))
    assert out[-1] == follower                 # resynchronised on the next frame
    assert dec.frames + dec.errors == len(out) + dec.errors >= (2 if len(frame) > 1 else 1)
    # a flipped data byte is a single-byte error in the payload, which CRC-16 always
    # catches: a corrupted COMMAND is never turned into a motor command
    if mode == "flip" and i not in _cobs_code_positions(good) and frame[i] != 0:
        assert out == [follower] and dec.crc_errors == 1
    if mode == "truncate" and i > 0:
        assert out == [follower]


@FAST
@given(st.integers(0, 255), st.binary(max_size=40))
def test_any_id_and_length_is_refused_unless_it_is_exactly_a_message(mid, body):
    payload = bytes((mid,)) + body
    dec = P.FrameDecoder()
    out = dec.feed(P.encode_frame(payload))
    try:
        expected = [P.decode_payload(payload)]
    except P.FrameError as exc:
        expected = []
        assert exc.kind in ("unknown", "length", "value")
    assert out == expected
    assert dec.frames + dec.errors == 1


@FAST
@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.integers(0, 15))
def test_can_decoder_never_raises(arb, data, node):
    dec = P.CanDecoder(node)
    for _ in range(3):
        m = dec.feed(arb, data)
        assert m is None or type(m).__name__ in ("State", "Command", "Hello", "Heartbeat",
                                                 "Fault", "Config", "GetInfo")


@FAST
@given(st.builds(P.State, u32, u32, i24, i24, i24, u16, u16, u16, u8, u8), st.integers(0, 15))
def test_can_state_round_trips(state, node):
    dec = P.CanDecoder(node)
    out = [dec.feed(i, d) for i, d in P.can_encode(state, node)]
    assert out[:2] == [None, None]
    assert out[2] == state._replace(seq=state.seq & 0xFF, t_us=state.t_us & 0xFFFFFF)


@FAST
@given(st.lists(st.tuples(st.binary(max_size=60), st.integers(-32768, 32767)), min_size=1, max_size=6))
def test_firmware_drives_motors_only_from_valid_commands(chunks):
    """Garbage between command frames, as the firmware emulator's receive path sees it:
    the motors end up at the last valid command, whatever the garbage was."""
    from hapticbridge.sim.emulator import FirmwareCore
    core = FirmwareCore(seed=0)
    dec = P.FrameDecoder()
    out = []
    for seq, (garbage, m1) in enumerate(chunks):
        stream = garbage + b"\x00" + P.encode(P.Command(seq, m1, 0, 0, 20, True))
        for msg in dec.feed(stream):
            core.handle(msg, 0, out)
    assert core.torque == pytest.approx((chunks[-1][1] * 20e-6, 0.0, 0.0), abs=1e-12)
    assert core.commands >= len(chunks)
