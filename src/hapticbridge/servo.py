"""The servo clock: run one pipeline ``tick()`` per period and keep timing statistics.

Four clocks (see ``transports/base.py``):

- ``start_thread("host")``: our own clock in a new thread. Absolute deadlines
  on ``time.perf_counter_ns``; sleep until ``spin_us`` before the deadline,
  then spin; if a tick ends one period or more past the next deadline, skip
  ahead to the next future deadline and count the skipped ticks as missed.
- ``start_thread("device")``: the device owns the clock; the thread calls
  ``tick()`` back to back and ``tick`` blocks inside the transport read.
  Periods are measured between ticks, or between ``mark_sample()`` calls when
  the tick reports when its sample arrived (then compute time excludes the wait).
- ``run_virtual(n)``: lock-step virtual time in the caller's thread, n ticks
  back to back, no sleeping; periods are recorded as nominal.
- ``external()``: a callable for a foreign scheduler (the vendor's servo
  thread) that times and runs one tick per call.

While a thread or external clock runs, the cyclic garbage collector is
collected, frozen and disabled, and ``sys.setswitchinterval`` is lowered (so a
CPU-bound Python thread cannot hold the GIL for 5 ms); both are process-wide
and restored when the last loop stops (an application that makes reference
cycles while the loop runs can call ``gc.collect()`` itself at a quiet
moment; it pauses every thread, the servo's included). SCHED_FIFO (``rt=True``) and CPU
pinning (``cpu=N``) are applied to the servo thread when the system permits;
a refusal is recorded in ``stats()["rt_error"]``, never raised.

In thread mode a CPU-bound Python thread of the application shares the GIL
with the servo: the lowered switch interval keeps the rate, but a GIL holder
preempted by the OS stalls the servo too. ``hb.open(url, process=True)``
(the servo alone in a child process) is the remedy; the benchmark
(tools/bench_servo.py) measures both.

Errors: an exception raised by ``tick`` is caught and kept in ``error`` (the
first one since start) and counted. With ``on_error`` the loop calls
``on_error(exc)`` and KEEPS TICKING, so a fault-zeroing pipeline keeps writing
zero torque, unless ``on_error`` returns False (or itself raises), which
stops the loop. Without ``on_error`` the loop logs the exception and stops:
nobody is there to make the output safe. Either way the loop never dies
silently: ``running`` turns False, ``error`` holds the exception.

Nothing allocated in a tick outlives it: the statistics are preallocated
histograms of plain ints.
"""
from __future__ import annotations

import ctypes
import gc
import heapq
import logging
import math
import os
import sys
import threading
import time
from bisect import bisect_left
from itertools import accumulate
from typing import Any, Callable, Optional

__all__ = ["TimingStats", "ServoLoop", "CpuLatencyRequest", "CLOCKS", "CONTRACT_KEYS",
           "histogram_percentile", "histogram_percentiles", "histogram_blocks"]

log = logging.getLogger("hapticbridge.servo")

CLOCKS = ("host", "device")
#: keys every stats dict carries (the public contract of Device.stats())
CONTRACT_KEYS = ("ticks", "rate_hz", "period_p50_us", "period_p99_us", "period_p999_us",
                 "period_max_us", "missed", "compute_p50_us", "compute_p99_us")
_NEVER = 1 << 62
_P3 = (0.50, 0.99, 0.999)
_P2 = (0.50, 0.99)


#: the two-level histograms: fine bins grouped in blocks of 2**BLOCK_SHIFT, whose counts
#: are kept beside the bins as they are recorded (one more increment), so a percentile
#: reads ~hundreds of block counts and one block instead of every bin
BLOCK_SHIFT = 6
_BLOCK = 1 << BLOCK_SHIFT
_ZEROS = [0] * 1024


def histogram_blocks(n_bins: int) -> list:
    """The block counts for a histogram of ``n_bins`` bins (all zero)."""
    return [0] * ((n_bins + _BLOCK - 1) >> BLOCK_SHIFT)


def zero_histogram(hist: list) -> None:
    """Zero ``hist`` in place, 1024 bins at a time (never one long C call holding the GIL)."""
    n = len(hist)
    for a in range(0, n, 1024):
        b = min(n, a + 1024)
        hist[a:b] = _ZEROS[:b - a]


