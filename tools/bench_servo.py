#!/usr/bin/env python3
"""Benchmark the 1 kHz servo loop against a naive ``time.sleep(0.001)`` loop.

Cases (each idle and with a CPU-bound pure-Python thread in the application):

- ``naive``          the baseline: tick(); time.sleep(0.001), in a thread
- ``synthetic-thread``  ServoLoop in a thread, a plain-float tick (estimator + FK + Jacobian + Jᵀ·F)
- ``synthetic-process`` the same ServoLoop alone in a child process
- ``mock-thread``    the full pipeline: ``hb.open("mock://")`` in the application process
- ``mock-process``   the full pipeline in its own process: ``hb.open("mock://", process=True)``

Reports per case: rate, period jitter |period − 1 ms| p50/p99/p99.9/max,
misses, tick compute p50/p99, and ratios against the naive loop of the same
run. Prints one JSON document on stdout and a human summary on stderr.
With --rt the servo thread asks for SCHED_FIFO and the run holds a PM QoS
CPU-latency request (``/dev/cpu_dma_latency`` = 0; not during the naive
baseline, which is the loop a user writes without this library).
Final figures belong to a quiet machine; use --quick while developing.

The machine's floor, in the same run: beside each case a C monitor
(tools/vm_floor.c, built at run time with ``cc -O2``) sleeps to the same 1 ms
deadlines on the servo thread's CPU, one SCHED_FIFO priority below it (sleep
only: it takes no CPU from the case), and counts its missed deadlines with the
servo loop's own rule. So that both see the same CPU, the servo thread is then
pinned to the last CPU unless --cpu says otherwise. Each case reports
``floor`` and ``missed_beyond_floor`` = max(0, ours − floor); the misses
target gets a second verdict against it. --no-floor: no monitor, no pinning.

--poll-compare ROUNDS: instead of the cases, the ``mock://`` loop bare (A) and
with ``dev.state()`` + ``dev.stats()`` polled beside it at --poll-hz (B, 10 Hz
as the CLI's status line), interleaved A, B, B, A … in the same run, each
--seconds (default 6), --poll-modes thread,process; medians over the rounds.

    python tools/bench_servo.py --seconds 60 --rt        # the full benchmark
    python tools/bench_servo.py --quick                  # 3 s a case
    python tools/bench_servo.py --poll-compare 5         # the loop with stats() polled beside it
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import vm_floor  # noqa: E402  (tools/vm_floor.py, next to this file)

from hapticbridge.estimation import JointEstimator
from hapticbridge.kinematics import fk_jacobian_fast
from hapticbridge.model import OMNI
from hapticbridge.runtime import CpuLatencyRequest
from hapticbridge.servo import ServoLoop
from hapticbridge.timing import TimingStats

PERIOD = 0.001
RT_PRIORITY = 50          # ServoLoop's default rt_priority: the floor monitor runs one below
CASES = ("naive", "synthetic-thread", "synthetic-process", "mock-thread", "mock-process")
LOADS = ("idle", "load")


# -- the work of one tick -------------------------------------------------------------------

def make_synthetic_tick():
    """A plain-float stand-in for the pipeline: quantised encoder → estimator →
    FK + Jacobian → τ = Jᵀ·F of a spring to a point. Allocates nothing lasting."""
    est = JointEstimator(PERIOD, OMNI)
    delta = OMNI.rad_per_count
    state = [0]
    tau = [0.0, 0.0, 0.0]
    target = (0.12, 0.0, 0.05)
    floor, sin = math.floor, math.sin

    def tick() -> None:
        k = state[0] = state[0] + 1
        s = 0.2 * sin(k * 0.00628)
        est.update(floor((0.1 + s) / delta) * delta, floor((0.6 + s) / delta) * delta,
                   floor((0.3 - s) / delta) * delta)
        q = est.q
        r = fk_jacobian_fast(q[0], q[1], q[2], OMNI)
        fx, fy, fz = 200.0 * (target[0] - r[0]), 200.0 * (target[1] - r[1]), 200.0 * (target[2] - r[2])
        tau[0] = r[3] * fx + r[6] * fy + r[9] * fz
        tau[1] = r[4] * fx + r[7] * fy + r[10] * fz
        tau[2] = r[5] * fx + r[8] * fy + r[11] * fz

    return tick


# -- the CPU-bound application thread -----------------------------------------------------------

class BusyThread:
    """A pure-Python CPU-bound thread (holds the GIL but for the switch interval)."""

    def __init__(self) -> None:
        self.stop_flag = False
        self.loops = 0
        self.thread = threading.Thread(target=self._run, name="bench-busy", daemon=True)

    def _run(self) -> None:
        while not self.stop_flag:
            x = 0
            for i in range(2000):
                x += i * i
            self.loops += 1

    def __enter__(self) -> "BusyThread":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop_flag = True
        self.thread.join()


# -- the machine's floor ------------------------------------------------------------------------

def floor_monitor(cfg, watch=()):
    """A context manager for the case's measuring window: the C monitor (cfg a dict of
    FloorMonitor's arguments) or nothing (cfg None); ``.result`` after the block.
    ``watch``: TIDs of the servo thread(s), so stalls they caused are not the floor."""
    if cfg is None:
        return _NoFloor()
    return vm_floor.FloorMonitor(**cfg, watch=[t for t in watch if t])


def _loop_tid(loop) -> list:
    return [getattr(loop, "native_id", None)]


def _process_servo_tids(pid) -> list:
    """The SCHED_FIFO threads of process ``pid`` (its servo), else all its threads."""
    tids, fifo = [], []
    try:
        for name in os.listdir(f"/proc/{pid}/task"):
            tids.append(int(name))
            try:
                if os.sched_getscheduler(int(name)) == getattr(os, "SCHED_FIFO", 1):
                    fifo.append(int(name))
            except OSError:
                pass
    except (OSError, ValueError):
        return []
    return fifo or tids


class _NoFloor:
    result = None

    def __enter__(self) -> "_NoFloor":
        return self

    def __exit__(self, *exc) -> None:
        pass


# -- the cases ------------------------------------------------------------------------------------

def run_naive(seconds: float, floor_cfg=None) -> dict:
    """``tick(); time.sleep(0.001)`` in a thread, timed with the same histograms."""
    tick = make_synthetic_tick()
    stats = TimingStats(period=PERIOD)
    nominal = stats.nominal_ns
    pc = time.perf_counter_ns

    go = threading.Event()
    tid = []

    def loop() -> None:
        tid.append(threading.get_native_id())
        go.wait()
        end = pc() + int(seconds * 1e9)
        last = -1
        stats.mark_start(pc())
        while True:
            t0 = pc()
            if t0 >= end:
                break
            tick()
            t1 = pc()
            if last >= 0:
                period = t0 - last
                if period * 2 > 3 * nominal:        # the same rule as the external clocks
                    stats.missed += (period + nominal // 2) // nominal - 1
                stats.record(period, t1 - t0)
            else:
                stats.record(-1, t1 - t0)
            stats.end_ns = t1
            last = t0
            time.sleep(PERIOD)

    th = threading.Thread(target=loop, name="bench-naive")
    th.start()
    while not tid:
        time.sleep(0.001)
    with floor_monitor(floor_cfg, tid) as fm:
        go.set()
        th.join()
    d = stats.as_dict()
    d.update(sched="SCHED_OTHER", rt_error=None, floor=fm.result)
    return d


def run_servo_thread(seconds: float, rt: bool, cpu, warmup: float = 0.3, pm_qos: bool = False,
                     floor_cfg=None) -> dict:
    loop = ServoLoop(make_synthetic_tick(), PERIOD, rt=rt, cpu=cpu, name="bench-servo", pm_qos=pm_qos,
                     rt_priority=RT_PRIORITY)
    loop.start_thread("host")
    time.sleep(warmup)
    with floor_monitor(floor_cfg, _loop_tid(loop)) as fm:
        loop.reset_stats()
        time.sleep(seconds)
    loop.stop()
    d = loop.stats()
    d["floor"] = fm.result
    return d


def _servo_child(seconds: float, rt: bool, cpu, floor_cfg, conn) -> None:
    try:
        conn.send(("ok", run_servo_thread(seconds, rt, cpu, floor_cfg=floor_cfg)))
    except BaseException as exc:  # noqa: BLE001 - report it to the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}"))


def run_servo_process(seconds: float, rt: bool, cpu, floor_cfg=None) -> dict:
    """The monitor is started by the child around its own measuring window."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_servo_child, args=(seconds, rt, cpu, floor_cfg, child),
                       name="bench-servo-process")
    proc.start()
    child.close()
    try:
        if not parent.poll(seconds + 60):
            raise RuntimeError("the servo process did not report")
        status, value = parent.recv()
    finally:
        proc.join(5)
    if status != "ok":
        raise RuntimeError(value)
    value["process"] = True
    return value


