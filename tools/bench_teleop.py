#!/usr/bin/env python3
"""Benchmark the teleop link and the bilateral loop.

- one-way latency on loopback UDP, leader packets at 1 kHz to a receiver in
  another process (p50/p99/max, µs; CLOCK_MONOTONIC is system-wide), against
  a raw-socket baseline of the same size measured in the same run;
- sustained packets per second (send as fast as possible, count accepted);
- encode and verify cost per packet (µs), and a session's set-up (the
  follower's REPLY, the leader's check of it, the HKDF of the session keys);
- tracking RMS error of the follower on two lock-step simulated OMNIs, the
  leader's hand tracing a 1 Hz, 30 mm circle, at 0 and 100 ms round trip.

    python tools/bench_teleop.py [--seconds 5] [--quick] [--json-only]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import sys
import time

from hapticbridge.teleop import KIND_FOLLOWER, KIND_LEADER, Link, PacketCodec, UdpEndpoint
from hapticbridge.teleop.handshake import HandshakeCodec
from hapticbridge.teleop.packet import PACKET_SIZE

KEY = os.urandom(32)


def _pct(xs, q):
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def _receiver(conn, raw: bool, key: bytes, seconds: float) -> None:
    """Receive until ``seconds`` of silence-bounded time; report latencies (s) or counts."""
    if raw:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        conn.send(s.getsockname())
        lat, n = [], 0
        s.settimeout(0.5)
        end = time.monotonic() + seconds + 2.0
        while time.monotonic() < end:
            try:
                data = s.recv(PACKET_SIZE + 64)
            except socket.timeout:
                if n:
                    break
                continue
            n += 1
            lat.append(time.monotonic() - float.fromhex(data[:24].decode().strip()))
        conn.send((lat, n, n))
        return
    ep = UdpEndpoint(("127.0.0.1", 0))
    link = Link(ep, kind=KIND_FOLLOWER, key=key)
    conn.send(ep.address)
    lat = []
    end = time.monotonic() + seconds + 2.0
    while time.monotonic() < end:
        if not ep.wait(0.5):
            if link.counters["accepted"]:
                break
            continue
        before = link.counters["accepted"]
        link.poll()
        if link.counters["accepted"] > before and link.last_one_way_wall is not None:
            lat.append(link.last_one_way_wall)
    conn.send((lat, link.counters["received"], link.counters["accepted"]))


def _start(raw: bool, seconds: float):
    parent, child = mp.Pipe()
    p = mp.Process(target=_receiver, args=(child, raw, KEY, seconds), daemon=True)
    p.start()
    addr = parent.recv()
    return p, parent, tuple(addr)


def _connected_leader(addr) -> Link:
    """A leader Link to the receiver at ``addr``, its session set up (the handshake is not timed)."""
    link = Link(UdpEndpoint(("127.0.0.1", 0)), kind=KIND_LEADER, peer=addr, key=KEY)
    if not link.wait_established(10.0):
        raise SystemExit("bench_teleop: no session with the receiver process within 10 s")
    return link


def latency(seconds: float, raw: bool) -> dict:
    """Packets at 1 kHz (absolute deadlines) to the receiver process."""
    p, conn, addr = _start(raw, seconds)
    n = int(seconds * 1000)
    if raw:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        pad = b" " * (PACKET_SIZE - 24)
    else:
        link = _connected_leader(addr)
    t0 = time.monotonic()
    for i in range(n):
        deadline = t0 + i * 0.001
        while True:
            d = deadline - time.monotonic()
            if d <= 0:
                break
            if d > 0.0002:
                time.sleep(d - 0.0002)
        if raw:
            s.sendto(time.monotonic().hex().ljust(24).encode() + pad, addr)   # the send time, as text
        else:
            link.send(i * 0.001, (0.1, 0.0, 0.05), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    lat, received, accepted = conn.recv()
    p.join(5)
    us = [x * 1e6 for x in lat]
    return {"packets": n, "received": received, "accepted": accepted,
            "p50_us": _pct(us, 0.5), "p99_us": _pct(us, 0.99), "max_us": max(us) if us else float("nan")}


def throughput(seconds: float) -> dict:
    """Send as fast as possible for ``seconds``; how many the receiver accepted per second."""
    p, conn, addr = _start(False, seconds)
    link = _connected_leader(addr)
    t0 = time.monotonic()
    sent = 0
    while time.monotonic() - t0 < seconds:
        for _ in range(50):
            link.send(0.0, (0.1, 0.0, 0.05), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        sent += 50
        time.sleep(0)                        # let the receiver in on 2 cores
    dt = time.monotonic() - t0
    _, received, accepted = conn.recv()
    p.join(5)
    return {"sent_per_s": sent / dt, "accepted_per_s": accepted / dt, "loss_fraction": 1 - accepted / max(1, sent)}


def codec_cost(n: int) -> dict:
    c = PacketCodec(KEY)
    args = (KIND_LEADER, 1, 1, 0.0, 0.0, 0.1, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0.0)
    t = time.perf_counter()
    for _ in range(n):
        data = c.encode(*args)
    enc = (time.perf_counter() - t) / n * 1e6
    data = bytes(data)
    t = time.perf_counter()
    for _ in range(n):
        c.decode(data)
    dec = (time.perf_counter() - t) / n * 1e6
    h = HandshakeCodec(KEY)
    nl, nf = os.urandom(16), os.urandom(16)
    m = max(100, n // 20)
    t = time.perf_counter()
    for _ in range(m):
        h.decode(h.reply(1, nl, nf))
        h.session_keys(nl, nf)
    setup = (time.perf_counter() - t) / m * 1e6
    return {"encode_us": enc, "verify_decode_us": dec, "session_setup_us": setup}


def tick_cost(ticks: int) -> dict:
    """Median time of one servo tick (µs) of each side with teleop, against the same device alone."""
    import hapticbridge as hb
    from hapticbridge.teleop.demo import TeleopRig

    def per_tick(dev, n):
        ts = []
        for _ in range(n):
            t = time.perf_counter_ns()
            dev.run(dev.period)
            ts.append((time.perf_counter_ns() - t) / 1e3)
        return _pct(ts, 0.5)

    with hb.open("mock://?realtime=0&hand=none&tremor=0") as d:
        d.run(0.01)
        d.hold()
        alone = per_tick(d, ticks)
    with TeleopRig(wall=None) as rig:
        rig.run(0.05)
        leader = per_tick(rig.leader_dev, ticks // 2)
        follower = per_tick(rig.follower_dev, ticks // 2)
    return {"device_alone_us": alone, "leader_us": leader, "follower_us": follower,
            "leader_ratio": leader / alone, "follower_ratio": follower / alone}


def tracking(seconds: float) -> dict:
    from hapticbridge.teleop.demo import run_demo
    out = {}
    for rtt in (0.0, 0.1):
        r = run_demo(seconds=seconds, path="circle", radius=0.03, freq=1.0, delay=rtt)
        out[f"{int(rtt * 1e3)}ms"] = {"tracking_rms_mm": r["tracking_rms_mm"],
                                     "tracking_rms_delay_compensated_mm": r["tracking_rms_delay_compensated_mm"],
                                     "network_energy_min_J": r["network_energy_min_J"]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of each network measurement")
    ap.add_argument("--quick", action="store_true", help="1 s measurements (a smoke run)")
    ap.add_argument("--json-only", action="store_true")
    a = ap.parse_args(argv)
    secs = 1.0 if a.quick else a.seconds
    res = {"seconds": secs}
    res["latency_raw_socket"] = latency(secs, raw=True)
    res["latency_link"] = latency(secs, raw=False)
    res["latency_ratio_p50"] = res["latency_link"]["p50_us"] / res["latency_raw_socket"]["p50_us"]
    res["throughput"] = throughput(secs)
    res["codec"] = codec_cost(20000 if not a.quick else 5000)
    res["tick_cost"] = tick_cost(4000 if not a.quick else 1000)
    res["tracking_circle_30mm_1Hz"] = tracking(3.0 if a.quick else 6.0)
    print(json.dumps(res))
    if not a.json_only:
        lr, ll = res["latency_raw_socket"], res["latency_link"]
        tr = res["tracking_circle_30mm_1Hz"]
        print(f"\none-way loopback latency at 1 kHz: link p50 {ll['p50_us']:.0f} µs, p99 {ll['p99_us']:.0f} µs, "
              f"max {ll['max_us']:.0f} µs (target p99 <= 1000 µs); raw socket p50 {lr['p50_us']:.0f} µs, "
              f"p99 {lr['p99_us']:.0f} µs; link/raw p50 ×{res['latency_ratio_p50']:.2f}; "
              f"{ll['accepted']}/{ll['packets']} accepted", file=sys.stderr)
        print(f"sustained: {res['throughput']['accepted_per_s']:.0f} packets/s accepted "
              f"({res['throughput']['sent_per_s']:.0f}/s sent); encode {res['codec']['encode_us']:.1f} µs, "
              f"verify+decode {res['codec']['verify_decode_us']:.1f} µs a packet; a session's set-up "
              f"(REPLY, its check, HKDF) {res['codec']['session_setup_us']:.1f} µs", file=sys.stderr)
        tc = res["tick_cost"]
        print(f"servo tick (lock-step, median): device alone {tc['device_alone_us']:.0f} µs, leader "
              f"{tc['leader_us']:.0f} µs (×{tc['leader_ratio']:.2f}), follower {tc['follower_us']:.0f} µs "
              f"(×{tc['follower_ratio']:.2f})", file=sys.stderr)
        print(f"tracking RMS, 30 mm 1 Hz circle: {tr['0ms']['tracking_rms_mm']:.2f} mm at 0 ms (target <= 2 mm), "
              f"{tr['100ms']['tracking_rms_mm']:.2f} mm at 100 ms round trip "
              f"({tr['100ms']['tracking_rms_delay_compensated_mm']:.2f} mm against the leader 50 ms earlier)",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