def histogram_percentile(hist: list, p: float) -> Optional[float]:
    """The p-quantile (0..1) of a histogram as a bin index (1 µs bins: µs); None if empty.

    The plain reference: it accumulates every bin (a long C call and a list as long
    as ``hist``); the servo's statistics use ``histogram_percentiles``."""
    cum = list(accumulate(hist))
    n = cum[-1]
    if n == 0:
        return None
    target = max(1, math.ceil(p * n))
    return float(bisect_left(cum, target))


def histogram_percentiles(hist: list, blocks: list, ps) -> list:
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
    out = []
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

    __slots__ = ("max_us", "nominal_ns", "period_hist", "jitter_hist", "compute_hist",
                 "period_blocks", "jitter_blocks", "compute_blocks", "idle_blocks",
                 "ticks", "periods", "missed", "overruns", "late_wakes", "period_sum_ns", "period_max_ns",
                 "period_min_ns", "jitter_max_ns", "compute_sum_ns", "compute_max_ns",
                 "idle_hist", "idle_count", "idle_max_ns", "start_ns", "end_ns", "start_time")

    def __init__(self, max_us: int = 20000, period: float = 0.001) -> None:
        if not isinstance(max_us, int) or max_us < 10:
            raise ValueError(f"max_us must be an int ≥ 10, got {max_us!r}")
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a finite number of seconds > 0, got {period!r}")
        self.max_us = max_us
        self.nominal_ns = int(round(period * 1e9))
        self.period_hist = [0] * (max_us + 1)
        self.jitter_hist = [0] * (max_us + 1)
        self.compute_hist = [0] * (max_us + 1)
        self.idle_hist = [0] * (max_us + 1)
        self.period_blocks = histogram_blocks(max_us + 1)
        self.jitter_blocks = histogram_blocks(max_us + 1)
        self.compute_blocks = histogram_blocks(max_us + 1)
        self.idle_blocks = histogram_blocks(max_us + 1)
        self.reset()

    def reset(self) -> None:
        """Forget everything recorded (histograms are zeroed in place, in short pieces)."""
        for h in (self.period_hist, self.jitter_hist, self.compute_hist, self.idle_hist,
                  self.period_blocks, self.jitter_blocks, self.compute_blocks, self.idle_blocks):
            zero_histogram(h)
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
        top = self.max_us
        self.ticks += 1
        if period_ns >= 0:
            self.periods += 1
            self.period_sum_ns += period_ns
            i = (period_ns + 500) // 1000
            if i > top:
                i = top
            self.period_hist[i] += 1            # the bin before its block (histogram_percentiles)
            self.period_blocks[i >> BLOCK_SHIFT] += 1
            if period_ns > self.period_max_ns:
                self.period_max_ns = period_ns
            if period_ns < self.period_min_ns:
                self.period_min_ns = period_ns
            j = period_ns - self.nominal_ns
            if j < 0:
                j = -j
            if j > self.jitter_max_ns:
                self.jitter_max_ns = j
            i = (j + 500) // 1000
            if i > top:
                i = top
            self.jitter_hist[i] += 1
            self.jitter_blocks[i >> BLOCK_SHIFT] += 1
        self.compute_sum_ns += compute_ns
        if compute_ns > self.compute_max_ns:
            self.compute_max_ns = compute_ns
        if compute_ns > self.nominal_ns:
            self.overruns += 1
        i = (compute_ns + 500) // 1000
        if i > top:
            i = top
        self.compute_hist[i] += 1
        self.compute_blocks[i >> BLOCK_SHIFT] += 1

    def record_idle(self, idle_ns: int) -> None:
        """The work done between two ticks (the ``idle`` hook: a simulated device's physics), ns."""
        self.idle_count += 1
        if idle_ns > self.idle_max_ns:
            self.idle_max_ns = idle_ns
        i = (idle_ns + 500) // 1000
        top = self.max_us
        if i > top:
            i = top
        self.idle_hist[i] += 1
        self.idle_blocks[i >> BLOCK_SHIFT] += 1

    def mark_start(self, t_ns: int) -> None:
        """The clock's start (perf_counter_ns) and wall time, for elapsed/rate."""
        self.start_ns = t_ns
        self.end_ns = t_ns
        self.start_time = time.time()

    def _pcts(self, hist: list, blocks: list, ps, max_ns: int) -> list:
        """Percentiles in µs; a value in the overflow bin, or rounded past the maximum
        ``max_ns``, reports the maximum."""
        top = max_ns / 1000.0
        cap = self.max_us
        return [v if v is None or (v < cap and v <= top) else top
                for v in histogram_percentiles(hist, blocks, ps)]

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
        p50, p99, p999 = self._pcts(self.period_hist, self.period_blocks, _P3, period_max_ns)
        c50, c99, c999 = self._pcts(self.compute_hist, self.compute_blocks, _P3, compute_max_ns)
        j50, j99, j999 = self._pcts(self.jitter_hist, self.jitter_blocks, _P3, jitter_max_ns)
        i50, i99 = self._pcts(self.idle_hist, self.idle_blocks, _P2, idle_max_ns)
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


