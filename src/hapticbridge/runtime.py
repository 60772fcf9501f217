"""Process-wide and per-thread runtime settings for real-time loops.

Process-wide, reference-counted (``_SETTINGS``): while a servo loop runs, the
cyclic garbage collector is collected, frozen and disabled, and the GIL switch
interval is lowered (``sys.setswitchinterval``); both are restored when the
last user leaves. Other real-time threads (the in-process firmware emulator)
take only the switch interval, through ``fast_switching``.

Per thread (applied by the thread itself): SCHED_FIFO and CPU pinning
(``apply_scheduling``; a refusal is reported, never raised), timer slack
(``set_timer_slack``), a short EEVDF slice (``request_short_slice``), and the
system-wide PM QoS CPU latency request (``CpuLatencyRequest``).
"""
from __future__ import annotations

import ctypes
import gc
import os
import sys
import threading
from typing import Any, Dict, List, Optional

__all__ = ["CpuLatencyRequest", "fast_switching", "request_short_slice", "set_timer_slack",
           "apply_scheduling", "sched_name", "current_sched_name", "SHORT_SLICE_NS"]


class _ProcessSettings:
    """Reference-counted gc freeze and switch interval (process-wide state).

    Servo loops take both; other real-time threads (the in-process firmware
    emulator) take only the switch interval, through ``fast_switching``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._gc_users = 0
        self._switch_users = 0
        self._gc_was_enabled = True
        self._old_switch = sys.getswitchinterval()

    def enter(self, switch_interval: Optional[float], freeze_gc: bool = True) -> None:
        """Take the settings: the switch interval at most ``switch_interval`` (s; None
        leaves it) and, with ``freeze_gc``, the gc collected, frozen and disabled."""
        with self._lock:
            if freeze_gc:
                if self._gc_users == 0:
                    self._gc_was_enabled = gc.isenabled()
                    gc.collect()
                    gc.freeze()
                    gc.disable()
                self._gc_users += 1
            if self._switch_users == 0:
                self._old_switch = sys.getswitchinterval()
            self._switch_users += 1
            if switch_interval is not None and switch_interval < sys.getswitchinterval():
                sys.setswitchinterval(switch_interval)

    def exit(self, freeze_gc: bool = True) -> None:
        """Give back what ``enter`` took; the last user restores the process's own values."""
        with self._lock:
            self._switch_users -= 1
            if self._switch_users == 0:
                sys.setswitchinterval(self._old_switch)
            if freeze_gc:
                self._gc_users -= 1
                if self._gc_users == 0:
                    gc.unfreeze()
                    if self._gc_was_enabled:
                        gc.enable()

    @property
    def users(self) -> int:
        """How many users hold the gc freeze."""
        return self._gc_users


_SETTINGS = _ProcessSettings()


class fast_switching:
    """While active, the GIL switch interval is at most ``interval`` (s), shared
    and reference-counted with the servo loops (restored when the last one ends)."""

    def __init__(self, interval: float = 1e-4) -> None:
        self.interval = interval
        self._active = False

    def __enter__(self) -> "fast_switching":
        if not self._active:
            _SETTINGS.enter(self.interval, freeze_gc=False)
            self._active = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._active:
            self._active = False
            _SETTINGS.exit(freeze_gc=False)


