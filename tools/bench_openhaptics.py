#!/usr/bin/env python3
"""Benchmark the OpenHaptics shim against the stand-in libHD (built here with cc).

For each scheduler rate (1 kHz, 2 kHz) it runs, one after the other, on the
stand-in's scheduler thread:
  c_baseline   a servo callback written in C doing the same HD calls (no Python)
  naive_py     the same calls from a plain ctypes callback, as public wrappers
               write it (a new Python thread state every call)
  shim         OpenHapticsTransport's servo callback with a trivial tick
  pipeline     hb.open("openhaptics:…"): the whole bridge tick (1 kHz only)
and reports the callback rate, the period jitter (|period − nominal|) and the
time spent per callback (measured in C around the call, so it includes GIL
acquisition). Ratios are against c_baseline measured in the same run.

Every scenario runs while the process holds a PM QoS CPU-latency request
(``/dev/cpu_dma_latency`` = 0, part of the real-time recipe: what
``hb.open("openhaptics:…", rt=True)`` holds while its callback clock runs),
so idle CPUs poll instead of halting between frames; ``shim_no_pm_qos``
repeats the shim at 1 kHz without it, to show what the request buys on
this machine (a halted vCPU wakes with cold caches). ``--no-pm-qos`` runs
everything without it.

    python tools/bench_openhaptics.py --seconds 5      # --quick for a smoke run
Prints a human summary and a JSON document (also to --json FILE).
"""
from __future__ import annotations

import argparse
import ctypes
import json
import statistics
import sys
import tempfile
import time

import hapticbridge as hb
from hapticbridge.openhaptics import hdapi as hd
from hapticbridge.openhaptics.standin import StandIn, build_standin
from hapticbridge.servo import CpuLatencyRequest
from hapticbridge.transports.base import parse_url
from hapticbridge.transports.openhaptics import OpenHapticsTransport


def pct(xs, p):
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(p / 100.0 * len(s)))]


def summarize(si: StandIn, rate: int, seconds: float) -> dict:
    periods, dispatch = si.timing(int(seconds * rate) + 10)
    periods, dispatch = periods[10:], dispatch[10:]          # skip the start-up ticks
    nominal = 1.0 / rate
    jitter = [abs(p - nominal) for p in periods]
    us = 1e6
    return {
        "ticks": len(periods),
        "rate_hz": len(periods) / sum(periods) if periods else 0.0,
        "period_p50_us": pct(periods, 50) * us,
        "jitter_p50_us": pct(jitter, 50) * us, "jitter_p99_us": pct(jitter, 99) * us,
        "jitter_p999_us": pct(jitter, 99.9) * us, "jitter_max_us": max(jitter) * us if jitter else 0.0,
        "callback_p50_us": pct(dispatch, 50) * us, "callback_p99_us": pct(dispatch, 99) * us,
        "callback_mean_us": statistics.fmean(dispatch) * us if dispatch else 0.0,
        "late_ticks": si.late_ticks(),
    }


def run_raw(lib, si, rate, seconds, cb, data) -> dict:
    h = lib.hdInitDevice(None)
    lib.check("hdInitDevice")
    lib.acquire_scheduler(rate)
    try:
        time.sleep(0.05)
        si.clear_timing()
        handle = lib.hdScheduleAsynchronous(cb, data, hd.HD_MAX_SCHEDULER_PRIORITY)
        lib.check("hdScheduleAsynchronous")
        time.sleep(seconds)
        lib.hdUnschedule(handle)
        return summarize(si, rate, seconds)
    finally:
        lib.release_scheduler()
        lib.hdDisableDevice(h)
        lib.drain()


def naive_callback(lib, h):
    ja, ga, b, tq = (ctypes.c_double * 3)(), (ctypes.c_double * 3)(), ctypes.c_int(), (ctypes.c_double * 3)()

    def cb(_data):
        lib.hdMakeCurrentDevice(h)
        lib.hdBeginFrame(h)
        lib.hdGetDoublev(hd.HD_CURRENT_JOINT_ANGLES, ja)
        lib.hdGetDoublev(hd.HD_CURRENT_GIMBAL_ANGLES, ga)
        lib.hdGetIntegerv(hd.HD_CURRENT_BUTTONS, b)
        lib.hdGetSchedulerTimeStamp()
        lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, tq)
        lib.hdEndFrame(h)
        lib.hdGetError()
        return hd.HD_CALLBACK_CONTINUE
    return hd.CALLBACK(cb)


def run_shim(path, si, rate, seconds) -> dict:
    t = OpenHapticsTransport(parse_url(f"openhaptics:?lib={path}&rate={rate}"))
    t.open()
    try:
        def tick(sample, cmd):
            cmd.enable = True
        time.sleep(0.05)
        si.clear_timing()
        t.start_clock(tick)
        time.sleep(seconds)
        t.stop_clock()
        out = summarize(si, rate, seconds)
        out["callback_errors"] = t.callback_errors
        return out
    finally:
        t.close()


