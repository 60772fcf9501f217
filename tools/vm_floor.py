#!/usr/bin/env python3
"""The machine's floor for a 1 kHz sleeper, measured in the same run as a benchmark case.

On a noisy VM a servo thread misses deadlines the code cannot help: the vCPU is
not running (the hypervisor has it), the timer fires late. To tell those misses
from ours, run a C monitor (tools/vm_floor.c, built here at run time with
``cc -O2`` into a temporary directory) beside the case:

    with FloorMonitor(cpu=1, priority=49) as floor:
        run_the_case()                      # the servo thread pinned to CPU 1, FIFO 50
    floor.result   # {"missed": …, "late_gt_1ms": …, "steal_ms": …, "stalls": […], …}

The monitor sleeps to absolute 1 ms deadlines (clock_nanosleep TIMER_ABSTIME,
no spinning: it takes no CPU from the case), mlockall, pinned to the same CPU
as the servo thread and at SCHED_FIFO one priority BELOW it (it never preempts
the servo; the servo's spin + tick can delay it by a few hundred µs, which
shows in ``late_gt_100us`` but never in a miss). Missed deadlines are counted
exactly like ServoLoop's host clock. If SCHED_FIFO is refused the monitor runs
SCHED_OTHER and ``rt_error`` says so. It places no PM QoS request: the
benchmark's own setting is what both see.

Before counting, the monitor sweeps its phase over the period for ~0.1 s and
settles in the middle of the longest quiet stretch: away from the servo's
spin + tick, so it rarely waits for the servo and its ordinary lateness is the
machine's.

A stall (a wake ≥ ``stall_us`` late) is listed with its times on
CLOCK_MONOTONIC (= ``time.perf_counter_ns`` on Linux), the time the monitor
spent runnable-but-not-running over it (``missed_runnable``: the guest itself
held the CPU: interrupts and softirqs, a higher-priority thread, or on a
kernel without preemption, "Dynamic Preempt: none" as on this VM, any task
inside the kernel; about 0 when the timer fired late because the vCPU was not
running) and the CPU time the threads being measured (``watch``: their TIDs)
used since the monitor's previous wake. A stall during which the monitor was
runnable (its timer fired: the vCPU was there) while they ran at least half
that time is OURS (``missed_watched``), not the machine's: the guest was
executing our code (or executing it slowly: from inside we cannot tell, so it
never counts in our favour). When the timer itself fired late the vCPU was
away, and the stall is the machine's whoever was on the CPU (a thread on the
CPU when the vCPU stops is charged the lost time as run time).
``missed_machine`` = ``missed`` − ``missed_watched`` is the floor a benchmark
compares against, so our own code holding the CPU never excuses our misses. /proc/stat steal
time accrued during the case is reported per CPU (USER_HZ resolution, 10 ms).

No C compiler: ``result == {"available": False, "error": "no C compiler"}`` and
the benchmark carries on.

    python tools/vm_floor.py --seconds 10 --cpu 1          # the floor alone, now
"""
from __future__ import annotations

import argparse
import bisect
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Iterable, Optional

SOURCE = Path(__file__).with_name("vm_floor.c")
_build_lock = threading.Lock()
_build: Optional[tuple] = None       # (TemporaryDirectory, binary path or None, error or None)


def build() -> tuple:
    """Compile vm_floor.c once per process; (binary path, None) or (None, reason)."""
    global _build
    with _build_lock:
        if _build is None:
            cc = next((p for p in map(shutil.which, filter(None, (os.environ.get("CC"), "cc", "gcc", "clang")))
                       if p), None)
            if not cc:
                _build = (None, None, "no C compiler")
            elif not SOURCE.exists():
                _build = (None, None, f"{SOURCE} is missing")
            else:
                tmp = tempfile.TemporaryDirectory(prefix="hb-vm-floor-")
                exe = os.path.join(tmp.name, "vm_floor")
                try:
                    r = subprocess.run([cc, "-O2", "-o", exe, str(SOURCE)], capture_output=True, text=True,
                                       timeout=120)
                    fail = None if r.returncode == 0 else (r.stderr or r.stdout).strip()[-300:]
                except (OSError, subprocess.SubprocessError) as exc:
                    fail = str(exc)
                if fail is not None:
                    tmp.cleanup()
                    _build = (None, None, f"compile failed: {fail}")
                else:
                    _build = (tmp, exe, None)
        return _build[1], _build[2]


