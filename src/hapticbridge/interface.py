"""The one declared device interface: what ``hb.open(url)`` returns, in thread and process mode.

``Device`` (thread mode) and ``ProcessDevice`` (``process=True``) both implement
every member below with the same parameters; tests/test_device_interface.py
checks that (inspect.signature), so neither can drift from it. Annotate with
``hb.DeviceInterface`` for code that takes either, ``hb.Device`` for thread mode
(which also has ``add_tap``, ``remove_tap``, ``add_input``, ``remove_input`` and its parts:
transport, controller…).
Units: SI in the base frame (m, m/s, rad, rad/s, N, N·m, s).
"""
from __future__ import annotations

from typing import Any, Callable, Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from .model import DeviceModel
from .types import DeviceInfo, DeviceState, Limits

__all__ = ["DeviceInterface", "MEMBERS"]


@runtime_checkable
class DeviceInterface(Protocol):
    """One haptic device (see the README's Python API for the contract of each member)."""

    @property
    def model(self) -> DeviceModel:
        """The device model (link lengths, limits)."""

    # -- life cycle -------------------------------------------------------------
    @property
    def clock(self) -> str:
        """"host", "virtual" (lock-step), "device" or "callback"."""

    @property
    def lockstep(self) -> bool:
        """Whether device time advances only inside ``run`` (a virtual clock)."""

    def start(self) -> Any:
        """Start the servo loop (no-op in lock-step); returns the device."""

    def stop(self) -> None:
        """Stop the servo loop, zero force."""

    def close(self) -> None:
        """Stop, zero the force, close the transport; idempotent."""

    def __enter__(self) -> Any: ...

    def __exit__(self, *exc: Any) -> None: ...

    def run(self, seconds: float) -> DeviceState:
        """Block until ``seconds`` of device time have passed; the state at the end."""

    # -- reading ----------------------------------------------------------------
    def state(self) -> DeviceState:
        """A consistent snapshot of the latest tick."""

    def measured_js(self) -> np.ndarray:
        """Joint angles (rad)."""

    def measured_jv(self) -> np.ndarray:
        """Joint velocities (rad/s)."""

    def measured_jf(self) -> np.ndarray:
        """Joint torques sent at the last tick (N·m)."""

    def measured_cp(self) -> np.ndarray:
        """Tip position (m)."""

    def measured_cv(self) -> np.ndarray:
        """Tip velocity (m/s)."""

    def measured_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (m) and stylus quaternion (x, y, z, w)."""

    def measured_cf(self) -> np.ndarray:
        """Tip force commanded at the last tick, after safety (N)."""

    @property
    def buttons(self) -> int:
        """Button bitmask of the latest tick."""

    @property
    def time(self) -> float:
        """Device time of the latest tick (s)."""

    @property
    def fault(self) -> Optional[str]:
        """The latched fault, or None."""

    def clear_fault(self) -> None:
        """Clear a latched fault (back in free mode)."""

    # -- commanding (any thread; effective at the next tick) ----------------------
    def servo_cf(self, force: Sequence[float]) -> None:
        """A tip force (N)."""

    def servo_cp(self, position: Sequence[float], stiffness: Optional[float] = None,
                 damping: Optional[float] = None, clamp: bool = False, **options: Any) -> None:
        """Cartesian impedance to ``position`` (m)."""

    def servo_jp(self, q: Sequence[float], kp: Optional[float] = None, kd: Optional[float] = None,
                 **options: Any) -> None:
        """Joint PD to ``q`` (rad)."""

    def servo_jf(self, torque: Sequence[float]) -> None:
        """Joint torques (N·m)."""

    def free(self) -> None:
        """No force."""

    def hold(self) -> None:
        """Hold the present pose."""

    def on_tick(self, fn: Optional[Callable[..., Any]]) -> None:
        """``fn(view)`` every tick on the servo thread (a ServoView); None removes it."""

    # -- information --------------------------------------------------------------
    def stats(self) -> dict:
        """Servo timing statistics."""

    def info(self) -> DeviceInfo:
        """Identity of the device."""

    def record(self, path: Any, **options: Any) -> Any:
        """Record every tick to an MCAP file (a context manager)."""

    def serve(self, *, listen: Sequence[str] = (), connect: Sequence[str] = (), namespace: str = "/omni",
              domain: Optional[int] = None, zenoh_config: Optional[str] = None,
              tls_ca: Optional[str] = None, tls_cert: Optional[str] = None, tls_key: Optional[str] = None,
              rate: Optional[float] = None, decimation: Optional[dict] = None,
              command_timeout: Optional[float] = 0.05, ramp: float = 0.02,
              node_name: str = "hapticbridge", commands: bool = True, insecure: bool = False,
              command_subjects: Sequence[str] = (), ros2dds: bool = False) -> Any:
        """Serve the device on Zenoh (CRTK topics in ROS 2 form, remote commands); a Server."""

    @property
    def limits(self) -> Limits:
        """The command limits: max_force (N), max_stiffness (N/m), max_damping (N·s/m)."""

    @property
    def simulator(self) -> Any:
        """The simulated arm of a ``mock://`` device (thread mode), else None."""


#: the names every implementation provides (the Protocol's members)
MEMBERS: tuple[str, ...] = tuple(sorted(
    n for n in vars(DeviceInterface)
    if (not n.startswith("_") or n in ("__enter__", "__exit__"))
    and n not in ("_is_protocol", "_is_runtime_protocol")))
