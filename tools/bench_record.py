#!/usr/bin/env python3
"""Benchmark recording: servo jitter with and without a recorder, the tap's
cost on the servo thread, offline writer throughput, and bytes per sample.

Cases, all measured in the same run:

- ``jitter``      the full pipeline on ``mock://`` (host clock, 1 kHz) in
                  alternating segments without and with ``dev.record(...)``
                  running; period jitter |period − 1 ms| p50/p99/p99.9/max and
                  misses per segment, medians over rounds, and the p99 increase
                  (target: recording adds ≤ 20 µs to p99).
- ``tap``         the recorder's per-tick tap on a live pipeline, against an
                  empty tap measured the same way (target ≤ 2 µs).
- ``throughput``  McapSink alone (no ring, no process) encoding and writing
                  ticks of a real recording, per compression; baseline: the
                  bare mcap Writer adding the same pre-encoded messages
                  (target ≥ 200k samples/s).
- ``size``        bytes per tick of the file, per compression.

Prints one JSON document on stdout and a human summary on stderr. Final
figures belong to a quiet machine; use --quick while developing.

    python tools/bench_record.py --seconds 20 --rounds 3 --rt    # the full benchmark
    python tools/bench_record.py --quick                        # about 15 s
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time

import numpy as np

import hapticbridge as hb
from hapticbridge import record
from hapticbridge.recording.layout import FIELDS, PROTO_SIZE, SLOT_DTYPE, encode_states
from hapticbridge.recording.ring import SharedRing
from hapticbridge.recording.writer import McapSink

KEYS = ("jitter_p50_us", "jitter_p99_us", "jitter_p999_us", "jitter_max_us", "missed", "rate_hz")


def _segment(dev, seconds: float) -> dict:
    dev.loop.reset_stats()
    dev.run(seconds)
    s = dev.stats()
    return {k: s.get(k) for k in KEYS}


def bench_jitter(seconds: float, rounds: int, rt: bool, tmp: str) -> dict:
    plain, recorded, recs = [], [], []
    with hb.open("mock://", rt=rt) as dev:
        dev.run(0.5)  # warm up
        for r in range(rounds):
            plain.append(_segment(dev, seconds))
            with dev.record(os.path.join(tmp, f"jitter{r}.mcap")) as rec:
                dev.run(0.3)  # the writer's start-up is not part of the steady state
                recorded.append(_segment(dev, seconds))
            recs.append(rec.summary)
        sched = dev.stats().get("sched")

    def med(rows, k):
        vals = [row[k] for row in rows if row[k] is not None]
        return statistics.median(vals) if vals else None

    out = {"seconds": seconds, "rounds": rounds, "sched": sched,
           "without": {k: med(plain, k) for k in KEYS}, "with": {k: med(recorded, k) for k in KEYS},
           "segments_without": plain, "segments_with": recorded,
           "dropped": sum(s["dropped"] for s in recs), "saved": sum(s["saved"] for s in recs)}
    a, b = out["without"]["jitter_p99_us"], out["with"]["jitter_p99_us"]
    out["p99_increase_us"] = (b - a) if a is not None and b is not None else None
    out["p99_ratio"] = (b / a) if a and b is not None else None
    return out


def _time_calls(fn, arg, n: int, batches: int) -> float:
    """Median ns per call over batches of n calls."""
    per = []
    for _ in range(batches):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn(arg)
        per.append((time.perf_counter_ns() - t0) / n)
    return statistics.median(per)


def bench_tap(n: int) -> dict:
    with hb.open("mock://?realtime=0&hand=circle") as dev:
        dev.run(0.2)
        p = dev.pipeline.observer     # what taps receive: the read-only TickView
        ring = SharedRing(1 << 14)
        try:
            tap = ring.make_tap()
            empty = lambda pl: None  # noqa: E731 - the baseline: the cost of a call
            base = _time_calls(empty, p, n, 15)
            cost = _time_calls(tap, p, n, 15)
        finally:
            tap = None
            ring.close()
    return {"tap_ns": cost, "empty_call_ns": base, "tap_net_ns": cost - base, "ratio": cost / base}


def _sample_slots(n: int, tmp: str) -> np.ndarray:
    path = os.path.join(tmp, "sample.mcap")
    with hb.open("mock://?realtime=0&hand=figure8") as dev, dev.record(path):
        dev.run(min(n, 20000) / 1000.0)
    rec = record.load(path)
    slots = np.zeros(len(rec), SLOT_DTYPE)
    slots["index"] = np.arange(len(rec))
    for f in FIELDS:
        slots[f.name] = getattr(rec, f.name)
    reps = -(-n // len(rec))
    out = np.concatenate([slots] * reps)[:n]
    out["index"] = np.arange(n)
    out["tick"] = np.arange(1, n + 1)
    out["t"] = np.arange(1, n + 1) * 0.001
    return out


def bench_throughput(n: int, tmp: str, batch: int = 500) -> dict:
    slots = _sample_slots(n, tmp)
    res = {}
    for comp in ("zstd", "lz4", "none"):
        path = os.path.join(tmp, f"tp_{comp}.mcap")
        t0 = time.perf_counter()
        sink = McapSink(path, viz_every=10, compression=comp, epoch_ns=0)
        for i in range(0, n, batch):
            sink.write_batch(slots[i:i + batch])
            if (i // batch) % 200 == 199:   # a chunk close every 0.1 M ticks (at least every 0.5 s live)
                sink.flush()
        sink.close()
        dt = time.perf_counter() - t0
        res[comp] = {"samples_per_s": n / dt, "bytes_per_sample": os.path.getsize(path) / n}
    # baseline: the bare mcap Writer adding the same pre-encoded /omni/state messages
    from mcap.writer import CompressionType, Writer
    blob = encode_states(slots).tobytes()
    path = os.path.join(tmp, "tp_bare.mcap")
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        cid = w.register_channel("/omni/state", "protobuf", w.register_schema("s", "protobuf", b""))
        for i in range(n):
            w.add_message(cid, i, blob[i * PROTO_SIZE:(i + 1) * PROTO_SIZE], i, i)
        w.finish()
    bare = n / (time.perf_counter() - t0)
    for comp in res:
        res[comp]["ratio_vs_bare_writer"] = res[comp]["samples_per_s"] / bare
    return {"samples": n, "bare_mcap_writer_samples_per_s": bare, "by_compression": res,
            "message_bytes": PROTO_SIZE}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="jitter segment length (s), default 20")
    ap.add_argument("--rounds", type=int, default=3, help="alternating without/with rounds, default 3")
    ap.add_argument("--samples", type=int, default=300_000, help="throughput samples, default 300k")
    ap.add_argument("--rt", action="store_true", help="SCHED_FIFO for the servo thread (when permitted)")
    ap.add_argument("--quick", action="store_true", help="short run: 3 s segments, 1 round, 60k samples")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.rounds, args.samples = 3.0, 1, 60_000
    with tempfile.TemporaryDirectory(prefix="bench_record_") as tmp:
        out = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                           "platform": platform.platform()},
               "tap": bench_tap(20_000),
               "throughput": bench_throughput(args.samples, tmp),
               "jitter": bench_jitter(args.seconds, args.rounds, args.rt, tmp)}
    print(json.dumps(out, indent=2, default=str))
    j, tp, tap = out["jitter"], out["throughput"], out["tap"]
    w, r = j["without"], j["with"]
    err = sys.stderr
    print("\nrecording benchmark", file=err)
    print(f"  tap on the servo thread: {tap['tap_ns'] / 1000:.2f} µs a tick (median; an empty call "
          f"{tap['empty_call_ns'] / 1000:.2f} µs, ratio {tap['ratio']:.1f}x; target ≤ 2 µs)", file=err)
    print(f"  servo jitter p99 without / with recording: {w['jitter_p99_us']:.1f} / {r['jitter_p99_us']:.1f} µs "
          f"(+{j['p99_increase_us']:.1f} µs, ratio {j['p99_ratio']:.2f}; target ≤ +20 µs), p99.9 "
          f"{w['jitter_p999_us']:.1f} / {r['jitter_p999_us']:.1f} µs, missed {w['missed']} / {r['missed']}, "
          f"sched {j['sched']}, {j['rounds']}×{j['seconds']:.0f} s; ticks saved {j['saved']}, dropped {j['dropped']}",
          file=err)
    for comp, v in tp["by_compression"].items():
        print(f"  writer {comp:5s}: {v['samples_per_s'] / 1e3:7.0f}k samples/s ({v['ratio_vs_bare_writer']:.2f}x the bare "
              f"mcap writer's {tp['bare_mcap_writer_samples_per_s'] / 1e3:.0f}k/s), {v['bytes_per_sample']:.1f} B/sample",
              file=err)
    print(f"  (one /omni/state message is {tp['message_bytes']} B before compression; Foxglove topics every 10th tick)",
          file=err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
