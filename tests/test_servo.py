"""The servo loop: its clocks, errors, waiters and scheduling settings (the statistics:
test_timing.py; the process-wide settings: test_runtime.py).

Real-time tests are short and tolerant of a loaded machine: they assert that
the loop ran and that its statistics are consistent, never how fast it was.
SCHED_FIFO is never requested here.
"""
from __future__ import annotations

import gc
import json
import queue
import sys
import threading
import time
import tracemalloc

import pytest

from hapticbridge.servo import THREAD_CLOCKS, CONTRACT_KEYS, CpuLatencyRequest, ServoLoop, TickWaiters
from hapticbridge.transports.base import Clock

PERIOD = 0.001


class Counter:
    """A tick that counts its calls and records what it saw."""

    def __init__(self, fail_at=None, sleep_at=None, sleep_s=0.0):
        self.n = 0
        self.fail_at = fail_at
        self.sleep_at = sleep_at
        self.sleep_s = sleep_s
        self.gc_enabled_seen = None
        self.args = None

    def __call__(self, *args):
        self.n += 1
        if self.n == 1:
            self.gc_enabled_seen = gc.isenabled()
        if args:
            self.args = args
        if self.sleep_at is not None and self.n == self.sleep_at:
            time.sleep(self.sleep_s)
        if self.fail_at is not None and self.n >= self.fail_at:
            raise RuntimeError(f"tick {self.n} failed")


