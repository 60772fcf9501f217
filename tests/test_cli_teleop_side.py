"""``hapticbridge teleop leader | follower`` as a process manager or a log file sees them."""
from __future__ import annotations

import json
import signal

import pytest

from hapticbridge.cli import main

from cli_helpers import spawn, stop, wait_for


def test_the_status_line_is_whole_lines_on_a_non_terminal(capsys):
    """It was one line joined with carriage returns, growing for as long as the side ran."""
    assert main(["teleop", "follower", "mock://?realtime=0&hand=none", "--listen", "127.0.0.1:0",
                 "--seconds", "0.3", "--json"]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    status = [ln for ln in err.splitlines() if ln.startswith("link ")]
    assert status and all("accepted" in ln for ln in status)


@pytest.mark.slow
def test_sigterm_stops_a_side_with_its_summary():
    proc = spawn(["teleop", "follower", "mock://?hand=none", "--listen", "127.0.0.1:0", "--json"])
    wait_for(proc, "teleop follower on 127.0.0.1:")
    out, err = stop(proc, signal.SIGTERM)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["fault"] is None and summary["accepted"] == 0
    assert "Traceback" not in err


def test_the_status_line_shows_a_latched_fault():
    """It went on showing 'link up engaged' after the follower had latched a fault and stopped."""
    import hapticbridge as hb
    from hapticbridge.cli.teleop import _status_line
    from hapticbridge.teleop import KIND_FOLLOWER, Follower, Link, memory_pair

    _, b = memory_pair()
    link = Link(b, kind=KIND_FOLLOWER)

    def broken():
        raise OSError("the network stack failed")
    link.poll = broken                       # lock-step: the tick pumps the link, so the tick raises
    with hb.open("mock://?realtime=0&hand=none") as dev:
        dev.run(0.002)
        side = Follower(dev, link, clutch=0).attach()
        assert "FAULT" not in _status_line(side)
        dev.run(0.01)
        assert dev.fault and "OSError" in dev.fault
        line = _status_line(side)
        assert line.startswith("FAULT: ") and dev.fault in line
