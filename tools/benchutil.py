"""Timing helpers shared by the benchmarks in tools/ (per-call medians, batch throughput).

The benchmarks run as scripts (``python tools/bench_x.py``), so tools/ is on
``sys.path`` and they ``import benchutil``. Figures are medians over repeated
timed blocks; compare them only with figures measured in the same run.
"""
from __future__ import annotations

import gc
import statistics
import time
from typing import Any, Callable

__all__ = ["per_call_us", "batch_rate"]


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
