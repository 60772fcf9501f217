"""The timing statistics (timing.py): the two-level histograms give the same percentiles
as the plain reference, a reading stays small (no histogram-sized work or memory),
TimingStats reports the contract, and the servo loop and the pipeline share one
Histogram."""
from __future__ import annotations

import math
import tracemalloc

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hapticbridge as hb
from hapticbridge import servo, timing
from hapticbridge.timing import (BLOCK_SHIFT, CONTRACT_KEYS, Histogram, TimingStats, histogram_blocks,
                                 histogram_percentile, histogram_percentiles)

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
        assert d[key] == histogram_percentile(p.compute_histogram.bins, q) * 100 / 1000.0


# -- TimingStats ---------------------------------------------------------------------------

def test_stats_percentiles_from_known_periods():
    st = TimingStats(max_us=5000, period=0.001)
    st.record(-1, 2_000)                       # the first tick: no period
    for _ in range(990):
        st.record(1_000_000, 2_000)             # exactly nominal
    for _ in range(9):
        st.record(1_100_000, 3_000)             # 100 µs late
    st.record(4_000_000, 1_500_000)             # one long one, compute beyond the period
    d = st.as_dict()
    assert set(CONTRACT_KEYS) <= set(d)
    assert d["ticks"] == 1001
    assert d["period_p50_us"] == 1000.0
    assert d["period_p99_us"] == 1000.0         # 990/1000 periods at nominal
    assert d["period_p999_us"] == 1100.0
    assert d["period_max_us"] == 4000.0
    assert d["jitter_p50_us"] == 0.0 and d["jitter_p999_us"] == 100.0 and d["jitter_max_us"] == 3000.0
    assert d["compute_p50_us"] == 2.0 and d["compute_max_us"] == 1500.0
    assert d["overruns"] == 1
    mean = (990 * 1000 + 9 * 1100 + 4000) / 1000
    assert d["period_mean_us"] == pytest.approx(mean)
    assert d["rate_hz"] == pytest.approx(1e6 / mean)


def test_stats_overflow_bin_reports_the_exact_maximum():
    st = TimingStats(max_us=100, period=0.00005)
    for _ in range(10):
        st.record(250_321, 10)
    d = st.as_dict()
    assert d["period_p50_us"] == d["period_max_us"] == pytest.approx(250.321)


def test_stats_reset_and_empty():
    st = TimingStats()
    st.record(1_000_000, 1_000)
    st.missed += 3
    st.reset()
    d = st.as_dict()
    assert d["ticks"] == 0 and d["missed"] == 0 and d["period_p50_us"] is None
    assert d["rate_hz"] == 0.0
    assert sum(st.period_hist) == sum(st.compute_hist) == 0


def test_stats_record_allocates_nothing_that_survives():
    st = TimingStats()
    st.record(1_000_000, 1_000)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for k in range(20_000):
            st.record(999_000 + k % 3000, 1_000 + k % 700)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 4096


@pytest.mark.parametrize("kwargs", [{"max_us": 5}, {"max_us": 1.5}, {"period": 0.0},
                                    {"period": float("nan")}])
def test_stats_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        TimingStats(**kwargs)


# -- Histogram: the one recorder the servo statistics and the pipeline share ------------------

def test_the_servo_module_re_exports_the_statistics():
    for name in ("TimingStats", "CONTRACT_KEYS", "BLOCK_SHIFT", "histogram_blocks", "zero_histogram",
                 "histogram_percentile", "histogram_percentiles"):
        assert getattr(servo, name) is getattr(timing, name)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 3_000_000), max_size=300), st.sampled_from([(1000, True), (100, False)]),
       st.integers(2, 2000))
def test_histogram_bins_as_the_servo_and_pipeline_did(values, unit, n_bins):
    """Rounded 1 µs bins (TimingStats), truncated 0.1 µs bins (the pipeline), the last bin
    catching every larger value; block counts always the sums of their bins."""
    bin_ns, rounded = unit
    h = Histogram(n_bins, bin_ns=bin_ns, rounded=rounded)
    expect = [0] * n_bins
    for v in values:
        h.record(v)
        i = (v + (bin_ns // 2 if rounded else 0)) // bin_ns
        expect[min(i, n_bins - 1)] += 1
    assert h.bins == expect and h.blocks == blocks_of(expect) and h.count == len(values)
    ps = (0.5, 0.99, 0.999)
    assert h.percentiles(ps) == [histogram_percentile(expect, p) for p in ps]
    assert h.percentiles_us(ps) == [None if v is None else v * bin_ns / 1000.0
                                    for v in (histogram_percentile(expect, p) for p in ps)]
    h.reset()
    assert h.count == 0 and not any(h.bins) and h.percentiles(ps) == [None] * 3


def test_histogram_record_allocates_nothing_that_survives():
    h = Histogram(10001, bin_ns=100, rounded=False)
    h.record(1000)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for k in range(20_000):
            h.record(800 + k * 37)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 4096


@pytest.mark.parametrize("args", [(1,), (1.5,), (10, 0), (10, 2.5)])
def test_histogram_bad_arguments(args):
    with pytest.raises(ValueError):
        Histogram(*args)


def test_the_servo_and_the_pipeline_record_through_the_same_histogram():
    s = TimingStats()
    assert all(isinstance(h, Histogram) for h in (s.period_histogram, s.jitter_histogram,
                                                  s.compute_histogram, s.idle_histogram))
    assert s.period_hist is s.period_histogram.bins and s.idle_blocks is s.idle_histogram.blocks
    with hb.open("mock://?realtime=0") as dev:
        dev.run(0.05)
        h = dev.pipeline.compute_histogram
        assert isinstance(h, Histogram) and h.bin_ns == 100
        assert h.count == dev.pipeline.tick > 0