def run_body_hot(path, n: int = 20000) -> dict:
    """The shim's per-frame Python body called back to back in this thread (warm
    caches, no GIL hand-over): what the callback costs minus the cold-cache and
    scheduling effects of running once a millisecond."""
    t = OpenHapticsTransport(parse_url(f"openhaptics:?lib={path}"))
    t.open()
    try:
        def tick(sample, cmd):
            cmd.enable = True
        servo = t._make_servo(tick)
        pc = time.perf_counter_ns
        for _ in range(1000):
            servo(None)
        times = []
        for _ in range(n):
            a = pc()
            servo(None)
            times.append(pc() - a)
        return {"body_p50_us": pct(times, 50) / 1000.0, "body_p99_us": pct(times, 99) / 1000.0}
    finally:
        t.close()


def run_pipeline(path, si, rate, seconds) -> dict:
    si.set_path(0, (0.0, 0.5, 0.8), (0.1, 0.1, 0.1), (0.5, 0.5, 0.5))
    with hb.open(f"openhaptics:?lib={path}&rate={rate}", rate_hz=rate, rt=True) as dev:
        dev.run(0.05)
        si.clear_timing()
        dev.run(seconds)
        out = summarize(si, rate, seconds)
        st = dev.stats()
        out["bridge_compute_p50_us"] = st.get("compute_p50_us")
        out["bridge_compute_p99_us"] = st.get("compute_p99_us")
    si.stop_path(0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="duration of each scenario (s)")
    ap.add_argument("--quick", action="store_true", help="0.5 s per scenario (smoke run)")
    ap.add_argument("--rates", default="1000,2000", help="scheduler rates (Hz), comma-separated")
    ap.add_argument("--json", help="also write the JSON result to this file")
    ap.add_argument("--no-pm-qos", action="store_true",
                    help="run without the PM QoS CPU-latency request")
    args = ap.parse_args(argv)
    seconds = 0.5 if args.quick else args.seconds
    rates = [int(r) for r in args.rates.split(",") if r.strip()]

    build = tempfile.mkdtemp(prefix="hb_standin_")
    path = build_standin(build)
    si = StandIn(path)
    lib = hd.load_library(path)
    qos = CpuLatencyRequest(0)
    if not args.no_pm_qos:
        qos.open()
    results: dict = {"seconds": seconds, "python": sys.version.split()[0], "rates": {},
                     "pm_qos": qos.active, "pm_qos_error": None if args.no_pm_qos else qos.error}
    for rate in rates:
        si.reset()
        hv = ctypes.c_uint(0)                                   # the default device's handle
        c_cb = ctypes.cast(si.c_servo_callback, hd.CALLBACK)
        r = {"c_baseline": run_raw(lib, si, rate, seconds, c_cb,
                                   ctypes.cast(ctypes.pointer(hv), ctypes.c_void_p))}
        r["naive_py"] = run_raw(lib, si, rate, seconds, naive_callback(lib, 0), None)
        r["shim"] = run_shim(path, si, rate, seconds)
        if rate == 1000:
            r["pipeline"] = run_pipeline(path, si, rate, seconds)
            if qos.active:
                qos.close()
                r["shim_no_pm_qos"] = run_shim(path, si, rate, seconds)
                qos.open()
        base = r["c_baseline"]
        for name, v in r.items():
            v["callback_p50_ratio_vs_c"] = v["callback_p50_us"] / base["callback_p50_us"]
            v["jitter_p99_ratio_vs_c"] = (v["jitter_p99_us"] / base["jitter_p99_us"]
                                          if base["jitter_p99_us"] else float("nan"))
        results["rates"][str(rate)] = r
    results["shim_body_hot"] = run_body_hot(path, 2000 if args.quick else 20000)
    qos.close()

    print(f"OpenHaptics shim on the stand-in libHD, {seconds:g} s per scenario "
          f"(callback time measured in C around each call, GIL included); PM QoS request "
          f"{'held' if results['pm_qos'] else 'not held: ' + str(results['pm_qos_error'] or '--no-pm-qos')}")
    for rate, r in results["rates"].items():
        print(f"\n{rate} Hz")
        print(f"  {'scenario':<15} {'rate Hz':>8} {'cb p50 µs':>10} {'cb p99 µs':>10} "
              f"{'×C p50':>7} {'jit p50':>8} {'jit p99':>8} {'jit p99.9':>9} {'late':>5}")
        for name, v in r.items():
            print(f"  {name:<15} {v['rate_hz']:8.1f} {v['callback_p50_us']:10.1f} "
                  f"{v['callback_p99_us']:10.1f} {v['callback_p50_ratio_vs_c']:7.1f} "
                  f"{v['jitter_p50_us']:8.1f} {v['jitter_p99_us']:8.1f} {v['jitter_p999_us']:9.1f} "
                  f"{v['late_ticks']:5d}")
    shim = results["rates"].get("1000", {}).get("shim")
    if shim:
        verdict = "meets" if shim["callback_p50_us"] <= 15.0 else "misses"
        naive = results["rates"]["1000"]["naive_py"]["callback_p50_us"]
        print(f"\nshim at 1 kHz: {shim['callback_p50_us']:.1f} µs median per callback "
              f"({verdict} the ≤ 15 µs target); naive ctypes callback {naive:.1f} µs "
              f"({naive / shim['callback_p50_us']:.1f}× the shim)")
    hot = results["shim_body_hot"]
    print(f"shim body called back to back (warm caches): {hot['body_p50_us']:.1f} µs median, "
          f"{hot['body_p99_us']:.1f} µs p99 — the gap to the in-scheduler figure is cache "
          f"coldness and scheduling after each 1 ms sleep, largest on a loaded machine")
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
