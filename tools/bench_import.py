#!/usr/bin/env python3
"""Benchmark start-up cost: how long a fresh interpreter takes to run a short command.

Each round runs, in fresh interpreters, in an order that rotates from round to round:

- ``baseline``:  ``python -c pass`` (the interpreter's own start-up, the floor);
- ``import``:    ``python -c "import hapticbridge"``;
- ``open-mock``: ``python -c "import hapticbridge as hb; hb.open('mock://?realtime=0').close()"``;
- ``cli-info``:  ``hapticbridge info mock://`` (the installed console script, or
  ``python -m hapticbridge`` where there is none).

The summary quotes, per case, the median wall time over rounds (seconds, subprocess start to
exit) and its excess over the baseline's median of the same run, against the 0.5 s target for
``cli-info`` (warm disk: ``--warmup`` runs of each case come first). One extra run of each
case under ``python -X importtime`` (not timed) lists which heavy packages were imported
(scipy, filterpy, matplotlib, mcap, foxglove, cryptography, serial, can) with the import time
of their own modules (self times summed), and the slowest top-level imports. JSON on stdout, a table on stderr.

``--ref-src DIR`` adds the same three hapticbridge cases run with ``PYTHONPATH=DIR`` (e.g.
the ``src`` of a ``git worktree`` of an older commit), prefixed ``ref-``, interleaved in the
same rounds: before and after in one run.

    python tools/bench_import.py              # 15 rounds
    python tools/bench_import.py --runs 5 --warmup 1
    git worktree add /tmp/hb_old 33c104f && python tools/bench_import.py --ref-src /tmp/hb_old/src
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import time
from typing import Dict, List, Optional

HEAVY = ("scipy", "filterpy", "matplotlib", "mcap", "foxglove", "cryptography", "serial", "can")
TARGET_S = 0.5
OPEN_MOCK = "import hapticbridge as hb; hb.open('mock://?realtime=0').close()"
_IMPORTTIME = re.compile(r"^import time:\s+(\d+)\s*\|\s*(\d+)\s*\|(\s*)(\S+)\s*$")


def _cases(url: str) -> Dict[str, List[str]]:
    """Each case's argv without the interpreter (``-m`` or ``-c`` form, for ``-X importtime``)."""
    return {
        "baseline": ["-c", "pass"],
        "import": ["-c", "import hapticbridge"],
        "open-mock": ["-c", OPEN_MOCK],
        "cli-info": ["-m", "hapticbridge", "info", url],
    }


def _timed_argv(name: str, args: List[str]) -> List[str]:
    if name == "cli-info":   # what a user types: the console script beside this interpreter
        script = shutil.which("hapticbridge", path=os.path.dirname(sys.executable))
        if script:
            return [script] + args[2:]
    return [sys.executable] + args


def _env(src: Optional[str]) -> Optional[Dict[str, str]]:
    """The environment of a case: this one, or with ``src`` first on PYTHONPATH."""
    if src is None:
        return None
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([src] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def _time_once(argv: List[str], env: Optional[Dict[str, str]]) -> float:
    t0 = time.perf_counter()
    p = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=120, env=env)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{argv} exited {p.returncode}: {p.stderr.decode()[-500:]}")
    return dt


