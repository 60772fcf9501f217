#!/usr/bin/env python3
"""Benchmark the device on the network: Zenoh latency, command round trip, servo cost, fan-out.

Parts (``--parts``, all by default), each against the target of the issue printed beside it:

``latency``: ``hapticbridge serve mock://`` in a child process on loopback, this process
subscribing to ``/omni/measured_cp`` with the plain zenoh API (rmw_zenoh's key): the one-way
latency of each sample from its attachment's ``source_timestamp`` (the serving host's wall
clock at the tick; both processes read the same clock) to its arrival here, p50/p99/max over
``--seconds`` (default 60) at the servo rate (1 kHz), and the losses from gaps in the
attachment's ``sequence_number`` (the tick). Target: p99 ≤ 1 ms, 0 lost.

``roundtrip``: a ``geometry_msgs/WrenchStamped`` published on ``/omni/servo_cf`` (a new force
each time, every ~10 ms, so the watchdog never fires) → applied at a serving tick → the first
``/omni/measured_cf`` sample whose force is the one sent: p50/p99/max of publish → received,
split into publish → the tick that applied it (the sample's source_timestamp) and that tick →
received. Target: p99 ≤ 2 ms.

``cost``: the servo thread's cost of serving: a ``mock://`` device in this process, windows of
``--cost-window`` s alternating serving on (``dev.serve`` with a subscriber process taking every
topic) and off (no server), ``--cost-rounds`` of each, interleaved (ABBA); the medians over
windows of the tick's compute p50/p99, the pipeline's p50/p99 and the period p99 from
``dev.stats()``. Target: ≤ 5 µs added at the compute p50.

``fanout``: the serving process with 0, 1, 4 and 16 subscriber processes (``--fanout``) on
measured_cp and measured_js: each subscriber's losses (tick gaps) and samples, and the CPU
seconds per second of the serving process (and its servo process with ``--process``) over the
window (utime + stime from /proc), against ``hapticbridge run`` of the same device.

``--process``: the served device in process mode (``serve --process``: the server's I/O thread
in the servo process); the cost part then opens a process-mode device a window.

JSON on stdout, a human summary on stderr. Not a test: run it on a quiet machine, e.g.

    python tools/bench_zenoh.py                   # the issue's durations (about 3 minutes)
    python tools/bench_zenoh.py --seconds 3       # every part shortened, while developing
"""
from __future__ import annotations

import argparse
import json
import os
import select
import signal
import statistics
import subprocess
import sys
import threading
import time
from typing import Any, Optional

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src")
if os.path.isdir(SRC) and SRC not in sys.path:
    sys.path.insert(0, SRC)

NS = "/omni"
TARGETS = {"latency_p99_ms": 1.0, "lost": 0, "roundtrip_p99_ms": 2.0, "cost_added_p50_us": 5.0}
PARTS = ("latency", "roundtrip", "cost", "fanout")


# -- helpers ---------------------------------------------------------------------------------
def pct(xs: list, q: float) -> Optional[float]:
    """The q-quantile (0..1) of ``xs`` (nearest rank), None when empty."""
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, int(round(q * (len(s) - 1)))))]


def summary_ms(xs_ns: list) -> dict:
    ms = [x / 1e6 for x in xs_ns]
    return {"n": len(ms), "p50_ms": pct(ms, 0.5), "p99_ms": pct(ms, 0.99), "max_ms": max(ms) if ms else None}


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = SRC + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def key(topic: str, domain: int = 0) -> str:
    from hapticbridge.net import ros2
    return ros2.topic_key(domain, ros2.topic_name(NS, topic), ros2.TOPICS[topic][0])


def _stat(pid: int) -> Optional[list]:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def cpu_seconds(pid: int) -> Optional[float]:
    """utime + stime (s) of a live process and all its live descendants (the serve process's
    publisher process, a process-mode servo process and its publisher; Linux /proc), None
    elsewhere."""
    fields = _stat(pid)
    if fields is None:
        return None
    parents: dict = {}
    stats: dict = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            f = _stat(int(name))
            if f is not None:
                parents.setdefault(int(f[1]), []).append(int(name))
                stats[int(name)] = f
    ticks, todo = 0, [pid]
    while todo:
        p = todo.pop()
        f = stats.get(p, fields if p == pid else None)
        if f is not None:
            ticks += int(f[11]) + int(f[12])
        todo.extend(parents.get(p, ()))
    return ticks / os.sysconf("SC_CLK_TCK")


