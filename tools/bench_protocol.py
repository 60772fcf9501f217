"""Benchmark the firmware protocol: codec cost, round trips, fresh-frame service.

    python tools/bench_protocol.py                 # full: 60 s service run
    python tools/bench_protocol.py --quick         # a few seconds in all
    python tools/bench_protocol.py --seconds 20 --json out.json
    python tools/bench_protocol.py --seconds 20 --service-only          # part 3 alone
    python tools/bench_protocol.py --pair-only --baseline-src /tmp/old/src   # part 4, A/B

1. Encode + decode per frame (STATE and COMMAND through the streaming
   decoder); baseline: the same framing with a pure-Python COBS, as written
   without the ``cobs`` C extension. Target ≤ 3 µs.
2. Round trip host → emulator → host (HEARTBEAT echo) over a pty (emulator in
   its own process) and over the python-can virtual bus (in-process);
   baseline: the pty round trip reading one byte at a time.
3. Fraction of 1 kHz ticks served by a fresh state frame on a pty over
   ``--seconds`` of device time (target ≥ 99.9 %). The host loop runs
   SCHED_FIFO 30 pinned to the last CPU, the emulator (its own process,
   firmware thread SCHED_FIFO 40) on the CPU before, and the run holds a PM QoS
   request (/dev/cpu_dma_latency = 0), as a real-time ServoLoop does: without
   it an idle vCPU halts and every wake-up along the pty path (emulator,
   the tty's kworker, host) starts cold, here 1 % of the ticks late instead
   of 0.1-0.3 %. --no-pm-qos, --no-pin, --no-host-rt, --no-emu-rt,
   --emu-spin-us change that for comparison.
   The machine's floor in the same run: a C monitor (tools/vm_floor.c) on each
   of the two CPUs, one FIFO priority below the thread that runs there, sleeps
   to 1 ms deadlines. A tick not served fresh is "explained" only when its
   sample time falls inside a stall of a monitor (its own wake ≥ 1 ms late,
   from the deadline to the wake), stalls during which our own threads held
   the CPU excepted; "beyond the floor" = (served + explained) / expected, for
   the host loop's CPU alone and for either CPU (the emulator stands in for
   firmware, whose stalls a real device would not have).
4. The CLI pair as a user runs it, at default settings (no --rt, no pinning,
   no PM QoS): ``hapticbridge emulate pty`` and ``hapticbridge run
   serial:/dev/pts/N --seconds S --json`` as two processes, the run's status line
   on a pty as on a terminal; fraction fresh = ticks / device periods (target
   ≥ 99.5 %). Beside each run, the machine's floor: the C monitor as a plain
   SCHED_OTHER 1 kHz sleeper on each CPU (fraction of its deadlines on time), and
   the CPU the rest of the machine used meanwhile (/proc/stat less our
   processes). ``--pair-runs`` runs of ``--pair-seconds`` each, medians;
   ``--baseline-src DIR/src`` also runs that tree (e.g. ``git worktree add
   /tmp/old COMMIT``), interleaved ABBA; ``--burners N`` CPU-burning processes
   beside it for the figure under load; ``--pair-only`` this part alone.

Prints one JSON document on stdout and a human summary on stderr, like the
other benchmarks (``> out.json`` keeps the JSON alone). Medians and ratios are
measured in the same run; absolute numbers depend on the machine's load.
"""
from __future__ import annotations

import argparse
import binascii
import bisect
import json
import os
import statistics
import struct
import sys
import threading
import time
from pathlib import Path

import hapticbridge as hb
from hapticbridge import protocol as P
from hapticbridge.errors import TransportError
from hapticbridge.servo import CpuLatencyRequest
from hapticbridge.transports.base import parse_url, transport_class
from hapticbridge.types import MotorCommand, RawSample

sys.path.insert(0, str(Path(__file__).resolve().parent))
import vm_floor  # noqa: E402  (tools/vm_floor.py, next to this file)


def _pct(xs, q):
    xs = sorted(xs)
    if not xs:
        return float("nan")
    return xs[min(len(xs) - 1, int(q * (len(xs) - 1) + 0.5))]


