#!/usr/bin/env python3
"""What checking an ``on_tick`` result costs the servo tick (``Safety.guard_user``).

Times ``guard_user(fn, None)`` for callbacks returning a tuple of floats (the
fast path), a list of floats, a tuple of ints, a numpy array and None, beside
two references measured in the same run, interleaved (A/B/C per round,
medians over rounds, and the least disturbed round):

- ``call``: the bare ``fn(None)`` call, the floor every guard pays;
- ``old``: the earlier check (unpack three, ``float()`` each,
  ``isfinite`` each; it let ``"123"``, bytes, dicts and sets through), kept
  here as the baseline.

The guard's own cost is ``guard - call`` (ns a tick). JSON on stdout, a
summary on stderr. No pass/fail: compare the figures of one run.

    python tools/bench_user_force.py          # --rounds 101 --calls 2000
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from time import perf_counter_ns

import numpy as np

from hapticbridge.safety import FAULT_CODES, Safety


def _old_guard(safety: Safety, fn, state):
    """guard_user as it was (timing and the unpack-and-float check)."""
    if safety.faulted:
        return None
    start = perf_counter_ns()
    try:
        out = fn(state)
    except BaseException as exc:  # noqa: BLE001
        safety.latch(FAULT_CODES["user_callback"], f"on_tick raised {type(exc).__name__}: {exc}")
        return None
    if not safety.check_overrun(perf_counter_ns() - start):
        return None
    if out is None:
        return None
    try:
        fx, fy, fz = out
        fx, fy, fz = float(fx), float(fy), float(fz)
    except (TypeError, ValueError):
        safety.latch(FAULT_CODES["bad_user_force"], f"bad {out!r}")
        return None
    if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
        safety.latch(FAULT_CODES["bad_user_force"], f"non-finite {out!r}")
        return None
    return (fx, fy, fz)


CASES = {
    "tuple_float": (0.1, -0.2, 0.3),
    "list_float": [0.1, -0.2, 0.3],
    "tuple_int": (0, 1, 0),
    "ndarray": np.array([0.1, -0.2, 0.3]),
    "none": None,
}


def _time(run, calls: int) -> float:
    t0 = perf_counter_ns()
    run(calls)
    return (perf_counter_ns() - t0) / calls


def measure(rounds: int, calls: int) -> dict:
    s = Safety(user_budget_s=1e6)        # no overrun in a benchmark
    out = {}
    for name, value in CASES.items():
        def fn(state, v=value):
            return v

        def bare(n, fn=fn):
            for _ in range(n):
                fn(None)

        def new(n, fn=fn, g=s.guard_user):
            for _ in range(n):
                g(fn, None)

        def old(n, fn=fn):
            for _ in range(n):
                _old_guard(s, fn, None)

        assert s.guard_user(fn, None) == (None if value is None else tuple(float(x) for x in value))
        assert not s.faulted, s.fault
        res = {"call": [], "old": [], "guard": []}
        runs = (("call", bare), ("old", old), ("guard", new))
        for r in range(rounds):                   # interleaved, the order reversed every round (ABC CBA)
            for key, run in (runs if r % 2 == 0 else runs[::-1]):
                res[key].append(_time(run, calls))
        med = {k: statistics.median(v) for k, v in res.items()}
        low = {k: min(v) for k, v in res.items()}   # the machine's least disturbed block
        out[name] = {"call_ns": round(med["call"], 1), "old_ns": round(med["old"], 1),
                     "guard_ns": round(med["guard"], 1),
                     "old_cost_ns": round(med["old"] - med["call"], 1),
                     "guard_cost_ns": round(med["guard"] - med["call"], 1),
                     "old_cost_min_ns": round(low["old"] - low["call"], 1),
                     "guard_cost_min_ns": round(low["guard"] - low["call"], 1)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=101)
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args(argv)
    res = measure(args.rounds, args.calls)
    json.dump({"rounds": args.rounds, "calls": args.calls, "cases": res}, sys.stdout, indent=1)
    print(file=sys.stdout)
    print("on_tick result check, ns a tick (cost = total - the bare call; median of the blocks, "
          "and the least disturbed block):", file=sys.stderr)
    for name, r in res.items():
        print(f"  {name:12s} old {r['old_cost_ns']:7.1f} (min {r['old_cost_min_ns']:6.1f})   "
              f"new {r['guard_cost_ns']:7.1f} (min {r['guard_cost_min_ns']:6.1f})   "
              f"(bare call {r['call_ns']:.1f})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
