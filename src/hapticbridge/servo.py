"""The servo clock: run one pipeline ``tick()`` per period and keep timing statistics.

Four clocks (``Clock``, see ``transports/base.py``):

- ``start_thread(Clock.HOST)``: our own clock in a new thread. Absolute deadlines
  on ``time.perf_counter_ns``; sleep until ``spin_us`` before the deadline,
  then spin; if a tick ends one period or more past the next deadline, skip
  ahead to the next future deadline and count the skipped ticks as missed.
- ``start_thread(Clock.DEVICE)``: the device owns the clock; the thread calls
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
a refusal is recorded in ``stats()["rt_error"]``, never raised. Those settings
live in ``runtime.py``; the statistics (``TimingStats``, the histograms) in
``timing.py``; both stay importable from here.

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

import heapq
import logging
import math
import threading
import time
import warnings
from typing import Any, Callable, Dict, List, Optional, Union

from .runtime import (_SETTINGS, SHORT_SLICE_NS, CpuLatencyRequest, _ProcessSettings,  # noqa: F401
                      _sched_name, _set_timer_slack, apply_scheduling, current_sched_name,
                      fast_switching, request_short_slice)
from .timing import (BLOCK_SHIFT, CONTRACT_KEYS, Histogram, TimingStats,  # noqa: F401
                     histogram_blocks, histogram_percentile, histogram_percentiles, zero_histogram)
from .transports.base import Clock

__all__ = ["TimingStats", "ServoLoop", "TickWaiters", "CpuLatencyRequest", "THREAD_CLOCKS",
           "CONTRACT_KEYS", "histogram_percentile", "histogram_percentiles", "histogram_blocks"]

log = logging.getLogger("hapticbridge.servo")

#: the clocks ``start_thread`` runs in a thread of its own (the others: run_virtual, external)
THREAD_CLOCKS = (Clock.HOST, Clock.DEVICE)
_NEVER = 1 << 62


def __getattr__(name: str) -> Any:
    if name == "CLOCKS":    # its former name, which transports/base.py gives all four clocks
        warnings.warn("hapticbridge.servo.CLOCKS is THREAD_CLOCKS now (every clock: "
                      "hapticbridge.transports.base.Clock)", DeprecationWarning, stacklevel=2)
        return THREAD_CLOCKS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class TickWaiters:
    """Threads blocked until a tick counter reaches a number (``ServoLoop.wait_ticks``).

    A heap of ``[n, id, Event]`` entries, smallest ``n`` first. The servo thread
    reads ``wake_at`` (the smallest ``n`` waited for, else a huge number) after
    each tick without the lock and calls ``fire`` only once the counter reached
    it, so a tick nobody waits for costs one comparison. Waiters register only
    between ``open()`` and a ``fire(final=True)``, which wakes them all."""

    __slots__ = ("_lock", "_heap", "wake_at", "_accepting")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._heap: List[list] = []
        self.wake_at = _NEVER
        self._accepting = False

    def open(self) -> None:
        """Accept waiters (a clock starts)."""
        with self._lock:
            self._accepting = True

    def wait(self, n: int, count: Callable[[], int], timeout: Optional[float] = None) -> bool:
        """Block until ``count()`` reaches ``n``; True when it has, False on timeout or
        if the waiters were closed (the loop stopped) first."""
        if count() >= n:
            return True
        ev = threading.Event()
        entry = [n, id(ev), ev]
        with self._lock:
            if count() >= n:
                return True
            if not self._accepting:
                return False
            heapq.heappush(self._heap, entry)
            self.wake_at = self._heap[0][0]
        ev.wait(timeout)
        with self._lock:
            if entry in self._heap:
                self._heap.remove(entry)
                heapq.heapify(self._heap)
                self.wake_at = self._heap[0][0] if self._heap else _NEVER
        return count() >= n

    def fire(self, n: int, final: bool = False) -> None:
        """Wake the waiters for counts up to ``n``; ``final``: wake every one and accept
        no more until ``open()``."""
        with self._lock:
            if final:
                self._accepting = False
            w = self._heap
            while w and (final or w[0][0] <= n):
                heapq.heappop(w)[2].set()
            self.wake_at = w[0][0] if w else _NEVER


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
        self._stop_requested = False
        self._clock: Optional[Clock] = None
        self._ticks = 0
        self._errors = 0
        self.error: Optional[BaseException] = None
        self._rt_info: Dict[str, Any] = {"sched": current_sched_name(), "cpu": None,
                                         "rt_error": None, "pm_qos": False}
        self._mark_ns = -1
        self._last_ns = -1
        self._mark_t = -1.0                 # the marked sample's device time (s), -1: none
        self._last_t = -1.0
        self._lock = threading.Lock()       # guards _external_active
        self._waiters = TickWaiters()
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
    def clock(self) -> Optional[Clock]:
        """The clock in use (a ``Clock``: "host", "device", "virtual", "callback"), or None."""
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
        self._last_t = -1.0
        self._stats = fresh

    # -- starting and stopping ---------------------------------------------------------------
    def _begin(self, clock: Clock) -> None:
        if self.running:
            raise RuntimeError(f"servo loop {self.name!r} is already running ({self._clock} clock)")
        self._clock = clock
        self._stop_requested = False
        self.error = None
        self._errors = 0
        self._stats.reset()
        self._last_ns = -1
        self._mark_ns = -1
        self._last_t = self._mark_t = -1.0
        self._waiters.open()

    def start_thread(self, clock: Union[Clock, str] = Clock.HOST, timeout: float = 5.0) -> None:
        """Run the loop in a new thread on the "host" clock (ours) or the
        "device" clock (tick blocks in the transport read). Returns once the
        thread has applied its scheduling settings."""
        if clock not in THREAD_CLOCKS:
            raise ValueError(f"unknown clock {clock!r}; start_thread takes one of "
                             f"{', '.join(THREAD_CLOCKS)} (use run_virtual() or external() for the others)")
        clock = Clock(clock)
        self._begin(clock)
        self._started.clear()
        target = self._run_host if clock is Clock.HOST else self._run_device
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
            self._waiters.fire(self._ticks, final=True)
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
            self._waiters.fire(self._ticks, final=True)

    def _apply_scheduling(self, qos: Optional[CpuLatencyRequest] = None) -> None:
        info = apply_scheduling(cpu=self.cpu, rt=self.rt, rt_priority=self.rt_priority, qos=qos)
        if info["rt_error"]:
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
        waiters = self._waiters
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
            if n >= waiters.wake_at:
                waiters.fire(n)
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
            self._mark_t = -1.0
            try:
                tick()
            except Exception as exc:
                if not self._handle_error(exc):
                    break
            self._record_external(t0, pc())

    def mark_sample(self, device_t: float = -1.0) -> None:
        """Device/callback clocks: call from the tick right after the sample
        arrived; periods are then measured between samples and compute time
        runs from the sample to the end of the tick (excluding the wait).
        ``device_t``: the sample's device time (s, ≥ 0), when it has one: misses
        are then the device periods between samples that no tick served (a burst
        served back to back after a late wake-up misses none), not gaps in arrival."""
        self._mark_ns = time.perf_counter_ns()
        self._mark_t = device_t

    def _record_external(self, t0: int, t1: int) -> None:
        """Record a tick of a foreign clock: period between samples, misses from gaps."""
        mark = self._mark_ns
        if mark >= 0:
            t0 = mark
        last = self._last_ns
        stats = self._stats
        mark_t = self._mark_t
        if last >= 0:
            period_ns = t0 - last
            nominal = self._period_ns
            if self._last_t >= 0.0:     # samples carry device time: the next one tells the misses
                if mark_t >= 0.0:
                    gap = int((mark_t - self._last_t) * 1e9 / nominal + 0.5)
                    if gap > 1:
                        stats.missed += gap - 1
            elif period_ns * 2 > 3 * nominal:    # a gap of ≥ 1.5 periods: frames were missed
                stats.missed += (period_ns + nominal // 2) // nominal - 1
        else:
            period_ns = -1
        if mark_t >= 0.0:
            self._last_t = mark_t
        stats.record(period_ns, t1 - t0)
        stats.end_ns = t1
        self._last_ns = t0
        n = self._ticks + 1
        self._ticks = n
        waiters = self._waiters
        if n >= waiters.wake_at:
            waiters.fire(n)

    # -- virtual and external clocks ---------------------------------------------------------
    def run_virtual(self, n_ticks: int) -> int:
        """Run ``n_ticks`` ticks back to back in the caller's thread (lock-step,
        virtual time). Periods are recorded as nominal, compute as measured.
        Returns the number of ticks run (fewer if an error stopped the loop)."""
        if not isinstance(n_ticks, int) or n_ticks < 0:
            raise ValueError(f"n_ticks must be an int ≥ 0, got {n_ticks!r}")
        if self.running:
            raise RuntimeError(f"servo loop {self.name!r} is already running ({self._clock} clock)")
        if self._clock is not Clock.VIRTUAL:
            self._begin(Clock.VIRTUAL)
            self._stats.mark_start(time.perf_counter_ns())
        self._stop_requested = False
        self._waiters.open()
        self._virtual_active = True
        try:
            return self._virtual_ticks(n_ticks)
        finally:
            self._virtual_active = False
            self._waiters.fire(self._ticks, final=True)

    def _virtual_ticks(self, n_ticks: int) -> int:
        stats = self._stats
        record = stats.record
        tick = self._tick
        pc = time.perf_counter_ns
        nominal = self._period_ns
        waiters = self._waiters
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
            if n >= waiters.wake_at:
                waiters.fire(n)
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
        self._begin(Clock.CALLBACK)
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
            self._mark_t = -1.0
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
        return self._waiters.wait(n, self._count, timeout)

    def _count(self) -> int:
        return self._ticks

    def __enter__(self) -> "ServoLoop":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def __repr__(self) -> str:
        return (f"<ServoLoop {self.name!r} period={self.period * 1e3:g} ms clock={self._clock} "
                f"running={self.running} ticks={self._ticks}>")
