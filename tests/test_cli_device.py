"""``hapticbridge demo | run``: edge durations, replay endings, the status line, SIGTERM.

Lock-step ``mock://?realtime=0`` wherever the behaviour does not need a clock;
subprocesses are waited on by the lines they print, never by a fixed sleep."""
from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import record
from hapticbridge.cli import main
from hapticbridge.device import Device

from cli_helpers import run_cli, spawn, stop, wait_for



@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """0.3 s of the simulated OMNI under a moving hand, recorded from its first tick."""
    path = tmp_path_factory.mktemp("cli") / "s.mcap"
    with hb.open("mock://?realtime=0&hand=circle") as dev, dev.record(path):
        dev.run(0.3)
    return path, record.load(path)


# -- durations -------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ["demo", "--lockstep", "--seconds", "0"], ["demo", "--seconds", "-1"], ["demo", "--seconds", "nan"],
    ["run", "mock://?realtime=0", "--seconds", "-1"], ["run", "--seconds", "0"],
    ["record", "mock://?realtime=0", "-o", "x.mcap", "--seconds", "0"],
    ["record", "mock://?realtime=0", "-o", "x.mcap", "--seconds", "inf"],
    ["teleop", "follower", "mock://?realtime=0", "--seconds", "0"],
    ["teleop", "demo", "--seconds", "-2"], ["emulate", "pty", "--seconds", "0"]])
