"""Benchmark of the simulated OMNI and the lock-step mock transport.

    python tools/bench_sim.py            # about 10 s
    python tools/bench_sim.py --quick    # about 2 s

Measures, in the same run:
- ``SimulatedOmni.step`` for one 1 ms servo tick (8 sub-steps), a still hand
  (the arm at rest, stiction) and a circling hand (the arm moving): median and
  p99 µs, against a baseline that integrates the same equations with
  numpy (``np.linalg.solve`` per sub-step), the way a straightforward
  implementation would;
- the mock transport in lock-step: wall time for 10 s of device time
  (read + write per tick), and through the whole pipeline (``hb.open(...).run``).
Prints one JSON object, then a human summary.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from hapticbridge.dynamics import coriolis, gravity_torque, mass_matrix
from hapticbridge.model import OMNI
from hapticbridge.sim import CircleHand, SimulatedOmni, StillHand
from hapticbridge.transports.base import parse_url
from hapticbridge.transports.mock import MockTransport
from hapticbridge.types import MotorCommand, RawSample


def numpy_step(q, qd, tau, dt, substeps, model=OMNI):
    """The baseline: the same rigid-body equations (no friction, stops or hand), numpy per sub-step."""
    h = dt / substeps
    d = model.dynamics
    for _ in range(substeps):
        M = np.array(mass_matrix(*q, model)).reshape(3, 3)
        rhs = tau - np.array(coriolis(*q, *qd, model)) - np.array(gravity_torque(*q, model)) \
            - np.array(d.viscous) * qd
        qd = qd + h * np.linalg.solve(M, rhs)
        q = q + h * qd
    return q, qd


def percentile(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100.0 * len(xs)))]


def time_ticks(fn, n):
    out = []
    clock = time.perf_counter_ns
    for _ in range(n):
        t0 = clock()
        fn()
        out.append((clock() - t0) / 1000.0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000, help="timed ticks per case")
    ap.add_argument("--device-seconds", type=float, default=10.0, help="device time of the lock-step runs")
    ap.add_argument("--quick", action="store_true", help="short run (2000 ticks, 2 s device time)")
    ap.add_argument("--substeps", type=int, default=8)
    args = ap.parse_args(argv)
    if args.quick:
        args.ticks, args.device_seconds = 2000, 2.0

    tau = (0.01, 0.02, -0.01)
    moving = SimulatedOmni(substeps=args.substeps, seed=1)
    moving.set_hand(CircleHand(moving.tip_position(), radius=0.02, freq=0.5, ramp=0.0, tremor=0.02))
    for _ in range(500):
        moving.step(0.001, tau)
    fast_moving = time_ticks(lambda: moving.step(0.001, tau), args.ticks)
    sim = SimulatedOmni(substeps=args.substeps, seed=1)
    sim.set_hand(StillHand(sim.tip_position(), tremor=0.02))
    for _ in range(500):
        sim.step(0.001, tau)
    fast = time_ticks(lambda: sim.step(0.001, tau), args.ticks)

    state = [np.array(sim.q), np.array(sim.qd)]
    tau_np = np.array(tau)

    def base():
        state[0], state[1] = numpy_step(state[0], state[1], tau_np, 0.001, args.substeps)
    base_ticks = max(200, args.ticks // 10)
    baseline = time_ticks(base, base_ticks)

    # lock-step transport: read + write per tick
    tr = MockTransport(parse_url("mock://?realtime=0&seed=1&hand=circle"))
    tr.open()
    s, cmd = RawSample(), MotorCommand()
    cmd.enable = True
    n = round(args.device_seconds / tr.period)
    t0 = time.perf_counter()
    for _ in range(n):
        tr.read(s)
        tr.write(cmd)
    transport_wall = time.perf_counter() - t0
    tr.close()

    # the whole pipeline in lock-step
    pipeline_wall = None
    try:
        import hapticbridge as hb
        with hb.open("mock://?realtime=0&seed=1&hand=circle") as dev:
            t0 = time.perf_counter()
            dev.run(args.device_seconds)
            pipeline_wall = time.perf_counter() - t0
    except Exception as exc:  # noqa: BLE001 - the facade is another engineer's module
        print(f"pipeline run skipped: {type(exc).__name__}: {exc}", file=sys.stderr)

    med_fast, med_base = statistics.median(fast), statistics.median(baseline)
    med_moving = statistics.median(fast_moving)
    result = {
        "substeps": args.substeps,
        "step_1ms_tick_us": {"median": round(med_fast, 2), "p99": round(percentile(fast, 99), 2),
                             "n": len(fast)},
        "step_1ms_tick_moving_us": {"median": round(med_moving, 2),
                                    "p99": round(percentile(fast_moving, 99), 2), "n": len(fast_moving)},
        "numpy_baseline_tick_us": {"median": round(med_base, 2), "p99": round(percentile(baseline, 99), 2),
                                   "n": len(baseline)},
        "speedup_vs_numpy": round(med_base / med_fast, 1),
        "lockstep_transport": {"device_s": args.device_seconds, "wall_s": round(transport_wall, 3),
                               "x_realtime": round(args.device_seconds / transport_wall, 1)},
        "lockstep_pipeline": None if pipeline_wall is None else {
            "device_s": args.device_seconds, "wall_s": round(pipeline_wall, 3),
            "x_realtime": round(args.device_seconds / pipeline_wall, 1)},
    }
    print(json.dumps(result))
    print(f"SimulatedOmni.step, one 1 ms tick with {args.substeps} sub-steps: median {med_fast:.1f} µs "
          f"(p99 {percentile(fast, 99):.1f}); numpy baseline of the same equations {med_base:.1f} µs: "
          f"{med_base / med_fast:.1f}x faster")
    print(f"  with the arm moving (circle hand, friction sliding): median {med_moving:.1f} µs "
          f"(p99 {percentile(fast_moving, 99):.1f}); {med_base / med_moving:.1f}x the numpy baseline")
    print(f"mock:// lock-step, {args.device_seconds:g} s of device time: transport read+write "
          f"{transport_wall:.3f} s ({args.device_seconds / transport_wall:.0f}x real time)"
          + ("" if pipeline_wall is None else
             f"; whole pipeline {pipeline_wall:.3f} s ({args.device_seconds / pipeline_wall:.0f}x real time)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
