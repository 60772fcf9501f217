"""Timing statistics: preallocated histograms of plain ints and the servo loop's TimingStats.

A ``Histogram`` counts durations (ns) in fixed bins plus an overflow bin, and
keeps a count per block of ``2**BLOCK_SHIFT`` bins beside them as it records
(one more increment), so a percentile reads a few hundred block counts and one
block instead of every bin: reading the statistics beside a running servo
thread holds the GIL a few µs at a stretch. Recording allocates nothing that
outlives the call. The servo loop (``TimingStats``) and the pipeline's own
compute histogram both use it.
"""
from __future__ import annotations

import math
import time
from bisect import bisect_left
from itertools import accumulate
from typing import Any, List, Optional, Sequence

__all__ = ["Histogram", "TimingStats", "CONTRACT_KEYS", "BLOCK_SHIFT", "histogram_blocks",
           "zero_histogram", "histogram_percentile", "histogram_percentiles"]

#: keys every stats dict carries (the public contract of Device.stats())
CONTRACT_KEYS = ("ticks", "rate_hz", "period_p50_us", "period_p99_us", "period_p999_us",
                 "period_max_us", "missed", "compute_p50_us", "compute_p99_us")

#: the two-level histograms: fine bins grouped in blocks of 2**BLOCK_SHIFT, whose counts
#: are kept beside the bins as they are recorded (one more increment), so a percentile
#: reads ~hundreds of block counts and one block instead of every bin
BLOCK_SHIFT = 6
_BLOCK = 1 << BLOCK_SHIFT
_ZEROS = [0] * 1024
_NEVER = 1 << 62
_P3 = (0.50, 0.99, 0.999)
_P2 = (0.50, 0.99)


def histogram_blocks(n_bins: int) -> List[int]:
    """The block counts for a histogram of ``n_bins`` bins (all zero)."""
    return [0] * ((n_bins + _BLOCK - 1) >> BLOCK_SHIFT)


def zero_histogram(hist: List[int]) -> None:
    """Zero ``hist`` in place, 1024 bins at a time (never one long C call holding the GIL)."""
    n = len(hist)
    for a in range(0, n, 1024):
        b = min(n, a + 1024)
        hist[a:b] = _ZEROS[:b - a]


def histogram_percentile(hist: Sequence[int], p: float) -> Optional[float]:
    """The p-quantile (0..1) of a histogram as a bin index (1 µs bins: µs); None if empty.

    The plain reference: it accumulates every bin (a long C call and a list as long
    as ``hist``); the servo's statistics use ``histogram_percentiles``."""
    cum = list(accumulate(hist))
    n = cum[-1]
    if n == 0:
        return None
    target = max(1, math.ceil(p * n))
    return float(bisect_left(cum, target))


def histogram_percentiles(hist: Sequence[int], blocks: Sequence[int],
                          ps: Sequence[float]) -> List[Optional[float]]:
    """The p-quantiles (each 0..1) of ``hist`` as bin indices, None if empty; equal to
    ``histogram_percentile(hist, p)`` for each p.

    ``blocks[k]`` is the count of bins ``k·2**BLOCK_SHIFT …`` (kept by the recorder,
    which increments the bin before its block, so a reading taken while a servo thread
    records still finds every target in its block). Cost: one pass over the blocks and
    one block per p; no C call longer than a few µs."""
    cum = list(accumulate(blocks))
    n = cum[-1] if cum else 0
    if n <= 0:
        return [None] * len(ps)
    last = len(hist) - 1
    out: List[Optional[float]] = []
    for p in ps:
        target = max(1, math.ceil(p * n))
        k = bisect_left(cum, target)
        if k >= len(cum):                   # a concurrent reset: the counts shrank meanwhile
            k = len(cum) - 1
        below = cum[k - 1] if k else 0
        lo = k << BLOCK_SHIFT
        within = list(accumulate(hist[lo:lo + _BLOCK]))
        j = bisect_left(within, target - below)
        if j >= len(within):                # a concurrent reset again
            j = len(within) - 1
        out.append(float(min(lo + j, last)))
    return out


