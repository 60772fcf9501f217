#!/usr/bin/env python3
"""Benchmark the loop as a user runs it: the CLI against the bare library loop, interleaved.

Each round runs, one after the other in fresh interpreters:

- ``bare-run``:  ``hb.open("mock://")`` and one ``dev.run(SECONDS)`` call: the servo loop with
  nothing polling it (the floor the CLI is compared with);
- ``cli-run``:   ``hapticbridge run mock:// --seconds SECONDS --json`` (status line on stderr,
  which here is a pipe: a line a second);
- ``bare-demo``: the demo's own set-up (circle hand, 700 N/m wall in ``on_tick``) and one
  ``dev.run(SECONDS)``;
- ``cli-demo``:  ``hapticbridge demo --seconds SECONDS --json`` (recording, plot, status line);
- ``cli-demo-norec``: the same with ``--no-record`` (what the recording's writer process costs
  the loop on this machine's cores).

Rounds alternate the cases (A, B, A, B, ...) because this machine's own stalls change within
minutes; the summary quotes medians over rounds of missed ticks, period p99/max and the
CLI's excess over the bare loop of the same round. JSON on stdout, a table on stderr.

    python tools/bench_cli.py                 # 5 rounds of 6 s
    python tools/bench_cli.py --rounds 3 --seconds 4
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

BARE_RUN = """
import json, sys, hapticbridge as hb
with hb.open("mock://") as dev:
    dev.run(float(sys.argv[1]))
    print(json.dumps({"stats": dev.stats()}))
"""

BARE_DEMO = """
import json, sys, hapticbridge as hb
from hapticbridge.cli.device import Wall
from hapticbridge.sim.hand import CircleHand
with hb.open("mock://?seed=0") as dev:
    sim = dev.transport.sim
    c = sim.tip_position()
    sim.set_hand(CircleHand(center=c, radius=0.03, freq=0.5, plane="xz"))
    dev.on_tick(Wall(height=c[2] - 0.015, stiffness=700.0))
    dev.free()
    dev.run(float(sys.argv[1]))
    print(json.dumps({"stats": dev.stats()}))
"""


def _run(argv: list, cwd: str) -> dict:
    p = subprocess.run(argv, capture_output=True, text=True, cwd=cwd, timeout=600)
    if p.returncode not in (0, 1):
        raise RuntimeError(f"{argv[:4]} exited {p.returncode}: {p.stderr[-500:]}")
    out = json.loads(p.stdout)
    s = out.get("stats", out)
    return {"missed": s["missed"], "ticks": s["ticks"], "period_p99_us": s["period_p99_us"],
            "period_max_us": s["period_max_us"], "rate_hz": s["rate_hz"], "exit": p.returncode}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=6.0)
    args = ap.parse_args()
    py, secs = sys.executable, f"{args.seconds:g}"
    cases = {
        "bare-run": lambda d: [py, "-c", BARE_RUN, secs],
        "cli-run": lambda d: [py, "-m", "hapticbridge", "run", "mock://", "--seconds", secs, "--json"],
        "bare-demo": lambda d: [py, "-c", BARE_DEMO, secs],
        "cli-demo": lambda d: [py, "-m", "hapticbridge", "demo", "--seconds", secs, "--json",
                               "-o", os.path.join(d, "demo.mcap")],
        "cli-demo-norec": lambda d: [py, "-m", "hapticbridge", "demo", "--seconds", secs, "--json",
                                     "--no-record"],
    }
    results = {name: [] for name in cases}
    with tempfile.TemporaryDirectory() as d:
        for r in range(args.rounds):
            order = list(cases) if r % 2 == 0 else list(reversed(cases))
            for name in order:
                results[name].append(_run(cases[name](d), d))
                print(f"round {r + 1}/{args.rounds} {name:15s} missed {results[name][-1]['missed']}",
                      file=sys.stderr)
    med = {name: {k: statistics.median(x[k] for x in rows) for k in ("missed", "period_p99_us", "period_max_us",
                                                                      "rate_hz")}
           for name, rows in results.items()}
    excess = {cli: statistics.median(c["missed"] - b["missed"] for c, b in zip(results[cli], results[bare]))
              for cli, bare in (("cli-run", "bare-run"), ("cli-demo", "bare-demo"),
                                ("cli-demo-norec", "bare-demo"))}
    print(json.dumps({"seconds": args.seconds, "rounds": args.rounds, "runs": results, "median": med,
                      "median_excess_missed": excess}, indent=2))
    print(f"\n{'case':15s} {'missed':>7s} {'p99 µs':>8s} {'max µs':>8s} {'rate Hz':>8s}   (medians of "
          f"{args.rounds} interleaved rounds of {args.seconds:g} s)", file=sys.stderr)
    for name, m in med.items():
        print(f"{name:15s} {m['missed']:7.0f} {m['period_p99_us']:8.1f} {m['period_max_us']:8.1f} "
              f"{m['rate_hz']:8.2f}", file=sys.stderr)
    for cli, e in excess.items():
        print(f"{cli}: median {e:+.0f} missed ticks beyond the bare loop of the same round", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
