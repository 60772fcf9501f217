#!/usr/bin/env python3
"""Benchmark the teleop sides as a user runs them: faults under load, and a UDP flood.

``sessions``: the README's follower and leader commands (``hapticbridge
teleop follower mock:// ... --clutch-button 0`` and ``teleop leader
"mock://?hand=circle" --peer ...``), started together, ``--seconds`` each,
``--runs`` times back to back, with a CPU-burning process (``python3 -c 'while 1: pass'``)
beside them (``--burners``). Counts the runs in which either side latched a
fault or exited non-zero. With several ``--src NAME=DIR`` (a source tree put
first on PYTHONPATH, e.g. an old checkout's ``src``), the variants run
interleaved, one run of each in turn, so they share the machine's load.

``flood``: a follower (a real-time ``mock://`` device and ``Follower`` on
loopback UDP, in this process) driven by a leader process; a flooder process
sends unauthenticated datagrams (the right size and magic, a wrong HMAC: the
most expensive to reject) at the follower's port as fast as it can. Windows
of ``--window`` s rotate idle, flooded and burner (the flooder, or a CPU
burner alone as the control: what a busy CPU costs without a flood, stopped
and continued with SIGSTOP/SIGCONT); each window's servo statistics come from
``dev.stats()`` after a ``reset_stats``. Reports the median over windows of
the period and compute p99 (µs), flooded ÷ idle beside burner ÷ idle, the
faults, the follower's drop counters (the Link's, the full socket buffer's,
and the kernel's UDP NoPorts: datagrams no socket took, as a socket connected
to its peer refuses others') and the flood's rate. ``--no-leader``: the flood
at a listening follower that has no peer yet. Run it against another tree
with ``--src DIR``.

    python tools/bench_teleop_cli.py sessions [--runs 20] [--seconds 4] [--src new=src --src old=OLD/src]
    python tools/bench_teleop_cli.py flood [--windows 6] [--window 1.0] [--src DIR] [--no-leader]

JSON on stdout, a human summary on stderr.
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO_SRC = os.path.join(os.path.dirname(HERE), "src")


def _env(src: str, key: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["HAPTICBRIDGE_TELEOP_KEY"] = key
    return env


def _burners(n: int) -> list:
    return [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]


def _stop_all(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        p.wait()


def _parse_json(text: str):
    for line in reversed(text.strip().splitlines()):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return None


def _free_port() -> int:
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def one_session(src: str, key: str, seconds: float) -> dict:
    """The README's follower + leader for ``seconds`` each, started together (as in two
    terminals; a free port picked for the follower); their exit codes, faults, traffic."""
    env = _env(src, key)
    hb = [sys.executable, "-m", "hapticbridge", "teleop"]
    port = _free_port()
    fol = subprocess.Popen(hb + ["follower", "mock://", "--listen", f"127.0.0.1:{port}", "--clutch-button", "0",
                                 "--seconds", str(seconds), "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lead = subprocess.Popen(hb + ["leader", "mock://?hand=circle", "--peer", f"127.0.0.1:{port}",
                                  "--seconds", str(seconds), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        lout, lerr = lead.communicate(timeout=seconds + 120)
        fout, ferr = fol.communicate(timeout=seconds + 120)
    finally:
        _stop_all([fol, lead])
    fs, ls = _parse_json(fout) or {}, _parse_json(lout) or {}
    faults = [f"{side}: {st.get('fault')}" for side, st in (("follower", fs), ("leader", ls)) if st.get("fault")]
    if not fs or not ls:
        faults.append(f"no summary: {(ferr + lerr).strip().splitlines()[-1:] }")
    status_lines = [ln for ln in (ferr + lerr).splitlines() if ln.startswith(("link ", "FAULT"))]
    return {"follower_rc": fol.returncode, "leader_rc": lead.returncode, "faults": faults,
            "fault_in_status_line": any("FAULT" in ln for ln in status_lines),
            "follower_accepted": fs.get("accepted"), "leader_accepted": ls.get("accepted"),
            "follower_sent": fs.get("sent"), "leader_sent": ls.get("sent"),
            "user_overruns": {"follower": (fs.get("servo") or {}).get("user_overruns"),
                              "leader": (ls.get("servo") or {}).get("user_overruns")}}


def sessions(a) -> dict:
    variants = dict(s.split("=", 1) for s in a.src) if a.src else {"this": REPO_SRC}
    variants = {k: os.path.abspath(v) for k, v in variants.items()}
    key = secrets.token_hex(32)
    runs: dict = {k: [] for k in variants}
    burn = _burners(a.burners)
    try:
        time.sleep(0.5)
        for i in range(a.runs):
            order = list(variants) if i % 2 == 0 else list(reversed(variants))   # ABBA
            for name in order:
                r = one_session(variants[name], key, a.seconds)
                runs[name].append(r)
                if not a.json_only:
                    bad = r["faults"] or r["follower_rc"] or r["leader_rc"]
                    print(f"  {name:>6} run {i + 1:2d}: follower exit {r['follower_rc']}, leader exit "
                          f"{r['leader_rc']}{', ' + '; '.join(r['faults']) if bad and r['faults'] else ''}",
                          file=sys.stderr, flush=True)
    finally:
        _stop_all(burn)
    out = {"mode": "sessions", "runs": a.runs, "seconds": a.seconds, "burners": a.burners,
           "cpus": os.cpu_count(), "loadavg_after": os.getloadavg(), "variants": {}}
    for name, rs in runs.items():
        faulted = [r for r in rs if r["faults"]]
        nonzero = [r for r in rs if r["follower_rc"] != 0 or r["leader_rc"] != 0]
        acc = [r["follower_accepted"] for r in rs if r["follower_accepted"] is not None]
        lacc = [r["leader_accepted"] for r in rs if r["leader_accepted"] is not None]
        out["variants"][name] = {
            "src": variants[name], "runs_with_fault": len(faulted), "runs_nonzero_exit": len(nonzero),
            "faults": [f for r in rs for f in r["faults"]],
            "fault_shown_in_status_line": sum(1 for r in faulted if r.get("fault_in_status_line")),
            "follower_accepted_median": statistics.median(acc) if acc else None,
            "leader_accepted_median": statistics.median(lacc) if lacc else None, "runs_detail": rs}
    return out


# -- flood ------------------------------------------------------------------------------------
def _flooder(port: int, conn) -> None:
    """Send 184-byte datagrams with the magic and a wrong MAC at 127.0.0.1:port as fast as possible."""
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk = [b"HT\x01\x01" + os.urandom(180) for _ in range(64)]
    dest = ("127.0.0.1", port)
    n, t0 = 0, time.monotonic()
    signal.signal(signal.SIGTERM, lambda *a: (conn.send((n, time.monotonic() - t0)), os._exit(0)))
    sendto = s.sendto
    while True:
        for d in junk:
            try:
                sendto(d, dest)
            except OSError:
                pass
        n += 64


def _snmp() -> dict:
    """The kernel's UDP NoPorts (datagrams for which no socket took them, e.g. a connected
    socket's refusals) and ICMP OutDestUnreachs (its answers, rate-limited) counters (Linux)."""
    out: dict = {}
    try:
        with open("/proc/net/snmp") as f:
            lines = f.read().splitlines()
    except OSError:
        return out
    for names, values in zip(lines[::2], lines[1::2]):
        proto, names = names.split(":", 1)
        vals = dict(zip(names.split(), values.split(":", 1)[1].split()))
        if proto == "Udp":
            out["udp_noports"] = int(vals.get("NoPorts", 0))
            out["udp_rcvbuf_errors"] = int(vals.get("RcvbufErrors", 0))
        elif proto == "Icmp":
            out["icmp_out_dest_unreachs"] = int(vals.get("OutDestUnreachs", 0))
    return out


