"""recording.spawn: the recorder's writer is started through posix_spawn (the GIL
free while the child starts) with the part of Popen the recorder uses."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hapticbridge.recording.spawn import SpawnedProcess, spawn

pytestmark = pytest.mark.skipif(os.name != "posix", reason="posix_spawn")

CHILD = """
import os, sys
data = sys.stdin.buffer.read()
fds = sorted(int(n) for n in os.listdir("/proc/self/fd"))
with open(sys.argv[1], "w") as f:
    f.write(repr((data, fds, os.environ.get("HB_SPAWN_TEST"))))
sys.exit(int(sys.argv[2]))
"""


def _run(tmp_path, code: int = 0, pass_fds=()):
    out = tmp_path / "out.txt"
    env = dict(os.environ, HB_SPAWN_TEST="yes")
    proc = spawn([sys.executable, "-c", CHILD, str(out), str(code)], env, pass_fds=pass_fds)
    proc.stdin.write(b"cfg line\n")
    proc.stdin.close()
    rc = proc.wait(30)
    return rc, eval(out.read_text())


def test_the_child_reads_its_stdin_sees_the_environment_and_reports_its_exit_code(tmp_path):
    rc, (data, fds, env) = _run(tmp_path, code=3)
    assert rc == 3
    assert data == b"cfg line\n" and env == "yes"


def test_no_descriptor_leaks_into_the_child_but_those_passed(tmp_path):
    leak_r, leak_w = os.pipe()
    keep = os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)
    os.set_inheritable(leak_r, True)          # as a descriptor a parent passed to us would be
    try:
        rc, (_, fds, _) = _run(tmp_path, pass_fds=(keep,))
        assert rc == 0
        assert keep in fds and leak_r not in fds and leak_w not in fds
        assert os.get_inheritable(keep) is False          # restored in the parent
    finally:
        for fd in (leak_r, leak_w, keep):
            os.close(fd)


def test_wait_times_out_and_kill_ends_the_child():
    proc = spawn([sys.executable, "-c", "import sys; sys.stdin.read()"], dict(os.environ))
    assert isinstance(proc, SpawnedProcess)
    try:
        assert proc.poll() is None
        with pytest.raises(subprocess.TimeoutExpired):
            proc.wait(0.05)                  # it waits for the end of its stdin
    finally:
        proc.kill()
        assert proc.wait(30) == -9 and proc.returncode == -9
        proc.stdin.close()


def test_a_missing_program_is_one_clear_error(tmp_path):
    missing = str(tmp_path / "no-such-python")
    with pytest.raises(OSError, match="no-such-python"):   # posix_spawn reports exec failures
        spawn([missing], dict(os.environ))