# -- process-wide settings shared by every running loop ------------------------------------

class _ProcessSettings:
    """Reference-counted gc freeze and switch interval (process-wide state).

    Servo loops take both; other real-time threads (the in-process firmware
    emulator) take only the switch interval, through ``fast_switching``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._gc_users = 0
        self._switch_users = 0
        self._gc_was_enabled = True
        self._old_switch = sys.getswitchinterval()

    def enter(self, switch_interval: Optional[float], freeze_gc: bool = True) -> None:
        with self._lock:
            if freeze_gc:
                if self._gc_users == 0:
                    self._gc_was_enabled = gc.isenabled()
                    gc.collect()
                    gc.freeze()
                    gc.disable()
                self._gc_users += 1
            if self._switch_users == 0:
                self._old_switch = sys.getswitchinterval()
            self._switch_users += 1
            if switch_interval is not None and switch_interval < sys.getswitchinterval():
                sys.setswitchinterval(switch_interval)

    def exit(self, freeze_gc: bool = True) -> None:
        with self._lock:
            self._switch_users -= 1
            if self._switch_users == 0:
                sys.setswitchinterval(self._old_switch)
            if freeze_gc:
                self._gc_users -= 1
                if self._gc_users == 0:
                    gc.unfreeze()
                    if self._gc_was_enabled:
                        gc.enable()

    @property
    def users(self) -> int:
        return self._gc_users


_SETTINGS = _ProcessSettings()


class fast_switching:
    """While active, the GIL switch interval is at most ``interval`` (s), shared
    and reference-counted with the servo loops (restored when the last one ends)."""

    def __init__(self, interval: float = 1e-4) -> None:
        self.interval = interval
        self._active = False

    def __enter__(self) -> "fast_switching":
        if not self._active:
            _SETTINGS.enter(self.interval, freeze_gc=False)
            self._active = True
        return self

    def __exit__(self, *exc) -> None:
        if self._active:
            self._active = False
            _SETTINGS.exit(freeze_gc=False)


def _set_timer_slack(ns: int) -> bool:
    """Linux: make this thread's sleeps wake within ``ns`` (prctl PR_SET_TIMERSLACK)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


#: sched_setattr's syscall number by machine (the syscall has no libc wrapper)
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "arm64": 274, "riscv64": 274, "i686": 351, "i386": 351,
                  "armv7l": 380, "ppc64le": 355, "ppc64": 355, "s390x": 345}
SHORT_SLICE_NS = 100_000    # the shortest slice EEVDF grants (0.1 ms)


def request_short_slice(ns: int = SHORT_SLICE_NS) -> bool:
    """Linux ≥ 6.12: ask the scheduler (EEVDF) for a short slice for this SCHED_OTHER thread.

    ``sched_setattr``'s ``sched_runtime`` is a fair task's slice request; no privilege
    needed. A thread that wakes every period to run for a fraction of it then preempts
    a CPU-bound task when it wakes, instead of waiting for the end of that task's slice
    (0.7 ms × (1 + log2 CPUs), 1.4 ms on 2 CPUs): on a busy machine its wake-ups are
    late by a millisecond or more far less often. The policy and nice value are kept;
    a SCHED_FIFO thread is left alone; older kernels accept and ignore the request.
    True when the kernel took it."""
    if not sys.platform.startswith("linux"):
        return False
    import platform
    import struct
    nr = _SCHED_SETATTR.get(platform.machine())
    try:
        if nr is None or os.sched_getscheduler(0) != os.SCHED_OTHER:
            return False
        nice = os.getpriority(os.PRIO_PROCESS, 0)     # this thread's (Linux: per thread)
        # struct sched_attr: size, policy, flags, nice, priority, runtime, deadline, period
        attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQ", 48, os.SCHED_OTHER, 0, nice, 0,
                                                       int(ns), 0, 0), 48)
        return ctypes.CDLL(None, use_errno=True).syscall(nr, 0, attr, 0) == 0
    except (OSError, AttributeError, ValueError):
        return False


