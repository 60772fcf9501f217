"""Benchmark the firmware protocol: codec cost, round trips, fresh-frame service.

    python tools/bench_protocol.py                 # full: 60 s service run
    python tools/bench_protocol.py --quick         # a few seconds in all
    python tools/bench_protocol.py --seconds 20 --json out.json

1. Encode + decode per frame (STATE and COMMAND through the streaming
   decoder); baseline: the same framing with a pure-Python COBS, as written
   without the ``cobs`` C extension. Target ≤ 3 µs.
2. Round trip host → emulator → host (HEARTBEAT echo) over a pty (emulator in
   its own process) and over the python-can virtual bus (in-process);
   baseline: the pty round trip reading one byte at a time.
3. Fraction of 1 kHz ticks served by a fresh state frame on a pty over
   ``--seconds`` of device time (target ≥ 99.9 %).

Prints one JSON document, then a human summary. Medians and ratios are
measured in the same run; absolute numbers depend on the machine's load.
"""
from __future__ import annotations

import argparse
import binascii
import json
import os
import statistics
import struct
import sys
import time

import hapticbridge as hb
from hapticbridge import protocol as P
from hapticbridge.errors import TransportError
from hapticbridge.transports.base import parse_url, transport_class
from hapticbridge.types import MotorCommand, RawSample


def _pct(xs, q):
    xs = sorted(xs)
    if not xs:
        return float("nan")
    return xs[min(len(xs) - 1, int(q * (len(xs) - 1) + 0.5))]


