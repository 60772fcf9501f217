"""Running ``hapticbridge`` as a user does, in subprocesses that never outlive a test."""
from __future__ import annotations

import os
import signal
import subprocess
import sys

HB = [sys.executable, "-m", "hapticbridge"]


def one_line(err: str) -> str:
    """``err`` is one line, no traceback."""
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


def spawn(argv, **kw) -> subprocess.Popen:
    """``hapticbridge ARGV`` in its own session (its writer process with it), text pipes."""
    return subprocess.Popen(HB + list(argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kw)


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL to what is left of ``proc``'s session (nothing, normally)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def run_cli(argv, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    """``hapticbridge ARGV`` to its end; on a timeout the whole session is killed (a writer
    process would otherwise hold the pipes open) and TimeoutExpired raised."""
    proc = spawn(argv, **kw)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        proc.communicate()
        raise
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def wait_for(proc: subprocess.Popen, text: str) -> str:
    """Read ``proc``'s stderr up to the first line holding ``text`` (the line)."""
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if text in line:
            return line
    raise AssertionError(f"{text!r} never came; stderr:\n" + "".join(lines))


def stop(proc: subprocess.Popen, sig: int, *, group: bool = False, timeout: float = 120) -> tuple[str, str]:
    """Send ``sig`` (to the whole session with ``group``) and collect stdout, stderr."""
    try:
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        return proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            kill_group(proc)
            proc.communicate()
