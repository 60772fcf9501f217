"""tools/bench_protocol.py speaks like the other benchmarks: one JSON document on stdout, the
human summary on stderr (``> out.json`` keeps the JSON alone)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow   # each runs tools/bench_protocol.py

ROOT = Path(__file__).resolve().parents[1]


def test_json_on_stdout_and_the_summary_on_stderr(tmp_path):
    # the shortest run that still prints every part: no SCHED_FIFO, PM QoS, pinning or C floor
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_protocol.py"), "--quick",
                           "--seconds", "0.2", "--no-rt", "--no-pm-qos", "--no-pin", "--no-floor"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)             # the whole of stdout: nothing after the JSON
    assert {"codec", "rtt_pty", "rtt_can", "service_pty"} <= set(result)
    assert "summary" in proc.stderr and "codec: STATE encode+decode" in proc.stderr
    assert "pty service:" in proc.stderr and "CAN virtual bus round trip" in proc.stderr
    pair = result["cli_pair"]                    # the CLI pair, as a user runs it: one short run
    assert pair["runs"] == 1 and pair["this"]["failed"] == []
    run = pair["this"]["runs_detail"][0]
    assert run["ticks"] > 0 and 0 < run["fraction_fresh"] <= 1
    assert "CLI pair (hapticbridge emulate pty + hapticbridge run" in proc.stderr


def test_the_cli_pair_alone_interleaves_a_baseline_tree(tmp_path):
    # the baseline: this same source tree through PYTHONPATH (as a worktree of older code would be)
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_protocol.py"), "--pair-only",
                           "--pair-runs", "1", "--pair-seconds", "0.3", "--no-floor",
                           "--baseline-src", str(ROOT / "src")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert set(result) >= {"cli_pair"} and "codec" not in result and "service_pty" not in result
    pair = result["cli_pair"]
    assert pair["baseline_src"] == str(ROOT / "src")
    for name in ("this", "baseline"):
        assert len(pair[name]["fraction_fresh_runs"]) == 1 and pair[name]["failed"] == []
    assert "baseline " + str(ROOT / "src") in proc.stderr
