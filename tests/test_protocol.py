"""The Python codec against the golden vectors, the spec's rules and the DBC."""
from __future__ import annotations

import binascii
import json
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from hapticbridge import protocol as P
from hapticbridge.errors import CommandError, TransportError

ROOT = Path(__file__).resolve().parent.parent
FW = ROOT / "firmware_protocol"
SERIAL = json.loads((FW / "vectors" / "serial.json").read_text())
CAN = json.loads((FW / "vectors" / "can.json").read_text())
TYPES = {"HELLO": P.Hello, "STATE": P.State, "COMMAND": P.Command, "HEARTBEAT": P.Heartbeat,
         "FAULT": P.Fault, "CONFIG": P.Config, "GET_INFO": P.GetInfo}


def _msg(vec):
    fields = dict(vec["fields"])
    if vec["message"] == "COMMAND":
        fields["enable"] = bool(fields["enable"])
    return TYPES[vec["message"]](**fields)


@pytest.mark.parametrize("vec", SERIAL["vectors"], ids=lambda v: v["name"])
def test_serial_vector_encodes_and_decodes(vec):
    msg = _msg(vec)
    assert P.encode_payload(msg).hex() == vec["payload"]
    assert P.encode(msg).hex() == vec["frame"]
    assert P.decode_frame(bytes.fromhex(vec["frame"])) == msg


@pytest.mark.parametrize("vec", SERIAL["invalid"], ids=lambda v: v["name"])
def test_invalid_vector_is_refused_with_its_kind(vec):
    with pytest.raises(P.FrameError) as info:
        P.decode_frame(bytes.fromhex(vec["frame"]))
    assert info.value.kind == vec["error"]


def test_framing_is_cobs_of_payload_and_crc_with_a_zero_delimiter():
    msg = P.State(0, 0, 0, 0, 0, 0, 0, 0, 0, 0)  # payload full of zero bytes
    frame = P.encode(msg)
    assert frame[-1] == 0 and 0 not in frame[:-1]
    raw = __import__("cobs.cobs", fromlist=["decode"]).decode(frame[:-1])
    payload, crc = raw[:-2], int.from_bytes(raw[-2:], "little")
    assert payload[0] == P.STATE and len(payload) == 29
    assert crc == binascii.crc_hqx(payload, 0xFFFF) == P.crc16(payload)


def test_crc_is_ccitt_false():
    assert P.crc16(b"123456789") == 0x29B1  # the catalogue check value of CRC-16/CCITT-FALSE


def test_state_fast_path_equals_generic_encoder_and_wraps_counters():
    generic = P.encode(P.State(5, 2**32 - 1, -7, 8, 9, 10, 11, 12, 3, 1))
    assert P.encode_state(5 + 2**32, 2**32 - 1, -7, 8, 9, 10, 11, 12, 3, 1) == generic
    cmd = P.encode(P.Command(9, -300, 0, 300, 20, True))
    assert P.encode_command(9, -300, 0, 300, 20, True) == cmd


@pytest.mark.parametrize("bad", [
    P.Command(0, 40000, 0, 0, 20, True),      # motor beyond int16
    P.Command(0, 0, 0, 0, 0, True),           # scale 0
    P.Command(0, 0, 0, 0, 128, True),         # scale beyond 7 bits
    P.Command(0, 1.5, 0, 0, 20, True),        # not an integer
    P.State(-1, 0, 0, 0, 0, 0, 0, 0, 0, 0),   # negative seq
    P.State(0, 0, 0, 0, 0, 70000, 0, 0, 0, 0),  # gimbal beyond u16
    P.Config(0, 10000, 0),                    # zero rate
])
def test_encoder_refuses_out_of_range_fields(bad):
    with pytest.raises(CommandError):
        P.encode(bad)


def test_fast_command_refuses_nan_and_out_of_range():
    with pytest.raises(CommandError):
        P.encode_command(0, 40000, 0, 0, 20, True)
    with pytest.raises(CommandError):
        P.encode_command(0, 0, 0, 0, 0, True)
    with pytest.raises((CommandError, TypeError)):
        P.encode_command(0, float("nan"), 0, 0, 20, True)