class CpuLatencyRequest:
    """Hold a Linux PM QoS CPU latency request (``/dev/cpu_dma_latency``) while open.

    With ``max_us=0`` idle CPUs stop entering halt/deep sleep states, which is
    what makes a sleeping servo thread wake up milliseconds late, notably in
    virtual machines (the vCPU halts and the hypervisor runs something else).
    This is what ``cyclictest`` does. It is system-wide and costs power on
    idle CPUs while held; it needs write access to the device (root). Use as
    a context manager or ``open()``/``close()``; ``error`` says why a request
    was refused (it never raises for that).
    """

    PATH = "/dev/cpu_dma_latency"

    def __init__(self, max_us: int = 0) -> None:
        if not isinstance(max_us, int) or max_us < 0:
            raise ValueError(f"max_us must be an int ≥ 0, got {max_us!r}")
        self.max_us = max_us
        self._fd: Optional[int] = None
        self.error: Optional[str] = None

    @property
    def active(self) -> bool:
        return self._fd is not None

    def open(self) -> bool:
        """Place the request; True when it is in force."""
        if self._fd is not None:
            return True
        try:
            fd = os.open(self.PATH, os.O_WRONLY)
        except OSError as exc:
            self.error = f"PM QoS request refused ({self.PATH}: {exc.strerror or exc})"
            return False
        try:
            os.write(fd, int(self.max_us).to_bytes(4, sys.byteorder, signed=True))
        except OSError as exc:
            os.close(fd)
            self.error = f"PM QoS request refused (write: {exc.strerror or exc})"
            return False
        self._fd = fd
        self.error = None
        return True

    def close(self) -> None:
        """Withdraw the request (the kernel drops it when the file closes). Idempotent."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> "CpuLatencyRequest":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _sched_name(policy: int) -> str:
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE"):
        if getattr(os, name, None) == policy:
            return name
    return str(policy)


class ServoLoop:
    """Run ``tick()`` (one whole pipeline step) at ``period`` seconds.

    ``rt`` ask for SCHED_FIFO at ``rt_priority`` in the servo thread; ``cpu``
    pin the servo thread to that CPU; ``spin_us`` how long before a deadline
    to stop sleeping and spin; ``switch_interval`` the GIL switch interval
    while running (s; None leaves it); ``on_error(exc)`` fault handler (see
    the module docstring); ``max_us`` histogram range; ``pm_qos`` hold a
    ``CpuLatencyRequest(0)`` while a thread or callback clock runs (system-wide:
    keeps idle CPUs out of halt states; a refusal lands in ``stats()["rt_error"]``);
    None (default) means the same as ``rt``: part of the real-time recipe.
    ``idle()`` (host clock only) runs after each tick, outside the timed
    tick, before the wait for the next deadline: a simulated device advances
    its physics there, as a real device's time passes between ticks; its
    duration is histogrammed apart (``idle_work_*`` in stats) and an
    exception from it is handled like one from ``tick``.
    """

    def __init__(self, tick: Callable[..., Any], period: float = 0.001, *, rt: bool = False,
                 cpu: Optional[int] = None, spin_us: float = 200.0,
                 name: str = "hapticbridge-servo", on_error: Optional[Callable] = None,
                 rt_priority: int = 50, switch_interval: Optional[float] = 1e-4,
                 max_us: int = 20000, pm_qos: Optional[bool] = None,
                 idle: Optional[Callable[[], Any]] = None) -> None:
        if not callable(tick):
            raise TypeError(f"tick must be callable, got {tick!r}")
        if idle is not None and not callable(idle):
            raise TypeError(f"idle must be callable or None, got {idle!r}")
        if not (isinstance(period, (int, float)) and math.isfinite(period) and 1e-5 <= period <= 1.0):
            raise ValueError(f"period must be between 1e-5 and 1 s, got {period!r}")
        if not (isinstance(spin_us, (int, float)) and 0 <= spin_us <= period * 1e6):
            raise ValueError(f"spin_us must be between 0 and the period ({period * 1e6:g} µs), got {spin_us!r}")
        if cpu is not None and (not isinstance(cpu, int) or cpu < 0):
            raise ValueError(f"cpu must be a CPU number ≥ 0 or None, got {cpu!r}")
        if on_error is not None and not callable(on_error):
            raise TypeError(f"on_error must be callable or None, got {on_error!r}")
        if not isinstance(rt_priority, int) or not 1 <= rt_priority <= 99:
            raise ValueError(f"rt_priority must be an int in 1..99, got {rt_priority!r}")
        if switch_interval is not None and not (0 < switch_interval < 1):
            raise ValueError(f"switch_interval must be in (0, 1) s or None, got {switch_interval!r}")
        self._tick = tick
        self._idle = idle
        self.period = float(period)
        self._period_ns = int(round(period * 1e9))
        self.rt = bool(rt)
        self.cpu = cpu
        self.rt_priority = int(rt_priority)
        self.spin_us = float(spin_us)
        self._spin_ns = int(spin_us * 1000)
        self.name = name
        self.on_error = on_error
        self.switch_interval = switch_interval
        self.pm_qos = self.rt if pm_qos is None else bool(pm_qos)
        self._stats = TimingStats(max_us=max_us, period=self.period)
        self._thread: Optional[threading.Thread] = None
        self._external_active = False
        self._external_qos: Optional[CpuLatencyRequest] = None
        self._virtual_active = False
        self._accepting = False          # wait_ticks may register (guarded by _lock)
        self._stop_requested = False
        self._clock: Optional[str] = None
        self._ticks = 0
        self._errors = 0
        self.error: Optional[BaseException] = None
        self._rt_info: dict = {"sched": _sched_name(os.sched_getscheduler(0))
                               if hasattr(os, "sched_getscheduler") else "unknown",
                               "cpu": None, "rt_error": None, "pm_qos": False}
        self._mark_ns = -1
        self._last_ns = -1
        self._lock = threading.Lock()
        self._waiters: list = []
        self._wake_at = _NEVER
        self._started = threading.Event()
        self._setup_error: Optional[BaseException] = None

    # -- state ---------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        """True while a thread or external clock is active."""
        t = self._thread
        return (t is not None and t.is_alive()) or self._external_active or self._virtual_active

    @property
    def native_id(self) -> Optional[int]:
        """The OS thread id of the servo thread (thread clocks, while running), else None."""
        t = self._thread
        return t.native_id if t is not None and t.is_alive() else None

    @property
    def ticks(self) -> int:
        """Ticks run since the loop was created (never reset; for wait_ticks)."""
        return self._ticks

    @property
    def clock(self) -> Optional[str]:
        """The clock in use: "host", "device", "virtual", "callback", or None."""
        return self._clock

    def stats(self) -> dict:
        """Timing statistics since the last start (see TimingStats.as_dict), plus
        clock, sched ("SCHED_FIFO"/"SCHED_OTHER"; "foreign" for a callback clock), cpu,
        rt_error, pm_qos, errors; a device clock's short_slice (request_short_slice granted)."""
        d = self._stats.as_dict()
        d.update(self._rt_info)
        d["clock"] = self._clock
        d["errors"] = self._errors
        d["error"] = repr(self.error) if self.error is not None else None
        return d

    def reset_stats(self) -> None:
        """Start the statistics afresh (the tick counter keeps counting).

        Safe while the loop runs: a fresh TimingStats is built in the caller's
        thread and swapped in whole; the servo thread takes it at its next tick
        and never records into a half-zeroed one (resetting in place beside it
        could leave block counts out of step with their bins)."""
        old = self._stats
        fresh = TimingStats(max_us=old.max_us, period=self.period)
        fresh.mark_start(time.perf_counter_ns())
        self._last_ns = -1
        self._stats = fresh

    # -- starting and stopping ---------------------------------------------------------------
    def _begin(self, clock: str) -> None:
        if self.running:
            raise RuntimeError(f"servo loop {self.name!r} is already running ({self._clock} clock)")
        self._clock = clock
        self._stop_requested = False
        self.error = None
        self._errors = 0
        self._stats.reset()
        self._last_ns = -1
        self._mark_ns = -1
        with self._lock:
            self._accepting = True

    def start_thread(self, clock: str = "host", timeout: float = 5.0) -> None:
        """Run the loop in a new thread on the "host" clock (ours) or the
        "device" clock (tick blocks in the transport read). Returns once the
        thread has applied its scheduling settings."""
        if clock not in CLOCKS:
            raise ValueError(f"unknown clock {clock!r}; start_thread takes one of {', '.join(CLOCKS)} "
                             f"(use run_virtual() or external() for the others)")
        self._begin(clock)
        self._started.clear()
        target = self._run_host if clock == "host" else self._run_device
        self._thread = threading.Thread(target=self._thread_main, args=(target,), name=self.name,
                                        daemon=True)
        self._setup_error = None
        self._thread.start()
        if not self._started.wait(timeout):
            raise RuntimeError(f"servo thread {self.name!r} did not start within {timeout} s")
        if self._setup_error is not None:
            self._thread.join(timeout)
            raise RuntimeError(f"servo thread {self.name!r} failed to start: "
                               f"{self._setup_error!r}") from self._setup_error

    def stop(self, timeout: float = 1.0) -> bool:
        """Stop the loop and join its thread; idempotent. True if it has stopped
        (False if a tick is still blocked after ``timeout`` seconds)."""
        self._stop_requested = True
        t = self._thread
        stopped = True
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
            stopped = not t.is_alive()
        with self._lock:
            was_external, self._external_active = self._external_active, False
        if was_external:
            _SETTINGS.exit()
            qos, self._external_qos = self._external_qos, None
            if qos is not None:
                qos.close()
            self._fire_waiters(final=True)
        return stopped

    # -- the thread ------------------------------------------------------------------------
    def _thread_main(self, target: Callable[[], None]) -> None:
        entered = False
        qos = CpuLatencyRequest(0) if self.pm_qos else None
        try:
            if qos is not None:
                qos.open()
            _SETTINGS.enter(self.switch_interval)
            entered = True
            self._apply_scheduling(qos)
            self._stats.mark_start(time.perf_counter_ns())
            self._started.set()
            target()
        except BaseException as exc:  # the loop machinery itself failed: never silently
            if not self._started.is_set():
                self._setup_error = exc
            self._record_error(exc)
            log.exception("servo loop %r failed", self.name)
        finally:
            if qos is not None:
                qos.close()
            if entered:
                _SETTINGS.exit()
            self._started.set()
            self._fire_waiters(final=True)

    def _apply_scheduling(self, qos: Optional[CpuLatencyRequest] = None) -> None:
        info = {"sched": "SCHED_OTHER", "cpu": None, "rt_error": None,
                "pm_qos": bool(qos is not None and qos.active)}
        problems = []
        if qos is not None and not qos.active:
            problems.append(qos.error or "PM QoS request refused")
        try:
            info["cpu"] = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            pass
        if self.cpu is not None:
            try:
                os.sched_setaffinity(0, {self.cpu})
                info["cpu"] = self.cpu
            except (AttributeError, OSError, ValueError) as exc:
                problems.append(f"pinning to CPU {self.cpu} refused: {exc}")
        if self.rt:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
            except AttributeError:
                problems.append("SCHED_FIFO is not available on this platform")
            except (OSError, ValueError) as exc:
                problems.append(f"SCHED_FIFO refused ({exc}); it needs CAP_SYS_NICE or an rtprio "
                                f"limit (ulimit -r / limits.conf)")
        try:
            info["sched"] = _sched_name(os.sched_getscheduler(0))
        except (AttributeError, OSError):
            info["sched"] = "unknown"
        _set_timer_slack(1000)
        if problems:
            info["rt_error"] = "; ".join(problems)
            log.warning("servo loop %r: %s", self.name, info["rt_error"])
        self._rt_info = info

    def _run_host(self) -> None:
        stats = self._stats
        record = stats.record
        record_idle = stats.record_idle
        tick = self._tick
        idle = self._idle
        pc = time.perf_counter_ns
        sleep = time.sleep
        period = self._period_ns
        spin = self._spin_ns
        deadline = pc() + period
        last = -1
        while not self._stop_requested:
            remaining = deadline - pc()
            if remaining > spin:
                sleep((remaining - spin) * 1e-9)
                if pc() > deadline:          # woke past the deadline: spin_us too short here
                    stats.late_wakes += 1
            while pc() < deadline:
                pass
            t0 = pc()
            try:
                tick()
            except Exception as exc:
                if not self._handle_error(exc):
                    break
            t1 = pc()
            if self._stats is not stats:        # reset_stats swapped in a fresh one
                stats = self._stats
                record = stats.record
                record_idle = stats.record_idle
                last = -1
            record(t0 - last if last >= 0 else -1, t1 - t0)
            stats.end_ns = t1
            last = t0
            n = self._ticks + 1
            self._ticks = n
            if n >= self._wake_at:
                self._fire_waiters()
            deadline += period
            late = t1 - deadline
            if late >= period:
                skipped = late // period + 1
                stats.missed += skipped
                deadline += skipped * period
            if idle is not None:
                i0 = pc()
                try:
                    idle()
                except Exception as exc:
                    if not self._handle_error(exc):
                        break
                record_idle(pc() - i0)

    def _run_device(self) -> None:
        stats = self._stats
        tick = self._tick
        pc = time.perf_counter_ns
        # each frame wakes this thread: on a busy machine, behind a CPU-bound task's slice,
        # a wake-up a period late lets the next frame supersede this one (a tick lost)
        self._rt_info["short_slice"] = request_short_slice()
        while not self._stop_requested:
            t0 = pc()
            self._mark_ns = -1
            try:
                tick()
            except Exception as exc:
                if not self._handle_error(exc):
                    break
            self._record_external(t0, pc())

    def mark_sample(self) -> None:
        """Device/callback clocks: call from the tick right after the sample
        arrived; periods are then measured between samples and compute time
        runs from the sample to the end of the tick (excluding the wait)."""
        self._mark_ns = time.perf_counter_ns()

    def _record_external(self, t0: int, t1: int) -> None:
        """Record a tick of a foreign clock: period between samples, misses from gaps."""
        mark = self._mark_ns
        if mark >= 0:
            t0 = mark
        last = self._last_ns
        stats = self._stats
        if last >= 0:
            period_ns = t0 - last
            nominal = self._period_ns
            if period_ns * 2 > 3 * nominal:      # a gap of ≥ 1.5 periods: frames were missed
                stats.missed += (period_ns + nominal // 2) // nominal - 1
        else:
            period_ns = -1
        stats.record(period_ns, t1 - t0)
        stats.end_ns = t1
        self._last_ns = t0
        n = self._ticks + 1
        self._ticks = n
        if n >= self._wake_at:
            self._fire_waiters()

    # -- virtual and external clocks ---------------------------------------------------------
    def run_virtual(self, n_ticks: int) -> int:
        """Run ``n_ticks`` ticks back to back in the caller's thread (lock-step,
        virtual time). Periods are recorded as nominal, compute as measured.
        Returns the number of ticks run (fewer if an error stopped the loop)."""
        if not isinstance(n_ticks, int) or n_ticks < 0:
            raise ValueError(f"n_ticks must be an int ≥ 0, got {n_ticks!r}")
        if self.running:
            raise RuntimeError(f"servo loop {self.name!r} is already running ({self._clock} clock)")
        if self._clock != "virtual":
            self._begin("virtual")
            self._stats.mark_start(time.perf_counter_ns())
        self._stop_requested = False
        with self._lock:
            self._accepting = True
        self._virtual_active = True
        try:
            return self._virtual_ticks(n_ticks)
        finally:
            self._virtual_active = False
            self._fire_waiters(final=True)

    def _virtual_ticks(self, n_ticks: int) -> int:
        stats = self._stats
        record = stats.record
        tick = self._tick
        pc = time.perf_counter_ns
        nominal = self._period_ns
        first = stats.ticks == 0
        done = 0
        for _ in range(n_ticks):
            t0 = pc()
            try:
                tick()
            except Exception as exc:
                if not self._handle_error(exc):
                    break
            t1 = pc()
            record(-1 if first else nominal, t1 - t0)
            first = False
            stats.end_ns = t1
            done += 1
            n = self._ticks + 1
            self._ticks = n
            if n >= self._wake_at:
                self._fire_waiters()
            if self._stop_requested:
                break
        return done

    def external(self, fn: Optional[Callable[..., Any]] = None) -> Callable[..., bool]:
        """Start a callback clock: returns ``callback(*args) -> bool`` to be called
        once per frame from the foreign (vendor) thread. Each call runs
        ``fn(*args)`` (default: the loop's ``tick``), e.g. ``fn(sample, cmd)``
        for ``Transport.start_clock``, times it and returns True; after
        ``stop()`` (or an error that stops the loop) it runs nothing and
        returns False, which the transport maps to the vendor's "done"."""
        if fn is not None and not callable(fn):
            raise TypeError(f"external(fn): fn must be callable, got {fn!r}")
        self._begin("callback")
        _SETTINGS.enter(self.switch_interval)
        self._hold_pm_qos_for_callback()
        self._external_active = True
        self._stats.mark_start(time.perf_counter_ns())
        tick = self._tick if fn is None else fn
        pc = time.perf_counter_ns
        record = self._record_external

        def servo_callback(*args) -> bool:
            if self._stop_requested or not self._external_active:
                return False
            self._mark_ns = -1
            t0 = pc()
            try:
                tick(*args)
            except Exception as exc:
                if not self._handle_error(exc):
                    self.stop()
                    return False
            record(t0, pc())
            return True

        return servo_callback

    def _hold_pm_qos_for_callback(self) -> None:
        """Callback clocks: the foreign scheduler thread sleeps between frames too, and
        on a CPU allowed to halt every callback starts cold (here 40 µs instead of 8);
        hold the same PM QoS request a thread clock does (when ``pm_qos``)."""
        info = {"sched": "foreign", "cpu": None, "rt_error": None, "pm_qos": False}   # the vendor's thread
        if self.pm_qos:
            qos = CpuLatencyRequest(0)
            if qos.open():
                self._external_qos = qos
                info["pm_qos"] = True
            else:
                info["rt_error"] = qos.error
                log.warning("servo loop %r: %s", self.name, qos.error)
        self._rt_info = info

    # -- errors ------------------------------------------------------------------------------
    def _record_error(self, exc: BaseException) -> None:
        self._errors += 1
        if self.error is None:
            self.error = exc

    def _handle_error(self, exc: Exception) -> bool:
        """True to keep ticking."""
        self._record_error(exc)
        handler = self.on_error
        if handler is None:
            log.error("servo loop %r: tick raised %r; stopping (no on_error handler)", self.name, exc,
                      exc_info=exc)
            self._stop_requested = True
            return False
        try:
            keep = handler(exc)
        except Exception as exc2:
            self._record_error(exc2)
            log.exception("servo loop %r: on_error raised while handling %r; stopping", self.name, exc)
            self._stop_requested = True
            return False
        if keep is False:
            self._stop_requested = True
            return False
        return True

    # -- waiting -----------------------------------------------------------------------------
    def wait_ticks(self, n: int, timeout: Optional[float] = None) -> bool:
        """Block until the tick counter (``ticks``) reaches ``n``. True when it
        has; False on timeout or if the loop stopped first."""
        if self._ticks >= n:
            return True
        ev = threading.Event()
        entry = [n, id(ev), ev]
        with self._lock:
            if self._ticks >= n:
                return True
            if not self._accepting:
                return False
            heapq.heappush(self._waiters, entry)
            self._wake_at = self._waiters[0][0]
        ev.wait(timeout)
        with self._lock:
            if entry in self._waiters:
                self._waiters.remove(entry)
                heapq.heapify(self._waiters)
                self._wake_at = self._waiters[0][0] if self._waiters else _NEVER
        return self._ticks >= n

    def _fire_waiters(self, final: bool = False) -> None:
        with self._lock:
            if final:
                self._accepting = False
            w = self._waiters
            n = self._ticks
            while w and (final or w[0][0] <= n):
                heapq.heappop(w)[2].set()
            self._wake_at = w[0][0] if w else _NEVER

    def __enter__(self) -> "ServoLoop":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def __repr__(self) -> str:
        return (f"<ServoLoop {self.name!r} period={self.period * 1e3:g} ms clock={self._clock} "
                f"running={self.running} ticks={self._ticks}>")