def test_durations_that_are_not_positive_are_refused(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "positive, finite number of seconds" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.slow
@pytest.mark.parametrize("seconds", ["0.0005", "0.001"])
def test_a_demo_shorter_than_a_tick_runs_one_tick_and_says_so(seconds, tmp_path):
    """It hung at 100 % CPU (0.0005) or crashed formatting missing statistics (0.001)."""
    res = run_cli(["demo", "--lockstep", "--seconds", seconds, "--quiet", "--json"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["ticks"] == 1 and summary["period_p99_us"] is None
    assert len(record.load(tmp_path / "hapticbridge-demo.mcap")) == 1
    res = run_cli(["demo", "--lockstep", "--seconds", seconds, "--quiet", "--no-record"], cwd=tmp_path)
    assert res.returncode == 0 and "1 ticks" in res.stdout and "Traceback" not in res.stderr, res.stderr


def test_run_rounds_to_whole_ticks(capsys):
    assert main(["run", "mock://?realtime=0", "--seconds", "0.0004", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("run: 1 ticks") and "stopped" not in out
    assert main(["run", "mock://?realtime=0", "--seconds", "0.0126", "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["stats"]["ticks"] == 13
    # --hold's first ticks (reading the pose to hold) are part of --seconds, not 10 more
    assert main(["run", "mock://?realtime=0", "--seconds", "0.5", "--hold", "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["stats"]["ticks"] == 500


# -- the status line -----------------------------------------------------------------
def test_the_status_line_reads_the_statistics_only_when_it_is_shown(monkeypatch, capsys):
    calls = []
    real = Device.stats
    monkeypatch.setattr(Device, "stats", lambda self: calls.append(1) or real(self))
    assert main(["run", "mock://?realtime=0", "--seconds", "3", "--quiet"]) == 0
    assert len(calls) == 1                        # the summary's, none for a line never shown
    capsys.readouterr()
    calls.clear()
    assert main(["run", "mock://?realtime=0", "--seconds", "3"]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("t=")]
    assert lines and "\r" not in "".join(lines)   # not a terminal: whole lines
    assert len(calls) == len(lines) + 1           # one a line shown, and the summary


# -- the demo's summary is the run's ----------------------------------------------------
@pytest.mark.slow
def test_demo_summary_agrees_with_its_recording(tmp_path):
    """On the host clock: nothing the loop does after the run (the recording's close, the
    plot) may enter the summary; its ticks, contact and deepest penetration are the file's."""
    out = tmp_path / "d.mcap"
    res = run_cli(["demo", "--seconds", "1.5", "--quiet", "--json", "-o", str(out)])
    assert res.returncode == 0, res.stderr
    s = json.loads(res.stdout)
    r = record.load(out)
    assert s["ticks"] == len(r) and r.gaps == 0
    pen = s["wall_height_m"] - r.position[:, 2]
    assert s["max_penetration_mm"] == pytest.approx(max(0.0, pen.max()) * 1000, abs=1e-3)
    assert s["contact_fraction"] == pytest.approx(np.mean(pen > 0), abs=1e-4)
    assert s["plot"] == str(tmp_path / "d.png")


def test_demo_does_not_offer_what_it_refuses(capsys):
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    assert "--process" not in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "--process" in capsys.readouterr().out


# -- replay endings ---------------------------------------------------------------------
@pytest.mark.parametrize("options", ["?realtime=0", "", "?speed=4"])
@pytest.mark.parametrize("extra", [[], ["--seconds", "5"], ["--seconds", "0.3"]])
def test_a_replay_that_reaches_its_end_ends_normally(session, options, extra, capsys):
    """One ending every time, lock-step or host clock, --seconds past the end or exactly at it."""
    path, rec = session
    assert main(["run", f"replay:{path}{options}", "--quiet", *extra]) == 0
    out = capsys.readouterr().out
    assert f"end of the recording {path} (t = {rec.t[-1]:.3f} s)" in out, out
    assert "FAULT" not in out and "stopped" not in out
    if options == "?realtime=0":
        assert out.startswith(f"run: {len(rec)} ticks")
    assert main(["run", f"replay:{path}{options}", "--quiet", "--json", *extra]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["state"]["fault"] is None and got["ended"].startswith("end of the recording")


@pytest.mark.slow
def test_a_replay_in_its_own_process_ends_the_same_way(session, capsys):
    path, rec = session
    assert main(["run", f"replay:{path}?realtime=0", "--process", "--seconds", "5", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"end of the recording {path}" in out and "FAULT" not in out and "stopped" not in out


def test_a_replay_stopped_before_its_end_does_not_claim_it(session, capsys):
    path, rec = session
    assert main(["run", f"replay:{path}?realtime=0", "--seconds", "0.1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("run: 100 ticks") and "end of the recording" not in out


# a looped replay from the command line: tests/test_replay.py (a recording whose ends differ)


def test_a_looped_replay_on_the_host_clock_starts_again_at_the_top(session):
    """The host-clock index never wrapped: after one lap the last tick was held for a whole lap."""
    path, rec = session
    span = rec.t[-1] - rec.t[0] + 0.001
    with hb.open(f"replay:{path}?loop=1") as dev:
        seen = []
        dev.add_tap(lambda p: seen.append((p.t, tuple(p.raw))))
        dev.run(2.5 * span)
    last = tuple(rec.raw[-1])
    second_lap = [raw for t, raw in seen if rec.t[0] + span <= t < rec.t[0] + 2 * span - 0.01]
    assert second_lap and any(raw != last for raw in second_lap), "the second lap held the last tick"
    assert np.all(np.diff([t for t, _ in seen]) >= 0)


# -- SIGTERM ------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_stops_run_as_ctrl_c_does():
    proc = spawn(["run", "mock://"])
    wait_for(proc, "t=")                  # the loop runs
    out, err = stop(proc, signal.SIGTERM)
    assert proc.returncode == 0, err
    assert out.startswith("run: ") and "FAULT" not in out
    assert "leaked" not in err and "Traceback" not in err


@pytest.mark.slow
def test_sigterm_during_a_demo_finishes_its_recording(tmp_path):
    out_file = tmp_path / "t.mcap"
    proc = spawn(["demo", "--seconds", "600", "-o", str(out_file), "--json"])
    wait_for(proc, "t=")
    out, err = stop(proc, signal.SIGTERM)
    assert proc.returncode == 0, err
    s = json.loads(out)
    r = record.load(out_file)
    assert not r.truncated and len(r) == s["ticks"] > 0
    assert "leaked" not in err and "Traceback" not in err


@pytest.mark.slow
def test_ctrl_c_stops_a_lockstep_demo_without_a_fault(tmp_path):
    """A lock-step run ticks in the main thread: Ctrl-C must stop it between steps, not be
    raised inside the wall's on_tick (which latched a KeyboardInterrupt fault and exit 1)."""
    out_file = tmp_path / "c.mcap"
    proc = spawn(["demo", "--lockstep", "--seconds", "100000", "-o", str(out_file), "--json"])
    wait_for(proc, "t=")
    out, err = stop(proc, signal.SIGINT)
    assert proc.returncode == 0, err
    s = json.loads(out)
    assert s["fault"] is None and s["ticks"] > 0
    r = record.load(out_file)
    assert not r.truncated and len(r) == s["ticks"]
    assert "Traceback" not in err


def test_ctrl_c_inside_a_command_loop_asks_it_to_stop_instead_of_raising():
    """What makes the test above deterministic: within a command's loop, a first Ctrl-C only
    sets stop_requested() (it is never raised wherever the main thread happens to be, a
    lock-step tick included); a second one interrupts."""
    from hapticbridge.cli.session import graceful, stop_requested, terminate_gracefully
    with terminate_gracefully():
        with graceful():
            signal.raise_signal(signal.SIGINT)
            assert stop_requested()
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGINT)
    assert not stop_requested()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.slow
def test_the_zero_tick_recording_of_an_early_stop_is_not_plotted(tmp_path, capsys):
    """A session stopped before its first tick: its file is finished, the plot step says why
    there is no plot instead of crashing."""
    from hapticbridge.cli.recording import finish_session
    from hapticbridge.record import Recorder
    with hb.open("mock://?realtime=0") as dev:
        rec = Recorder(dev, tmp_path / "z.mcap").start()
        files = finish_session(rec, None, prog="demo")
    assert files == (str(tmp_path / "z.mcap"), None)
    assert "no plot" in capsys.readouterr().err
    assert len(record.load(tmp_path / "z.mcap")) == 0
    assert not os.path.exists(tmp_path / "z.png")