def test_major_version_mismatch_is_refused_clearly():
    P.check_version(P.Hello(1, 9, 1, 0, 15000, 1))   # a newer minor is fine
    future = next(v for v in SERIAL["vectors"] if v["name"] == "hello_future_major")
    hello = P.decode_frame(bytes.fromhex(future["frame"]))
    with pytest.raises(P.ProtocolVersionError, match=r"2\.3.*1\.0.*major") as info:
        P.check_version(hello)
    assert isinstance(info.value, TransportError)


def test_streaming_decoder_splits_joins_and_resynchronises():
    msgs = [P.State(i, i * 1000, i, -i, 2 * i, 1, 2, 3, 0, 1) for i in range(20)]
    stream = b"".join(P.encode(m) for m in msgs)
    dec = P.FrameDecoder()
    got = []
    for i in range(0, len(stream), 7):  # arbitrary chunking
        got += dec.feed(stream[i:i + 7])
    assert got == msgs and dec.errors == 0 and dec.frames == 20
    # garbage in the middle costs exactly the frame it touches
    dec = P.FrameDecoder()
    corrupted = bytearray(stream)
    corrupted[40] ^= 0xFF
    got = dec.feed(bytes(corrupted))
    assert len(got) == 19 and dec.errors == 1 and msgs[1] not in got
    # a long run without delimiters is discarded and decoding resumes
    dec = P.FrameDecoder()
    assert dec.feed(b"\x11" * 500) == []
    assert dec.oversize == 1
    assert dec.feed(b"\x00" + P.encode(msgs[3])) == [msgs[3]]


#: every name protocol.py exported before it became a package (messages, serial, can)
OLD_NAMES = """PROTOCOL_MAJOR PROTOCOL_MINOR PROTOCOL_VERSION HELLO STATE COMMAND HEARTBEAT FAULT CONFIG
GET_INFO Hello State Command Heartbeat Fault Config GetInfo Message MODEL_UNKNOWN MODEL_OMNI MODEL_TOUCH
MODEL_NAMES CAP_GIMBAL CAP_BUTTONS CAP_INKWELL CAP_FAULT_INJECTION STATUS_MOTORS_ON STATUS_WATCHDOG
STATUS_FAULT STATUS_BOOT STATUS_OVERRUN FAULT_WATCHDOG FAULT_OVERCURRENT FAULT_OVERTEMP FAULT_ENCODER
FAULT_BAD_CONFIG FAULT_BAD_COMMAND FAULT_REBOOT FAULT_NAMES fault_text CONFIG_CLEAR_FAULT DEFAULT_RATE_HZ
DEFAULT_WATCHDOG_US DEFAULT_TORQUE_SCALE MAX_FRAME crc16 encode_payload decode_payload encode_frame
decode_frame encode encode_state encode_command FrameError ProtocolVersionError check_version
FrameDecoder CAN_BASE CAN_NODE_MASK CAN_COMMAND can_encode CanDecoder unwrap message_name
iter_frames""".split()


def test_every_name_of_the_old_module_is_importable_from_the_package():
    missing = [n for n in OLD_NAMES if n not in P.__all__ or not hasattr(P, n)]
    assert missing == [] and len(set(P.__all__)) == len(P.__all__)


def test_message_ids_are_an_int_enum_with_the_wire_values():
    assert {m.name: int(m) for m in P.MsgId} == {"HELLO": 1, "STATE": 2, "COMMAND": 3, "HEARTBEAT": 4,
                                                  "FAULT": 5, "CONFIG": 6, "GET_INFO": 7}
    assert P.STATE is P.MsgId.STATE and P.STATE == 2 and isinstance(P.STATE, int)
    for name, cls in TYPES.items():
        assert P.message_name(cls(*[0] * len(cls._fields))) == name
        assert P.encode_payload(cls(*[1] * len(cls._fields)))[0] == P.MsgId[name]


def test_records_are_typed_named_tuples():
    """Each record declares its fields' types (editors and mypy check them); decoded records
    carry plain ints (and COMMAND's enable a bool), never enum members."""
    import typing
    for cls in TYPES.values():
        hints = typing.get_type_hints(cls)
        assert list(hints) == list(cls._fields)
        assert all(t is (bool if f == "enable" else int) for f, t in hints.items()), cls
    state = P.decode_frame(P.encode(P.State(1, 2, 3, 4, 5, 6, 7, 8, 9, 0)))
    assert type(state) is P.State and all(type(v) is int for v in state)
    cmd = P.decode_frame(P.encode(P.Command(1, 2, 3, 4, 20, True)))
    assert type(cmd.enable) is bool and type(cmd.scale) is int


