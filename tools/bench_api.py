#!/usr/bin/env python3
"""Cost and longest GIL stretch of the calls a user makes while the servo loop runs.

For each call, on a running ``mock://`` device in thread mode (and the serial
transport on an emulator pty):

- ``cost``: median, p99 and max µs a call (perf_counter_ns around it);
- ``ccall``: the longest single bytecode inside it (a C-level call is one: a
  piece that never offers the GIL to another thread, the stall a servo thread
  waiting for the GIL sees), timed by a ``sys.settrace`` opcode hook in thread
  CPU time (robust to a loaded machine) and wall time (which also counts the
  C calls that release the GIL: sleeps, waits, I/O); the verdict takes the
  median call's longest piece;
- ``probe``: a thread sleeping 20 µs in a loop, its longest wake-up gap in a
  call less its median gap with the main thread asleep (switch interval 5 µs,
  so Python-level code hands the GIL over within µs): the stall in practice,
  which on a loaded machine the OS sets rather than the GIL.

Calls: ``stats`` (Device.stats), ``state``, ``link_stats`` (serial),
``record_start`` / ``record_stop`` (Recorder: the writer process spawn and
join; also the servo's own max period and misses around each, beside a
``control_sleep`` window of the same length with nothing in it), ``live``
(LiveView streaming at 60 Hz beside the loop, and one ``publish`` a call).
The issue's targets: no piece over ~50 µs, ``stats`` ≤ 200 µs a call.
JSON on stdout, a summary on stderr.

    python tools/bench_api.py                 # --quick: fewer calls; --no-serial, --no-record, --no-live
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from typing import Optional

import hapticbridge as hb
from hapticbridge.servo import _set_timer_slack

PROBE_SLEEP = 20e-6
SWITCH = 5e-6
STRETCH_TARGET_US = 50.0
STATS_TARGET_US = 200.0


class GilProbe:
    """A thread that, while armed, sleeps ``PROBE_SLEEP`` in a loop and keeps (wake-up time,
    gap since the previous wake-up) pairs (ns); disarmed it waits and costs nothing."""

    def __init__(self) -> None:
        self._stop = False
        self._wakes: list = []
        self._armed = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._thread = threading.Thread(target=self._run, name="gil-probe", daemon=True)

    def _run(self) -> None:
        _set_timer_slack(1000)
        pc, sleep = time.perf_counter_ns, time.sleep
        while not self._stop:
            self._idle.set()
            self._armed.wait()
            self._idle.clear()
            if self._stop:
                break
            wakes = self._wakes
            last = pc()
            while self._armed.is_set():
                sleep(PROBE_SLEEP)
                t = pc()
                wakes.append((t, t - last))
                last = t

    def __enter__(self) -> "GilProbe":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop = True
        self._armed.set()
        self._thread.join()

    def arm(self) -> None:
        """Start collecting, at the measurement's switch interval."""
        self._idle.wait()
        self._wakes = []
        self._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH)
        self._armed.set()
        time.sleep(0.001)

    def disarm(self) -> list:
        """Stop; the (wake-up time, gap) pairs collected (ns)."""
        self._armed.clear()
        self._idle.wait()
        sys.setswitchinterval(self._old_switch)
        w, self._wakes = self._wakes, []
        return w


