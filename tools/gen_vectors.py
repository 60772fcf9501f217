"""Regenerate firmware_protocol/vectors/*.json and firmware_protocol/omni.dbc.

    python tools/gen_vectors.py            # write the files
    python tools/gen_vectors.py --check    # exit 1 if the committed files differ

The vectors are the golden frames: message fields → exact bytes on the wire,
produced by hapticbridge.protocol. The DBC is written from the signal table
below (an independent description of the CAN layout); the test suite checks
that cantools decodes our CAN frames with it to the same field values.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hapticbridge import protocol as P

ROOT = Path(__file__).resolve().parent.parent / "firmware_protocol"
I32_MIN, I32_MAX, U32_MAX = -2**31, 2**31 - 1, 2**32 - 1

#: (name, message, note) — edge cases on purpose: zero bytes, max values, negative counts
SERIAL_CASES = [
    ("hello_omni", P.Hello(1, 0, P.MODEL_OMNI, P.CAP_GIMBAL | P.CAP_BUTTONS | P.CAP_INKWELL,
                           15000, 0x00C0FFEE), "the emulator's HELLO"),
    ("hello_future_major", P.Hello(2, 3, P.MODEL_TOUCH, 0, 15000, 7),
     "a major-2 device: the host must refuse it"),
    ("state_zeros", P.State(0, 0, 0, 0, 0, 0, 0, 0, 0, 0), "all-zero payload: COBS code bytes only"),
    ("state_typical", P.State(1234, 1234000, 150, -2400, 3750, 2048, 1900, 2200, 1, 1),
     "a pose in range, button 1, motors on"),
    ("state_negative", P.State(7, 7000, -1, -15000, -123456, 1, 2, 3, 0, 0), "negative counts"),
    ("state_max", P.State(U32_MAX, U32_MAX, I32_MAX, I32_MAX, I32_MAX, 65535, 65535, 65535, 255, 255),
     "every field at its maximum"),
    ("state_min", P.State(0, 0, I32_MIN, I32_MIN, I32_MIN, 0, 0, 0, 0, 0), "int32 minimum counts"),
    ("state_watchdog", P.State(99, 99000, 10, 20, 30, 2048, 2048, 2048, 4,
                               P.STATUS_WATCHDOG | P.STATUS_BOOT), "watchdog tripped after boot, inkwell"),
    ("command_zero", P.Command(0, 0, 0, 0, 20, False), "motors off"),
    ("command_typical", P.Command(1234, 5000, -5000, 256, 20, True), "enabled, mixed signs"),
    ("command_extremes", P.Command(U32_MAX, 32767, -32768, -1, 127, True), "int16 extremes, max scale"),
    ("heartbeat", P.Heartbeat(42, P.STATUS_MOTORS_ON), ""),
    ("fault_watchdog", P.Fault(P.FAULT_WATCHDOG, 10500), "watchdog, 10.5 ms without a command"),
    ("fault_max", P.Fault(65535, U32_MAX), "vendor-specific code, max detail"),
    ("config_default", P.Config(1000, 10000, 0), "1 kHz, 10 ms watchdog"),
    ("config_clear", P.Config(500, 0, P.CONFIG_CLEAR_FAULT), "watchdog off (0), clear faults"),
    ("get_info", P.GetInfo(), "empty body"),
]


def _invalid_cases() -> list[dict]:
    good = P.encode(P.State(1, 2, 3, 4, 5, 6, 7, 8, 9, 0))
    raw = P.encode_payload(P.State(1, 2, 3, 4, 5, 6, 7, 8, 9, 0))
    out = []
    bad_crc = bytearray(good)
    bad_crc[5] ^= 0x01
    out.append(("bad_crc", bytes(bad_crc), "crc", "one bit flipped in the body"))
    out.append(("truncated", good[:10] + b"\x00", "cobs", "frame cut short"))
    short = raw[:-1]
    out.append(("wrong_length", P.encode_frame(short), "length", "STATE body one byte short, valid CRC"))
    out.append(("unknown_id", P.encode_frame(b"\x7f\x01\x02"), "unknown", "message ID 0x7f"))
    zero_scale = b"\x03" + bytes(4) + bytes(6) + b"\x80"
    out.append(("command_scale_zero", P.encode_frame(zero_scale), "value", "enable with scale 0"))
    out.append(("too_short", P.encode_frame(b"")[:-1] + b"\x00", "length", "CRC only, no ID"))
    out.append(("empty_after_cobs", b"\x01\x00", "length", "a valid COBS block of nothing"))
    out.append(("zero_code_inside", bytes.fromhex("0302") + b"\x00" + good[3:], "cobs",
                "a COBS block that runs past a delimiter: the first part is cut short"))
    return [{"name": n, "frame": f.hex(), "error": e, "note": note} for n, f, e, note in out]


def _fields(msg) -> dict:
    return {k: (int(v) if not isinstance(v, bool) else int(v)) for k, v in zip(msg._fields, msg)}


def serial_vectors() -> dict:
    vecs = []
    for name, msg, note in SERIAL_CASES:
        vecs.append({"name": name, "message": P.message_name(msg), "note": note,
                     "fields": _fields(msg), "payload": P.encode_payload(msg).hex(),
                     "frame": P.encode(msg).hex()})
    return {"protocol": P.PROTOCOL_VERSION,
            "framing": "frame = COBS(payload || crc16_le(payload)) || 00; payload = id || body",
            "vectors": vecs, "invalid": _invalid_cases()}


def can_vectors() -> dict:
    vecs = []
    for name, msg, note in SERIAL_CASES:
        if isinstance(msg, P.State) and not all(-2**23 <= e < 2**23 for e in (msg.enc1, msg.enc2, msg.enc3)):
            continue  # the CAN mapping carries int24 counts
        for node in ((1, 15) if name in ("state_typical", "command_typical") else (1,)):
            to_dev = isinstance(msg, (P.Config, P.Command, P.GetInfo))
            frames = P.can_encode(msg, node, to_device=to_dev)
            vecs.append({"name": f"{name}_node{node}", "message": P.message_name(msg), "note": note,
                         "node": node, "to_device": to_dev, "fields": _fields(msg),
                         "frames": [{"id": i, "data": d.hex()} for i, d in frames]})
    return {"protocol": P.PROTOCOL_VERSION,
            "mapping": "arbitration id = base + node (0..15); STATE seq mod 256, t_us mod 2**24",
            "vectors": vecs}


# -- the DBC: (frame, [(signal, start bit, bits, signed, unit, comment)]); the sender, the
# ID and the length are the protocol's (P.CAN_FROM_HOST, P.CAN_BASE, P.CAN_LENGTH) ------
DBC_FRAMES = [
    ("FAULT", [("code", 0, 16, False, "", "fault code"), ("detail", 16, 32, False, "", "")]),
    ("COMMAND", [("seq", 0, 8, False, "", "low byte of the state seq echoed"),
                 ("scale", 8, 7, False, "uNm/count", "torque scale"),
                 ("enable", 15, 1, False, "", "1 = motors on"),
                 ("motor1", 16, 16, True, "counts", ""), ("motor2", 32, 16, True, "counts", ""),
                 ("motor3", 48, 16, True, "counts", "")]),
    ("STATE_A", [("seq", 0, 8, False, "", ""), ("enc1", 8, 24, True, "counts", "waist"),
                 ("enc2", 32, 24, True, "counts", "shoulder"),
                 ("buttons", 56, 8, False, "", "")]),
    ("STATE_B", [("seq", 0, 8, False, "", ""), ("enc3", 8, 24, True, "counts", "elbow"),
                 ("gimbal1", 32, 16, False, "counts", ""), ("gimbal2", 48, 16, False, "counts", "")]),
    ("STATE_C", [("seq", 0, 8, False, "", ""), ("gimbal3", 8, 16, False, "counts", ""),
                 ("t_us", 24, 24, False, "us", "device time mod 2^24"),
                 ("status", 48, 8, False, "", "status flags")]),
    ("CONFIG", [("rate_hz", 0, 16, False, "Hz", ""), ("watchdog_us", 16, 32, False, "us", ""),
                ("flags", 48, 8, False, "", "bit0 clear fault")]),
    ("CONFIG_ACK", [("rate_hz", 0, 16, False, "Hz", ""), ("watchdog_us", 16, 32, False, "us", ""),
                    ("flags", 48, 8, False, "", "")]),
    ("HELLO_A", [("major", 0, 8, False, "", ""), ("minor", 8, 8, False, "", ""),
                 ("model", 16, 8, False, "", "1 OMNI, 2 TOUCH"),
                 ("capabilities", 24, 8, False, "", ""),
                 ("counts_per_rev", 32, 32, False, "counts", "")]),
    ("HELLO_B", [("serial", 0, 32, False, "", "serial number")]),
    ("GET_INFO", []),
    ("HEARTBEAT", [("counter", 0, 32, False, "", ""), ("status", 32, 8, False, "", "")]),
    ("HEARTBEAT_HOST", [("counter", 0, 32, False, "", ""), ("status", 32, 8, False, "", "")]),
]


def dbc_text(node: int = 1) -> str:
    lines = [f'VERSION "hapticbridge firmware protocol {P.PROTOCOL_VERSION} node {node}"', "",
             "NS_ :", "    CM_", "", "BS_:", "", "BU_: HOST OMNI", ""]
    comments = []
    for name, sigs in DBC_FRAMES:
        fid = P.CAN_BASE[name] + node
        sender = "HOST" if name in P.CAN_FROM_HOST else "OMNI"
        lines.append(f"BO_ {fid} {name}: {P.CAN_LENGTH[name]} {sender}")
        receiver = "HOST" if sender == "OMNI" else "OMNI"
        for sname, start, bits, signed, unit, comment in sigs:
            if signed:
                lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
            else:
                lo, hi = 0, (1 << bits) - 1
            lines.append(f' SG_ {sname} : {start}|{bits}@1{"-" if signed else "+"} (1,0) '
                         f'[{lo}|{hi}] "{unit}" {receiver}')
            if comment:
                comments.append(f'CM_ SG_ {fid} {sname} "{comment}";')
        lines.append("")
    lines.append(f'CM_ "hapticbridge firmware protocol {P.PROTOCOL_VERSION}, CAN mapping for node {node}. '
                 f'Arbitration id = base + node; regenerate for another node with '
                 f'tools/gen_vectors.py --dbc-node N. See PROTOCOL.md.";')
    lines.extend(comments)
    return "\n".join(lines) + "\n"


def outputs(node: int = 1) -> dict[Path, str]:
    dump = lambda d: json.dumps(d, indent=1) + "\n"  # noqa: E731
    return {ROOT / "vectors" / "serial.json": dump(serial_vectors()),
            ROOT / "vectors" / "can.json": dump(can_vectors()),
            ROOT / "omni.dbc": dbc_text(node)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare instead of writing")
    ap.add_argument("--dbc-node", type=int, default=1, help="node ID the DBC is written for")
    ap.add_argument("--dbc-out", type=Path, help="write only the DBC, to this path")
    args = ap.parse_args(argv)
    if args.dbc_out:
        args.dbc_out.write_text(dbc_text(args.dbc_node))
        return 0
    stale = []
    for path, text in outputs(args.dbc_node).items():
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(str(path.relative_to(ROOT.parent)))
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    if stale:
        print("stale:", ", ".join(stale), "(run tools/gen_vectors.py)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