def _imports(args: List[str], env: Optional[Dict[str, str]]) -> dict:
    """Heavy modules and the slowest top-level imports of one ``-X importtime`` run (µs)."""
    p = subprocess.run([sys.executable, "-X", "importtime"] + args, stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, text=True, timeout=120, env=env)
    heavy: Dict[str, int] = {}      # package -> the self time of all its modules
    top_level: Dict[str, int] = {}
    for line in p.stderr.splitlines():
        m = _IMPORTTIME.match(line)
        if not m:
            continue
        own, cum, indent, mod = int(m.group(1)), int(m.group(2)), len(m.group(3)), m.group(4)
        package = mod.split(".", 1)[0]
        if package in HEAVY:
            heavy[package] = heavy.get(package, 0) + own
        if indent <= 1:
            top_level[mod] = max(cum, top_level.get(mod, 0))
    slowest = sorted(top_level.items(), key=lambda kv: -kv[1])[:8]
    return {"heavy_loaded": sorted(heavy), "heavy_self_us": {h: heavy[h] for h in sorted(heavy)},
            "slowest_top_level_us": dict(slowest)}


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--runs", type=int, default=15, help="timed rounds (default 15)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed runs of each case first")
    ap.add_argument("--url", default="mock://", help="device URL for cli-info (default mock://)")
    ap.add_argument("--ref-src", default=None, metavar="DIR",
                    help="also run the hapticbridge cases with PYTHONPATH=DIR (another checkout's src)")
    args = ap.parse_args()
    if args.runs < 1 or args.warmup < 0:
        ap.error("--runs must be >= 1 and --warmup >= 0")
    if args.ref_src is not None and not os.path.isdir(os.path.join(args.ref_src, "hapticbridge")):
        ap.error(f"--ref-src {args.ref_src!r} holds no hapticbridge package")
    cases = _cases(args.url)
    envs: Dict[str, Optional[Dict[str, str]]] = {name: None for name in cases}
    if args.ref_src is not None:
        ref_src = os.path.abspath(args.ref_src)
        for name in [n for n in cases if n != "baseline"]:
            cases["ref-" + name] = cases[name]
            envs["ref-" + name] = _env(ref_src)
    argvs = {name: _timed_argv(name.removeprefix("ref-"), a) for name, a in cases.items()}
    names = list(cases)
    for _ in range(args.warmup):
        for name in names:
            _time_once(argvs[name], envs[name])
    samples: Dict[str, List[float]] = {name: [] for name in names}
    for r in range(args.runs):   # interleaved, the order rotating: no case always goes first
        for name in names[r % len(names):] + names[:r % len(names)]:
            samples[name].append(_time_once(argvs[name], envs[name]))
    base = statistics.median(samples["baseline"])
    report: dict = {
        "bench": "import", "runs": args.runs, "warmup": args.warmup, "target_s": TARGET_S,
        "python": platform.python_version(), "cpus": os.cpu_count(),
        "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "ref_src": args.ref_src, "baseline_median_s": base, "cases": {},
    }
    for name in names:
        s = samples[name]
        med = statistics.median(s)
        report["cases"][name] = {
            "argv": argvs[name], "median_s": med, "min_s": min(s), "max_s": max(s),
            "excess_over_baseline_s": med - base, "samples_s": s, **_imports(cases[name], envs[name])}
    info = report["cases"]["cli-info"]
    report["cli_info_under_target"] = info["median_s"] < TARGET_S
    if "ref-cli-info" in report["cases"]:
        ref = report["cases"]["ref-cli-info"]
        report["cli_info_excess_vs_ref"] = info["excess_over_baseline_s"] / ref["excess_over_baseline_s"]
    json.dump(report, sys.stdout, indent=2)
    sys.stdout.write("\n")

    err = sys.stderr
    err.write(f"start-up, median of {args.runs} interleaved runs (python {report['python']}, "
              f"{report['cpus']} cpus, load {report['loadavg']})\n")
    if args.ref_src:
        err.write(f"ref-: PYTHONPATH={args.ref_src}\n")
    err.write(f"{'case':<14} {'median s':>9} {'min s':>7} {'max s':>7} {'- baseline':>11}  heavy modules\n")
    for name in names:
        c = report["cases"][name]
        heavy = ", ".join(f"{h} {us / 1e3:.0f} ms" for h, us in c["heavy_self_us"].items())
        err.write(f"{name:<14} {c['median_s']:9.3f} {c['min_s']:7.3f} {c['max_s']:7.3f} "
                  f"{c['excess_over_baseline_s']:+11.3f}  {heavy or 'none'}\n")
    slow = ", ".join(f"{m} {us / 1e3:.0f} ms" for m, us in info["slowest_top_level_us"].items())
    err.write(f"cli-info slowest top-level imports: {slow}\n")
    err.write(f"cli-info {info['median_s']:.3f} s: "
              f"{'under' if report['cli_info_under_target'] else 'OVER'} the {TARGET_S} s target\n")
    if "cli_info_excess_vs_ref" in report:
        err.write(f"cli-info's excess over python -c pass: {report['cli_info_excess_vs_ref']:.2f}x ref's\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