class Histogram:
    """Durations in ``n_bins`` bins of ``bin_ns`` ns each, the last one the overflow bin,
    with their block counts (``histogram_percentiles``).

    ``rounded``: a value goes to the nearest bin (else the bin it falls in). ``record``
    is allocation-free apart from transient ints, and increments the bin before its
    block, so a percentile read from another thread meanwhile stays inside the block.
    """

    __slots__ = ("bins", "blocks", "bin_ns", "top", "_offset")

    def __init__(self, n_bins: int, bin_ns: int = 1000, rounded: bool = True) -> None:
        if not isinstance(n_bins, int) or n_bins < 2:
            raise ValueError(f"n_bins must be an int ≥ 2, got {n_bins!r}")
        if not isinstance(bin_ns, int) or bin_ns < 1:
            raise ValueError(f"bin_ns must be an int ≥ 1, got {bin_ns!r}")
        self.bins = [0] * n_bins
        self.blocks = histogram_blocks(n_bins)
        self.bin_ns = bin_ns
        self.top = n_bins - 1
        self._offset = bin_ns // 2 if rounded else 0

    def record(self, ns: int) -> None:
        """Count one duration (ns, an int ≥ 0); past the last bin it lands in the overflow bin."""
        i = (ns + self._offset) // self.bin_ns
        if i > self.top:
            i = self.top
        self.bins[i] += 1                   # the bin before its block (histogram_percentiles)
        self.blocks[i >> BLOCK_SHIFT] += 1

    def reset(self) -> None:
        """Zero the bins and their block counts in place, in short pieces."""
        zero_histogram(self.bins)
        zero_histogram(self.blocks)

    @property
    def count(self) -> int:
        """How many durations were recorded."""
        return sum(self.blocks)

    def percentiles(self, ps: Sequence[float]) -> List[Optional[float]]:
        """The p-quantiles (each 0..1) as bin indices (None if empty)."""
        return histogram_percentiles(self.bins, self.blocks, ps)

    def percentiles_us(self, ps: Sequence[float]) -> List[Optional[float]]:
        """The p-quantiles (each 0..1) in µs, each a bin's start (None if empty)."""
        bin_ns = self.bin_ns
        return [None if v is None else v * bin_ns / 1000.0 for v in self.percentiles(ps)]


def _part(histogram: str, part: str) -> Any:
    """A read-only property: the ``part`` ("bins" or "blocks") of the Histogram attribute
    ``histogram``."""
    return property(lambda self: getattr(getattr(self, histogram), part),
                    doc=f"{histogram}.{part} (a list of ints)")


