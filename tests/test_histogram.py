"""The servo statistics' two-level histograms: the same percentiles as the plain
reference, and a reading that stays small (no histogram-sized work or memory)."""
from __future__ import annotations

import math
import tracemalloc

from hypothesis import given
from hypothesis import strategies as st

import hapticbridge as hb
from hapticbridge.servo import (BLOCK_SHIFT, TimingStats, histogram_blocks, histogram_percentile,
                                histogram_percentiles)

PS = (0.0, 1e-9, 0.25, 0.5, 0.9, 0.99, 0.999, 1.0)


def blocks_of(hist: list) -> list:
    b = histogram_blocks(len(hist))
    for i, c in enumerate(hist):
        b[i >> BLOCK_SHIFT] += c
    return b


counts = st.one_of(st.just(0), st.integers(0, 3), st.integers(0, 10 ** 6))


@given(st.lists(counts, min_size=1, max_size=700), st.lists(st.floats(0.0, 1.0), max_size=5))
def test_percentiles_equal_the_plain_reference(hist, extra):
    ps = PS + tuple(extra)
    assert histogram_percentiles(hist, blocks_of(hist), ps) == [histogram_percentile(hist, p) for p in ps]


@given(st.integers(1, 3 * 64 + 5), st.integers(0, 3 * 64 + 4), st.integers(1, 5))
def test_a_single_occupied_bin_is_every_percentile(n_bins, where, count):
    where = min(where, n_bins - 1)
    hist = [0] * n_bins
    hist[where] = count
    assert histogram_percentiles(hist, blocks_of(hist), PS) == [float(where)] * len(PS)


def test_an_empty_histogram_has_no_percentiles():
    hist = [0] * 100
    assert histogram_percentiles(hist, blocks_of(hist), (0.5, 0.99)) == [None, None]


def reference(values_ns: list, p: float, max_us: int, max_ns: int):
    """The contract, straight from the raw values: 1 µs bins (rounded), an overflow bin;
    a percentile in the overflow bin, or rounded past the maximum, reports the maximum."""
    if not values_ns:
        return None
    bins = sorted(min((v + 500) // 1000, max_us) for v in values_ns)
    v = float(bins[max(1, math.ceil(p * len(bins))) - 1])
    top = max_ns / 1000.0
    return top if v >= max_us or v > top else v


ns_values = st.one_of(st.integers(0, 60_000), st.integers(0, 60).map(lambda k: k * 1000 + 500),
                      st.integers(10 ** 5, 10 ** 7))


@given(st.integers(10, 150), st.lists(st.tuples(ns_values, ns_values), max_size=300),
       st.lists(ns_values, max_size=50))
def test_timing_stats_report_the_contracts_percentiles(max_us, ticks, idles):
    s = TimingStats(max_us=max_us, period=0.00002)
    for k, (period, compute) in enumerate(ticks):
        s.record(-1 if k == 0 else period, compute)
    for i in idles:
        s.record_idle(i)
    d = s.as_dict()
    periods = [p for p, _ in ticks[1:]]
    computes = [c for _, c in ticks]
    jitters = [abs(p - s.nominal_ns) for p in periods]
    for key, values, pct in (("period", periods, (50, 99, 999)), ("compute", computes, (50, 99, 999)),
                             ("jitter", jitters, (50, 99, 999)), ("idle_work", idles, (50, 99))):
        top = max(values, default=0)
        for q in pct:
            p = q / 1000 if q == 999 else q / 100
            assert d[f"{key}_p{q}_us"] == reference(values, p, max_us, top), (key, q)


def test_reset_forgets_the_blocks_too():
    s = TimingStats(max_us=1000)
    for k in range(500):
        s.record(999_000 + k * 7, 3000 + k)
    s.reset()
    assert sum(s.period_blocks) == sum(s.compute_blocks) == sum(s.jitter_blocks) == 0
    assert s.as_dict()["period_p50_us"] is None
    s.record(-1, 5000)
    s.record(1_000_000, 5000)
    assert s.as_dict()["period_p50_us"] == 1000.0 and s.as_dict()["compute_p99_us"] == 5.0


def _peak_bytes(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_reading_the_statistics_builds_no_histogram_sized_list():
    """A stats() reading beside the servo loop must be short: no pass over the 20 001
    bins (whose list alone is 160 KiB), only block counts and single blocks."""
    s = TimingStats()                     # 20 001 bins
    for k in range(5000):
        s.record(950_000 + (k * 37) % 100_000, 2000 + (k * 13) % 30_000)
        s.record_idle(1000 + k)
    s.as_dict()
    assert _peak_bytes(s.as_dict) < 32 * 1024


def test_device_stats_build_no_histogram_sized_list():
    with hb.open("mock://?realtime=0") as dev:
        dev.run(0.2)
        dev.stats()
        peak = _peak_bytes(dev.stats)
        p = dev.pipeline
        d = dev.stats()
    assert peak < 48 * 1024
    for key, q in (("pipeline_p50_us", 0.5), ("pipeline_p99_us", 0.99), ("pipeline_p999_us", 0.999)):
        assert d[key] == histogram_percentile(p.compute_hist, q) * 100 / 1000.0