def read_steal() -> dict:
    """Steal time per CPU and in total from /proc/stat, in ms ({"cpu": ms, "cpu0": ms, …})."""
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    out = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if not line.startswith("cpu"):
                    break
                parts = line.split()
                if len(parts) > 8:
                    out[parts[0]] = int(parts[8]) * 1000.0 / hz
    except OSError:
        pass
    return out


def default_cpu() -> Optional[int]:
    """The CPU benchmarks pin the servo (and the monitor) to: the last one we may use."""
    try:
        return max(os.sched_getaffinity(0))
    except (AttributeError, OSError, ValueError):
        return None


class FloorMonitor:
    """Run the C monitor for the duration of a ``with`` block; ``result`` after it.

    ``cpu`` pin it there (None: not pinned); ``priority`` its SCHED_FIFO
    priority (0: SCHED_OTHER; put it one below the thread measured);
    ``period_us`` its period; ``stall_us`` wakes at least this late are listed
    in ``result["stalls"]`` as [deadline_ns, wake_ns, run_delay_ns, skipped];
    ``keep_stalls`` False drops that list from the result (kept: ``n_stalls``);
    ``watch`` TIDs of the threads being measured (see the module docstring);
    ``exe`` an already built monitor (e.g. passed to a child process; default:
    ``build()``).
    Never raises for an unavailable monitor: ``result["available"]`` is False
    and ``result["error"]`` says why.
    """

    def __init__(self, cpu: Optional[int] = None, priority: int = 49, period_us: int = 1000,
                 stall_us: int = 1000, keep_stalls: bool = False, label: str = "",
                 exe: Optional[str] = None, watch: Iterable[int] = ()) -> None:
        self.cpu = cpu
        self.priority = int(priority)
        self.period_us = int(period_us)
        self.stall_us = int(stall_us)
        self.keep_stalls = keep_stalls
        self.label = label
        self.exe = exe
        self.watch = [int(t) for t in watch if t]
        self.proc: Optional[subprocess.Popen] = None
        self.result: dict = {"available": False, "error": "not run"}
        self._steal0: dict = {}
        self._t0 = 0.0

    def __enter__(self) -> "FloorMonitor":
        exe, err = (self.exe, None) if self.exe else build()
        if exe is None:
            self.result = {"available": False, "error": err}
            return self
        cmd = [exe, "-p", str(self.priority), "-P", str(self.period_us), "-s", str(self.stall_us)]
        if self.cpu is not None:
            cmd += ["-c", str(self.cpu)]
        for tid in self.watch[:16]:
            cmd += ["-w", str(tid)]
        try:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, text=True)
        except OSError as exc:
            self.result = {"available": False, "error": f"cannot start the monitor: {exc}"}
            return self
        r, _, _ = select.select([self.proc.stdout], [], [], 10.0)
        line = self.proc.stdout.readline() if r else ""
        if not line.startswith("READY"):
            self._kill()
            self.result = {"available": False, "error": f"the monitor did not start ({line.strip()!r})"}
            self.proc = None
            return self
        self._steal0 = read_steal()
        self._t0 = time.perf_counter()
        return self

    def _kill(self) -> None:
        p = self.proc
        if p is not None and p.poll() is None:
            p.kill()
            p.wait(5)

    def __exit__(self, *exc) -> None:
        p = self.proc
        if p is None:
            return
        steal1 = read_steal()
        try:
            p.send_signal(signal.SIGTERM)
            out, err = p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self._kill()
            out, err = "", "the monitor did not stop"
        self.proc = None
        try:
            d = json.loads(out)
        except ValueError:
            self.result = {"available": False, "error": f"no report from the monitor: {(err or out)[-300:]!r}"}
            return
        steal = {k: round(steal1.get(k, 0.0) - v, 1) for k, v in self._steal0.items()}
        d["available"] = True
        d["error"] = None
        d["missed_machine"] = d["missed"] - d["missed_watched"]
        d["watched_tids"] = self.watch
        if err and err.strip():
            d["monitor_stderr"] = err.strip()[-300:]
        d["steal_ms"] = steal.pop("cpu", None)
        d["steal_ms_per_cpu"] = steal
        if self.label:
            d["label"] = self.label
        if not self.keep_stalls:
            d.pop("stalls", None)
        self.result = d