def set_timer_slack(ns: int) -> bool:
    """Linux: make this thread's sleeps wake within ``ns`` (prctl PR_SET_TIMERSLACK); True if set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return bool(libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


_set_timer_slack = set_timer_slack      # its former private name (the emulator, tools)


#: sched_setattr's syscall number by machine (the syscall has no libc wrapper)
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "arm64": 274, "riscv64": 274, "i686": 351, "i386": 351,
                  "armv7l": 380, "ppc64le": 355, "ppc64": 355, "s390x": 345}
SHORT_SLICE_NS = 100_000    # the shortest slice EEVDF grants (0.1 ms)


def request_short_slice(ns: int = SHORT_SLICE_NS) -> bool:
    """Linux ≥ 6.12: ask the scheduler (EEVDF) for a short slice for this SCHED_OTHER thread.

    ``sched_setattr``'s ``sched_runtime`` is a fair task's slice request; no privilege
    needed. A thread that wakes every period to run for a fraction of it then preempts
    a CPU-bound task when it wakes, instead of waiting for the end of that task's slice
    (0.7 ms × (1 + log2 CPUs), 1.4 ms on 2 CPUs): on a busy machine its wake-ups are
    late by a millisecond or more far less often. The policy and nice value are kept;
    a SCHED_FIFO thread is left alone; older kernels accept and ignore the request.
    True when the kernel took it."""
    if not sys.platform.startswith("linux"):
        return False
    import platform
    import struct
    nr = _SCHED_SETATTR.get(platform.machine())
    try:
        if nr is None or os.sched_getscheduler(0) != os.SCHED_OTHER:
            return False
        nice = os.getpriority(os.PRIO_PROCESS, 0)     # this thread's (Linux: per thread)
        # struct sched_attr: size, policy, flags, nice, priority, runtime, deadline, period
        attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQ", 48, os.SCHED_OTHER, 0, nice, 0,
                                                       int(ns), 0, 0), 48)
        return ctypes.CDLL(None, use_errno=True).syscall(nr, 0, attr, 0) == 0
    except (OSError, AttributeError, ValueError):
        return False


class CpuLatencyRequest:
    """Hold a Linux PM QoS CPU latency request (``/dev/cpu_dma_latency``) while open.

    With ``max_us=0`` idle CPUs stop entering halt/deep sleep states, which is
    what makes a sleeping servo thread wake up milliseconds late, notably in
    virtual machines (the vCPU halts and the hypervisor runs something else).
    This is what ``cyclictest`` does. It is system-wide and costs power on
    idle CPUs while held; it needs write access to the device (root). Use as
    a context manager or ``open()``/``close()``; ``error`` says why a request
    was refused (it never raises for that).
    """

    PATH = "/dev/cpu_dma_latency"

    def __init__(self, max_us: int = 0) -> None:
        if not isinstance(max_us, int) or max_us < 0:
            raise ValueError(f"max_us must be an int ≥ 0, got {max_us!r}")
        self.max_us = max_us
        self._fd: Optional[int] = None
        self.error: Optional[str] = None

    @property
    def active(self) -> bool:
        return self._fd is not None

    def open(self) -> bool:
        """Place the request; True when it is in force."""
        if self._fd is not None:
            return True
        try:
            fd = os.open(self.PATH, os.O_WRONLY)
        except OSError as exc:
            self.error = f"PM QoS request refused ({self.PATH}: {exc.strerror or exc})"
            return False
        try:
            os.write(fd, int(self.max_us).to_bytes(4, sys.byteorder, signed=True))
        except OSError as exc:
            os.close(fd)
            self.error = f"PM QoS request refused (write: {exc.strerror or exc})"
            return False
        self._fd = fd
        self.error = None
        return True

    def close(self) -> None:
        """Withdraw the request (the kernel drops it when the file closes). Idempotent."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> "CpuLatencyRequest":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- scheduler policy and CPU affinity of the calling thread -------------------------------

def sched_name(policy: int) -> str:
    """The name of a scheduling policy number ("SCHED_FIFO", …; else the number)."""
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE"):
        if getattr(os, name, None) == policy:
            return name
    return str(policy)


_sched_name = sched_name                # its former private name


def current_sched_name() -> str:
    """The calling thread's scheduling policy by name ("unknown" where it cannot be read)."""
    try:
        return sched_name(os.sched_getscheduler(0))
    except (AttributeError, OSError):
        return "unknown"


def apply_scheduling(*, cpu: Optional[int] = None, rt: bool = False, rt_priority: int = 50,
                     qos: Optional[CpuLatencyRequest] = None) -> Dict[str, Any]:
    """Apply a real-time thread's settings to the calling thread and say what took.

    ``cpu``: pin to that CPU; ``rt``: SCHED_FIFO at ``rt_priority``; ``qos``: a PM QoS
    request the caller has opened (only reported here); the timer slack is set to 1 µs.
    Returns {"sched", "cpu", "rt_error", "pm_qos"}: ``rt_error`` says what was refused
    (None when everything took); nothing is raised for a refusal."""
    info: Dict[str, Any] = {"sched": "SCHED_OTHER", "cpu": None, "rt_error": None,
                            "pm_qos": bool(qos is not None and qos.active)}
    problems: List[str] = []
    if qos is not None and not qos.active:
        problems.append(qos.error or "PM QoS request refused")
    try:
        info["cpu"] = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        pass
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            info["cpu"] = cpu
        except (AttributeError, OSError, ValueError) as exc:
            problems.append(f"pinning to CPU {cpu} refused: {exc}")
    if rt:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except AttributeError:
            problems.append("SCHED_FIFO is not available on this platform")
        except (OSError, ValueError) as exc:
            problems.append(f"SCHED_FIFO refused ({exc}); it needs CAP_SYS_NICE or an rtprio "
                            f"limit (ulimit -r / limits.conf)")
    info["sched"] = current_sched_name()
    set_timer_slack(1000)
    if problems:
        info["rt_error"] = "; ".join(problems)
    return info