class PieceTimer:
    """A ``sys.settrace`` hook with opcode events: the time between two consecutive
    events of this thread is one bytecode (a C-level call made from Python, however
    long, is one CALL; the interpreter can hand the GIL over only between bytecodes).
    ``cpu`` / ``wall``: the longest such piece so far in thread CPU time (robust to a
    loaded machine) and wall time (which also counts C calls that release the GIL:
    sleeps, waits, I/O), with the file:line where it ended (ns)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.cpu, self.cpu_name, self.wall, self.wall_name = 0, "", 0, ""
        self._c = self._w = None

    def trace(self, frame, event, arg):
        c, w = time.thread_time_ns(), time.perf_counter_ns()
        if self._c is not None:
            if c - self._c > self.cpu:
                self.cpu, self.cpu_name = c - self._c, _where(frame)
            if w - self._w > self.wall:
                self.wall, self.wall_name = w - self._w, _where(frame)
        frame.f_trace_opcodes = True
        self._c, self._w = time.thread_time_ns(), time.perf_counter_ns()    # not our own overhead
        return self.trace

    def __enter__(self) -> "PieceTimer":
        self._c = self._w = None
        sys.settrace(self.trace)
        return self

    def __exit__(self, *exc) -> None:
        sys.settrace(None)


def _where(frame) -> str:
    return f"{os.path.basename(frame.f_code.co_filename)}:{frame.f_lineno} ({frame.f_code.co_name})"


def ccall_figures(per_call: list) -> dict:
    """Per call (cpu ns, cpu name, wall ns, wall name) → the median and worst over calls."""
    if not per_call:
        return {}
    by_cpu = sorted(per_call, key=lambda r: r[0])
    by_wall = sorted(per_call, key=lambda r: r[2])
    return {"ccall_cpu_p50_us": _us(by_cpu[len(by_cpu) // 2][0]), "ccall_cpu_max_us": _us(by_cpu[-1][0]),
            "ccall_cpu_max_name": by_cpu[-1][1], "ccall_wall_p50_us": _us(by_wall[len(by_wall) // 2][2]),
            "ccall_wall_max_us": _us(by_wall[-1][2]), "ccall_wall_max_name": by_wall[-1][3]}


def timed_ccalls(fn, n: int) -> list:
    """``n`` calls of ``fn`` under the piece timer: one (cpu, where, wall, where) per call."""
    out = []
    timer = PieceTimer()
    for _ in range(n):
        timer.reset()
        with timer:
            fn()
        out.append((timer.cpu, timer.cpu_name, timer.wall, timer.wall_name))
    return out


def _q(sorted_values: list, p: float):
    if not sorted_values:
        return None
    return sorted_values[min(len(sorted_values) - 1, int(p * len(sorted_values)))]


def _us(ns) -> Optional[float]:
    return None if ns is None else ns / 1000.0


def per_call_gaps(wakes: list, spans: list) -> list:
    """For each call (t0, t1), the longest probe gap that ended inside it: a stretch the
    call held the GIL ends inside the call, where the probe gets it back (ns; calls without
    a wake-up left out)."""
    out = []
    k, n = 0, len(wakes)
    for t0, t1 in spans:
        while k < n and wakes[k][0] < t0:
            k += 1
        best = -1
        while k < n and wakes[k][0] <= t1:
            best = max(best, wakes[k][1])
            k += 1
        if best >= 0:
            out.append(best)
    return sorted(out)


def gil_figures(per_call: list, base_ns: float) -> dict:
    """``stretch_us``: the median over calls of each call's longest gap, less the baseline
    median gap (robust to the machine preempting the probe now and then); ``stretch_max_us``
    the same from the longest gap of all (includes such preemptions)."""
    if not per_call:
        return {"probed_calls": 0, "stretch_us": None, "stretch_max_us": None, "gap_max_us": None}
    return {"probed_calls": len(per_call),
            "stretch_us": _us(max(0.0, _q(per_call, 0.5) - base_ns)),
            "stretch_p90_us": _us(max(0.0, _q(per_call, 0.9) - base_ns)),
            "stretch_max_us": _us(max(0.0, per_call[-1] - base_ns)),
            "gap_max_us": _us(per_call[-1])}


def measure(probe: GilProbe, fn, n: int, base_ns: float) -> dict:
    """Call ``fn`` ``n`` times (cost, no probe), then ``n`` times under the probe."""
    pc = time.perf_counter_ns
    fn()                                     # warm
    costs = []
    for _ in range(n):
        t0 = pc()
        fn()
        costs.append(pc() - t0)
    costs.sort()
    spans = []
    probe.arm()
    for _ in range(n):
        t0 = pc()
        fn()
        spans.append((t0, pc()))
        time.sleep(0.0002)                   # the probe's gaps between calls are not the call's
    wakes = probe.disarm()
    return {"calls": n, "cost_p50_us": _us(_q(costs, 0.5)), "cost_p99_us": _us(_q(costs, 0.99)),
            "cost_max_us": _us(costs[-1]), **gil_figures(per_call_gaps(wakes, spans), base_ns),
            **ccall_figures(timed_ccalls(fn, min(n, 200)))}


def baseline(probe: GilProbe, seconds: float) -> dict:
    """The probe's gaps with the main thread asleep (the device running)."""
    probe.arm()
    time.sleep(seconds)
    gaps = sorted(g for _, g in probe.disarm())
    return {"gap_p50_us": _us(_q(gaps, 0.5)), "gap_p99_us": _us(_q(gaps, 0.99)),
            "gap_max_us": _us(gaps[-1]), "wakeups": len(gaps), "_p50_ns": _q(gaps, 0.5)}