def _py_cobs_encode(data: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def _py_cobs_decode(data: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(data):
        code = data[i]
        out += data[i + 1:i + code]
        i += code
        if code < 255 and i < len(data):
            out.append(0)
    return bytes(out)


_STATE = struct.Struct("<IIiiiHHHBB")


def _baseline_roundtrip(seq: int) -> tuple:
    payload = b"\x02" + _STATE.pack(seq, seq * 1000, 150, -2400, 3750, 2048, 1900, 2200, 1, 1)
    crc = binascii.crc_hqx(payload, 0xFFFF)
    frame = _py_cobs_encode(payload + crc.to_bytes(2, "little")) + b"\x00"
    raw = _py_cobs_decode(frame[:-1])
    assert binascii.crc_hqx(raw[:-2], 0xFFFF) == int.from_bytes(raw[-2:], "little")
    return _STATE.unpack_from(raw, 1)


def bench_codec(n: int) -> dict:
    dec = P.FrameDecoder()
    enc_state, enc_cmd, feed = P.encode_state, P.encode_command, dec.feed
    perf = time.perf_counter_ns

    def ours(k: int) -> float:
        t0 = perf()
        for i in range(k):
            feed(enc_state(i, i * 1000, 150, -2400, 3750, 2048, 1900, 2200, 1, 1))
        return (perf() - t0) / k / 1000

    def ours_cmd(k: int) -> float:
        t0 = perf()
        for i in range(k):
            feed(enc_cmd(i, 1200, -300, 45, 20, True))
        return (perf() - t0) / k / 1000

    def base(k: int) -> float:
        t0 = perf()
        for i in range(k):
            _baseline_roundtrip(i)
        return (perf() - t0) / k / 1000

    reps = 15
    batch = max(100, n // reps)
    s = [ours(batch) for _ in range(reps)]
    c = [ours_cmd(batch) for _ in range(reps)]
    b = [base(batch) for _ in range(reps)]
    assert dec.errors == 0
    med_s, med_c, med_b = statistics.median(s), statistics.median(c), statistics.median(b)
    return {"state_encode_decode_us_p50": round(med_s, 3), "command_encode_decode_us_p50": round(med_c, 3),
            "baseline_pure_python_cobs_us_p50": round(med_b, 3),
            "speedup_vs_baseline": round(med_b / med_s, 2), "target_us": 3.0,
            "meets_target": med_s <= 3.0 and med_c <= 3.0, "frames_per_rep": batch, "reps": reps}


def _rtt_heartbeats(t, n: int) -> list:
    s = RawSample()
    rtts = []
    for _ in range(n):
        before = len(t.heartbeat_rtts)
        t.send_heartbeat()
        guard = time.perf_counter() + 1.0
        while len(t.heartbeat_rtts) == before and time.perf_counter() < guard:
            try:
                t.read(s, 0.01)
            except TransportError:
                pass
        if len(t.heartbeat_rtts) > before:
            rtts.append(t.heartbeat_rtts[-1] * 1e6)
    return rtts


def _summ(xs) -> dict:
    return {"n": len(xs), "p50_us": round(_pct(xs, 0.5), 1), "p99_us": round(_pct(xs, 0.99), 1),
            "max_us": round(max(xs), 1) if xs else None}


def _raw_rtt(port: str, n: int, bulk: bool) -> list:
    """The HEARTBEAT echo on a bare pyserial port: read in bulk (select + in_waiting)
    or one byte at a time (the baseline: what ``read_until`` does)."""
    import select
    import serial
    ser = serial.serial_for_url(port, timeout=0.5)
    rtts = []
    try:
        ser.write(P.encode(P.Config(1000, 0, P.CONFIG_CLEAR_FAULT)))
        time.sleep(0.05)
        ser.reset_input_buffer()
        for i in range(n):
            want = P.encode(P.Heartbeat(0x5A000000 + i, 0))
            t0 = time.perf_counter()
            ser.write(want)
            buf = bytearray()
            guard = t0 + 1.0
            found = False
            dec = P.FrameDecoder()
            while bulk and not found and time.perf_counter() < guard:
                select.select([ser.fileno()], [], [], 0.1)
                for m in dec.feed(ser.read(ser.in_waiting or 1)):
                    found = found or (isinstance(m, P.Heartbeat) and m.counter == 0x5A000000 + i)
            while not bulk and not found and time.perf_counter() < guard:
                b = ser.read(1)
                if not b:
                    continue
                if b != b"\x00":
                    buf += b
                    continue
                try:
                    m = P.decode_frame(bytes(buf))
                except P.FrameError:
                    m = None
                buf.clear()
                found = isinstance(m, P.Heartbeat) and m.counter == 0x5A000000 + i
            if found:
                rtts.append((time.perf_counter() - t0) * 1e6)
    finally:
        ser.close()
    return rtts


def bench_rtt_pty(n: int) -> dict:
    with hb.emulate("pty") as emu:
        t = transport_class("serial")(parse_url(emu.url + "?watchdog_ms=0&link_timeout=1"))
        t.open()
        try:
            ours = _rtt_heartbeats(t, n)
        finally:
            t.close()
        port = emu.url[len("serial:"):]
        raw_bulk = _raw_rtt(port, max(50, n // 2), bulk=True)
        base = _raw_rtt(port, max(50, n // 2), bulk=False)
    o, rb, b = _summ(ours), _summ(raw_bulk), _summ(base)
    return {"transport": o, "raw_bulk_read": rb, "baseline_byte_at_a_time": b,
            "p50_ratio_baseline_over_raw_bulk": round(b["p50_us"] / rb["p50_us"], 2) if raw_bulk and base else None}


def bench_rtt_can(n: int) -> dict:
    with hb.emulate("can:virtual:hbbench?node=1") as emu:
        t = transport_class("can")(parse_url(emu.url + "&watchdog_ms=0&link_timeout=1"))
        t.open()
        try:
            ours = _rtt_heartbeats(t, n)
        finally:
            t.close()
    return {"virtual_bus_in_process": _summ(ours)}


HOST_PRIORITY = 30       # the host loop's SCHED_FIFO priority (the emulator's firmware thread: 40)
EMU_PRIORITY = 40


def _host_rt(on: bool):
    """SCHED_FIFO for this thread (opt-in); returns (active, error, previous policy)."""
    if not on:
        return False, "off", None
    try:
        prev = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HOST_PRIORITY))
        return True, None, prev
    except (AttributeError, OSError) as exc:
        return False, str(exc), None


def _host_rt_off(prev) -> None:
    if prev is not None:
        os.sched_setscheduler(0, prev[0], prev[1])


def _pin_process(pid: int, cpu: int):
    """Pin every thread of process ``pid`` to ``cpu``; None or the reason it failed."""
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setaffinity(int(tid), {cpu})
        return None
    except (AttributeError, OSError, ValueError) as exc:
        return f"pinning the emulator to CPU {cpu} refused: {exc}"


def _fifo_threads(pid: int) -> list:
    """The SCHED_FIFO threads of process ``pid`` (the emulator's firmware thread), else all."""
    tids, fifo = [], []
    try:
        for name in os.listdir(f"/proc/{pid}/task"):
            tids.append(int(name))
            try:
                if os.sched_getscheduler(int(name)) == os.SCHED_FIFO:
                    fifo.append(int(name))
            except OSError:
                pass
    except (AttributeError, OSError, ValueError):
        return []
    return fifo or tids


def _cpus() -> list:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


def _intersect(a: list, b: list) -> list:
    """Intersection of two sorted, merged interval lists."""
    out, i, j = [], 0, 0
    while i < len(a) and j < len(b):
        lo, hi = max(a[i][0], b[j][0]), min(a[i][1], b[j][1])
        if lo <= hi:
            out.append([lo, hi])
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return out


def _union(a: list, b: list) -> list:
    merged: list = []
    for x, y in sorted(a + b):
        if merged and x <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], y)
        else:
            merged.append([x, y])
    return merged


def bench_service(seconds: float, rt: bool, *, host_rt=None, emu_rt=None, pm_qos: bool = True,
                  pin: bool = True, emu_spin_us=None, floor: bool = True) -> dict:
    """Device-clocked loop on a pty: each tick reads the next STATE and answers it.

    ``rt``: SCHED_FIFO for both the host loop (30) and the emulator's firmware thread
    (40), unless ``host_rt``/``emu_rt`` say otherwise; ``pm_qos``: hold
    /dev/cpu_dma_latency = 0 during the run (a halted vCPU wakes cold: slower and
    later); ``pin``: the host loop on the last CPU, the emulator process on another;
    ``emu_spin_us``: the emulator's spin before each deadline (None: its default);
    ``floor``: a C floor monitor (tools/vm_floor.py) on each CPU, one priority below
    the thread that runs there, to tell the machine's stalls from ours.
    """
    host_rt = rt if host_rt is None else host_rt
    emu_rt = rt if emu_rt is None else emu_rt
    cpus = _cpus()
    host_cpu = emu_cpu = None
    if pin and len(cpus) >= 2:
        host_cpu, emu_cpu = cpus[-1], cpus[-2]
    qos = CpuLatencyRequest(0)
    if pm_qos:
        qos.open()
    opts = {"rt": emu_rt}
    if emu_spin_us is not None:
        opts["spin_us"] = int(emu_spin_us)
    notes = []
    prev_aff = None
    if floor:
        vm_floor.build()            # compile the monitor before the emulator starts streaming
    try:
        with hb.emulate("pty", **opts) as emu:
            if emu_cpu is not None:
                err = _pin_process(emu.proc.pid, emu_cpu)
                if err:
                    notes.append(err)
            emu_rt_status = emu.status()
            if host_cpu is not None:
                try:
                    prev_aff = os.sched_getaffinity(0)
                    os.sched_setaffinity(0, {host_cpu})
                except OSError as exc:
                    notes.append(f"pinning the host loop to CPU {host_cpu} refused: {exc}")
                    prev_aff = None
            host_active, host_rt_error, prev = _host_rt(host_rt)
            monitors = []      # started before the link opens (opening it flushes what the emulator sent)
            if floor:
                emu_tids = _fifo_threads(emu.proc.pid)
                host_tid = threading.get_native_id()
                if host_cpu is not None:
                    plan = [("host", host_cpu, HOST_PRIORITY - 1 if host_active else 0, [host_tid]),
                            ("emulator", emu_cpu, EMU_PRIORITY - 1 if emu_rt_status["rt_active"] else 0,
                             emu_tids)]
                else:   # nothing pinned: one monitor per CPU, below both, watching both
                    prio = HOST_PRIORITY - 1 if host_active else 0
                    plan = [(f"cpu{c}", c, prio, [host_tid] + emu_tids) for c in cpus[-2:]]
                for label, cpu, prio, watch in plan:
                    m = vm_floor.FloorMonitor(cpu=cpu, priority=prio, keep_stalls=True, watch=watch,
                                              label=label)
                    m.__enter__()
                    monitors.append(m)
            t = transport_class("serial")(parse_url(emu.url + "?watchdog_ms=100&link_timeout=0.5"))
            t.open()
            s, c = RawSample(), MotorCommand()
            served = 0
            first_t = None
            first_seq = 0
            gaps = []
            seqs = []           # the seq of each served tick
            arrivals = []       # and when read() returned it (perf_counter_ns)
            last_wall = None
            errors = 0
            pc = time.perf_counter_ns
            try:
                while True:
                    try:
                        fresh = t.read(s, 0.05)
                    except TransportError:
                        errors += 1
                        continue
                    if not fresh:
                        continue
                    now = pc()
                    if last_wall is not None:
                        gaps.append((now - last_wall) / 1000)
                    last_wall = now
                    if first_t is None:
                        first_t, first_seq = s.t, s.seq
                    served += 1
                    seqs.append(s.seq)
                    arrivals.append(now - int((s.t - first_t) * 1e9))
                    c.values[:] = [0, 0, 0]
                    c.enable, c.seq = False, s.seq
                    t.write(c)
                    if s.t - first_t >= seconds:
                        break
                stats = t.link_stats()
            finally:
                for m in monitors:
                    m.__exit__(None, None, None)
                _host_rt_off(prev)
                if prev_aff is not None:
                    os.sched_setaffinity(0, prev_aff)
                t.close()
    finally:
        qos_active = qos.active
        qos.close()
    expected = s.seq - first_seq + 1
    frac = served / expected
    base = min(arrivals)
    ages = [(a - base) / 1000 for a in arrivals]     # µs later than the fastest delivery of the run
    out = {"seconds_device_time": round(s.t - first_t, 3), "ticks_expected": expected,
           "ticks_served_fresh": served, "fraction_fresh": round(frac, 6), "target": 0.999,
           "meets_target": frac >= 0.999, "lost": stats["lost"], "skipped_late": stats["skipped"],
           "errors": errors, "interarrival_p50_us": round(_pct(gaps, 0.5), 1),
           "interarrival_p99_us": round(_pct(gaps, 0.99), 1),
           "interarrival_max_us": round(max(gaps), 1) if gaps else None,
           "age_p50_us": round(_pct(ages, 0.5), 1), "age_p99_us": round(_pct(ages, 0.99), 1),
           "age_max_us": round(max(ages), 1),
           "host_sched_fifo": host_active, "host_rt_error": host_rt_error,
           "emulator_sched_fifo": emu_rt_status["rt_active"], "emulator_rt_error": emu_rt_status["rt_error"],
           "emulator_spin_us": emu_spin_us, "pm_qos": qos_active,
           "pm_qos_error": qos.error if pm_qos and not qos_active else None,
           "host_cpu": host_cpu, "emulator_cpu": emu_cpu, "notes": notes or None}
    out["floor"] = _service_floor(monitors, seqs, arrivals, first_seq, expected, served,
                                  pinned=host_cpu is not None) if floor else None
    return out


def _service_floor(monitors, seqs, arrivals, first_seq, expected, served, pinned) -> dict:
    """Which unserved ticks fall inside a stall of the machine (the monitor's own wake
    ≥ 1 ms late, from its deadline to its wake, stalls our threads caused excluded)?

    A tick's time is when the emulator sampled it on CLOCK_MONOTONIC: its device time
    plus the offset of device time to this clock, the smallest (arrival − device
    time) over the run (so at most a tick's transport latency early)."""
    results = {m.label: m.result for m in monitors}
    if not monitors or not all(r.get("available") for r in results.values()):
        bad = [r.get("error") for r in results.values() if not r.get("available")]
        return {"available": False, "error": bad[0] if bad else "no monitor", "monitors": results}
    offset = min(arrivals)                       # CLOCK_MONOTONIC at device time 0 (+ min latency)
    got = set(seqs)
    missing = [k for k in range(first_seq, first_seq + expected) if k not in got]
    when = [offset + (k - first_seq) * 1_000_000 for k in missing]
    iv = {label: vm_floor.stall_intervals(r) for label, r in results.items()}
    labels = list(iv)
    if pinned:
        host_iv, any_iv = iv["host"], _union(iv["host"], iv["emulator"])
    else:   # the host thread could have run on either CPU: explained only when both stalled
        host_iv = _intersect(iv[labels[0]], iv[labels[-1]])
        any_iv = _union(iv[labels[0]], iv[labels[-1]])
    ex_host = vm_floor.count_in(host_iv, when)
    ex_any = vm_floor.count_in(any_iv, when)
    # the unexplained ones: how far from the nearest stall of either CPU (not counted as
    # explained: a diagnostic)
    dist = {"le_1ms": 0, "le_5ms": 0, "farther": 0}
    starts = [a for a, _ in any_iv]
    for t in when:
        i = bisect.bisect_right(starts, t) - 1
        if i >= 0 and t <= any_iv[i][1]:
            continue
        d = 1 << 62
        if i >= 0:
            d = t - any_iv[i][1]
        if i + 1 < len(any_iv):
            d = min(d, any_iv[i + 1][0] - t)
        dist["le_1ms" if d <= 1_000_000 else "le_5ms" if d <= 5_000_000 else "farther"] += 1
    for r in results.values():
        r["stalls_kept"] = len(r.get("stalls") or ())
        r.pop("stalls", None)
    frac_host = (served + ex_host) / expected
    frac_any = (served + ex_any) / expected
    return {"available": True, "unserved": len(missing),
            "explained_by_host_cpu_stalls": ex_host, "explained_by_either_cpu_stalls": ex_any,
            "fraction_fresh_beyond_host_floor": round(frac_host, 6),
            "fraction_fresh_beyond_floor_both_cpus": round(frac_any, 6),
            "meets_target_beyond_host_floor": frac_host >= 0.999,
            "meets_target_beyond_floor_both_cpus": frac_any >= 0.999,
            "unexplained_distance_to_a_stall": dist,
            "host_cpu_stall_ms": round(sum(b - a for a, b in host_iv) / 1e6, 1),
            "either_cpu_stall_ms": round(sum(b - a for a, b in any_iv) / 1e6, 1),
            "monitors": results}


# -- 4. the CLI pair, as a user runs it ----------------------------------------------------
_BURN = "while True: pass"


def _machine_busy_s() -> float:
    """CPU seconds all CPUs spent busy so far (/proc/stat: everything but idle and iowait)."""
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()
    except OSError:
        return float("nan")
    v = [int(x) for x in parts[1:]]
    return (sum(v[:8]) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")


def _children_cpu_s() -> float:
    import resource
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def cli_pair_once(seconds: float, src=None, floor: bool = True, env_extra=None) -> dict:
    """One ``hapticbridge emulate pty`` + ``hapticbridge run serial:/dev/pts/N --seconds S``
    as a user runs them: two processes at default settings (no --rt, no pinning, no PM QoS),
    the run's status line on a terminal (a pty we drain). ``src``: run that source tree
    instead (PYTHONPATH, e.g. a ``git worktree`` of older code); ``env_extra``: more environment
    variables for both processes. Beside it, ``floor``: a C
    1 kHz SCHED_OTHER sleeper on each CPU (tools/vm_floor.c), the machine's own floor.

    Fraction fresh = ticks / the device periods run (each tick of a device-clocked loop is
    one fresh frame; a frame lost or superseded before the host read it is a tick less)."""
    import pty
    import select
    import subprocess
    env = dict(os.environ, **(env_extra or {}))
    if src:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(src), env.get("PYTHONPATH"))))
    py = [sys.executable, "-m", "hapticbridge"]
    monitors = []
    if floor:
        for c in _cpus()[-2:]:
            m = vm_floor.FloorMonitor(cpu=c, priority=0, label=f"cpu{c}")
            m.__enter__()
            monitors.append(m)
    busy0, ours0, wall0 = _machine_busy_s(), _children_cpu_s(), time.monotonic()
    emu = subprocess.Popen(py + ["emulate", "pty", "--seconds", str(seconds + 60)], env=env,
                           stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run = None
    master = -1
    try:
        r, _, _ = select.select([emu.stdout], [], [], 30.0)
        url = emu.stdout.readline().strip() if r else ""
        if not url.startswith("serial:"):
            raise RuntimeError(f"the emulator did not start ({url!r})")
        master, slave = pty.openpty()        # the status line refreshes in place, as on a terminal
        run = subprocess.Popen(py + ["run", url, "--seconds", str(seconds), "--json"], env=env,
                               stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave)
        os.close(slave)
        status = bytearray()
        out = bytearray()
        fds = {master: status, run.stdout.fileno(): out}
        deadline = time.monotonic() + seconds + 60
        while fds and time.monotonic() < deadline:
            ready, _, _ = select.select(list(fds), [], [], 1.0)
            for fd in ready:
                try:
                    chunk = os.read(fd, 65536)
                except OSError:
                    chunk = b""
                if chunk:
                    fds[fd] += chunk
                else:
                    del fds[fd]
        code = run.wait(10)
    finally:
        for p in (run, emu):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        if master != -1:
            os.close(master)
        for f in (emu.stdout, emu.stderr, run.stdout if run else None):
            if f:
                f.close()
        for m in monitors:
            m.__exit__(None, None, None)
    wall = time.monotonic() - wall0
    busy, ours = _machine_busy_s() - busy0, _children_cpu_s() - ours0
    ncpu = len(_cpus()) or 1
    try:
        d = json.loads(out.decode())
    except ValueError:
        return {"ok": False, "error": f"run exited {code}: {status.decode(errors='replace')[-500:]!r}"}
    st, sv = d["state"], d["stats"]
    expected = max(1, round(st["t"] * 1e6 / sv["period_nominal_us"]) + 1)   # ticks at t = 0 … t
    res = {"ok": code == 0, "exit_code": code, "device_time_s": st["t"], "ticks": sv["ticks"],
           "ticks_expected": expected, "fraction_fresh": round(min(1.0, sv["ticks"] / expected), 6),
           "rate_hz": sv["rate_hz"], "missed": sv["missed"], "period_p99_us": sv["period_p99_us"],
           "fault": st.get("fault"),
           "other_load_cpu_pct": round(100.0 * max(0.0, busy - ours) / (wall * ncpu), 1),
           "ours_cpu_pct": round(100.0 * ours / (wall * ncpu), 1)}
    fl = [m.result for m in monitors]
    if fl and all(r.get("available") for r in fl):
        res["floor_fraction_on_time"] = {r["label"]: round(1.0 - r["missed_machine"] / max(1, r["deadlines"]), 6)
                                         for r in fl}
        res["floor_late_gt_1ms"] = {r["label"]: r["late_gt_1ms"] for r in fl}
    elif fl:
        res["floor_error"] = next(r.get("error") for r in fl if not r.get("available"))
    return res


def bench_cli_pair(seconds: float, runs: int, baseline_src=None, floor: bool = True, burners: int = 0) -> dict:
    """``runs`` CLI pairs of this code (and, with ``baseline_src``, of that tree, interleaved:
    ABBA…), medians; ``burners`` CPU-burning processes beside them for the loaded figure."""
    import subprocess
    variants = [("this", None)] + ([("baseline", str(baseline_src))] if baseline_src else [])
    if floor:
        vm_floor.build()
    burn = [subprocess.Popen([sys.executable, "-c", _BURN]) for _ in range(burners)]
    results: dict = {name: [] for name, _ in variants}
    try:
        for i in range(runs):
            order = variants if i % 2 == 0 else variants[::-1]
            for name, src in order:
                results[name].append(cli_pair_once(seconds, src, floor))
    finally:
        for b in burn:
            b.kill()
            b.wait()
    out = {"seconds": seconds, "runs": runs, "burners": burners, "target": 0.995,
           "baseline_src": str(baseline_src) if baseline_src else None}
    for name, rs in results.items():
        good = [r for r in rs if "fraction_fresh" in r]
        fr = [r["fraction_fresh"] for r in good]
        floors = [min(r["floor_fraction_on_time"].values()) for r in good if "floor_fraction_on_time" in r]
        med = statistics.median(fr) if fr else None
        out[name] = {"fraction_fresh_median": med, "fraction_fresh_runs": fr,
                     "meets_target": med is not None and med >= 0.995,
                     "missed_median": statistics.median(r["missed"] for r in good) if good else None,
                     "floor_fraction_on_time_median": statistics.median(floors) if floors else None,
                     "other_load_cpu_pct_median": (statistics.median(r["other_load_cpu_pct"] for r in good)
                                                   if good else None),
                     "faults": [r["fault"] for r in good if r.get("fault")],
                     "failed": [r.get("error") for r in rs if "fraction_fresh" not in r],
                     "runs_detail": rs}
    return out


def summary_cli_pair(cp: dict) -> str:
    pct = lambda x: "-" if x is None else f"{100 * x:.2f} %"  # noqa: E731
    lines = [f"  CLI pair (hapticbridge emulate pty + hapticbridge run --seconds {cp['seconds']:g}, defaults, "
             f"status line on a pty), {cp['runs']} run(s) each"
             + (f", {cp['burners']} CPU burner(s) beside" if cp["burners"] else "") + ":"]
    for name in ("this", "baseline"):
        v = cp.get(name)
        if v is None:
            continue
        label = "this code" if name == "this" else f"baseline {cp['baseline_src']}"
        lines.append(f"    {label}: fresh median {pct(v['fraction_fresh_median'])} (target ≥ 99.5 %: "
                     f"{'met' if v['meets_target'] else 'MISSED'}); runs "
                     + ", ".join(pct(x) for x in v["fraction_fresh_runs"])
                     + f"; missed median {v['missed_median']}; C SCHED_OTHER floor on time (worse CPU) "
                     f"median {pct(v['floor_fraction_on_time_median'])}; other load on the machine median "
                     f"{v['other_load_cpu_pct_median']} % of its CPUs"
                     + (f"; a fault in {len(v['faults'])} run(s) (first: {v['faults'][0]})" if v["faults"] else "")
                     + (f"; FAILED {v['failed']}" if v["failed"] else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="firmware protocol benchmark (JSON + summary)")
    ap.add_argument("--seconds", type=float, default=60.0, help="service run length, device time (s)")
    ap.add_argument("--quick", action="store_true", help="short runs everywhere (~10 s in all)")
    ap.add_argument("--json", help="also write the JSON here")
    ap.add_argument("--no-rt", action="store_true",
                    help="do not ask for SCHED_FIFO (the service run uses it when permitted)")
    ap.add_argument("--no-host-rt", action="store_true", help="service run: the host loop SCHED_OTHER")
    ap.add_argument("--no-emu-rt", action="store_true", help="service run: the emulator SCHED_OTHER")
    ap.add_argument("--no-pm-qos", dest="pm_qos", action="store_false",
                    help="service run: no PM QoS request (/dev/cpu_dma_latency = 0 is held by default, "
                         "as a real-time ServoLoop does)")
    ap.add_argument("--no-pin", dest="pin", action="store_false",
                    help="service run: leave the host loop and the emulator unpinned (default: host on "
                         "the last CPU, emulator on the one before)")
    ap.add_argument("--emu-spin-us", type=int, default=None,
                    help="service run: the emulator's spin before each deadline (default: its own, 100)")
    ap.add_argument("--no-floor", dest="floor", action="store_false",
                    help="service run: no C floor monitors (tools/vm_floor.c)")
    ap.add_argument("--service-only", action="store_true", help="only the fresh-frame service run")
    ap.add_argument("--pair-only", action="store_true",
                    help="only part 4: the CLI pair (hapticbridge emulate pty + hapticbridge run) at defaults")
    ap.add_argument("--pair-runs", type=int, default=5, help="CLI pair: runs of each variant (medians)")
    ap.add_argument("--pair-seconds", type=float, default=10.0, help="CLI pair: run --seconds of each run")
    ap.add_argument("--baseline-src", default=None,
                    help="CLI pair: also run this source tree (PYTHONPATH; e.g. a git worktree of older "
                         "code: DIR/src), interleaved with this code")
    ap.add_argument("--burners", type=int, default=0,
                    help="CLI pair: this many CPU-burning processes beside it (the figure under load)")
    args = ap.parse_args(argv)
    seconds = min(args.seconds, 3.0) if args.quick else args.seconds
    n_codec = 20_000 if args.quick else 200_000
    n_rtt = 300 if args.quick else 2000
    rt = not args.no_rt
    pair_runs, pair_seconds = (1, min(args.pair_seconds, 1.0)) if args.quick else (args.pair_runs, args.pair_seconds)
    result = {}
    if not args.service_only and not args.pair_only:
        result.update(codec=bench_codec(n_codec), rtt_pty=bench_rtt_pty(n_rtt), rtt_can=bench_rtt_can(n_rtt))
    if not args.pair_only:
        result["service_pty"] = bench_service(seconds, rt=rt, host_rt=rt and not args.no_host_rt,
                                              emu_rt=rt and not args.no_emu_rt, pm_qos=args.pm_qos,
                                              pin=args.pin, emu_spin_us=args.emu_spin_us, floor=args.floor)
    if not args.service_only:
        result["cli_pair"] = bench_cli_pair(pair_seconds, max(1, pair_runs), args.baseline_src,
                                            floor=args.floor, burners=max(0, args.burners))
    result.update(python=sys.version.split()[0], quick=args.quick)
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    print("\nsummary", file=sys.stderr)
    if "codec" in result:
        summary_codec_rtt(result)
    if "service_pty" in result:
        print(summary_service(result["service_pty"]), file=sys.stderr)
    if "cli_pair" in result:
        print(summary_cli_pair(result["cli_pair"]), file=sys.stderr)
    return 0


def summary_codec_rtt(result: dict) -> None:
    c, rp, rc = result["codec"], result["rtt_pty"], result["rtt_can"]
    print(f"  codec: STATE encode+decode {c['state_encode_decode_us_p50']} µs, COMMAND "
          f"{c['command_encode_decode_us_p50']} µs (target ≤ 3 µs); pure-Python COBS baseline "
          f"{c['baseline_pure_python_cobs_us_p50']} µs ({c['speedup_vs_baseline']}× slower)", file=sys.stderr)
    b, o, rb = rp["baseline_byte_at_a_time"], rp["transport"], rp["raw_bulk_read"]
    print(f"  pty round trip through the serial transport: p50 {o['p50_us']} µs, p99 {o['p99_us']} µs, "
          f"max {o['max_us']} µs; bare port, bulk reads p50 {rb['p50_us']} µs vs one byte at a time "
          f"p50 {b['p50_us']} µs ({rp['p50_ratio_baseline_over_raw_bulk']}×)", file=sys.stderr)
    v = rc["virtual_bus_in_process"]
    print(f"  CAN virtual bus round trip: p50 {v['p50_us']} µs, p99 {v['p99_us']} µs, max {v['max_us']} µs",
          file=sys.stderr)


def summary_service(sv: dict) -> str:
    pin = (f"host on CPU {sv['host_cpu']}, emulator on CPU {sv['emulator_cpu']}" if sv["host_cpu"] is not None
           else "unpinned")
    lines = [f"  pty service: {sv['ticks_served_fresh']}/{sv['ticks_expected']} ticks fresh over "
             f"{sv['seconds_device_time']} s = {100 * sv['fraction_fresh']:.3f} % (target ≥ 99.9 %); "
             f"lost {sv['lost']}, late {sv['skipped_late']}; interarrival p50 {sv['interarrival_p50_us']} "
             f"p99 {sv['interarrival_p99_us']} max {sv['interarrival_max_us']} µs; frame age above the "
             f"fastest p50 {sv['age_p50_us']} p99 {sv['age_p99_us']} µs",
             f"    SCHED_FIFO host {sv['host_sched_fifo']}, emulator {sv['emulator_sched_fifo']}; "
             f"PM QoS {sv['pm_qos']}{' (' + sv['pm_qos_error'] + ')' if sv.get('pm_qos_error') else ''}; "
             f"{pin}; emulator spin {sv['emulator_spin_us'] if sv['emulator_spin_us'] is not None else 'default'}"
             + (f"; {'; '.join(sv['notes'])}" if sv.get("notes") else "")]
    f = sv.get("floor")
    if f is None:
        lines.append("    floor: not run (--no-floor)")
    elif not f.get("available"):
        lines.append(f"    floor: unavailable ({f.get('error')})")
    else:
        for label, r in f["monitors"].items():
            lines.append(f"    {label} CPU: C {vm_floor.describe(r)}")
        d = f["unexplained_distance_to_a_stall"]
        where = ("the host loop's CPU monitor" if sv["host_cpu"] is not None
                 else "both CPUs' monitors at once (unpinned: the host loop's CPU unknown)")
        lines.append(f"    of {f['unserved']} unserved ticks, {f['explained_by_host_cpu_stalls']} fell inside a ≥ 1 ms "
                     f"stall of {where}, {f['explained_by_either_cpu_stalls']} inside one of "
                     f"either CPU's (stalls our own threads held the CPU through not counted); unexplained "
                     f"ones within 1 ms of a stall {d['le_1ms']}, within 5 ms {d['le_5ms']}, farther {d['farther']}")
        ok = lambda b: "met" if b else "MISSED"  # noqa: E731
        lines.append(f"    fraction fresh ≥ 99.9 % beyond the floor (served + explained)/expected: host CPU "
                     f"{100 * f['fraction_fresh_beyond_host_floor']:.3f} % {ok(f['meets_target_beyond_host_floor'])}; "
                     f"both CPUs {100 * f['fraction_fresh_beyond_floor_both_cpus']:.3f} % "
                     f"{ok(f['meets_target_beyond_floor_both_cpus'])}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