class Served:
    """``hapticbridge serve URL --listen tcp/127.0.0.1:PORT --json --quiet`` in a child process,
    stopped with SIGINT (Ctrl-C); ``summary`` is its JSON summary once stopped."""

    def __init__(self, url: str, extra: tuple = (), command: str = "serve") -> None:
        from hapticbridge.net.session import free_port
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        where = ("--listen", self.endpoint) if command == "serve" else ()
        self.proc = subprocess.Popen([sys.executable, "-m", "hapticbridge", command, url, *where,
                                      "--json", "--quiet", *extra], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=_env(), stdin=subprocess.DEVNULL)
        self.summary: Optional[dict] = None
        self.stderr = ""

    def stop(self) -> Optional[dict]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            out, self.stderr = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, self.stderr = self.proc.communicate()
        try:
            self.summary = json.loads(out) if out.strip() else None
        except ValueError:
            self.summary = None
        return self.summary

    def __enter__(self) -> "Served":
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def session(connect: tuple = (), listen: tuple = ()):
    from hapticbridge.net.session import NetOptions, open_session
    return open_session(NetOptions(connect=connect, listen=listen))


class Tally:
    """Samples of one key: arrival − source_timestamp (ns) and tick gaps (a zenoh callback)."""

    def __init__(self, keep_latency: bool = True, count_only: bool = False) -> None:
        from hapticbridge.net.ros2 import decode_attachment
        self.decode = decode_attachment
        self.keep = keep_latency
        self.lat: list = []
        self.n = 0
        self.first: Optional[int] = None
        self.last: Optional[int] = None
        self.lost = 0
        self.out_of_order = 0
        self.got_first = threading.Event()
        self.payload: Optional[bytes] = None
        self.count_only = count_only       # a wildcard key: several topics, no one tick sequence

    def __call__(self, sample) -> None:
        if self.count_only:
            self.n += 1
            return
        now = time.time_ns()
        seq, ts, _gid = self.decode(sample.attachment.to_bytes())
        if self.last is None:
            self.first = seq
            self.payload = sample.payload.to_bytes()
            self.got_first.set()
        elif seq > self.last + 1:
            self.lost += seq - self.last - 1
        elif seq <= self.last:
            self.out_of_order += 1
            return
        self.last = seq
        self.n += 1
        if self.keep:
            self.lat.append(now - ts)

    def result(self) -> dict:
        if self.count_only:
            return {"samples": self.n}
        return {"samples": self.n, "lost": self.lost, "out_of_order": self.out_of_order,
                "first_tick": self.first, "last_tick": self.last}


# -- 1: one-way latency ----------------------------------------------------------------------
def part_latency(a) -> dict:
    from hapticbridge.net import cdr
    with Served(a.url, a.serve_args) as srv:
        s = session(connect=(srv.endpoint,))
        tally = Tally()
        try:
            sub = s.declare_subscriber(key("measured_cp"), tally)
            if not tally.got_first.wait(30):
                srv.stop()
                raise SystemExit(f"latency: no measured_cp sample within 30 s; serve said: {srv.stderr[-800:]}")
            decoded = cdr.decode_pose_stamped(tally.payload)
            warm = time.monotonic() + a.warmup
            while time.monotonic() < warm:
                time.sleep(0.05)
            del tally.lat[:]          # the link's first moments are not the steady state
            time.sleep(a.seconds)
            res = tally.result()
            lat = list(tally.lat)
            sub.undeclare()
        finally:
            s.close()
        summary = srv.stop() or {}
    out = {"seconds": a.seconds, "warmup_s": a.warmup, **res, **summary_ms(lat),
           "first_sample_frame": decoded[1], "server_published": summary.get("published"),
           "server_dropped": summary.get("dropped"), "server_rate_hz": summary.get("rate_hz")}
    out["target_met"] = (out["p99_ms"] is not None and out["p99_ms"] <= TARGETS["latency_p99_ms"]
                         and res["lost"] == 0)
    return out