def stall_intervals(result: dict, min_us: float = 1000.0) -> list:
    """The monitor's stalls ≥ ``min_us`` as sorted, merged [start_ns, end_ns] intervals
    (deadline → wake), without those during which the watched threads held the CPU
    (ours): only the machine's own stalls."""
    iv = sorted((s[0], s[1]) for s in result.get("stalls") or ()
                if s[1] - s[0] >= min_us * 1000 and not s[5])
    merged: list = []
    for a, b in iv:
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    return merged


def count_in(intervals: list, times_ns: Iterable[int]) -> int:
    """How many of ``times_ns`` fall inside one of the sorted, merged ``intervals``."""
    starts = [a for a, _ in intervals]
    n = 0
    for t in times_ns:
        i = bisect.bisect_right(starts, t) - 1
        if i >= 0 and t <= intervals[i][1]:
            n += 1
    return n


def describe(d: Optional[dict]) -> str:
    """One line for a summary."""
    if not d:
        return "floor: not run"
    if not d.get("available"):
        return f"floor: unavailable ({d.get('error')})"
    cpu = d.get("cpu")
    where = f"CPU {cpu}" if cpu is not None else "unpinned"
    sched = d["sched"] + (f" {d['priority']}" if d["sched"] == "SCHED_FIFO" else "")
    steal = d.get("steal_ms")
    s = (f"floor ({where}, {sched}{', ' + d['rt_error'] if d.get('rt_error') else ''}): "
         f"missed {d['missed_machine']} of {d['deadlines']}")
    if d.get("missed_watched"):
        s += f" (+{d['missed_watched']} in stalls while our threads held the CPU, not counted)"
    if not d.get("watched_tids"):
        s += " (our threads not watched: stalls they caused would count here)"
    if d.get("missed_runnable"):
        s += (f"; {d['missed_runnable']} of all its misses while runnable (the CPU busy in the guest: "
              f"kernel, interrupts, a higher-priority thread)")
    s += (f"; wakes late >100 µs {d['late_gt_100us']}, >500 µs {d['late_gt_500us']}, "
          f">1 ms {d['late_gt_1ms']}; late p50 {d['late_p50_us']:.0f} p99 {d['late_p99_us']:.0f} "
          f"max {d['late_max_us']:.0f} µs")
    if steal is not None:
        per = ", ".join(f"{k} {v:g}" for k, v in sorted(d.get("steal_ms_per_cpu", {}).items()))
        s += f"; steal {steal:g} ms ({per})"
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="the machine's floor for a 1 kHz sleeper (C monitor)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: not pinned)")
    ap.add_argument("--priority", type=int, default=49, help="SCHED_FIFO priority, 0: SCHED_OTHER")
    ap.add_argument("--period-us", type=int, default=1000)
    ap.add_argument("--pm-qos", action="store_true", help="hold /dev/cpu_dma_latency = 0 meanwhile")
    ap.add_argument("--stalls", action="store_true", help="keep the list of stalls in the JSON")
    ap.add_argument("--watch", type=int, action="append", default=[], help="a TID being measured (repeatable)")
    args = ap.parse_args(argv)
    qos = None
    if args.pm_qos:
        from hapticbridge.servo import CpuLatencyRequest
        qos = CpuLatencyRequest(0)
        if not qos.open():
            print(f"note: {qos.error}", file=sys.stderr)
    try:
        with FloorMonitor(args.cpu, args.priority, args.period_us, keep_stalls=args.stalls,
                          watch=args.watch) as fm:
            if fm.proc is not None:
                time.sleep(args.seconds)
    finally:
        if qos is not None:
            qos.close()
    print(json.dumps(fm.result, indent=1))
    print(describe(fm.result), file=sys.stderr)
    return 0 if fm.result.get("available") else 1


if __name__ == "__main__":
    sys.exit(main())
