"""The ``hapticbridge teleop`` commands: demo output, the key refusal, a real leader/follower pair."""
from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from hapticbridge.cli import main


def test_demo_json_reports_tracking_force_and_latency(capsys):
    assert main(["teleop", "demo", "--seconds", "1.5", "--delay", "40", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["round_trip_delay_ms"] == 40.0 and r["passivity"] is True
    assert abs(r["link_age_ms_p50"] - 20.0) < 1.5        # half the round trip, in device time
    assert r["rtt_ms"] >= 40.0
    assert r["tracking_rms_mm"] < 10.0 and r["contact_fraction"] > 0.3
    assert r["network_energy_min_J"] >= -1e-6


def test_demo_human_summary(capsys):
    assert main(["teleop", "demo", "--seconds", "1", "--path", "circle"]) == 0
    out = capsys.readouterr().out
    assert "tracking error" in out and "link latency" in out


def test_a_public_address_without_a_key_is_refused(capsys, monkeypatch):
    monkeypatch.delenv("HAPTICBRIDGE_TELEOP_KEY", raising=False)
    assert main(["teleop", "follower", "mock://?realtime=0", "--listen", "0.0.0.0:0", "--seconds", "0.1"]) == 2
    assert "without a key" in capsys.readouterr().err
    assert main(["teleop", "demo", "--loss", "2"]) == 2


@pytest.mark.slow
def test_leader_and_follower_processes_over_udp(tmp_path):
    """A real follower and leader process exchange authenticated packets both ways.

    The follower runs until it is told to stop (Ctrl-C), after the leader has finished: a fixed
    ``--seconds`` on each side races the other's start-up (an interpreter and a device open take
    seconds on a loaded machine). Only that traffic flowed both ways without a rejected packet is
    asserted, not how much: the rate depends on the machine's load."""
    key = tmp_path / "teleop.key"
    key.write_text("5f" * 32)
    fol = subprocess.Popen([sys.executable, "-m", "hapticbridge", "teleop", "follower", "mock://?hand=none",
                            "--listen", "127.0.0.1:0", "--key-file", str(key), "--clutch-button", "0",
                            "--quiet", "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = fol.stderr.readline()                  # "teleop follower on 127.0.0.1:PORT ..."
        assert "127.0.0.1:" in line, line + fol.stderr.read()
        port = line.split("127.0.0.1:")[1].split()[0]
        lead = subprocess.run([sys.executable, "-m", "hapticbridge", "teleop", "leader", "mock://?hand=circle",
                               "--peer", f"127.0.0.1:{port}", "--key-file", str(key), "--seconds", "1.0",
                               "--quiet", "--json"], capture_output=True, text=True, timeout=120)
        fol.send_signal(signal.SIGINT)                # Ctrl-C: the follower stops and prints its summary
        out, err = fol.communicate(timeout=60)
    finally:
        fol.kill()
    assert lead.returncode == 0, lead.stderr
    assert fol.returncode == 0, err
    ls, fs = json.loads(lead.stdout), json.loads(out)
    assert fs["accepted"] > 0 and ls["accepted"] > 0          # both ways
    assert fs["accepted"] <= ls["sent"] and ls["accepted"] <= fs["sent"]
    assert sum(fs[k] for k in ("malformed", "unauthenticated", "replayed", "foreign_peer")) == 0
    assert sum(ls[k] for k in ("malformed", "unauthenticated", "replayed", "foreign_peer")) == 0
    assert fs["fault"] is None and ls["fault"] is None


def test_a_latched_fault_exits_1_with_one_line_naming_it(capsys):
    """Without passivity, 200 ms round trip shakes the arms until the velocity guard latches."""
    assert main(["teleop", "demo", "--no-passivity", "--delay", "200", "--json"]) == 1
    cap = capsys.readouterr()
    r = json.loads(cap.out)
    fault = [f for f in r["faults"] if f]
    assert fault
    lines = [ln for ln in cap.err.splitlines() if "FAULT" in ln]
    assert len(lines) == 1 and fault[0] in lines[0]
    assert main(["teleop", "demo", "--no-passivity", "--delay", "200"]) == 1
    out = capsys.readouterr().out
    assert sum("FAULT" in ln for ln in out.splitlines()) == 1


def test_a_short_demo_reports_no_nan(capsys):
    assert main(["teleop", "demo", "--seconds", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "nan" not in out.lower() and "tracking error" in out
    assert main(["teleop", "demo", "--seconds", "0.5", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)           # strict JSON: no NaN
    assert r["tracking_rms_mm"] is not None and r["force_rms_error_N"] is None


@pytest.mark.slow
def test_sigterm_stops_the_demo_with_its_summary_exit_0():
    from cli_helpers import spawn, stop, wait_for
    proc = spawn(["teleop", "demo", "--seconds", "600"])
    wait_for(proc, "Ctrl-C or SIGTERM stops early")
    out, err = stop(proc, signal.SIGTERM)
    assert proc.returncode == 0, err
    assert "stopped early" in out and "tracking error" in out
    assert "Traceback" not in err