def wait_until(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def assert_ordered(d, prefix):
    p50, p99, p999, mx = (d[f"{prefix}_p50_us"], d[f"{prefix}_p99_us"], d[f"{prefix}_p999_us"],
                          d[f"{prefix}_max_us"])
    assert p50 <= p99 <= p999 <= mx


# -- PM QoS: what the loop reports (the request itself: test_runtime.py) ------------------

def test_cpu_latency_refusal_is_reported(tmp_path, monkeypatch):
    monkeypatch.setattr(CpuLatencyRequest, "PATH", str(tmp_path / "missing"))
    req = CpuLatencyRequest(0)
    assert req.open() is False and "PM QoS" in req.error and not req.active
    loop = ServoLoop(Counter(), PERIOD, pm_qos=True)
    loop.start_thread()
    assert loop.wait_ticks(5, timeout=5.0)
    loop.stop()
    d = loop.stats()
    assert "PM QoS" in d["rt_error"] and d["pm_qos"] is False
    with pytest.raises(ValueError):
        CpuLatencyRequest(-1)


def test_pm_qos_follows_rt_unless_given():
    assert ServoLoop(Counter(), rt=True).pm_qos is True       # not started: no FIFO here
    assert ServoLoop(Counter()).pm_qos is False
    assert ServoLoop(Counter(), rt=True, pm_qos=False).pm_qos is False


# -- host clock (real time) ------------------------------------------------------------------

@pytest.mark.realtime
def test_host_loop_runs_one_second_with_consistent_stats():
    tick = Counter()
    loop = ServoLoop(tick, PERIOD)
    old_switch = sys.getswitchinterval()
    gc_was = gc.isenabled()
    loop.start_thread("host")
    assert loop.running and loop.clock == "host"
    time.sleep(1.0)
    assert loop.stop()
    assert not loop.running
    d = loop.stats()
    print("\nhost loop 1 s:", {k: d[k] for k in CONTRACT_KEYS})
    assert set(CONTRACT_KEYS) <= set(d)
    assert d["ticks"] == tick.n == loop.ticks > 1          # it ran (how often: the machine's load)
    assert d["errors"] == 0 and loop.error is None
    assert_ordered(d, "period")
    assert_ordered(d, "jitter")
    assert d["period_min_us"] <= d["period_p50_us"]
    assert 0 <= d["late_wakes"] <= d["ticks"] and 0 <= d["overruns"] <= d["ticks"]
    assert d["compute_p50_us"] <= d["compute_p99_us"] <= d["compute_max_us"]
    # the periods tile the run: their sum is the time from the first to the last tick
    assert d["period_mean_us"] * (d["ticks"] - 1) == pytest.approx(
        d["elapsed_s"] * 1e6, rel=0.05, abs=d["period_max_us"] + 2000)
    assert d["rate_hz"] == pytest.approx(1e6 / d["period_mean_us"])
    # every deadline on the grid either ran or was counted missed
    deadlines = d["period_mean_us"] * (d["ticks"] - 1) / 1000.0
    assert abs(d["ticks"] - 1 + d["missed"] - deadlines) <= 2 + d["period_max_us"] / 1000.0
    # the gc was frozen and off during the loop, and everything is restored
    assert tick.gc_enabled_seen is False
    assert gc.isenabled() == gc_was and sys.getswitchinterval() == old_switch
    assert d["sched"] == "SCHED_OTHER" and d["rt_error"] is None


@pytest.mark.realtime
def test_idle_hook_runs_between_ticks_outside_the_timed_tick():
    order = []
    tick_n = [0]

    def tick():
        tick_n[0] += 1
        order.append("tick")

    def idle():
        order.append("idle")
        time.sleep(0.0002)          # 200 µs of "physics": in idle_work, not in compute

    loop = ServoLoop(tick, PERIOD, idle=idle)
    loop.start_thread("host")
    assert loop.wait_ticks(50, timeout=5.0)
    loop.stop()
    d = loop.stats()
    n = len(order) // 2 * 2
    assert order[:n] == ["tick", "idle"] * (n // 2)        # strictly alternating, tick first
    assert d["idle_work_p50_us"] >= 150 and d["compute_p50_us"] < d["idle_work_p50_us"]
    assert d["idle_work_p50_us"] <= d["idle_work_p99_us"] <= d["idle_work_max_us"]
    plain = ServoLoop(Counter(), PERIOD)
    plain.run_virtual(3)
    assert plain.stats()["idle_work_p50_us"] is None       # no hook: no figures


@pytest.mark.realtime
def test_idle_hook_errors_are_handled_like_tick_errors():
    seen = []

    def idle():
        raise RuntimeError("physics blew up")

    loop = ServoLoop(Counter(), PERIOD, idle=idle, on_error=lambda exc: seen.append(exc) or len(seen) < 3)
    loop.start_thread("host")
    assert wait_until(lambda: not loop.running)
    assert len(seen) == 3 and isinstance(loop.error, RuntimeError)
    with pytest.raises(TypeError):
        ServoLoop(Counter(), PERIOD, idle=5)


def test_callback_clock_holds_the_pm_qos_request_until_stop(tmp_path, monkeypatch):
    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    monkeypatch.setattr(CpuLatencyRequest, "PATH", str(target))
    loop = ServoLoop(Counter(), PERIOD, pm_qos=True)
    cb = loop.external()
    assert cb() and loop.stats()["pm_qos"] is True and loop.stats()["rt_error"] is None
    held = loop._external_qos
    assert held is not None and held.active
    assert int.from_bytes(target.read_bytes(), sys.byteorder, signed=True) == 0
    loop.stop()
    assert not held.active and loop._external_qos is None
    monkeypatch.setattr(CpuLatencyRequest, "PATH", str(tmp_path / "missing"))
    refused = ServoLoop(Counter(), PERIOD, pm_qos=True)
    refused.external()
    assert refused.stats()["pm_qos"] is False and "PM QoS" in refused.stats()["rt_error"]
    refused.stop()
    quiet = ServoLoop(Counter(), PERIOD)          # pm_qos follows rt: off
    quiet.external()
    assert quiet.stats()["pm_qos"] is False and quiet._external_qos is None
    quiet.stop()


@pytest.mark.realtime
def test_late_tick_skips_ahead_and_counts_misses():
    tick = Counter(sleep_at=20, sleep_s=0.0045)
    loop = ServoLoop(tick, PERIOD)
    loop.start_thread("host")
    assert loop.wait_ticks(60, timeout=5.0)
    loop.stop()
    d = loop.stats()
    assert d["missed"] >= 3                   # ≥ 3.5 periods lost after the 4.5 ms tick
    assert d["overruns"] >= 1
    assert d["compute_max_us"] >= 4500
    assert d["period_max_us"] >= 4500


@pytest.mark.realtime
def test_no_spin_means_every_sleep_ends_past_the_deadline():
    loop = ServoLoop(Counter(), PERIOD, spin_us=0)
    loop.start_thread()
    assert loop.wait_ticks(50, timeout=5.0)
    loop.stop()
    d = loop.stats()
    assert d["ticks"] // 2 <= d["late_wakes"] <= d["ticks"]


def test_stop_is_idempotent_and_restart_works():
    tick = Counter()
    loop = ServoLoop(tick, PERIOD)
    loop.start_thread()
    with pytest.raises(RuntimeError, match="already running"):
        loop.start_thread()
    assert loop.wait_ticks(10, timeout=5.0)
    assert loop.stop() and loop.stop()
    first = loop.ticks
    loop.start_thread()
    assert loop.wait_ticks(first + 10, timeout=5.0)
    loop.stop()
    assert loop.ticks >= first + 10
    assert loop.stats()["ticks"] <= loop.ticks - first   # stats restart with each start


def test_gc_and_switch_interval_restored_only_after_the_last_loop():
    old_switch = sys.getswitchinterval()
    a, b = ServoLoop(Counter(), PERIOD, name="a"), ServoLoop(Counter(), PERIOD, name="b")
    a.start_thread()
    b.start_thread()
    assert not gc.isenabled() and sys.getswitchinterval() < old_switch
    a.stop()
    assert not gc.isenabled()                 # b still runs
    b.stop()
    assert gc.isenabled() and sys.getswitchinterval() == old_switch


def test_refused_cpu_pinning_is_reported_not_raised():
    tick = Counter()
    loop = ServoLoop(tick, PERIOD, cpu=4095)
    loop.start_thread()
    assert loop.wait_ticks(5, timeout=5.0)
    loop.stop()
    d = loop.stats()
    assert "CPU 4095" in d["rt_error"]
    assert tick.n >= 5


def test_tick_error_without_handler_stops_the_loop_loudly(caplog):
    loop = ServoLoop(Counter(fail_at=5), PERIOD)
    loop.start_thread()
    assert wait_until(lambda: not loop.running)
    assert isinstance(loop.error, RuntimeError) and "tick 5" in str(loop.error)
    d = loop.stats()
    assert d["errors"] == 1 and "tick 5" in d["error"]
    assert any("stopping" in r.getMessage() for r in caplog.records)
    assert loop.wait_ticks(100, timeout=0.1) is False


def test_tick_error_with_handler_keeps_ticking():
    seen = []
    tick = Counter(fail_at=5)
    loop = ServoLoop(tick, PERIOD, on_error=seen.append)   # returns None: keep going
    loop.start_thread()
    assert loop.wait_ticks(30, timeout=5.0)
    assert loop.running
    loop.stop()
    assert len(seen) >= 25 and loop.stats()["errors"] == len(seen)
    assert "tick 5" in str(loop.error)        # the first error is kept


def test_handler_returning_false_or_raising_stops():
    loop = ServoLoop(Counter(fail_at=3), PERIOD, on_error=lambda exc: False)
    loop.start_thread()
    assert wait_until(lambda: not loop.running)
    assert loop.ticks == 2

    def bad_handler(exc):
        raise ValueError("handler broke")

    loop2 = ServoLoop(Counter(fail_at=3), PERIOD, on_error=bad_handler)
    loop2.start_thread()
    assert wait_until(lambda: not loop2.running)
    assert loop2.stats()["errors"] == 2


def test_wait_ticks():
    loop = ServoLoop(Counter(), PERIOD)
    assert loop.wait_ticks(1, timeout=0.01) is False          # not started
    loop.start_thread()
    results = []
    waiters = [threading.Thread(target=lambda n=n: results.append(loop.wait_ticks(n, 5.0)))
               for n in (5, 20, 40)]
    for w in waiters:
        w.start()
    for w in waiters:
        w.join()
    assert results == [True, True, True] and loop.ticks >= 40
    assert loop.wait_ticks(3) is True                         # already past
    late = []
    w = threading.Thread(target=lambda: late.append(loop.wait_ticks(10 ** 9, 5.0)))
    w.start()
    time.sleep(0.02)
    loop.stop()
    w.join(2.0)
    assert late == [False]                                    # woken by stop, not by the timeout


def test_a_device_clock_counts_misses_by_device_time_not_by_arrival_gaps():
    """A device-clocked tick marks each sample with its device time: misses are the device
    periods no tick served. Samples that arrive 10 ms apart but 1 ms apart in device time
    (a device that ran late, or a burst served back to back) miss nothing; a sample two
    periods after the one before misses one. Before, every arrival gap of 1.5 periods or
    more counted as misses (here ~9 a gap), although each frame was served."""
    frames: queue.Queue = queue.Queue()

    def tick():
        try:
            t = frames.get(timeout=0.02)
        except queue.Empty:
            return                       # a read timeout: a tick without a sample
        loop.mark_sample(t)

    loop = ServoLoop(tick, PERIOD)
    loop.start_thread("device")
    try:
        for i in range(5):               # device time 0 … 4 ms, 10 ms apart on arrival
            frames.put(i * PERIOD)
            time.sleep(0.01)
        for t in (5, 6, 7):              # a burst
            frames.put(t * PERIOD)
        frames.put(9 * PERIOD)           # frame 8 never served
        guard = time.monotonic() + 10
        while not frames.empty() and time.monotonic() < guard:
            time.sleep(0.01)
        time.sleep(0.05)
    finally:
        loop.stop()
    assert loop.stats()["missed"] == 1


def test_tick_waiters_wake_in_order_and_every_one_on_close():
    """The waiter heap alone, with a counter the test moves (no clock, no timing)."""
    w = TickWaiters()
    count = [0]
    assert w.wait(1, lambda: count[0], timeout=0.01) is False     # not open: no waiting
    w.open()
    woke: "queue.Queue[tuple]" = queue.Queue()
    threads = [threading.Thread(target=lambda n=n: woke.put((n, w.wait(n, lambda: count[0], 30.0))))
               for n in (7, 3, 5)]
    for t in threads:
        t.start()
    assert wait_until(lambda: len(w._heap) == 3)
    assert w.wake_at == 3                                        # the smallest first
    count[0] = 5
    w.fire(5)
    assert sorted((woke.get(timeout=5.0), woke.get(timeout=5.0))) == [(3, True), (5, True)]
    assert w.wake_at == 7
    w.fire(count[0], final=True)                                 # the loop stopped: wake the rest
    assert woke.get(timeout=5.0) == (7, False)
    for t in threads:
        t.join(5.0)
    assert w.wake_at > 10 ** 12 and w.wait(6, lambda: count[0], 0.01) is False
    assert w.wait(5, lambda: count[0]) is True                   # already reached: no waiting


def test_clock_is_one_vocabulary_and_serialises_as_its_value():
    assert THREAD_CLOCKS == (Clock.HOST, Clock.DEVICE) == ("host", "device")
    loop = ServoLoop(Counter(), PERIOD)
    assert loop.clock is None
    loop.run_virtual(3)
    d = loop.stats()
    assert d["clock"] is Clock.VIRTUAL and loop.clock == "virtual"
    assert json.loads(json.dumps({"clock": d["clock"]})) == {"clock": "virtual"}
    assert f"{loop.clock}" == str(loop.clock) == "virtual" and "clock=virtual" in repr(loop)
    for given in ("host", Clock.HOST):                           # a plain string is still taken
        loop.start_thread(given)
        try:
            assert loop.wait_ticks(loop.ticks + 2, timeout=5.0)
            assert loop.stats()["clock"] is Clock.HOST
        finally:
            loop.stop()
    loop.external()
    assert loop.clock is Clock.CALLBACK
    loop.stop()


def test_the_old_servo_CLOCKS_name_still_imports_with_a_deprecation():
    with pytest.warns(DeprecationWarning, match="THREAD_CLOCKS"):
        from hapticbridge.servo import CLOCKS
    assert CLOCKS == THREAD_CLOCKS


def test_device_stats_name_the_clock_as_a_plain_string_in_json():
    import hapticbridge as hb
    with hb.open("mock://?realtime=0") as dev:
        dev.run(0.01)
        d = dev.stats()
    assert d["clock"] is Clock.VIRTUAL
    assert json.loads(json.dumps(d, default=str))["clock"] == "virtual"
    assert '"clock": "virtual"' in json.dumps({"clock": d["clock"]})


def test_stop_from_inside_the_tick():
    holder = {}

    def tick():
        if loop.ticks >= 9:
            holder["stopped"] = loop.stop()

    loop = ServoLoop(tick, PERIOD)
    loop.start_thread()
    assert wait_until(lambda: not loop.running)
    assert loop.ticks == 10 and holder["stopped"] is True


def test_tick_allocates_nothing_that_outlives_it():
    loop = ServoLoop(Counter(), PERIOD)
    loop.start_thread()
    assert loop.wait_ticks(20, timeout=5.0)
    tracemalloc.start()
    try:
        n0 = loop.ticks
        before = tracemalloc.get_traced_memory()[0]
        assert loop.wait_ticks(n0 + 200, timeout=5.0)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
        loop.stop()
    # the waiter's own Event and bookkeeping are the only survivors
    assert after - before < 8192


# -- device clock -------------------------------------------------------------------------------

def test_device_clock_ticks_on_each_sample():
    samples: queue.Queue = queue.Queue()
    got = []

    def tick():
        try:
            item = samples.get(timeout=0.05)
        except queue.Empty:
            return
        loop.mark_sample()
        got.append(item)

    loop = ServoLoop(tick, PERIOD)
    loop.start_thread("device")

    def device():
        for k in range(60):
            samples.put(k)
            time.sleep(0.003)           # a slow stream: every gap is ≥ 1.5 periods

    dev = threading.Thread(target=device)
    dev.start()
    dev.join()
    assert wait_until(lambda: len(got) == 60)
    loop.stop()
    d = loop.stats()
    assert got == list(range(60))
    assert d["clock"] == "device"
    assert d["period_p50_us"] >= 3000          # periods between samples, not between reads
    assert d["compute_p50_us"] < 1000          # the wait is not compute time
    assert d["missed"] >= 59 * 2               # 3 ms gaps at a 1 ms period: ≥ 2 frames each


# -- virtual clock -------------------------------------------------------------------------------

def test_run_virtual_is_lock_step_in_the_callers_thread():
    where = []
    loop = ServoLoop(lambda: where.append(threading.get_ident()), PERIOD)
    assert loop.run_virtual(500) == 500
    assert set(where) == {threading.get_ident()}
    d = loop.stats()
    assert d["ticks"] == 500 and d["clock"] == "virtual" and d["missed"] == 0
    assert d["period_p50_us"] == d["period_max_us"] == 1000.0 and d["rate_hz"] == pytest.approx(1000.0)
    assert d["compute_p50_us"] is not None
    assert loop.run_virtual(250) == 250 and loop.stats()["ticks"] == 750   # continues
    assert not loop.running


def test_run_virtual_stops_on_error_without_handler():
    tick = Counter(fail_at=7)
    loop = ServoLoop(tick, PERIOD)
    assert loop.run_virtual(100) == 6
    assert "tick 7" in str(loop.error)


def test_run_virtual_allocates_nothing_that_survives():
    loop = ServoLoop(Counter(), PERIOD)
    loop.run_virtual(100)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        loop.run_virtual(20_000)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 4096


# -- external (callback) clock ---------------------------------------------------------------------

def test_external_callback_from_a_foreign_thread():
    tick = Counter()
    loop = ServoLoop(tick, PERIOD)
    callback = loop.external()
    assert loop.running and loop.clock == "callback"
    returned = []

    def vendor_scheduler():
        for k in range(100):
            returned.append(callback("sample", "cmd"))
        time.sleep(0.0055)               # the vendor stalls: ≥ 4 frames lost
        returned.append(callback("sample", "cmd"))

    th = threading.Thread(target=vendor_scheduler)
    th.start()
    th.join()
    assert not gc.isenabled()            # frozen while the callback clock is active
    loop.stop()
    assert gc.isenabled()
    assert callback("sample", "cmd") is False      # after stop: nothing runs
    d = loop.stats()
    assert returned == [True] * 101 and tick.n == 101 == d["ticks"]
    assert tick.args == ("sample", "cmd")
    assert d["missed"] >= 4
    assert d["period_max_us"] >= 5500


def test_external_wraps_a_given_function():
    loop = ServoLoop(Counter(), PERIOD)
    seen = []
    cb = loop.external(lambda sample, cmd: seen.append((sample, cmd)))
    assert cb(1, 2) and cb(3, 4)
    loop.stop()
    assert seen == [(1, 2), (3, 4)] and loop.stats()["ticks"] == 2
    with pytest.raises(TypeError):
        ServoLoop(Counter()).external(5)


def test_external_error_handler_false_ends_the_callbacks():
    loop = ServoLoop(Counter(fail_at=3), PERIOD, on_error=lambda exc: False)
    cb = loop.external()
    assert [cb(), cb(), cb(), cb()] == [True, True, False, False]
    assert not loop.running and gc.isenabled()


# -- configuration errors ----------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, exc", [
    ({"period": 0.0}, ValueError), ({"period": float("inf")}, ValueError),
    ({"spin_us": 5000}, ValueError), ({"cpu": -1}, ValueError),
    ({"on_error": 3}, TypeError), ({"switch_interval": 0.0}, ValueError),
    ({"rt_priority": 0}, ValueError), ({"rt_priority": 120}, ValueError),
])
def test_bad_configuration(kwargs, exc):
    with pytest.raises(exc):
        ServoLoop(Counter(), **kwargs)


