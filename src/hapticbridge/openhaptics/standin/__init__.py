"""A stand-in libHD written in C, for tests and CI without the vendor driver.

    from hapticbridge.openhaptics.standin import build_standin, StandIn
    path = build_standin(tmpdir)              # compiles libhd_standin.c with cc
    hb.open(f"openhaptics:?lib={path}")       # the real shim, against the stand-in
    sim = StandIn(path)                       # its test hooks: arm, faults, torques

The C source (shipped as package data) documents the simulated arm, the
scheduler and the fault hooks. Device indices: 0 = "Default Device", 1 = "Device2".
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shlex
import shutil
import subprocess
import sys
from ctypes import POINTER, c_char_p, c_double, c_int, c_uint, c_ulong
from pathlib import Path
from typing import Sequence, Union

__all__ = ["build_standin", "StandIn", "SOURCE", "DEVICE_NAMES"]

SOURCE = Path(__file__).with_name("libhd_standin.c")
DEVICE_NAMES = ("Default Device", "Device2")


def _suffix() -> str:
    if sys.platform == "darwin":
        return ".dylib"
    if sys.platform == "win32":
        return ".dll"
    return ".so"


def build_standin(outdir: Union[str, os.PathLike], cc: str | None = None) -> str:
    """Compile the stand-in into ``outdir``; returns the shared library's path.

    Uses ``cc`` (or ``$CC``) with ``-shared -fPIC -O2 -pthread``. The file name
    carries a hash of the source, so a rebuilt source never reuses a stale
    library; an existing build of the same source is reused.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:12]
    target = out / f"libhd_standin_{digest}{_suffix()}"
    if target.exists():
        return str(target)
    compiler = shlex.split(cc or os.environ.get("CC") or "cc")
    if shutil.which(compiler[0]) is None:
        raise RuntimeError(f"no C compiler {compiler[0]!r} on PATH: the stand-in libHD needs one "
                           f"(install gcc or clang, or set CC)")
    tmp = target.with_name(target.name + f".{os.getpid()}.tmp")
    cmd = [*compiler, "-shared", "-fPIC", "-O2", "-pthread", "-o", str(tmp), str(SOURCE), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"building the stand-in libHD failed ({' '.join(cmd)}):\n{proc.stderr}")
    os.replace(tmp, target)
    return str(target)


_D3 = c_double * 3


