"""Start a helper process without holding the GIL while it starts.

``subprocess.Popen`` holds the GIL until the child has called exec (CPython
3.11 uses vfork or ``os.posix_spawn``, neither releases it; CPython 3.12
drops it around vfork, gh-104372): on a busy machine that is milliseconds in
which a servo thread of the same process cannot run. A ctypes call releases
the GIL, so ``spawn`` calls the C library's ``posix_spawn`` through ctypes,
with a Popen-like handle. Where that is not available it falls back to Popen.
"""
from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from typing import Optional

__all__ = ["spawn", "SpawnedProcess"]


class SpawnedProcess:
    """The part of ``subprocess.Popen`` the recorder uses: ``pid``, ``stdin`` (a binary
    file writing to the child's stdin), ``poll()``, ``wait(timeout)`` (s), ``kill()``,
    ``returncode``."""

    def __init__(self, pid: int, stdin, args: list) -> None:
        self.pid, self.stdin, self.args = pid, stdin, args
        self.returncode: Optional[int] = None

    def _reap(self, flags: int) -> Optional[int]:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, flags)
            except ChildProcessError:         # reaped elsewhere: its status is lost
                self.returncode = 255
                return self.returncode
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def poll(self) -> Optional[int]:
        return self._reap(os.WNOHANG)

    def wait(self, timeout: Optional[float] = None) -> int:
        if timeout is None:
            return self._reap(0)
        deadline = time.monotonic() + timeout
        delay = 0.0005
        while self.poll() is None:
            if time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(delay)
            delay = min(2 * delay, 0.02)
        return self.returncode

    def kill(self) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _libc():
    libc = ctypes.CDLL(None, use_errno=True)
    vp = ctypes.c_void_p
    libc.posix_spawn.argtypes = [ctypes.POINTER(ctypes.c_int), ctypes.c_char_p, vp, vp,
                                 ctypes.POINTER(ctypes.c_char_p), ctypes.POINTER(ctypes.c_char_p)]
    libc.posix_spawn.restype = ctypes.c_int
    libc.posix_spawn_file_actions_init.argtypes = [vp]
    libc.posix_spawn_file_actions_destroy.argtypes = [vp]
    libc.posix_spawn_file_actions_adddup2.argtypes = [vp, ctypes.c_int, ctypes.c_int]
    libc.posix_spawn_file_actions_addopen.argtypes = [vp, ctypes.c_int, ctypes.c_char_p, ctypes.c_int,
                                                      ctypes.c_uint]
    libc.posix_spawn_file_actions_addclose.argtypes = [vp, ctypes.c_int]
    return libc


def _inheritable_fds() -> list:
    """This process's inheritable descriptors above 2 (e.g. one a parent passed us), which
    a spawned child would otherwise inherit (Popen's close_fds closes them)."""
    out = []
    try:
        names = os.listdir("/dev/fd")
    except OSError:
        names = [str(fd) for fd in range(3, 256)]
    for name in names:
        fd = int(name)
        if fd > 2:
            try:
                if os.get_inheritable(fd):
                    out.append(fd)
            except OSError:       # the listing's own descriptor, already closed
                pass
    return out


_LIBC = None


def _c_strings(items) -> "ctypes.Array":
    return (ctypes.c_char_p * (len(items) + 1))(*items, None)


def spawn(args: list, env: dict, pass_fds=()) -> "SpawnedProcess | subprocess.Popen":
    """Run ``args`` (``args[0]`` an absolute path) with environment ``env``: stdin a
    pipe (``.stdin``), stdout /dev/null, stderr inherited, the descriptors
    ``pass_fds`` kept open, no other. The GIL is free while the child starts."""
    global _LIBC
    pass_fds = tuple(pass_fds)
    if os.name != "posix" or not os.path.isabs(args[0]):
        return _popen(args, env, pass_fds)
    try:
        if _LIBC is None:
            _LIBC = _libc()
        libc = _LIBC
    except (OSError, AttributeError):
        return _popen(args, env, pass_fds)
    r, w = os.pipe()                          # both close-on-exec; dup2 onto 0 clears it there
    actions = (ctypes.c_longlong * 64)()      # posix_spawn_file_actions_t (80 bytes in glibc)
    libc.posix_spawn_file_actions_init(actions)
    was = [os.get_inheritable(fd) for fd in pass_fds]
    try:
        for fd in pass_fds:
            os.set_inheritable(fd, True)
        if (libc.posix_spawn_file_actions_adddup2(actions, r, 0)
                or libc.posix_spawn_file_actions_addopen(actions, 1, os.devnull.encode(), os.O_WRONLY, 0)
                or any(libc.posix_spawn_file_actions_addclose(actions, fd)
                       for fd in _inheritable_fds() if fd not in pass_fds)):
            raise OSError(ctypes.get_errno(), "posix_spawn file actions failed")
        argv = _c_strings([os.fsencode(a) for a in args])
        envp = _c_strings([os.fsencode(k) + b"=" + os.fsencode(v) for k, v in env.items()])
        pid = ctypes.c_int(0)
        err = libc.posix_spawn(ctypes.byref(pid), os.fsencode(args[0]), actions, None, argv, envp)
    except BaseException:
        os.close(w)
        raise
    finally:
        libc.posix_spawn_file_actions_destroy(actions)
        os.close(r)
        for fd, inheritable in zip(pass_fds, was):
            os.set_inheritable(fd, inheritable)
    if err:
        os.close(w)
        raise OSError(err, f"cannot start {args[0]}: {os.strerror(err)}")
    return SpawnedProcess(pid.value, os.fdopen(w, "wb"), list(args))


def _popen(args: list, env: dict, pass_fds=()) -> subprocess.Popen:
    return subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, close_fds=True,
                            pass_fds=pass_fds, env=env)


if __name__ == "__main__":  # pragma: no cover - a manual check: python -m hapticbridge.recording.spawn
    p = spawn([sys.executable, "-c", "import sys; print(sys.stdin.read(), file=sys.stderr)"], dict(os.environ))
    p.stdin.write(b"hello from the parent")
    p.stdin.close()
    print("exit", p.wait(10))