def test_thread_setup_failure_raises_in_start_thread(monkeypatch):
    import hapticbridge.servo as servo

    def refuse(switch_interval):
        raise OSError("no settings today")

    monkeypatch.setattr(servo._SETTINGS, "enter", refuse)
    loop = ServoLoop(Counter(), PERIOD)
    with pytest.raises(RuntimeError, match="failed to start"):
        loop.start_thread()
    assert not loop.running and isinstance(loop.error, OSError)


def test_bad_tick_and_clock():
    with pytest.raises(TypeError):
        ServoLoop(42)
    loop = ServoLoop(Counter())
    with pytest.raises(ValueError, match="clock"):
        loop.start_thread("vendor")
    with pytest.raises(ValueError):
        loop.run_virtual(-1)


@pytest.mark.realtime
def test_reset_stats_beside_a_running_loop_keeps_every_block_count_true():
    """reset_stats() from another thread while the servo records: the statistics it leaves
    are whole (each histogram's block counts equal the sums of their bins), so percentiles
    stay right. Zeroing in place beside the recording thread could leave blocks off."""
    from hapticbridge.servo import BLOCK_SHIFT
    loop = ServoLoop(Counter(), period=20e-6, spin_us=0.0)   # ticks back to back: records most often
    loop.start_thread("host")
    try:
        assert wait_until(lambda: loop.stats()["ticks"] > 0)
        for _ in range(2000):
            loop.reset_stats()
        assert wait_until(lambda: loop.stats()["ticks"] > 0)
    finally:
        loop.stop()
    s = loop._stats
    for hist, blocks in ((s.period_hist, s.period_blocks), (s.jitter_hist, s.jitter_blocks),
                         (s.compute_hist, s.compute_blocks), (s.idle_hist, s.idle_blocks)):
        sums = [sum(hist[k << BLOCK_SHIFT:(k + 1) << BLOCK_SHIFT]) for k in range(len(blocks))]
        assert sums == blocks
    assert sum(s.compute_hist) == s.ticks > 0
