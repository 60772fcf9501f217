"""Fuzzing the decoders: bad bytes are counted and dropped, never raised, never a command."""
from __future__ import annotations

import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from hapticbridge import protocol as P

u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-2**31, 2**31 - 1)
u16 = st.integers(0, 65535)
u8 = st.integers(0, 255)
i16 = st.integers(-32768, 32767)
i24 = st.integers(-2**23, 2**23 - 1)



def message_strategy(encoder: st.SearchStrategy) -> st.SearchStrategy:
    """Any protocol message, its encoder counts drawn from ``encoder`` (the link's range)."""
    return st.one_of(
        st.builds(P.State, u32, u32, encoder, encoder, encoder, u16, u16, u16, u8, u8),
        st.builds(P.Command, u32, i16, i16, i16, st.integers(1, 127), st.booleans()),
        st.builds(P.Hello, u8, u8, u8, u8, st.integers(1, 2**32 - 1), u32),
        st.builds(P.Heartbeat, u32, u8),
        st.builds(P.Fault, u16, u32),
        st.builds(P.Config, st.integers(1, 65535), u32, u8),
        st.just(P.GetInfo()),
    )


messages = message_strategy(i32)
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


_CAN_SIZES = {"FAULT": 6, "COMMAND": 8, "STATE_A": 8, "STATE_B": 8, "STATE_C": 7, "CONFIG": 7,
              "CONFIG_ACK": 7, "HELLO_A": 8, "HELLO_B": 4, "GET_INFO": 0, "HEARTBEAT": 5,
              "HEARTBEAT_HOST": 5}                       # PROTOCOL.md's CAN table
_CAN_NAMES = {base: name for name, base in P.CAN_BASE.items()}
_TO_DEVICE = {"CONFIG": True, "CONFIG_ACK": False, "HEARTBEAT": False, "HEARTBEAT_HOST": True}


_edge_bytes = st.sampled_from([0, 1, 0x7F, 0x80, 0xFF]) | u8


@st.composite
def can_frames(draw):
    """(arbitration ID, data, node): any ID and bytes, or (half the time) a known ID of the
    node with its exact length and edge-case bytes (zero scale/rate, sign bits)."""
    node = draw(st.integers(0, 15))
    if draw(st.booleans()):
        return draw(st.integers(0, 0x7FF)), draw(st.binary(max_size=8)), node
    name = draw(st.sampled_from(sorted(_CAN_SIZES)))
    body = draw(st.lists(_edge_bytes, min_size=_CAN_SIZES[name], max_size=_CAN_SIZES[name]))
    return P.CAN_BASE[name] + node, bytes(body), node


@FAST
@given(can_frames())
@example(frame=(P.CAN_BASE["CONFIG"] + 3, bytes(7), 3))                 # rate 0
@example(frame=(P.CAN_BASE["CONFIG_ACK"] + 3, b"\x00\x00\x01\x00\x00\x00\x01", 3))
@example(frame=(P.CAN_BASE["COMMAND"] + 9, b"\x05\x80\x01\x00\xff\xff\x00\x80", 9))   # scale 0
@example(frame=(P.CAN_BASE["COMMAND"] + 9, b"\x05\xff\x01\x00\xff\xff\x00\x80", 9))
@example(frame=(P.CAN_BASE["HEARTBEAT_HOST"] + 0, b"\x01\x02\x03\x04\x05", 0))
def test_can_decoder_takes_exactly_the_valid_frames_and_decodes_them_exactly(frame):
    arb, data, node = frame
    """One frame, any ID and bytes: a frame of another node, an unknown ID, a wrong length or a
    refused value gives None and the one counter that says why; a valid single-frame message
    decodes to the message that re-encodes to exactly these bytes; the first part of a
    multi-frame message waits; a last part alone is incomplete."""
    dec = P.CanDecoder(node)
    before = dec.counters()
    m = dec.feed(arb, data)
    changed = {k: v - before[k] for k, v in dec.counters().items() if v != before[k]}
    name = _CAN_NAMES.get(arb & ~P.CAN_NODE_MASK)
    if arb & P.CAN_NODE_MASK != node:
        assert m is None and changed == {"other_nodes": 1}
    elif name is None:
        assert m is None and changed == {"errors": 1, "unknown_ids": 1}
    elif len(data) != _CAN_SIZES[name]:
        assert m is None and changed == {"errors": 1, "length_errors": 1}
    elif name in ("STATE_A", "HELLO_A"):
        assert m is None and changed == {}                 # waits for the rest
    elif name in ("STATE_B", "STATE_C", "HELLO_B"):
        assert m is None and changed == {"errors": 1, "incomplete": 1}
    elif (name == "COMMAND" and data[1] & 0x7F == 0) or (name.startswith("CONFIG") and
                                                         data[0] | data[1] == 0):
        assert m is None and changed == {"errors": 1, "value_errors": 1}   # scale 0, rate 0
    else:
        assert m is not None and changed == {"frames": 1}
        assert P.can_encode(m, node, to_device=_TO_DEVICE.get(name)) == [(arb, bytes(data))]
        if name == "COMMAND":
            assert (m.seq, m.scale, m.enable) == (data[0], data[1] & 0x7F, bool(data[1] & 0x80))
            assert (m.motor1, m.motor2, m.motor3) == tuple(
                int.from_bytes(data[i:i + 2], "little", signed=True) for i in (2, 4, 6))


