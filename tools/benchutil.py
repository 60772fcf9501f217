"""Timing helpers shared by the benchmarks in tools/ (per-call medians, batch throughput).

The benchmarks run as scripts (``python tools/bench_x.py``), so tools/ is on
``sys.path`` and they ``import benchutil``. Figures are medians over repeated
timed blocks; compare them only with figures measured in the same run.
"""
from __future__ import annotations

import gc
import statistics
import sys
import time
from typing import Any, Callable

__all__ = ["per_call_us", "batch_rate", "write_summary"]


def per_call_us(fn: Callable[[], Any], seconds: float, block: int = 200) -> dict:
    """Median and p90 time (µs) of one call of ``fn()``, from repeated timed blocks of
    ``block`` calls (gc disabled while timing) for about ``seconds``, at least 5 blocks."""
    for _ in range(block):  # warm-up
        fn()
    samples = []
    deadline = time.perf_counter() + seconds
    gc_was = gc.isenabled()
    gc.disable()
    try:
        while True:
            t0 = time.perf_counter_ns()
            for _ in range(block):
                fn()
            samples.append((time.perf_counter_ns() - t0) / block / 1000.0)
            if len(samples) >= 5 and time.perf_counter() > deadline:
                break
    finally:
        if gc_was:
            gc.enable()
    samples.sort()
    return {"median_us": statistics.median(samples),
            "p90_us": samples[int(0.9 * (len(samples) - 1))],
            "blocks": len(samples), "calls_per_block": block}


def batch_rate(fn: Callable[[], Any], n: int, seconds: float, min_reps: int = 3,
               rate_key: str = "mconf_per_s") -> dict:
    """Median seconds per ``fn()`` call that processes a batch of ``n`` items, and millions of
    items per second under ``rate_key``; at least ``min_reps`` timed calls, at most 200."""
    fn()
    times = []
    deadline = time.perf_counter() + seconds
    while len(times) < min_reps or time.perf_counter() < deadline:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if len(times) >= 200:
            break
    med = statistics.median(times)
    return {"n": n, "median_s": med, rate_key: n / med / 1e6, "reps": len(times)}


def write_summary(title: str, scalar: dict, batch: dict, rate_key: str, rate_unit: str,
                  rtb: dict, rtb_heading: str, ratios: dict, targets: dict, out=None) -> None:
    """The human summary of a kinematics-style benchmark on stderr: per-call medians, batch
    rates (``rate_key``, in M ``rate_unit``/s), roboticstoolbox's figures when it ran (under
    ``rtb_heading``), the ratios and whether each target was met."""
    w = (out or sys.stderr).write

    def width(d: dict) -> int:
        return max((len(k) for k in d), default=0)

    w(f"\n{title} (medians; ratios from this run)\n")
    for k, v in scalar.items():
        w(f"  {k:<{width(scalar)}s} {v['median_us']:8.3f} µs/call\n")
    for k, v in batch.items():
        w(f"  {k:<{width(batch)}s} {v[rate_key]:8.2f} M {rate_unit}/s\n")
    if rtb["installed"]:
        w(f"  {rtb_heading}:\n")
        inner = max(width(rtb["per_call"]), width(rtb["batch"]))
        for k, v in rtb["per_call"].items():
            w(f"    {k:<{inner}s} {v['median_us']:8.3f} µs/call\n")
        for k, v in rtb["batch"].items():
            w(f"    {k:<{inner}s} {v[rate_key]:8.3f} M {rate_unit}/s\n")
    else:
        w(f"  roboticstoolbox: not measured ({rtb.get('reason')})\n")
    for k, v in ratios.items():
        w(f"  ratio {k:<{width(ratios)}s} {v:8.1f}×\n")
    for k, v in targets.items():
        w(f"  target {k:<{width(targets)}s} {'met' if v else 'NOT met'}\n")