def test_the_can_frame_tables_match_the_dbc():
    """One CAN mapping: who sends each frame (P.CAN_FROM_HOST, used by the host transport and
    the emulator's link alike), its ID and its length are those of firmware_protocol/omni.dbc."""
    assert P.CAN_FROM_HOST | P.CAN_FROM_DEVICE == set(P.CAN_BASE) == set(P.CAN_LENGTH)
    assert not P.CAN_FROM_HOST & P.CAN_FROM_DEVICE
    for m in DB.messages:
        assert m.frame_id == P.CAN_BASE[m.name] + 1 and m.length == P.CAN_LENGTH[m.name], m.name
        assert m.senders == ["HOST" if m.name in P.CAN_FROM_HOST else "OMNI"], m.name
    assert P.can_encode_command(300, 1, -2, 3, 20, True) == \
        P.can_encode(P.Command(300, 1, -2, 3, 20, True))[0][1]


def test_unwrap_extends_wrapping_counters():
    assert P.unwrap(250, 3, 8) == 259
    assert P.unwrap(259, 255, 8) == 255
    assert P.unwrap(2**24 - 10, 5, 24) == 2**24 + 5
    assert P.unwrap(0, 0, 32) == 0


# -- CAN ----------------------------------------------------------------------
DB = cantools.database.load_file(str(FW / "omni.dbc"))


@pytest.mark.parametrize("vec", CAN["vectors"], ids=lambda v: v["name"])
def test_can_vector_encodes_decodes_and_matches_the_dbc(vec):
    msg = _msg(vec)
    frames = P.can_encode(msg, vec["node"], to_device=vec["to_device"])
    assert [(i, d.hex()) for i, d in frames] == [(f["id"], f["data"]) for f in vec["frames"]]
    dec = P.CanDecoder(vec["node"])
    out = [m for m in (dec.feed(i, d) for i, d in frames) if m is not None]
    want = msg
    if isinstance(msg, P.State):
        want = msg._replace(seq=msg.seq & 0xFF, t_us=msg.t_us & 0xFFFFFF)
    elif isinstance(msg, P.Command):
        want = msg._replace(seq=msg.seq & 0xFF)
    assert out == [want] and dec.errors == 0
    # the DBC (written independently of the codec) decodes the same values
    merged = {}
    for arb, data in frames:
        merged.update(DB.decode_message(arb - vec["node"] + 1, data))
    for name, value in want._asdict().items():
        assert merged[name] == int(value), name


def test_can_decoder_drops_other_nodes_bad_lengths_and_broken_sequences():
    state = P.State(300, 5, 1, 2, 3, 4, 5, 6, 7, 0)
    a, b, c = P.can_encode(state, 2)
    dec = P.CanDecoder(2)
    assert dec.feed(a[0] - 2 + 3, a[1]) is None and dec.other_nodes == 1
    assert dec.feed(a[0], a[1][:5]) is None and dec.length_errors == 1
    assert dec.feed(0x7F2, b"") is None and dec.unknown_ids == 1
    a2, b2, c2 = P.can_encode(state._replace(seq=301), 2)
    dec.feed(*a)
    assert dec.feed(*b2) is None and dec.incomplete == 1     # parts of different states
    assert dec.feed(*c) is None                                 # C without A and B
    assert [dec.feed(*f) for f in (a2, b2, c2)][-1].seq == 301 & 0xFF
    assert dec.feed(P.CAN_BASE["COMMAND"] + 2, bytes(8)) is None and dec.value_errors == 1


def test_can_refuses_counts_beyond_int24_and_bad_nodes():
    with pytest.raises(CommandError, match="int24"):
        P.can_encode(P.State(0, 0, 2**23, 0, 0, 0, 0, 0, 0, 0))
    with pytest.raises(CommandError):
        P.can_encode(P.GetInfo(), node=16)


@pytest.mark.slow
def test_generated_files_are_up_to_date():
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_vectors.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