WINDOW_KINDS = ("idle", "flooded", "burner")


def flood(a) -> dict:
    import multiprocessing as mp
    if a.src:
        sys.path.insert(0, os.path.abspath(a.src))
    import hapticbridge as hb
    from hapticbridge.teleop import DROP_REASONS, Follower, open_link
    key = bytes.fromhex(secrets.token_hex(32))
    link = open_link("follower", listen="127.0.0.1:0", key=key)
    port = link.address[1]
    res: dict = {"mode": "flood", "src": os.path.dirname(hb.__file__), "windows": a.windows,
                 "window_s": a.window, "cpus": os.cpu_count(), "max_batch": a.max_batch,
                 "no_leader": a.no_leader, "loadavg_before": os.getloadavg()}
    leader = flooder = None
    sent = secs = None
    # the control: a CPU burner alone beside the follower (what a busy CPU costs, flood or not)
    burner = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
    os.kill(burner.pid, signal.SIGSTOP)
    with hb.open("mock://?hand=none") as dev:
        dev.run(0.05)
        side = Follower(dev, link, clutch=0)
        if a.max_batch and hasattr(side, "io"):
            side.io.max_batch = a.max_batch
        side.attach()
        leader = None if a.no_leader else subprocess.Popen([sys.executable, "-m", "hapticbridge", "teleop", "leader", "mock://?hand=circle",
                                   "--peer", f"127.0.0.1:{port}", "--quiet", "--json"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=_env(os.path.dirname(os.path.dirname(hb.__file__)), key.hex()))
        parent, child = mp.Pipe()
        flooder = mp.Process(target=_flooder, args=(port, child), daemon=True)
        flooder.start()
        os.kill(flooder.pid, signal.SIGSTOP)
        try:
            t_wait = time.monotonic() + 30
            while leader is not None and side.status()["accepted"] == 0 and time.monotonic() < t_wait:
                dev.run(0.05)
            dev.run(0.5)
            res["socket_connected_to"] = list(link.tied) if getattr(link, "tied", None) else None
            wins = []
            for i in range(len(WINDOW_KINDS) * a.windows):
                c, j = divmod(i, len(WINDOW_KINDS))
                kind = WINDOW_KINDS[(j + c) % len(WINDOW_KINDS)]     # each kind first in turn
                flooded = kind == "flooded"
                os.kill(flooder.pid, signal.SIGCONT if flooded else signal.SIGSTOP)
                os.kill(burner.pid, signal.SIGCONT if kind == "burner" else signal.SIGSTOP)
                time.sleep(0.05)
                before, k0 = side.status(), _snmp()
                dev.loop.reset_stats()
                dev.run(a.window)
                st, after, k1 = dev.stats(), side.status(), _snmp()
                wins.append({"kind": kind, "flooded": flooded, "period_p99_us": st["period_p99_us"],
                             "compute_p99_us": st["compute_p99_us"], "missed": st["missed"],
                             "user_overruns": st["user_overruns"], "fault": dev.fault,
                             "received": after["received"] - before["received"],
                             "accepted": after["accepted"] - before["accepted"],
                             "unauthenticated": after["unauthenticated"] - before["unauthenticated"],
                             "kernel_dropped": (None if after.get("kernel_dropped") is None else
                                                after["kernel_dropped"] - (before.get("kernel_dropped") or 0)),
                             "link_dropped": sum(after[r] - before[r] for r in DROP_REASONS),
                             **{k: k1[k] - k0[k] for k in k1 if k in k0},
                             "link_up_at_end": after["link_up"]})
                if dev.fault:
                    break
        finally:
            if flooder.is_alive():
                os.kill(flooder.pid, signal.SIGCONT)
                flooder.terminate()
                sent, secs = parent.recv() if parent.poll(5) else (None, None)
                flooder.join(5)
            _stop_all([burner])
            side.detach()
            final = side.status()
            final_fault = dev.fault
            if leader is not None:
                leader.send_signal(signal.SIGINT)
                try:
                    leader.communicate(timeout=30)
                except subprocess.TimeoutExpired:
                    leader.kill()
                    leader.communicate()
    link.close()
    idle = [w for w in wins if w["kind"] == "idle"]
    fl = [w for w in wins if w["kind"] == "flooded"]
    burn = [w for w in wins if w["kind"] == "burner"]

    def med(ws, k):
        xs = [w[k] for w in ws if w[k] is not None]
        return statistics.median(xs) if xs else None
    first = next((i for i, w in enumerate(wins) if w["fault"]), None)
    res.update(windows_detail=wins, fault=final_fault,
               fault_window=(None if first is None else
                             f"{first + 1} of {len(wins)} ({wins[first]['kind']})"),
               flood_sent=sent, flood_rate_per_s=(sent / secs if sent and secs else None),
               idle_period_p99_us=med(idle, "period_p99_us"), flood_period_p99_us=med(fl, "period_p99_us"),
               idle_compute_p99_us=med(idle, "compute_p99_us"), flood_compute_p99_us=med(fl, "compute_p99_us"),
               flood_received_per_window=med(fl, "received"), flood_accepted_per_window=med(fl, "accepted"),
               idle_accepted_per_window=med(idle, "accepted"),
               flood_kernel_dropped_per_window=med(fl, "kernel_dropped"),
               flood_link_dropped_per_window=med(fl, "link_dropped"),
               flood_udp_noports_per_window=med(fl, "udp_noports"),
               flood_icmp_unreach_per_window=med(fl, "icmp_out_dest_unreachs"),
               burner_period_p99_us=med(burn, "period_p99_us"), burner_compute_p99_us=med(burn, "compute_p99_us"),
               final_counters={k: final.get(k) for k in ("received", "accepted", "unauthenticated", "malformed",
                                                         "kernel_dropped", "io", "io_floods", "link_losses")},
               faulted=any(w["fault"] for w in wins))
    for k in ("period", "compute"):
        i, f, b = res[f"idle_{k}_p99_us"], res[f"flood_{k}_p99_us"], res[f"burner_{k}_p99_us"]
        res[f"{k}_p99_ratio"] = (f / i) if i and f is not None else None            # flooded ÷ idle
        res[f"burner_{k}_p99_ratio"] = (b / i) if i and b is not None else None     # burner ÷ idle
        res[f"flood_vs_burner_{k}_p99_ratio"] = (f / b) if b and f is not None else None
    res["flood_seconds"] = secs
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("sessions", help="faults in back-to-back CLI sessions beside a CPU burner")
    s.add_argument("--runs", type=int, default=20)
    s.add_argument("--seconds", type=float, default=4.0)
    s.add_argument("--burners", type=int, default=1)
    s.add_argument("--src", action="append", default=[], metavar="NAME=DIR",
                   help="a source tree to run (repeat to compare, interleaved); default this checkout")
    s.add_argument("--json-only", action="store_true")
    f = sub.add_parser("flood", help="servo p99 of a follower, idle against flooded")
    f.add_argument("--windows", type=int, default=6, help="idle/flooded window pairs")
    f.add_argument("--window", type=float, default=1.0, help="seconds a window")
    f.add_argument("--src", default=None, metavar="DIR", help="the source tree to import (default installed)")
    f.add_argument("--max-batch", type=int, default=None,
                   help="datagrams the follower's I/O thread reads a wake (default teleop.io.MAX_BATCH)")
    f.add_argument("--no-leader", action="store_true",
                   help="no leader: the flood at a follower still listening (before any lock)")
    f.add_argument("--json-only", action="store_true")
    a = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))   # clean up the burner and the sides
    res = sessions(a) if a.mode == "sessions" else flood(a)
    print(json.dumps(res))
    if a.json_only:
        return 0
    if a.mode == "sessions":
        print(f"\n{a.runs} runs of the README's follower + leader, {a.seconds:g} s each, "
              f"{a.burners} CPU burner(s) beside them, {os.cpu_count()} CPUs:", file=sys.stderr)
        for name, v in res["variants"].items():
            print(f"  {name:>6}: {v['runs_with_fault']} runs with a fault, {v['runs_nonzero_exit']} exited non-zero,"
                  f" fault shown in the status line in {v['fault_shown_in_status_line']}/{v['runs_with_fault']};"
                  f" packets accepted (median) by the follower {v['follower_accepted_median']}, by the leader "
                  f"{v['leader_accepted_median']}  ({v['src']})", file=sys.stderr)
    else:
        r = res
        rate = r["flood_rate_per_s"]
        print(f"\nflood of {rate / 1e3 if rate else float('nan'):.0f} k datagrams/s (wrong MAC) at a follower, "
              f"{a.windows} idle/flooded/burner {a.window:g} s windows interleaved"
              f"{', no leader' if a.no_leader else ''} ({r['src']}):", file=sys.stderr)
        nan = float("nan")
        print(f"  servo period p99 idle {r['idle_period_p99_us']} µs, flooded {r['flood_period_p99_us']} µs "
              f"(×{r['period_p99_ratio'] or nan:.2f}), a CPU burner alone {r['burner_period_p99_us']} µs "
              f"(×{r['burner_period_p99_ratio'] or nan:.2f}); flooded ÷ burner ×"
              f"{r['flood_vs_burner_period_p99_ratio'] or nan:.2f}", file=sys.stderr)
        print(f"  compute p99 idle {r['idle_compute_p99_us']} µs, flooded {r['flood_compute_p99_us']} µs "
              f"(×{r['compute_p99_ratio'] or nan:.2f}), burner {r['burner_compute_p99_us']} µs "
              f"(×{r['burner_compute_p99_ratio'] or nan:.2f}); socket connected to {r['socket_connected_to']}",
              file=sys.stderr)
        print(f"  fault: {r['fault']}{' in window ' + r['fault_window'] if r['fault'] else ''}; per flooded window: {r['flood_received_per_window']} read, "
              f"{r['flood_accepted_per_window']} leader packets accepted (idle {r['idle_accepted_per_window']}), "
              f"{r['flood_kernel_dropped_per_window']} dropped at the full socket buffer, "
              f"{r['flood_link_dropped_per_window']} dropped by the Link, {r['flood_udp_noports_per_window']} "
              f"refused by the kernel (UDP NoPorts; {r['flood_icmp_unreach_per_window']} ICMP unreachables sent)",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