i24s = st.integers(-2**23, 2**23 - 1)
can_messages = message_strategy(i24s)


def _can_wire(msg):
    """What CAN carries of a message: seq mod 256 (STATE, COMMAND), t_us mod 2**24 (STATE)."""
    if isinstance(msg, P.State):
        return msg._replace(seq=msg.seq & 0xFF, t_us=msg.t_us & 0xFFFFFF)
    if isinstance(msg, P.Command):
        return msg._replace(seq=msg.seq & 0xFF)
    return msg


@FAST
@given(st.lists(can_messages, max_size=8), st.integers(0, 15), st.data())
def test_can_messages_round_trip_through_invalid_frames_between_their_parts(msgs, node, data):
    """Valid messages of one node, with frames of other nodes, unknown IDs and wrong lengths
    between any two frames (also inside a STATE or HELLO): the decoder gives exactly the
    messages, in order, and counts each invalid frame once."""
    others = [n for n in range(16) if n != node]
    frames, n_other, n_bad = [], 0, 0
    unknown = sorted(set(range(0, 0x800, 0x10)) - set(P.CAN_BASE.values()))
    for msg in msgs:
        for frame in P.can_encode(msg, node):
            for _ in range(data.draw(st.integers(0, 2), label="junk")):
                kind = data.draw(st.sampled_from(["node", "unknown", "length"]), label="kind")
                if kind == "node":
                    base = data.draw(st.sampled_from(sorted(P.CAN_BASE.values())), label="base")
                    frames.append((base + data.draw(st.sampled_from(others)), b"\x01" * 8))
                    n_other += 1
                elif kind == "unknown":
                    frames.append((data.draw(st.sampled_from(unknown)) + node, b"\x02" * 8))
                    n_bad += 1
                else:
                    name = data.draw(st.sampled_from(sorted(_CAN_SIZES)), label="name")
                    size = data.draw(st.integers(0, 8).filter(lambda k: k != _CAN_SIZES[name]))
                    frames.append((P.CAN_BASE[name] + node, b"\x03" * size))
                    n_bad += 1
            frames.append(frame)
    dec = P.CanDecoder(node)
    out = [m for m in (dec.feed(a, d) for a, d in frames) if m is not None]
    assert out == [_can_wire(m) for m in msgs]
    assert dec.counters() == {"frames": len(msgs), "errors": n_bad,
                              "length_errors": dec.length_errors, "unknown_ids": dec.unknown_ids,
                              "value_errors": 0, "incomplete": 0, "other_nodes": n_other}
    assert dec.length_errors + dec.unknown_ids == n_bad


@FAST
@given(st.builds(P.State, u32, u32, i24s, i24s, i24s, u16, u16, u16, u8, u8), st.integers(0, 15),
       st.sampled_from(["b_seq", "c_seq", "no_a", "no_b", "a_twice"]), st.integers(1, 255))
def test_a_state_whose_parts_disagree_is_dropped_and_the_next_one_decodes(state, node, fault, d):
    a, b, c = P.can_encode(state, node)
    bump = lambda f: (f[0], bytes(((f[1][0] + d) & 0xFF,)) + f[1][1:])   # another seq byte
    frames = {"b_seq": [a, bump(b), c], "c_seq": [a, b, bump(c)], "no_a": [b, c],
              "no_b": [a, c], "a_twice": [a, a, b, c]}[fault]
    nxt = state._replace(seq=(state.seq + 1) & 0xFFFFFFFF)
    dec = P.CanDecoder(node)
    out = [dec.feed(i, x) for i, x in frames + P.can_encode(nxt, node)]
    got = [m for m in out if m is not None]
    if fault == "a_twice":       # the repeated A restarts the STATE: it still completes
        assert got == [_can_wire(state), _can_wire(nxt)]
    else:
        assert got == [_can_wire(nxt)]
    # each orphaned part is counted: B without its A, and then C without its B
    orphans = {"b_seq": 2, "c_seq": 1, "no_a": 2, "no_b": 1, "a_twice": 1}[fault]
    assert dec.incomplete == dec.errors == orphans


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
    from hapticbridge.sim.firmware import FirmwareCore
    core = FirmwareCore(seed=0)
    dec = P.FrameDecoder()
    out = []
    for seq, (garbage, m1) in enumerate(chunks):
        stream = garbage + b"\x00" + P.encode(P.Command(seq, m1, 0, 0, 20, True))
        for msg in dec.feed(stream):
            core.handle(msg, 0, out)
    assert core.torque == pytest.approx((chunks[-1][1] * 20e-6, 0.0, 0.0), abs=1e-12)
    assert core.commands >= len(chunks)