def _timed(fn, stats: TimingStats):
    """Wrap ``fn`` so each call's duration lands in ``stats`` (compute only)."""
    pc = time.perf_counter_ns
    record = stats.record

    def wrapper(*args):
        t0 = pc()
        try:
            return fn(*args)
        finally:
            record(-1, pc() - t0)

    return wrapper


def run_mock(seconds: float, rt: bool, cpu, process: bool, floor_cfg=None) -> dict:
    """The full pipeline on mock://. A tick's compute is read + Pipeline.process +
    write; the simulated device's physics runs between ticks (``idle_work_*``);
    ``pipeline_p*_us`` is the bridge's own part (calibration → estimator →
    kinematics → control → safety), as every Device.stats() reports it."""
    import hapticbridge as hb
    dev = hb.open("mock://", rt=rt, cpu=cpu, process=process)
    try:
        dev.start()
        if process:
            watch = _process_servo_tids(getattr(getattr(dev, "_proc", None), "pid", None))
        else:
            watch = _loop_tid(getattr(dev, "loop", None))
        with floor_monitor(floor_cfg, watch) as fm:
            time.sleep(seconds)
        stats = dev.stats()
    finally:
        dev.close()
    stats["floor"] = fm.result
    return stats


def run_mock_polled(seconds: float, rt: bool, cpu, process: bool, poll_hz: float, floor_cfg=None) -> dict:
    """``run_mock`` with the application's thread reading ``dev.state()`` and ``dev.stats()``
    ``poll_hz`` times a second, as the CLI's status line does (poll_hz 0: the bare loop,
    the same thread asleep). Adds the polls' count and cost (µs)."""
    import hapticbridge as hb
    pc = time.perf_counter_ns
    costs = []
    dev = hb.open("mock://", rt=rt, cpu=cpu, process=process)
    try:
        dev.start()
        time.sleep(0.3)
        if process:
            watch = _process_servo_tids(getattr(getattr(dev, "_proc", None), "pid", None))
        else:
            watch = _loop_tid(getattr(dev, "loop", None))
            dev.loop.reset_stats()
        with floor_monitor(floor_cfg, watch) as fm:
            t_end = time.monotonic() + seconds
            nxt = time.monotonic()
            while True:
                nxt += 1.0 / poll_hz if poll_hz else 0.1
                delay = min(nxt, t_end) - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if time.monotonic() >= t_end:
                    break
                if poll_hz:
                    t0 = pc()
                    dev.state()
                    dev.stats()
                    costs.append(pc() - t0)
        stats = dev.stats()
    finally:
        dev.close()
    stats["floor"] = fm.result
    costs.sort()
    stats["polls"] = len(costs)
    stats["poll_cost_p50_us"] = costs[len(costs) // 2] / 1000.0 if costs else None
    stats["poll_cost_max_us"] = costs[-1] / 1000.0 if costs else None
    return stats


POLL_KEYS = ("ticks", "rate_hz", "missed", "period_max_us", "jitter_p99_us", "jitter_p999_us", "jitter_max_us",
             "compute_p99_us", "polls", "poll_cost_p50_us", "poll_cost_max_us", "missed_beyond_floor", "sched")


def run_poll_compare(rounds: int, seconds: float, rt: bool, cpu, modes, poll_hz: float, floor_exe=None) -> dict:
    """The bare loop (A) and the loop with state()+stats() polled at ``poll_hz`` (B),
    interleaved A, B, A, B … (B first on odd rounds), ``rounds`` of each, per mode
    ("thread", "process"); medians over the rounds."""
    out = {}
    for mode in modes:
        runs = {"bare": [], "polled": []}
        for r in range(rounds):
            order = ("bare", "polled") if r % 2 == 0 else ("polled", "bare")
            for variant in order:
                print(f"poll-compare {mode} round {r + 1}/{rounds}: {variant} for {seconds:g} s …",
                      file=sys.stderr, flush=True)
                fc = floor_config("mock-" + mode, rt, cpu, floor_exe) if floor_exe else None
                d = run_mock_polled(seconds, rt, cpu, mode == "process", poll_hz if variant == "polled" else 0.0, fc)
                d["missed_beyond_floor"] = beyond_floor(d)
                runs[variant].append({k: d.get(k) for k in POLL_KEYS})
        med = {}
        for variant, lst in runs.items():
            med[variant] = {k: _median([x[k] for x in lst]) for k in POLL_KEYS
                            if k != "sched" and any(isinstance(x[k], (int, float)) for x in lst)}
        out[mode] = {"median": med, "runs": runs}
    return out


def _median(values):
    v = sorted(x for x in values if isinstance(x, (int, float)) and not isinstance(x, bool))
    if not v:
        return None
    m = len(v) // 2
    return v[m] if len(v) % 2 else (v[m - 1] + v[m]) / 2


def poll_summary(doc: dict) -> str:
    cfg = doc["config"]
    lines = [f"servo loop with state()+stats() polled at {cfg['poll_hz']:g} Hz (the CLI's status line) against the "
             f"bare loop, interleaved, {cfg['rounds']} rounds of {cfg['seconds']:g} s each, rt={cfg['rt']}, "
             f"cpu={cfg['cpu']}; medians over the rounds",
             f"{'mode/variant':18s} {'rate Hz':>9s} {'missed':>7s} {'beyond':>6s} {'max µs':>8s} {'jit p99':>7s} "
             f"{'p99.9':>6s} {'polls':>6s} {'poll µs p50':>11s} {'max':>8s}   missed per round", "-" * 112]
    for mode, r in doc["poll_compare"].items():
        for variant in ("bare", "polled"):
            m = r["median"][variant]
            per = [x["missed"] for x in r["runs"][variant]]
            lines.append(f"{mode + '/' + variant:18s} {fmt(m.get('rate_hz'), '.2f'):>9s} {fmt(m.get('missed'), 'g'):>7s} "
                         f"{fmt(m.get('missed_beyond_floor'), 'g'):>6s} {fmt(m.get('period_max_us')):>8s} "
                         f"{fmt(m.get('jitter_p99_us')):>7s} {fmt(m.get('jitter_p999_us')):>6s} "
                         f"{fmt(m.get('polls'), 'g'):>6s} {fmt(m.get('poll_cost_p50_us'), '.1f'):>11s} "
                         f"{fmt(m.get('poll_cost_max_us'), '.1f'):>8s}   {per}")
    lines.append("missed = skipped deadlines; beyond = missed less the C floor monitor's (when built); max = the "
                 "longest period; poll µs = one state() + stats() in the application's thread (process mode: "
                 "a pipe round trip, the servo in its own process)")
    return "\n".join(lines)


def run_warm_tick(n: int = 20000) -> dict:
    """The same mock:// tick (read + Pipeline.process + write) called back to back in
    this thread, the physics between calls untimed: what the code costs with warm
    caches, beside what the servo thread measures after each ~1 ms wait."""
    import hapticbridge as hb
    pc = time.perf_counter_ns
    with hb.open("mock://") as dev:
        step, between = dev.pipeline.step, dev.pipeline.between_ticks
        out = []
        for k in range(n + 2000):
            t0 = pc()
            step()
            t1 = pc()
            between()
            if k >= 2000:
                out.append(t1 - t0)
    out.sort()
    return {"tick_p50_us": out[len(out) // 2] / 1000.0, "tick_p99_us": out[int(0.99 * len(out))] / 1000.0,
            "ticks": n}


def floor_config(case: str, rt: bool, cpu, exe) -> dict:
    """The monitor mirrors the case's thread: the same CPU, SCHED_FIFO one priority
    below the servo (SCHED_OTHER when the servo is); the naive loop is neither rt
    nor pinned, nor is its monitor."""
    if case == "naive":
        return {"cpu": None, "priority": 0, "exe": exe}
    return {"cpu": cpu, "priority": RT_PRIORITY - 1 if rt else 0, "exe": exe}


def run_case(case: str, load: str, seconds: float, rt: bool, cpu, floor_exe=None) -> dict:
    """One case; the busy thread (if any) is created BEFORE the servo thread,
    so it never inherits SCHED_FIFO or the pinned CPU. ``floor_exe``: the built
    monitor, run beside the case's measuring window (None: no monitor)."""
    fc = floor_config(case, rt, cpu, floor_exe) if floor_exe else None
    busy = BusyThread() if load == "load" else None
    if busy:
        busy.__enter__()
    try:
        if case == "naive":
            d = run_naive(seconds, fc)
        elif case == "synthetic-thread":
            d = run_servo_thread(seconds, rt, cpu, floor_cfg=fc)
        elif case == "synthetic-process":
            d = run_servo_process(seconds, rt, cpu, fc)
        elif case == "mock-thread":
            d = run_mock(seconds, rt, cpu, process=False, floor_cfg=fc)
        elif case == "mock-process":
            d = run_mock(seconds, rt, cpu, process=True, floor_cfg=fc)
        else:
            raise ValueError(case)
    finally:
        if busy:
            busy.__exit__()
    if busy:
        d["busy_loops"] = busy.loops
    return d


# -- report -----------------------------------------------------------------------------------------

KEYS = ("ticks", "rate_hz", "period_p50_us", "period_p99_us", "period_p999_us", "period_max_us",
        "jitter_p50_us", "jitter_p99_us", "jitter_p999_us", "jitter_max_us", "missed",
        "compute_p50_us", "compute_p99_us", "compute_max_us", "overruns", "late_wakes", "pm_qos",
        "pipeline_p50_us", "pipeline_p99_us",
        "idle_work_p50_us", "idle_work_p99_us", "idle_work_max_us", "sched", "cpu", "rt_error",
        "busy_loops", "process", "error", "floor", "missed_beyond_floor")


def floor_missed(d: dict):
    """The floor our misses are compared with: the monitor's missed deadlines, without
    those from stalls during which our own servo thread held the CPU; None without a
    monitor."""
    f = d.get("floor")
    if not f or not f.get("available"):
        return None
    return f["missed_machine"]


def beyond_floor(d: dict):
    fm = floor_missed(d)
    return None if fm is None or d.get("missed") is None else max(0, d["missed"] - fm)


def evaluate(results: dict) -> dict:
    """The issue's targets, checked on the full pipeline (mock-*) when it ran,
    else on the synthetic ServoLoop cases."""
    out = {}
    base = "mock" if any(k.startswith("mock-") for k in results) else "synthetic"
    naive = results.get("naive/idle"), results.get("naive/load")
    for key, d in results.items():
        case, load = key.split("/")
        if not case.startswith(base) or "rate_hz" not in d:
            continue
        ticks = max(1, d["ticks"])
        checks = {
            "rate_within_0.1%": abs(d["rate_hz"] - 1000.0) <= 1.0,
            "misses_le_0.01%": d["missed"] <= 1e-4 * ticks,
        }
        if beyond_floor(d) is not None:
            checks["misses_le_0.01%_beyond_floor"] = beyond_floor(d) <= 1e-4 * ticks
        checks.update({
            "compute_p50_le_10us": (d["compute_p50_us"] or 0) <= 10.0,
        })
        if d.get("pipeline_p50_us") is not None:
            checks["pipeline_p50_le_10us"] = d["pipeline_p50_us"] <= 10.0
        if load == "idle":
            checks["jitter_p99_le_50us"] = d["jitter_p99_us"] <= 50.0
        elif case.endswith("process"):
            checks["jitter_p99_le_150us"] = d["jitter_p99_us"] <= 150.0
        ref = naive[0] if load == "idle" else naive[1]
        if ref and "jitter_p99_us" in ref:
            checks["naive_p99_ge_10x_worse"] = ref["jitter_p99_us"] >= 10.0 * max(d["jitter_p99_us"], 1.0)
        out[key] = checks
    return out


def ratios(results: dict) -> dict:
    out = {}
    for key, d in results.items():
        case, load = key.split("/")
        ref = results.get(f"naive/{load}")
        if case == "naive" or not ref or "jitter_p99_us" not in d:
            continue
        out[key] = {
            "naive_jitter_p99_over_this": ref["jitter_p99_us"] / max(d["jitter_p99_us"], 1.0),
            "naive_jitter_p999_over_this": ref["jitter_p999_us"] / max(d["jitter_p999_us"], 1.0),
            "rate_this_over_naive": d["rate_hz"] / ref["rate_hz"] if ref["rate_hz"] else None,
        }
    return out


def fmt(v, spec=".0f") -> str:
    return "-" if v is None else format(v, spec)


def summary(doc: dict) -> str:
    cfg = doc["config"]
    cpu_note = f" ({cfg['cpu_note']})" if cfg.get("cpu_note") else ""
    lines = [f"servo benchmark: {cfg['seconds']:g} s a case at 1 kHz, rt={cfg['rt']}, "
             f"pm_qos={cfg['pm_qos']}, cpu={cfg['cpu']}{cpu_note}, {doc['machine']['cpus']} CPUs, "
             f"Python {doc['machine']['python']}",
             f"{'case':26s} {'rate Hz':>9s} {'jit p50':>7s} {'p99':>6s} {'p99.9':>6s} {'max':>7s} "
             f"{'missed':>7s} {'floor':>6s} {'beyond':>6s} {'cmp p50':>7s} {'p99':>5s}  sched", "-" * 114]
    for key, d in doc["results"].items():
        if "rate_hz" not in d:
            lines.append(f"{key:26s} failed: {d.get('error')}")
            continue
        fm, bf = floor_missed(d), d.get("missed_beyond_floor")
        pl50, pl99 = d.get("pipeline_p50_us"), d.get("pipeline_p99_us")
        lines.append(f"{key:26s} {d['rate_hz']:9.2f} {fmt(d['jitter_p50_us']):>7s} {fmt(d['jitter_p99_us']):>6s} "
                     f"{fmt(d['jitter_p999_us']):>6s} {fmt(d['jitter_max_us']):>7s} {d['missed']:7d} "
                     f"{fmt(fm, 'd'):>6s} {fmt(bf, 'd'):>6s} "
                     f"{fmt(d['compute_p50_us']):>7s} {fmt(d['compute_p99_us']):>5s}  {d.get('sched')}"
                     + (f" ({d['rt_error']})" if d.get("rt_error") else "")
                     + (f"; bridge part p50 {fmt(pl50)} p99 {fmt(pl99)}" if pl50 is not None else ""))
    warm = doc.get("warm_tick")
    if warm:
        lines.append(f"the mock:// tick called back to back in one thread (warm caches): p50 "
                     f"{warm['tick_p50_us']:.1f} µs, p99 {warm['tick_p99_us']:.1f} µs; on the servo thread "
                     f"each tick starts after a ~1 ms wait with colder caches (the cmp column)")
    lines.append("jitter = |period − 1000 µs| in µs (1 µs bins); compute = tick duration in µs "
                 "(mock-*: read + Pipeline.process + write; the simulated device's physics runs between ticks; "
                 "'bridge part' = Pipeline.process)")
    if cfg.get("floor"):
        lines.append("floor = deadlines the C monitor (tools/vm_floor.c) missed beside the case on the same CPU, "
                     "one FIFO priority below the servo, counted by the servo's rule, without stalls during which "
                     "our servo thread held the CPU; beyond = max(0, missed − floor)")
    for key, d in doc["results"].items():
        if "rate_hz" not in d:
            continue
        extra = []
        if d.get("idle_work_p50_us") is not None or d.get("idle_work_p99_us") is not None:
            extra.append(f"device physics (between ticks) p50 {fmt(d.get('idle_work_p50_us'))} "
                         f"p99 {fmt(d.get('idle_work_p99_us'))} µs")
        f = d.get("floor")
        if f is not None or doc["config"].get("floor"):
            extra.append("C " + vm_floor.describe(f))
            if floor_missed(d) is not None:
                extra.append(f"ours missed {d['missed']}, C floor missed {floor_missed(d)}: misses beyond the "
                             f"machine's floor max(0, {d['missed']} − {floor_missed(d)}) = "
                             f"{d['missed_beyond_floor']} ({100 * d['missed_beyond_floor'] / max(1, d['ticks'] + d['missed']):.4f} "
                             f"% of deadlines; target ≤ 0.01 %)")
        if extra:
            lines.append(f"  {key}: " + ("\n  " + " " * (len(key) + 2)).join(extra))
    for key, r in doc["ratios"].items():
        lines.append(f"  {key}: naive p99 jitter is {r['naive_jitter_p99_over_this']:.1f}× this; "
                     f"p99.9 {r['naive_jitter_p999_over_this']:.1f}×")
    for key, checks in doc["targets"].items():
        bad = [k for k, ok in checks.items() if not ok]
        lines.append(f"  targets {key}: " + ("all met" if not bad else "MISSED " + ", ".join(bad))
                     + (" (met beyond the floor)" if "misses_le_0.01%" in bad
                        and checks.get("misses_le_0.01%_beyond_floor") else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=None,
                    help="duration of each case (s), default 60 (--poll-compare: of each run, default 6)")
    ap.add_argument("--quick", action="store_true", help="3 s a case (development)")
    ap.add_argument("--rt", action="store_true", help="SCHED_FIFO for the servo thread (when permitted)")
    ap.add_argument("--pm-qos", dest="pm_qos", action="store_true", default=None,
                    help="hold /dev/cpu_dma_latency at 0 during the run (default: on with --rt)")
    ap.add_argument("--no-pm-qos", dest="pm_qos", action="store_false",
                    help="the benchmark places no request (an rt device still does, as in a user's program)")
    ap.add_argument("--cpu", type=int, default=None,
                    help="pin the servo thread to this CPU (default: the last CPU when the floor monitor "
                         "is on, else not pinned)")
    ap.add_argument("--no-floor", dest="floor", action="store_false",
                    help="no C floor monitor beside the cases (and no default pinning)")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma list of {', '.join(CASES)}")
    ap.add_argument("--loads", default=",".join(LOADS), help="comma list of idle, load")
    ap.add_argument("--output", help="also write the JSON to this file")
    ap.add_argument("--poll-compare", type=int, metavar="ROUNDS", default=0,
                    help="instead of the cases: the mock:// loop bare and with state()+stats() polled beside "
                         "it (as the CLI does), interleaved, ROUNDS of each (--seconds each, default 6 here)")
    ap.add_argument("--poll-hz", type=float, default=10.0, help="polls a second for --poll-compare (default 10)")
    ap.add_argument("--poll-modes", default="thread", help="comma list of thread, process for --poll-compare")
    args = ap.parse_args(argv)
    seconds = 3.0 if args.quick else args.seconds if args.seconds is not None else 6.0 if args.poll_compare else 60.0
    if not (math.isfinite(seconds) and seconds > 0):
        ap.error("--seconds must be > 0")
    cases = [c for c in args.cases.split(",") if c]
    loads = [x for x in args.loads.split(",") if x]
    for c in cases:
        if c not in CASES:
            ap.error(f"unknown case {c!r}; choose from {', '.join(CASES)}")
    for x in loads:
        if x not in LOADS:
            ap.error(f"unknown load {x!r}; choose from idle, load")
    pm_qos = args.rt if args.pm_qos is None else args.pm_qos
    floor_exe, floor_error = vm_floor.build() if args.floor else (None, None)
    if args.floor and floor_exe is None:
        print(f"floor: unavailable ({floor_error})", file=sys.stderr)
    cpu, cpu_note = args.cpu, None
    if cpu is None and floor_exe is not None:
        cpu = vm_floor.default_cpu()
        cpu_note = "default: the last CPU, pinned so the floor monitor shares the servo's CPU"
    if args.poll_compare:
        modes = [m for m in args.poll_modes.split(",") if m]
        if any(m not in ("thread", "process") for m in modes) or not modes:
            ap.error("--poll-modes takes a comma list of thread, process")
        if not (math.isfinite(args.poll_hz) and 0 < args.poll_hz <= 1000):
            ap.error("--poll-hz must be in (0, 1000]")
        return poll_main(args, seconds, cpu, cpu_note, pm_qos, modes, floor_exe, floor_error)
    qos = CpuLatencyRequest(0)
    if pm_qos and not qos.open():
        print(f"note: {qos.error}", file=sys.stderr)
    qos_active = qos.active
    results = {}
    for case in cases:
        for load in loads:
            key = f"{case}/{load}"
            print(f"running {key} for {seconds:g} s …", file=sys.stderr, flush=True)
            # the naive loop is what a user writes without this library: no PM QoS either
            if case == "naive":
                qos.close()
            elif pm_qos:
                qos.open()
            try:
                d = run_case(case, load, seconds, args.rt, cpu, floor_exe)
                if args.floor and d.get("floor") is None:
                    d["floor"] = {"available": False, "error": floor_error or "not run"}
                d["missed_beyond_floor"] = beyond_floor(d)
                results[key] = {k: d.get(k) for k in KEYS if k in d}
                results[key]["bench_pm_qos"] = qos.active
            except Exception as exc:  # noqa: BLE001 - a case that cannot run is reported, not hidden
                results[key] = {"error": f"{type(exc).__name__}: {exc}"}
    qos.close()
    warm = run_warm_tick(2000 if args.quick else 20000) if any(c.startswith("mock") for c in cases) else None
    doc = {
        "benchmark": "servo",
        "warm_tick": warm,
        "config": {"seconds": seconds, "rt": args.rt, "cpu": cpu, "cpu_note": cpu_note,
                   "floor": args.floor, "floor_error": floor_error, "period_us": PERIOD * 1e6,
                   "pm_qos": qos_active, "pm_qos_error": qos.error if pm_qos else None},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform(), "load_avg": os.getloadavg()},
        "results": results,
        "ratios": ratios(results),
        "targets": evaluate(results),
    }
    return emit(doc, args.output, summary)


def poll_main(args, seconds: float, cpu, cpu_note, pm_qos: bool, modes, floor_exe, floor_error) -> int:
    qos = CpuLatencyRequest(0)
    if pm_qos and not qos.open():
        print(f"note: {qos.error}", file=sys.stderr)
    granted = qos.active          # before close(), which clears it
    try:
        res = run_poll_compare(args.poll_compare, seconds, args.rt, cpu, modes, args.poll_hz, floor_exe)
    finally:
        qos.close()
    doc = {"benchmark": "servo-poll",
           "config": {"rounds": args.poll_compare, "seconds": seconds, "poll_hz": args.poll_hz, "rt": args.rt,
                      "cpu": cpu, "cpu_note": cpu_note, "floor": args.floor, "floor_error": floor_error,
                      "pm_qos": granted, "pm_qos_error": qos.error if pm_qos else None, "modes": modes},
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "platform": platform.platform(), "load_avg": os.getloadavg()},
           "poll_compare": res}
    return emit(doc, args.output, poll_summary)


def emit(doc: dict, output, summarise) -> int:
    """The JSON on stdout (and in ``output`` if given), the human summary on stderr."""
    text = json.dumps(doc, indent=2)
    print(text)
    if output:
        with open(output, "w") as f:
            f.write(text + "\n")
    print(summarise(doc), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