# -- 2: servo_cf round trip ------------------------------------------------------------------
def part_roundtrip(a) -> dict:
    from hapticbridge.net import cdr, ros2
    pending: dict = {}               # fz (rounded) -> publish time (ns)
    got: list = []                   # (publish ns, tick source ns, arrival ns)
    lock = threading.Lock()
    matched = threading.Event()

    def on_cf(sample) -> None:
        now = time.time_ns()
        _seq, ts, _ = ros2.decode_attachment(sample.attachment.to_bytes())
        _stamp, _frame, force, _torque = cdr.decode_wrench_stamped(sample.payload.to_bytes())
        k = round(float(force[2]), 4)
        with lock:
            t_pub = pending.pop(k, None)
        if t_pub is not None:
            got.append((t_pub, ts, now))
            matched.set()

    with Served(a.url, a.serve_args) as srv:
        s = session(connect=(srv.endpoint,))
        try:
            sub = s.declare_subscriber(key("measured_cf"), on_cf)
            pub = s.declare_publisher(key("servo_cf"))
            gid = os.urandom(16)
            # the link first: send until a force comes back
            n, unmatched, t_end = 0, 0, None
            deadline = time.monotonic() + 30
            values = [round(0.2 + 0.0125 * i, 4) for i in range(80)]
            while True:
                v = values[n % len(values)]
                matched.clear()
                t = time.time_ns()
                with lock:
                    pending.clear()
                    pending[v] = t
                pub.put(cdr.encode_wrench_stamped(t, (0.0, 0.0, v), (0.0, 0.0, 0.0)),
                        attachment=ros2.encode_attachment(n, t, gid))
                n += 1
                ok = matched.wait(0.1)
                if t_end is None:
                    if ok:            # linked: the measured window starts now
                        got.clear()
                        t_end = time.monotonic() + a.rt_seconds
                    elif time.monotonic() > deadline:
                        srv.stop()
                        raise SystemExit("roundtrip: no measured_cf showed a servo_cf within 30 s; serve said: "
                                         + srv.stderr[-800:])
                    continue
                if not ok:
                    unmatched += 1
                if time.monotonic() > t_end:
                    break
                time.sleep(0.005 + 0.005 * ((n * 7919) % 10) / 10)   # de-phased from the servo tick
            pub.undeclare()
            sub.undeclare()
        finally:
            s.close()
        summary = srv.stop() or {}
    total = [c - p for p, _t, c in got]
    to_tick = [t - p for p, t, _c in got]
    from_tick = [c - t for _p, t, c in got]
    out = {"seconds": a.rt_seconds, "commands": len(got) + unmatched, "matched": len(got), "unmatched": unmatched,
           "roundtrip": summary_ms(total), "publish_to_tick": summary_ms(to_tick),
           "tick_to_received": summary_ms(from_tick),
           "server_commands": summary.get("commands"), "server_command_errors": summary.get("command_errors"),
           "server_last_command_error": summary.get("last_command_error"),
           "server_handoff": {k: (summary.get("serve") or {}).get(k) for k in ("handoff_waits", "handoff_timeouts")}}
    p99 = out["roundtrip"]["p99_ms"]
    out["target_met"] = p99 is not None and p99 <= TARGETS["roundtrip_p99_ms"] and unmatched == 0
    return out


# -- 3: the servo thread's cost of serving ---------------------------------------------------
def _subscriber_proc(endpoint: str, mode: str, keys: list, channel: bool = False) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), "_subscribe", "--endpoint", endpoint,
                             "--mode", mode, *sum((["--key", k] for k in keys), []),
                             *(["--channel"] if channel else [])],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env())


def _ready(proc: subprocess.Popen, timeout: float = 30.0) -> bool:
    """Wait for the subscriber's "ready" line."""
    r, _, _ = select.select([proc.stdout], [], [], timeout)
    return bool(r) and proc.stdout.readline().strip() == "ready"


