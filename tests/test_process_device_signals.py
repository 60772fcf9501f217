"""Process mode under signals: a whole-group SIGTERM (systemd, ``docker stop``) stops
``run --process`` as Ctrl-C does; the servo process still ends when its parent closes it,
kills it or dies, and always through its ``finally`` (forces zeroed, exit code 0)."""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from typing import Iterator

import pytest

import hapticbridge as hb
from cli_helpers import spawn, stop, wait_for

pytestmark = pytest.mark.slow   # servo processes, scripts in child interpreters

MOCK = "mock://?hand=none"


def _gone(pid: int, timeout: float = 60.0) -> bool:
    """True once ``pid`` has exited (gone, or a zombie nobody reaped yet), polling up to ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X"):
                    return True
        except (FileNotFoundError, ProcessLookupError):
            return True
        time.sleep(0.05)
    return False


def test_group_sigterm_stops_run_process_with_its_summary():
    """Every process of the group gets SIGTERM: the servo child must not leave before its
    parent has closed it (it left at once: 'the servo process is gone (Broken pipe)', exit 1)."""
    proc = spawn(["run", "mock://", "--process"])
    wait_for(proc, "t=")                  # the loop runs
    out, err = stop(proc, signal.SIGTERM, group=True)
    assert proc.returncode == 0, err
    assert out.startswith("run: ") and "FAULT" not in out, out
    for bad in ("Traceback", "gone", "leaked"):
        assert bad not in err, err


def test_closing_ends_the_servo_process_through_its_finally():
    dev = hb.open(MOCK, process=True)
    child = dev._proc
    dev.run(0.01)
    dev.close()
    assert child.poll() == 0              # close() waited for it: a clean exit, not a kill


def test_the_parent_killing_its_servo_process_ends_it_cleanly():
    """``_kill`` (a failed start, a child that does not close) stops a responsive child at once
    through its ``finally`` (exit 0), not by the SIGKILL that follows a grace period."""
    dev = hb.open(MOCK, process=True)
    child = dev._proc
    dev.start()
    dev._closed = True                    # as close() would, without the polite request
    dev._kill()
    assert child.poll() == 0, child.returncode


def test_sigterm_to_the_servo_process_alone_still_ends_it():
    """Nobody closes it (its parent is not being stopped): it leaves by itself, cleanly."""
    dev = hb.open(MOCK, process=True)
    child = dev._proc
    try:
        dev.start()
        child.send_signal(signal.SIGTERM)
        assert child.wait(60) == 0
    finally:
        dev._closed = True
        dev._kill()


PARENT = textwrap.dedent('''
    import sys, time
    import hapticbridge as hb
    dev = hb.open("mock://?hand=none", process=True)
    dev.start()
    print(dev._proc.pid, flush=True)
    time.sleep(600)
''')


@contextlib.contextmanager
def _parent_and_child() -> Iterator[tuple[subprocess.Popen, int]]:
    """A user script holding a process-mode device, and its servo process's pid; whatever is
    left of the script's session is killed afterwards."""
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True,
                              start_new_session=True)
    try:
        yield parent, int(parent.stdout.readline())
    finally:
        try:
            os.killpg(parent.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        parent.stdout.close()


def test_a_servo_process_whose_parent_died_exits():
    with _parent_and_child() as (parent, child):
        parent.kill()                     # no close, no atexit: the socket's end tells the child
        parent.wait()
        assert _gone(child), "the servo process outlived its parent"


def test_a_group_sigterm_to_a_script_that_ignores_it_ends_both():
    """A script of the user's without a SIGTERM handler dies at once; its servo process
    follows (the socket's end), not after hanging on."""
    with _parent_and_child() as (parent, child):
        os.killpg(parent.pid, signal.SIGTERM)
        assert parent.wait(60) == -signal.SIGTERM
        assert _gone(child), "the servo process outlived its parent"


def _term_self_then_work(view):
    """An on_tick (run in the servo process) that gets SIGTERM once and then works for longer
    than the grace: a request in progress when a group stop begins."""
    global _TERMED
    if not globals().get("_TERMED"):
        _TERMED = True
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(3.0)                    # > the 2 s grace
    return None


def test_the_grace_does_not_cut_a_request_short():
    """After a SIGTERM the servo process waits for its parent's silence, not a fixed time: the
    request running (here a lock-step run whose tick is slow) finishes and is answered."""
    dev = hb.open("mock://?realtime=0&hand=none", process=True)
    child = dev._proc
    try:
        assert dev.lockstep
        dev.on_tick(_term_self_then_work)
        st = dev.run(0.005)
        assert st.fault is None and st.tick > 0
    finally:
        dev.close()
    assert child.poll() == 0