def once(dev, probe: GilProbe, fn, base_ns: float, repeats: int, setup=None, teardown=None) -> dict:
    """A call made once per repeat (start or stop of something): the probe's longest gap in
    it, and — in a second pass without the probe, at the loop's own switch interval — the
    servo's max period and misses from just before the call to 50 ms after it."""
    pc = time.perf_counter_ns
    gaps, costs, pmax, missed, ccalls = [], [], [], [], []
    for _ in range(repeats):
        obj = setup() if setup else None
        ccalls.extend(timed_ccalls(lambda: fn(obj), 1))
        if teardown:
            teardown(obj)
    for probed in (True, False):
        for _ in range(repeats):
            obj = setup() if setup else None
            if probed:
                probe.arm()
            else:
                dev.loop.reset_stats()
            t0 = pc()
            fn(obj)
            t1 = pc()
            if probed:
                g = per_call_gaps(probe.disarm(), [(t0, t1)])
                gaps.extend(g)
            else:
                costs.append(t1 - t0)
                time.sleep(0.05)
                s = dev.stats()
                pmax.append(s["period_max_us"])
                missed.append(s["missed"])
            if teardown:
                teardown(obj)
    gaps.sort()
    return {"repeats": repeats, "cost_p50_us": _us(_q(sorted(costs), 0.5)),
            "stretch_us": _us(max(0.0, gaps[0] - base_ns)) if gaps else None,   # the least of the repeats
            "stretch_max_us": _us(max(0.0, gaps[-1] - base_ns)) if gaps else None,
            "servo_period_max_us": sorted(pmax)[len(pmax) // 2], "servo_period_max_all_us": pmax,
            "servo_missed": sorted(missed)[len(missed) // 2], "servo_missed_all": missed,
            **ccall_figures(ccalls)}


def bench_device(dev, probe: GilProbe, n: int, base_ns: float) -> dict:
    out = {"stats": measure(probe, dev.stats, n, base_ns), "state": measure(probe, dev.state, n, base_ns)}
    link = getattr(dev.transport, "link_stats", None)
    if link is not None:
        out["link_stats"] = measure(probe, link, n, base_ns)
    return out


def bench_record(dev, probe: GilProbe, base_ns: float, repeats: int) -> dict:
    """Recorder.start (the writer process spawned, the file opened) and Recorder.stop."""
    with tempfile.TemporaryDirectory() as tmp:
        names = iter(range(10 ** 6))

        def new():
            return dev.record(os.path.join(tmp, f"r{next(names)}.mcap"))

        def started():
            r = new()
            r.start()
            time.sleep(0.1)
            return r

        start = once(dev, probe, lambda r: r.start(), base_ns, repeats, setup=new,
                     teardown=lambda r: r.stop())
        stop = once(dev, probe, lambda r: r.stop(), base_ns, repeats, setup=started)
    # the same window with nothing in it: what the servo misses here anyway (a loaded machine)
    wait = (start["cost_p50_us"] or 0) * 1e-6
    control = once(dev, probe, lambda _: time.sleep(wait), base_ns, repeats)
    return {"record_start": start, "record_stop": stop, "control_sleep": control}


def bench_live(dev, probe: GilProbe, n: int, base_ns: float, seconds: float, repeats: int) -> dict:
    """LiveView.start/stop, its thread streaming at 60 Hz beside the loop, and one publish."""
    from hapticbridge.live import LiveView
    out = {"live_start": once(dev, probe, lambda lv: lv.start(), base_ns, repeats,
                              setup=lambda: LiveView(dev, port=0, rate_hz=60), teardown=lambda lv: lv.stop())}
    lv = LiveView(dev, port=0, rate_hz=60).start()
    try:
        probe.arm()
        time.sleep(seconds)
        gaps = sorted(g for _, g in probe.disarm())
        out["live_streaming"] = {"published": lv.published, "stretch_us": None,
                                 "stretch_max_us": _us(max(0.0, gaps[-1] - base_ns)) if gaps else None,
                                 "gap_p999_us": _us(_q(gaps, 0.999))}
        out["live_publish"] = measure(probe, lambda: lv.publish(dev.state()), max(1, n // 10), base_ns)
    finally:
        lv.stop()
    return out


def verdicts(results: dict) -> dict:
    out = {}
    for dev_key, calls in results.items():
        for name, d in calls.items():
            checks = {}
            if d.get("ccall_cpu_p50_us") is not None:      # the median call's longest piece
                checks["longest_c_call_le_50us"] = d["ccall_cpu_p50_us"] <= STRETCH_TARGET_US
            if name == "stats" and d.get("cost_p50_us") is not None:
                checks["cost_p50_le_200us"] = d["cost_p50_us"] <= STATS_TARGET_US
            if d.get("servo_missed") is not None:
                checks["servo_missed_none"] = d["servo_missed"] == 0
            out[f"{dev_key}/{name}"] = checks
    return out


def summary(doc: dict) -> str:
    b = doc["baseline"]
    lines = [f"API calls beside a running mock:// servo loop ({doc['machine']['cpus']} CPUs, Python "
             f"{doc['machine']['python']}, load {doc['machine']['load_avg'][0]:.2f})",
             f"{'call':22s} {'cost p50':>9s} {'p99':>8s} | {'C cpu p50':>9s} {'max':>7s} {'wall max':>9s} | "
             f"{'probe p50':>9s} {'max':>8s} | {'servo max':>9s} {'missed':>6s}  longest piece ended at (cpu; wall)",
             "-" * 130]

    def f(v, spec=".1f"):
        return "-" if v is None else format(v, spec)

    for dev_key, calls in doc["results"].items():
        for name, d in calls.items():
            if "error" in d:
                lines.append(f"{dev_key + '/' + name:22s} failed: {d['error']}")
                continue
            names = ""
            if d.get("ccall_cpu_max_name"):
                names = f"{d['ccall_cpu_max_name']}; {d['ccall_wall_max_name']}"
            lines.append(f"{dev_key + '/' + name:22s} {f(d.get('cost_p50_us')):>9s} {f(d.get('cost_p99_us')):>8s} | "
                         f"{f(d.get('ccall_cpu_p50_us')):>9s} {f(d.get('ccall_cpu_max_us')):>7s} "
                         f"{f(d.get('ccall_wall_max_us')):>9s} | "
                         f"{f(d.get('stretch_us')):>9s} {f(d.get('stretch_max_us')):>8s} | "
                         f"{f(d.get('servo_period_max_us'), '.0f'):>9s} {f(d.get('servo_missed'), 'd'):>6s}  {names}")
    lines.append("cost = µs a call; C cpu = the longest single bytecode inside a call (a C-level call is "
                 "one: one piece holding the GIL) in thread CPU time, median over calls (the verdict) and max "
                 "(on a VM the max also catches steal and interrupts: trivial builtins show up there); wall max "
                 "= the same by wall time (also counts C calls that release the GIL: sleeps, waits, I/O); "
                 f"probe = a thread sleeping 20 µs: its longest wake-up gap in a call less its baseline median "
                 f"gap ({b['gap_p50_us']:.0f} µs; baseline p99 {b['gap_p99_us']:.0f} µs, max {b['gap_max_us']:.0f} µs: "
                 "on a loaded machine the OS, not the GIL, sets it), median and max over calls; servo max / "
                 "missed: the servo's max period (µs) and misses from the call to 50 ms after it (median of "
                 "the repeats, no probe, no hook)")
    for key, checks in doc["targets"].items():
        bad = [k for k, ok in checks.items() if not ok]
        if checks:
            lines.append(f"  {key}: " + ("all met" if not bad else "MISSED " + ", ".join(bad)))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=1000, help="calls of each cheap API (default 1000)")
    ap.add_argument("--quick", action="store_true", help="200 calls, 2 repeats")
    ap.add_argument("--repeats", type=int, default=5, help="start/stop repeats (default 5)")
    ap.add_argument("--no-serial", dest="serial", action="store_false", help="skip the serial emulator")
    ap.add_argument("--no-record", dest="record", action="store_false", help="skip record start/stop")
    ap.add_argument("--no-live", dest="live", action="store_false", help="skip the live view")
    args = ap.parse_args(argv)
    n = 200 if args.quick else args.calls
    repeats = 2 if args.quick else args.repeats
    if n < 1 or repeats < 1:
        ap.error("--calls and --repeats must be ≥ 1")
    results: dict = {}
    with GilProbe() as probe:
        with hb.open("mock://") as dev:
            dev.start()
            time.sleep(0.5)                    # histograms filled, caches warm
            base = baseline(probe, 1.0)
            base_ns = base.pop("_p50_ns")
            results["mock"] = bench_device(dev, probe, n, base_ns)
            if args.record:
                results["mock"].update(bench_record(dev, probe, base_ns, repeats))
            if args.live:
                results["mock"].update(bench_live(dev, probe, n, base_ns, 0.5 if args.quick else 2.0, repeats))
        if args.serial:
            try:
                with hb.emulate("pty") as emu, hb.open(emu.url + "?watchdog_ms=200&link_timeout=0.5") as dev:
                    dev.start()
                    time.sleep(0.5)
                    results["serial"] = bench_device(dev, probe, n, base_ns)
            except Exception as exc:  # noqa: BLE001 - reported, not hidden
                results["serial"] = {"open": {"error": f"{type(exc).__name__}: {exc}"}}
    doc = {"benchmark": "api", "config": {"calls": n, "repeats": repeats, "probe_sleep_us": PROBE_SLEEP * 1e6,
                                          "switch_interval_us": SWITCH * 1e6},
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "load_avg": os.getloadavg()},
           "baseline": base, "results": results}
    doc["targets"] = verdicts(results)
    print(json.dumps(doc, indent=2))
    print(summary(doc), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
