"""``hapticbridge record | export | plot | emulate`` and ``--live``: one clear line for
every refusal, a lock on the output, what is on disk when the disk fills, SIGTERM."""
from __future__ import annotations

import json
import os
import resource
import signal
import socket

import pytest

from hapticbridge import record
from hapticbridge.cli import main

from cli_helpers import one_line, run_cli, spawn, stop, wait_for



@pytest.fixture
def busy_port():
    """A port some other program listens on (127.0.0.1)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


@pytest.fixture(scope="module")
def mcap(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "s.mcap"
    assert main(["record", "mock://?realtime=0", "-o", str(path), "--seconds", "0.2", "--quiet"]) == 0
    return path


# -- what record -o may overwrite ---------------------------------------------------------
@pytest.mark.slow
def test_record_never_overwrites_a_file_that_is_not_a_recording(tmp_path, capsys):
    script = tmp_path / "analysis.py"
    script.write_text("print('my work')\n")
    assert main(["record", "mock://?realtime=0", "-o", str(script), "--seconds", "0.05", "--quiet"]) == 1
    assert "not an MCAP recording" in one_line(capsys.readouterr().err)
    assert script.read_text() == "print('my work')\n"
    assert main(["demo", "--lockstep", "--seconds", "0.05", "--quiet", "-o", str(script)]) == 1
    assert "--force" in one_line(capsys.readouterr().err)
    assert script.read_text() == "print('my work')\n"
    # told to: it does
    assert main(["record", "mock://?realtime=0", "-o", str(script), "--seconds", "0.05", "--quiet",
                 "--force"]) == 0
    assert len(record.load(script)) == 50
    # a recording (or an empty file) is replaced without asking
    assert main(["record", "mock://?realtime=0", "-o", str(script), "--seconds", "0.07", "--quiet"]) == 0
    assert len(record.load(script)) == 70
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["record", "mock://?realtime=0", "-o", str(empty), "--seconds", "0.01", "--quiet"]) == 0


@pytest.mark.slow
def test_a_second_recording_of_the_same_file_is_refused(tmp_path, capsys):
    path = tmp_path / "shared.mcap"
    first = spawn(["record", "mock://", "-o", str(path)])
    try:
        wait_for(first, "ticks=")
        assert main(["record", "mock://?realtime=0", "-o", str(path), "--seconds", "0.1", "--quiet"]) == 1
        assert "being recorded by another process" in one_line(capsys.readouterr().err)
        assert main(["demo", "--lockstep", "--seconds", "0.1", "--quiet", "-o", str(path)]) == 1
        assert "being recorded by another process" in capsys.readouterr().err
    finally:
        out, err = stop(first, signal.SIGINT)
    assert first.returncode == 0, err
    saved = int(out.split(":")[1].split()[0])
    r = record.load(path)
    assert not r.truncated and len(r) == saved > 0 and r.gaps == 0


@pytest.mark.slow
def test_two_demos_in_one_folder_one_runs_one_is_refused(tmp_path):
    first = spawn(["demo", "--seconds", "600", "--json"], cwd=tmp_path)
    try:
        wait_for(first, "t=")
        second = run_cli(["demo", "--lockstep", "--seconds", "1", "--quiet"], cwd=tmp_path)
    finally:
        out, err = stop(first, signal.SIGINT)
    assert second.returncode == 1
    assert "being recorded by another process" in one_line(second.stderr)
    assert first.returncode == 0, err
    s = json.loads(out)
    assert s["plot"] and len(record.load(tmp_path / "hapticbridge-demo.mcap")) == s["ticks"] > 0


# -- a full disk -------------------------------------------------------------------------------
def _file_size_limit(nbytes: int):
    def limit() -> None:   # in the child: writes past nbytes fail with EFBIG (as on a full disk)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return limit


@pytest.mark.slow
@pytest.mark.parametrize("limit", [6_500_000, 6_780_000])
def test_a_full_disk_reports_the_ticks_the_file_holds(tmp_path, limit):
    """The limit (RLIMIT_FSIZE, inherited by the writer process) is above the 5 MB
    shared-memory ring and below the recording; the last line counts what is readable,
    whether the write failed inside a chunk (6.5 MB) or in the message indexes after a
    whole one (6.78 MB: the 16th chunk of 1000 ticks ends at 6.774 MB). Uncompressed, so
    the file fills in about 16 000 ticks instead of the 90 000 of zstd."""
    path = tmp_path / "full.mcap"
    res = run_cli(["record", "mock://?realtime=0", "-o", str(path), "--seconds", "200", "--quiet",
                   "--compression", "none"], timeout=300, preexec_fn=_file_size_limit(limit))
    assert res.returncode == 1
    assert "file size limit reached" in res.stderr and "Traceback" not in res.stderr
    reported = int(res.stdout.split(":")[1].split()[0])
    r = record.load(path)
    assert r.truncated and 0 < len(r) == reported


# -- one line, not a traceback --------------------------------------------------------------
@pytest.mark.slow
def test_output_into_a_missing_folder_isone_line(mcap, tmp_path, capsys):
    missing = tmp_path / "no" / "such"
    assert main(["export", str(mcap), "--csv", str(missing / "x.csv")]) == 1
    assert "no folder" in one_line(capsys.readouterr().err)
    assert main(["export", str(mcap), "--npz", str(missing / "x.npz")]) == 1
    one_line(capsys.readouterr().err)
    assert main(["plot", str(mcap), "-o", str(missing / "x.png")]) == 1
    assert "no folder" in one_line(capsys.readouterr().err)
    assert main(["record", "mock://?realtime=0", "-o", str(missing / "x.mcap"), "--seconds", "0.1"]) == 1
    one_line(capsys.readouterr().err)
    assert main(["record", "mock://?realtime=0", "-o", str(tmp_path / "y.mcap"), "--seconds", "0.1",
                 "--plot", str(missing / "y.png")]) == 1
    one_line(capsys.readouterr().err)
    assert not missing.exists() and not (tmp_path / "y.mcap").exists()


@pytest.mark.parametrize("argv", [["run", "mock://?realtime=0", "--seconds", "0.1"],
                                  ["demo", "--lockstep", "--seconds", "0.1", "-o", "live.mcap"],
                                  ["record", "mock://?realtime=0", "-o", "live.mcap", "--seconds", "0.1"]])
def test_live_on_a_busy_port_is_one_line_and_leaves_no_file(argv, busy_port, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(argv + ["--live", "--live-port", str(busy_port)]) == 1
    assert "cannot start the Foxglove live view" in one_line(capsys.readouterr().err)
    assert os.listdir(tmp_path) == []


def test_emulate_on_a_busy_or_impossible_port_isone_line(busy_port, capsys):
    assert main(["emulate", f"tcp:127.0.0.1:{busy_port}", "--seconds", "0.1"]) == 1
    assert "Address already in use" in one_line(capsys.readouterr().err)
    assert main(["emulate", "tcp:127.0.0.1:99999", "--seconds", "0.1"]) == 2
    assert "0..65535" in one_line(capsys.readouterr().err)


# -- SIGTERM ---------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("group", [False, True], ids=["process", "process group"])
def test_sigterm_finishes_the_recording_and_exits_0(tmp_path, group):
    """``docker stop`` signals the command; systemd signals every process of the unit, the
    writer process too: either way the file is finished and the shared memory freed."""
    path = tmp_path / "t.mcap"
    proc = spawn(["record", "mock://", "-o", str(path)])
    wait_for(proc, "ticks=")
    out, err = stop(proc, signal.SIGTERM, group=group)
    assert proc.returncode == 0, err
    assert "leaked" not in err and "Traceback" not in err
    saved = int(out.split(":")[1].split()[0])
    r = record.load(path)
    assert not r.truncated and len(r) == saved > 0