class StandIn:
    """The stand-in's test hooks (``standin_*``), bound with argtypes.

    Angles are vendor radians (j0..j2, j2 absolute), torques mN·m in vendor
    signs; ``dev`` is the device index (0 or 1).
    """

    _PROTOS = {
        "standin_device_count": (c_int, []),
        "standin_device_name": (c_char_p, [c_int]),
        "standin_is_initialized": (c_int, [c_int]),
        "standin_reset": (None, []),
        "standin_set_joint_angles": (c_int, [c_int, POINTER(c_double)]),
        "standin_get_joint_angles": (c_int, [c_int, POINTER(c_double)]),
        "standin_get_joint_velocities": (c_int, [c_int, POINTER(c_double)]),
        "standin_set_path": (c_int, [c_int, POINTER(c_double), POINTER(c_double), POINTER(c_double)]),
        "standin_stop_path": (c_int, [c_int]),
        "standin_set_gimbal": (c_int, [c_int, POINTER(c_double)]),
        "standin_set_buttons": (c_int, [c_int, c_int]),
        "standin_set_inkwell": (c_int, [c_int, c_int]),
        "standin_set_garbage_joint_angles": (c_int, [c_int, c_int]),
        "standin_set_frozen_joint_angles": (c_int, [c_int, c_int]),
        "standin_set_calibration": (c_int, [c_int, c_uint, c_int]),
        "standin_inject_error": (c_int, [c_int, c_uint, c_int]),
        "standin_fail_init": (None, [c_uint, c_int]),
        "standin_get_last_torque": (c_int, [c_int, POINTER(c_double)]),
        "standin_get_applied_torque": (c_int, [c_int, POINTER(c_double)]),
        "standin_is_enabled": (c_int, [c_int, c_uint]),
        "standin_frames": (c_ulong, [c_int]),
        "standin_scheduler_running": (c_int, []),
        "standin_scheduler_rate": (c_double, []),
        "standin_active_callbacks": (c_int, []),
        "standin_get_timing": (c_int, [POINTER(c_double), POINTER(c_double), c_int]),
        "standin_clear_timing": (None, []),
        "standin_late_ticks": (c_ulong, []),
        "standin_init_locale": (c_char_p, []),
    }

    def __init__(self, path: str) -> None:
        self.path = path
        self.dll = ctypes.CDLL(path)
        for name, (restype, argtypes) in self._PROTOS.items():
            fn = getattr(self.dll, name)
            fn.restype, fn.argtypes = restype, argtypes
        self.c_servo_callback = self.dll.standin_c_servo_callback  # the benchmark's C baseline

    def reset(self) -> None:
        self.dll.standin_reset()

    def set_joint_angles(self, dev: int, j: Sequence[float]) -> None:
        self.dll.standin_set_joint_angles(dev, _D3(*j))

    def _read3(self, fn, dev: int) -> tuple[float, float, float]:
        """Three doubles a hook ``fn(dev, double[3])`` copies out."""
        out = _D3()
        fn(dev, out)
        return out[0], out[1], out[2]

    def joint_angles(self, dev: int = 0) -> tuple[float, float, float]:
        return self._read3(self.dll.standin_get_joint_angles, dev)

    def joint_velocities(self, dev: int = 0) -> tuple[float, float, float]:
        return self._read3(self.dll.standin_get_joint_velocities, dev)

    def set_path(self, dev: int, centre: Sequence[float], amp: Sequence[float],
                 freq_hz: Sequence[float]) -> None:
        """Scripted motion j_k(t) = centre_k + amp_k·sin(2π·freq_k·t)."""
        self.dll.standin_set_path(dev, _D3(*centre), _D3(*amp), _D3(*freq_hz))

    def stop_path(self, dev: int = 0) -> None:
        self.dll.standin_stop_path(dev)

    def set_gimbal(self, dev: int, g: Sequence[float]) -> None:
        self.dll.standin_set_gimbal(dev, _D3(*g))

    def set_buttons(self, dev: int, mask: int) -> None:
        self.dll.standin_set_buttons(dev, mask)

    def set_inkwell(self, dev: int, docked: bool) -> None:
        self.dll.standin_set_inkwell(dev, int(docked))

    def set_garbage_joint_angles(self, dev: int, on: bool) -> None:
        self.dll.standin_set_garbage_joint_angles(dev, int(on))

    def set_frozen_joint_angles(self, dev: int, on: bool) -> None:
        """Joint angles stuck at their present value while encoders keep moving."""
        self.dll.standin_set_frozen_joint_angles(dev, int(on))

    def set_calibration(self, dev: int, status: int, styles: int = 0) -> None:
        self.dll.standin_set_calibration(dev, status, styles)

    def inject_error(self, dev: int, code: int, internal: int = 0) -> None:
        self.dll.standin_inject_error(dev, code, internal)

    def fail_init(self, code: int, internal: int = 0) -> None:
        self.dll.standin_fail_init(code, internal)

    def last_torque(self, dev: int = 0) -> tuple[float, float, float]:
        """Joint torques (mN·m) commanded in the device's last frame."""
        return self._read3(self.dll.standin_get_last_torque, dev)

    def applied_torque(self, dev: int = 0) -> tuple[float, float, float]:
        """What the simulated motors apply (0 with force output off; clamped)."""
        return self._read3(self.dll.standin_get_applied_torque, dev)

    def is_enabled(self, dev: int, cap: int) -> bool:
        return self.dll.standin_is_enabled(dev, cap) == 1

    def is_initialized(self, dev: int) -> bool:
        return self.dll.standin_is_initialized(dev) == 1

    def frames(self, dev: int = 0) -> int:
        return int(self.dll.standin_frames(dev))

    def scheduler_running(self) -> bool:
        return bool(self.dll.standin_scheduler_running())

    def active_callbacks(self) -> int:
        return int(self.dll.standin_active_callbacks())

    def timing(self, max_ticks: int = 65536) -> tuple[list, list]:
        """The latest ticks' (periods, dispatch durations) in seconds, oldest first."""
        p, d = (c_double * max_ticks)(), (c_double * max_ticks)()
        n = self.dll.standin_get_timing(p, d, max_ticks)
        return list(p[:n]), list(d[:n])

    def clear_timing(self) -> None:
        self.dll.standin_clear_timing()

    def init_locale(self) -> str:
        """The LC_NUMERIC locale the last hdInitDevice ran under."""
        return (self.dll.standin_init_locale() or b"").decode()

    def late_ticks(self) -> int:
        return int(self.dll.standin_late_ticks())