class TimingStats:
    """Histograms of tick period, |period − nominal| and compute time.

    ``max_us`` bins of 1 µs each (values rounded to the nearest µs) plus an
    overflow bin; ``period`` the nominal period (s). ``record`` is
    allocation-free apart from transient ints. Percentiles are read from
    the histograms (a value in the overflow bin reports the exact maximum),
    through block counts kept as ticks are recorded (``histogram_percentiles``):
    ``as_dict`` costs tens of µs and holds the GIL a few µs at a stretch, so
    an application may poll it beside a running loop.
    """

    __slots__ = ("max_us", "nominal_ns", "period_histogram", "jitter_histogram", "compute_histogram",
                 "idle_histogram",
                 "ticks", "periods", "missed", "overruns", "late_wakes", "period_sum_ns", "period_max_ns",
                 "period_min_ns", "jitter_max_ns", "compute_sum_ns", "compute_max_ns",
                 "idle_count", "idle_max_ns", "start_ns", "end_ns", "start_time")

    def __init__(self, max_us: int = 20000, period: float = 0.001) -> None:
        if not isinstance(max_us, int) or max_us < 10:
            raise ValueError(f"max_us must be an int ≥ 10, got {max_us!r}")
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a finite number of seconds > 0, got {period!r}")
        self.max_us = max_us
        self.nominal_ns = int(round(period * 1e9))
        #: the measured periods, |period − nominal|, compute times, idle-hook work (1 µs bins)
        self.period_histogram = Histogram(max_us + 1)
        self.jitter_histogram = Histogram(max_us + 1)
        self.compute_histogram = Histogram(max_us + 1)
        self.idle_histogram = Histogram(max_us + 1)
        self.reset()

    # the bins and block counts under their former names (tests and tools read them)
    period_hist = _part("period_histogram", "bins")
    period_blocks = _part("period_histogram", "blocks")
    jitter_hist = _part("jitter_histogram", "bins")
    jitter_blocks = _part("jitter_histogram", "blocks")
    compute_hist = _part("compute_histogram", "bins")
    compute_blocks = _part("compute_histogram", "blocks")
    idle_hist = _part("idle_histogram", "bins")
    idle_blocks = _part("idle_histogram", "blocks")

    def reset(self) -> None:
        """Forget everything recorded (histograms are zeroed in place, in short pieces)."""
        for h in (self.period_histogram, self.jitter_histogram, self.compute_histogram,
                  self.idle_histogram):
            h.reset()
        self.ticks = 0
        self.periods = 0
        self.missed = 0
        self.overruns = 0
        self.late_wakes = 0
        self.period_sum_ns = 0
        self.period_max_ns = 0
        self.period_min_ns = _NEVER
        self.jitter_max_ns = 0
        self.compute_sum_ns = 0
        self.compute_max_ns = 0
        self.idle_count = 0
        self.idle_max_ns = 0
        self.start_ns = -1
        self.end_ns = -1
        self.start_time = 0.0

    def record(self, period_ns: int, compute_ns: int) -> None:
        """One tick: ``period_ns`` since the previous tick's start (negative: none,
        the first tick) and ``compute_ns`` the tick's own duration (ns, ints)."""
        self.ticks += 1
        if period_ns >= 0:
            self.periods += 1
            self.period_sum_ns += period_ns
            self.period_histogram.record(period_ns)
            if period_ns > self.period_max_ns:
                self.period_max_ns = period_ns
            if period_ns < self.period_min_ns:
                self.period_min_ns = period_ns
            j = period_ns - self.nominal_ns
            if j < 0:
                j = -j
            if j > self.jitter_max_ns:
                self.jitter_max_ns = j
            self.jitter_histogram.record(j)
        self.compute_sum_ns += compute_ns
        if compute_ns > self.compute_max_ns:
            self.compute_max_ns = compute_ns
        if compute_ns > self.nominal_ns:
            self.overruns += 1
        self.compute_histogram.record(compute_ns)

    def record_idle(self, idle_ns: int) -> None:
        """The work done between two ticks (the ``idle`` hook: a simulated device's physics), ns."""
        self.idle_count += 1
        if idle_ns > self.idle_max_ns:
            self.idle_max_ns = idle_ns
        self.idle_histogram.record(idle_ns)

    def mark_start(self, t_ns: int) -> None:
        """The clock's start (perf_counter_ns) and wall time, for elapsed/rate."""
        self.start_ns = t_ns
        self.end_ns = t_ns
        self.start_time = time.time()

    def _pcts(self, hist: Histogram, ps: Sequence[float], max_ns: int) -> List[Optional[float]]:
        """Percentiles in µs; a value in the overflow bin, or rounded past the maximum
        ``max_ns``, reports the maximum."""
        top = max_ns / 1000.0
        cap = self.max_us
        return [v if v is None or (v < cap and v <= top) else top
                for v in hist.percentiles(ps)]

    def as_dict(self) -> dict:
        """The contract keys plus extras (µs unless named otherwise).

        ticks, rate_hz (1 / mean measured period), period_p50/p99/p999/max_us
        (measured periods), missed (skipped deadlines), compute_p50/p99_us;
        extras: period_mean_us, period_min_us, jitter_p50/p99/p999/max_us
        (|period − nominal|), compute_mean/max_us, idle_work_p50/p99/max_us
        (host clock: the ``idle`` hook's work between ticks, None without
        one), overruns (compute longer
        than a period), late_wakes (host clock: the sleep ended after the
        deadline, so ``spin_us`` was too short), period_nominal_us,
        elapsed_s, start_time (Unix s).
        """
        periods = self.periods
        # one reading of each maximum, so percentiles (capped at it) never exceed the max
        # reported beside them while the servo thread keeps recording
        period_max_ns = self.period_max_ns
        compute_max_ns = self.compute_max_ns
        jitter_max_ns = self.jitter_max_ns
        idle_max_ns = self.idle_max_ns
        mean_ns = self.period_sum_ns / periods if periods else None
        elapsed = (self.end_ns - self.start_ns) * 1e-9 if self.start_ns >= 0 else 0.0
        if mean_ns:
            rate = 1e9 / mean_ns
        else:
            rate = 0.0
        pmax = period_max_ns / 1000.0 if periods else None
        p50, p99, p999 = self._pcts(self.period_histogram, _P3, period_max_ns)
        c50, c99, c999 = self._pcts(self.compute_histogram, _P3, compute_max_ns)
        j50, j99, j999 = self._pcts(self.jitter_histogram, _P3, jitter_max_ns)
        i50, i99 = self._pcts(self.idle_histogram, _P2, idle_max_ns)
        return {
            "ticks": self.ticks,
            "rate_hz": rate,
            "period_p50_us": p50,
            "period_p99_us": p99,
            "period_p999_us": p999,
            "period_max_us": pmax,
            "missed": self.missed,
            "compute_p50_us": c50,
            "compute_p99_us": c99,
            "compute_p999_us": c999,
            "compute_max_us": compute_max_ns / 1000.0 if self.ticks else None,
            "compute_mean_us": self.compute_sum_ns / self.ticks / 1000.0 if self.ticks else None,
            "period_mean_us": mean_ns / 1000.0 if mean_ns is not None else None,
            "period_min_us": self.period_min_ns / 1000.0 if periods else None,
            "jitter_p50_us": j50,
            "jitter_p99_us": j99,
            "jitter_p999_us": j999,
            "jitter_max_us": jitter_max_ns / 1000.0 if periods else None,
            "idle_work_p50_us": i50,
            "idle_work_p99_us": i99,
            "idle_work_max_us": idle_max_ns / 1000.0 if self.idle_count else None,
            "overruns": self.overruns,
            "late_wakes": self.late_wakes,
            "period_nominal_us": self.nominal_ns / 1000.0,
            "elapsed_s": elapsed,
            "start_time": self.start_time,
        }