def _finish(proc: subprocess.Popen) -> dict:
    try:
        out, err = proc.communicate(input="", timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    try:
        return json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": err.strip()[-500:]}


def part_cost(a) -> dict:
    import hapticbridge as hb
    from hapticbridge.net.session import free_port
    listen = f"tcp/127.0.0.1:{free_port()}"
    sub = _subscriber_proc(listen, "listen", [f"0{NS}/**", f"hapticbridge/0/{NS[1:]}/**"],
                           channel=a.cost_subscriber == "channel")
    keys = ("compute_p50_us", "compute_p99_us", "pipeline_p50_us", "pipeline_p99_us", "period_p99_us", "missed")
    wins: list = []
    try:
        if not _ready(sub):
            raise SystemExit(f"cost: the subscriber process did not start: {sub.stderr.read()[-800:]}")
        shared = None if a.process else hb.open(a.url, rt=a.rt)   # process mode: a device a window
        fault = None
        try:
            if shared is not None:
                shared.run(0.3)
            for i in range(2 * a.cost_rounds):
                on = (i % 4) in (1, 2)               # ABBA: off, on, on, off, ...
                dev = shared if shared is not None else hb.open(a.url, process=True, rt=a.rt)
                server = dev.serve(connect=(listen,)) if on else None
                try:
                    dev.run(0.3)                     # settle (the link, the first samples)
                    if shared is not None:
                        dev.loop.reset_stats()
                    before = server.status()["published"] if server else 0
                    dev.run(a.cost_window)
                    st = dev.stats()
                    w = {"serving": on, **{k: st.get(k) for k in keys}}
                    if server:
                        s = server.status()
                        w.update(published=s["published"] - before, dropped=s.get("dropped"))
                    wins.append(w)
                    fault = fault or dev.fault
                finally:
                    if server is not None:
                        server.close()
                    if shared is None:
                        dev.close()
        finally:
            if shared is not None:
                shared.close()
    finally:
        got = _finish(sub)
    out: dict = {"rounds": a.cost_rounds, "window_s": a.cost_window, "process": a.process, "fault": fault, "windows": wins,
                 "subscriber": got, "subscriber_kind": a.cost_subscriber}
    for name, on in (("on", True), ("off", False)):
        for k in keys:
            xs = [w[k] for w in wins if w["serving"] is on and w[k] is not None]
            out[f"{k}_{name}"] = statistics.median(xs) if xs else None
    for k in keys[:-1]:
        on_, off_ = out[f"{k}_on"], out[f"{k}_off"]
        out[f"{k}_added"] = None if on_ is None or off_ is None else on_ - off_
    added = out["compute_p50_us_added"]
    out["target_met"] = added is not None and added <= TARGETS["cost_added_p50_us"]
    return out


# -- 4: fan-out --------------------------------------------------------------------------------
def _cpu_window(proc: subprocess.Popen, settle: float, seconds: float) -> tuple:
    """(CPU s per s of ``proc`` over ``seconds`` after ``settle`` s, the window's length)."""
    time.sleep(settle)
    c0, t0 = cpu_seconds(proc.pid), time.monotonic()
    time.sleep(seconds)
    c1, t1 = cpu_seconds(proc.pid), time.monotonic()
    return (None if c0 is None or c1 is None else round((c1 - c0) / (t1 - t0), 4)), round(t1 - t0, 3)


def part_fanout(a) -> dict:
    # the control: the same device run without serving (`hapticbridge run`), the same window
    with Served(a.url, a.serve_args, command="run") as bare:
        base_cpu, _ = _cpu_window(bare.proc, a.warmup + 1.0, a.fanout_seconds)
        bare.stop()
    cases = []
    for n in a.fanout:
        with Served(a.url, a.serve_args) as srv:
            subs = [_subscriber_proc(srv.endpoint, "connect", [key("measured_cp"), key("measured_js")])
                    for _ in range(n)]
            try:
                ready = [_ready(p, 60) for p in subs]
                # every subscriber linked and in its steady state, then the window
                cpu, window = _cpu_window(srv.proc, a.warmup + 0.5, a.fanout_seconds)
            finally:
                summary = srv.stop() or {}
                results = [_finish(p) for p in subs]
            per = [r.get(key("measured_cp"), {}) for r in results]
            cases.append({
                "subscribers": n, "ready": sum(ready), "window_s": window, "serve_cpu_s_per_s": cpu,
                "serve_cpu_added_s_per_s": None if cpu is None or base_cpu is None else round(cpu - base_cpu, 4),
                "publisher_cpu_s_per_device_s": _per(summary.get("serve", {}).get("io_cpu_s"),
                                                     summary.get("device_time_s")),
                "lost_each": [p.get("lost") for p in per], "samples_each": [p.get("samples") for p in per],
                "lost_total": sum(p.get("lost") or 0 for p in per),
                "js_lost_total": sum((r.get(key("measured_js"), {}) or {}).get("lost") or 0 for r in results),
                "server_published": summary.get("published"), "server_dropped": summary.get("dropped"),
                "errors": [r["error"] for r in results if "error" in r]})
    return {"window_s": a.fanout_seconds, "run_cpu_s_per_s": base_cpu, "cases": cases,
            "target_met": all(c["lost_total"] == 0 and c["ready"] == c["subscribers"] for c in cases)}


def _per(x: Any, t: Any) -> Optional[float]:
    return round(x / t, 4) if isinstance(x, (int, float)) and isinstance(t, (int, float)) and t > 0 else None


# -- the subscriber process --------------------------------------------------------------------
def subscribe_main(argv: list) -> int:
    ap = argparse.ArgumentParser(prog="bench_zenoh.py _subscribe")
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--mode", choices=("connect", "listen"), default="connect")
    ap.add_argument("--key", action="append", default=[])
    ap.add_argument("--channel", action="store_true",
                    help="take the samples into zenoh's own ring channel, no Python per sample (the cost "
                         "part: a consumer that costs this machine little, as one on another machine)")
    a = ap.parse_args(argv)
    s = session(connect=(a.endpoint,)) if a.mode == "connect" else session(listen=(a.endpoint,))
    if a.channel:
        import zenoh
        subs = [s.declare_subscriber(k, zenoh.handlers.RingChannel(1)) for k in a.key]
        print("ready", flush=True)
        try:
            sys.stdin.read()
        finally:
            for sub in subs:
                sub.undeclare()
            s.close()
        print(json.dumps({k: {"channel": True} for k in a.key}), flush=True)
        return 0
    tallies = {k: Tally(keep_latency=False, count_only="*" in k) for k in a.key}
    subs = [s.declare_subscriber(k, t) for k, t in tallies.items()]
    print("ready", flush=True)
    try:
        sys.stdin.read()                # until the benchmark closes our stdin
    finally:
        for sub in subs:
            sub.undeclare()
        s.close()
    print(json.dumps({k: t.result() for k, t in tallies.items()}), flush=True)
    return 0


# -- main ------------------------------------------------------------------------------------
def _fmt(x: Any, f: str = ".3f") -> str:
    return "-" if x is None else format(x, f)


def human(res: dict, out=sys.stderr) -> None:
    w = out.write
    w(f"\nhapticbridge on Zenoh, loopback, {res['url']} ({os.cpu_count()} CPUs, load {res['loadavg_before']})\n")
    if "latency" in res:
        r = res["latency"]
        w(f"  one-way latency measured_cp, {r['seconds']:g} s: p50 {_fmt(r['p50_ms'])} ms, p99 {_fmt(r['p99_ms'])} "
          f"ms, max {_fmt(r['max_ms'])} ms; {r['samples']} samples, {r['lost']} lost   "
          f"[target p99 ≤ {TARGETS['latency_p99_ms']} ms, 0 lost: {'met' if r['target_met'] else 'NOT met'}]\n")
    if "roundtrip" in res:
        r = res["roundtrip"]
        w(f"  servo_cf → measured_cf round trip, {r['matched']} commands: p50 {_fmt(r['roundtrip']['p50_ms'])} ms, "
          f"p99 {_fmt(r['roundtrip']['p99_ms'])} ms, max {_fmt(r['roundtrip']['max_ms'])} ms "
          f"(to the tick p50 {_fmt(r['publish_to_tick']['p50_ms'])} ms, back p50 "
          f"{_fmt(r['tick_to_received']['p50_ms'])} ms); {r['unmatched']} unmatched   "
          f"[target p99 ≤ {TARGETS['roundtrip_p99_ms']} ms: {'met' if r['target_met'] else 'NOT met'}]\n")
    if "cost" in res:
        r = res["cost"]
        w(f"  servo cost of serving ({r['rounds']} on + {r['rounds']} off windows of {r['window_s']:g} s, medians):"
          f"\n    compute p50 {_fmt(r['compute_p50_us_off'], '.1f')} → {_fmt(r['compute_p50_us_on'], '.1f')} µs "
          f"(+{_fmt(r['compute_p50_us_added'], '.1f')})  [target ≤ +{TARGETS['cost_added_p50_us']} µs: "
          f"{'met' if r['target_met'] else 'NOT met'}]; compute p99 {_fmt(r['compute_p99_us_off'], '.1f')} → "
          f"{_fmt(r['compute_p99_us_on'], '.1f')} µs\n    pipeline p50 {_fmt(r['pipeline_p50_us_off'], '.1f')} → "
          f"{_fmt(r['pipeline_p50_us_on'], '.1f')} µs, p99 {_fmt(r['pipeline_p99_us_off'], '.1f')} → "
          f"{_fmt(r['pipeline_p99_us_on'], '.1f')} µs; period p99 {_fmt(r['period_p99_us_off'], '.1f')} → "
          f"{_fmt(r['period_p99_us_on'], '.1f')} µs; missed {_fmt(r['missed_off'], '.0f')} → "
          f"{_fmt(r['missed_on'], '.0f')}\n")
    if "fanout" in res:
        r = res["fanout"]
        w(f"  fan-out: `hapticbridge run` of the same device (no serving) {_fmt(r['run_cpu_s_per_s'])} CPU s/s\n")
        for c in r["cases"]:
            w(f"  fan-out {c['subscribers']:2d} subscriber process(es), {c['window_s']:g} s: serving process "
              f"{_fmt(c['serve_cpu_s_per_s'])} CPU s/s (+{_fmt(c['serve_cpu_added_s_per_s'])} over run; publisher "
              f"{_fmt(c['publisher_cpu_s_per_device_s'])}); lost {c['lost_total']} (each {c['lost_each']})"
              f"{'; ' + str(c['errors']) if c['errors'] else ''}   [target 0 lost: "
              f"{'met' if c['lost_total'] == 0 else 'NOT met'}]\n")


def main(argv: Optional[list] = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_subscribe"]:
        return subscribe_main(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="latency window (s, default 60); "
                    "the other parts' default durations are capped by it")
    ap.add_argument("--rt-seconds", type=float, default=None, help="round-trip window (s, default min(20, --seconds))")
    ap.add_argument("--cost-rounds", type=int, default=None, help="on/off window pairs (default 6, 2 if --seconds < 10)")
    ap.add_argument("--cost-window", type=float, default=None, help="seconds a cost window (default min(3, --seconds))")
    ap.add_argument("--fanout", default="0,1,4,16", help="subscriber process counts (default 0,1,4,16)")
    ap.add_argument("--fanout-seconds", type=float, default=None, help="fan-out window (s, default min(10, --seconds))")
    ap.add_argument("--warmup", type=float, default=1.0, help="seconds after the first sample before measuring")
    ap.add_argument("--url", default="mock://", help="the served device (default mock://, real time, 1 kHz)")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"which parts (default {','.join(PARTS)})")
    ap.add_argument("--cost-subscriber", choices=("channel", "callback"), default="channel",
                    help="the cost part's subscriber process: zenoh's ring channel (default: no Python per "
                         "sample, as a consumer on another machine would cost this one) or a Python callback "
                         "per sample (its load on this 2-CPU machine then counts as serving's)")
    ap.add_argument("--process", action="store_true",
                    help="serve in process mode (serve --process; the cost part opens the device with process=True)")
    ap.add_argument("--rt", action="store_true", help="SCHED_FIFO for the served servo thread when permitted (serve --rt)")
    a = ap.parse_args(argv)
    a.rt_seconds = a.rt_seconds or min(20.0, a.seconds)
    a.cost_rounds = a.cost_rounds or (6 if a.seconds >= 10 else 2)
    a.cost_window = a.cost_window or min(3.0, a.seconds)
    a.fanout_seconds = a.fanout_seconds or min(10.0, a.seconds)
    a.fanout = [int(x) for x in a.fanout.split(",") if x.strip()]
    a.serve_args = tuple(f for f, on in (("--process", a.process), ("--rt", a.rt)) if on)
    parts = [p.strip() for p in a.parts.split(",") if p.strip()]
    bad = [p for p in parts if p not in PARTS]
    if bad:
        ap.error(f"unknown part(s) {bad}; choose from {', '.join(PARTS)}")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    res: dict = {"url": a.url, "cpus": os.cpu_count(), "loadavg_before": os.getloadavg(), "targets": TARGETS}
    run = {"latency": part_latency, "roundtrip": part_roundtrip, "cost": part_cost, "fanout": part_fanout}
    for p in parts:
        print(f"bench_zenoh: {p} ...", file=sys.stderr, flush=True)
        res[p] = run[p](a)
    res["loadavg_after"] = os.getloadavg()
    print(json.dumps(res, default=str))
    human(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