def _py_cobs_encode(data: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def _py_cobs_decode(data: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(data):
        code = data[i]
        out += data[i + 1:i + code]
        i += code
        if code < 255 and i < len(data):
            out.append(0)
    return bytes(out)


_STATE = struct.Struct("<IIiiiHHHBB")


def _baseline_roundtrip(seq: int) -> tuple:
    payload = b"\x02" + _STATE.pack(seq, seq * 1000, 150, -2400, 3750, 2048, 1900, 2200, 1, 1)
    crc = binascii.crc_hqx(payload, 0xFFFF)
    frame = _py_cobs_encode(payload + crc.to_bytes(2, "little")) + b"\x00"
    raw = _py_cobs_decode(frame[:-1])
    assert binascii.crc_hqx(raw[:-2], 0xFFFF) == int.from_bytes(raw[-2:], "little")
    return _STATE.unpack_from(raw, 1)


def bench_codec(n: int) -> dict:
    dec = P.FrameDecoder()
    enc_state, enc_cmd, feed = P.encode_state, P.encode_command, dec.feed
    perf = time.perf_counter_ns

    def ours(k: int) -> float:
        t0 = perf()
        for i in range(k):
            feed(enc_state(i, i * 1000, 150, -2400, 3750, 2048, 1900, 2200, 1, 1))
        return (perf() - t0) / k / 1000

    def ours_cmd(k: int) -> float:
        t0 = perf()
        for i in range(k):
            feed(enc_cmd(i, 1200, -300, 45, 20, True))
        return (perf() - t0) / k / 1000

    def base(k: int) -> float:
        t0 = perf()
        for i in range(k):
            _baseline_roundtrip(i)
        return (perf() - t0) / k / 1000

    reps = 15
    batch = max(100, n // reps)
    s = [ours(batch) for _ in range(reps)]
    c = [ours_cmd(batch) for _ in range(reps)]
    b = [base(batch) for _ in range(reps)]
    assert dec.errors == 0
    med_s, med_c, med_b = statistics.median(s), statistics.median(c), statistics.median(b)
    return {"state_encode_decode_us_p50": round(med_s, 3), "command_encode_decode_us_p50": round(med_c, 3),
            "baseline_pure_python_cobs_us_p50": round(med_b, 3),
            "speedup_vs_baseline": round(med_b / med_s, 2), "target_us": 3.0,
            "meets_target": med_s <= 3.0 and med_c <= 3.0, "frames_per_rep": batch, "reps": reps}


def _rtt_heartbeats(t, n: int) -> list:
    s = RawSample()
    rtts = []
    for _ in range(n):
        before = len(t.heartbeat_rtts)
        t.send_heartbeat()
        guard = time.perf_counter() + 1.0
        while len(t.heartbeat_rtts) == before and time.perf_counter() < guard:
            try:
                t.read(s, 0.01)
            except TransportError:
                pass
        if len(t.heartbeat_rtts) > before:
            rtts.append(t.heartbeat_rtts[-1] * 1e6)
    return rtts


def _summ(xs) -> dict:
    return {"n": len(xs), "p50_us": round(_pct(xs, 0.5), 1), "p99_us": round(_pct(xs, 0.99), 1),
            "max_us": round(max(xs), 1) if xs else None}


def _raw_rtt(port: str, n: int, bulk: bool) -> list:
    """The HEARTBEAT echo on a bare pyserial port: read in bulk (select + in_waiting)
    or one byte at a time (the baseline: what ``read_until`` does)."""
    import select
    import serial
    ser = serial.serial_for_url(port, timeout=0.5)
    rtts = []
    try:
        ser.write(P.encode(P.Config(1000, 0, P.CONFIG_CLEAR_FAULT)))
        time.sleep(0.05)
        ser.reset_input_buffer()
        for i in range(n):
            want = P.encode(P.Heartbeat(0x5A000000 + i, 0))
            t0 = time.perf_counter()
            ser.write(want)
            buf = bytearray()
            guard = t0 + 1.0
            found = False
            dec = P.FrameDecoder()
            while bulk and not found and time.perf_counter() < guard:
                select.select([ser.fileno()], [], [], 0.1)
                for m in dec.feed(ser.read(ser.in_waiting or 1)):
                    found = found or (isinstance(m, P.Heartbeat) and m.counter == 0x5A000000 + i)
            while not bulk and not found and time.perf_counter() < guard:
                b = ser.read(1)
                if not b:
                    continue
                if b != b"\x00":
                    buf += b
                    continue
                try:
                    m = P.decode_frame(bytes(buf))
                except P.FrameError:
                    m = None
                buf.clear()
                found = isinstance(m, P.Heartbeat) and m.counter == 0x5A000000 + i
            if found:
                rtts.append((time.perf_counter() - t0) * 1e6)
    finally:
        ser.close()
    return rtts


def bench_rtt_pty(n: int) -> dict:
    with hb.emulate("pty") as emu:
        t = transport_class("serial")(parse_url(emu.url + "?watchdog_ms=0&link_timeout=1"))
        t.open()
        try:
            ours = _rtt_heartbeats(t, n)
        finally:
            t.close()
        port = emu.url[len("serial:"):]
        raw_bulk = _raw_rtt(port, max(50, n // 2), bulk=True)
        base = _raw_rtt(port, max(50, n // 2), bulk=False)
    o, rb, b = _summ(ours), _summ(raw_bulk), _summ(base)
    return {"transport": o, "raw_bulk_read": rb, "baseline_byte_at_a_time": b,
            "p50_ratio_baseline_over_raw_bulk": round(b["p50_us"] / rb["p50_us"], 2) if raw_bulk and base else None}


def bench_rtt_can(n: int) -> dict:
    with hb.emulate("can:virtual:hbbench?node=1") as emu:
        t = transport_class("can")(parse_url(emu.url + "&watchdog_ms=0&link_timeout=1"))
        t.open()
        try:
            ours = _rtt_heartbeats(t, n)
        finally:
            t.close()
    return {"virtual_bus_in_process": _summ(ours)}


def _host_rt(on: bool):
    """SCHED_FIFO for this thread (opt-in); returns (active, error, previous policy)."""
    if not on:
        return False, "off", None
    try:
        prev = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(30))
        return True, None, prev
    except (AttributeError, OSError) as exc:
        return False, str(exc), None


def _host_rt_off(prev) -> None:
    if prev is not None:
        os.sched_setscheduler(0, prev[0], prev[1])


def bench_service(seconds: float, rt: bool) -> dict:
    """Device-clocked loop on a pty: each tick reads the next STATE and answers it."""
    with hb.emulate("pty", rt=rt) as emu:
        emu_rt = emu.status()
        host_rt, host_rt_error, prev = _host_rt(rt)
        t = transport_class("serial")(parse_url(emu.url + "?watchdog_ms=100&link_timeout=0.5"))
        t.open()
        s, c = RawSample(), MotorCommand()
        served = 0
        first_t = None
        gaps = []
        last_wall = None
        errors = 0
        try:
            while True:
                try:
                    fresh = t.read(s, 0.05)
                except TransportError:
                    errors += 1
                    continue
                if not fresh:
                    continue
                now = time.perf_counter()
                if last_wall is not None:
                    gaps.append((now - last_wall) * 1e6)
                last_wall = now
                if first_t is None:
                    first_t, first_seq = s.t, s.seq
                served += 1
                c.values[:] = [0, 0, 0]
                c.enable, c.seq = False, s.seq
                t.write(c)
                if s.t - first_t >= seconds:
                    break
            stats = t.link_stats()
        finally:
            _host_rt_off(prev)
            t.close()
    expected = s.seq - first_seq + 1
    frac = served / expected
    return {"seconds_device_time": round(s.t - first_t, 3), "ticks_expected": expected,
            "ticks_served_fresh": served, "fraction_fresh": round(frac, 6), "target": 0.999,
            "meets_target": frac >= 0.999, "lost": stats["lost"], "skipped_late": stats["skipped"],
            "errors": errors, "interarrival_p50_us": round(_pct(gaps, 0.5), 1),
            "interarrival_p99_us": round(_pct(gaps, 0.99), 1),
            "interarrival_max_us": round(max(gaps), 1) if gaps else None,
            "host_sched_fifo": host_rt, "host_rt_error": host_rt_error,
            "emulator_sched_fifo": emu_rt["rt_active"], "emulator_rt_error": emu_rt["rt_error"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="firmware protocol benchmark (JSON + summary)")
    ap.add_argument("--seconds", type=float, default=60.0, help="service run length, device time (s)")
    ap.add_argument("--quick", action="store_true", help="short runs everywhere (~10 s in all)")
    ap.add_argument("--json", help="also write the JSON here")
    ap.add_argument("--no-rt", action="store_true",
                    help="do not ask for SCHED_FIFO (the service run uses it when permitted)")
    args = ap.parse_args(argv)
    seconds = min(args.seconds, 3.0) if args.quick else args.seconds
    n_codec = 20_000 if args.quick else 200_000
    n_rtt = 300 if args.quick else 2000
    result = {"codec": bench_codec(n_codec), "rtt_pty": bench_rtt_pty(n_rtt),
              "rtt_can": bench_rtt_can(n_rtt), "service_pty": bench_service(seconds, rt=not args.no_rt),
              "python": sys.version.split()[0], "quick": args.quick}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    c, rp, rc, sv = result["codec"], result["rtt_pty"], result["rtt_can"], result["service_pty"]
    print("\nsummary")
    print(f"  codec: STATE encode+decode {c['state_encode_decode_us_p50']} µs, COMMAND "
          f"{c['command_encode_decode_us_p50']} µs (target ≤ 3 µs); pure-Python COBS baseline "
          f"{c['baseline_pure_python_cobs_us_p50']} µs ({c['speedup_vs_baseline']}× slower)")
    b, o, rb = rp["baseline_byte_at_a_time"], rp["transport"], rp["raw_bulk_read"]
    print(f"  pty round trip through the serial transport: p50 {o['p50_us']} µs, p99 {o['p99_us']} µs, "
          f"max {o['max_us']} µs; bare port, bulk reads p50 {rb['p50_us']} µs vs one byte at a time "
          f"p50 {b['p50_us']} µs ({rp['p50_ratio_baseline_over_raw_bulk']}×)")
    v = rc["virtual_bus_in_process"]
    print(f"  CAN virtual bus round trip: p50 {v['p50_us']} µs, p99 {v['p99_us']} µs, max {v['max_us']} µs")
    print(f"  pty service: {sv['ticks_served_fresh']}/{sv['ticks_expected']} ticks fresh over "
          f"{sv['seconds_device_time']} s = {100 * sv['fraction_fresh']:.3f} % (target ≥ 99.9 %); "
          f"lost {sv['lost']}, late {sv['skipped_late']}; SCHED_FIFO host {sv['host_sched_fifo']}, "
          f"emulator {sv['emulator_sched_fifo']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
