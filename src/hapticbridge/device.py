"""The public facade: ``hb.open(url)`` → Device.

A Device owns one transport, its calibration, estimator, controller, safety
and servo loop, and exposes the contract of the README: start/stop/close,
run, state and measured_*, servo_* commands, on_tick, stats. It is
thread-safe and a context manager that always leaves zero force on exit.
"""
from __future__ import annotations

import inspect
import math
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, NoReturn, Optional, Sequence, Union

import numpy as np

from .calibration import Calibration
from .control import Controller
from . import cleanup
from .errors import CommandError, DeviceLost, HapticBridgeError, URLError
from .estimation import JointEstimator
from .model import MODELS, OMNI, DeviceModel
from .pipeline import Pipeline
from .safety import FaultKind, Safety
from .servo import ServoLoop
from .transports.base import Clock, Transport, parse_url, transport_class
from .types import DeviceInfo, DeviceState, Limits, _ro
from .view import (CP_ACCEPTED, JP_ACCEPTED, ServoView, TickView, check_options, command_cf,
                   command_cp, command_jf, command_jp)

if TYPE_CHECKING:
    import os

    from .interface import DeviceInterface

__all__ = ["Device", "open_device", "MODELS", "ServoView", "TickView"]


def closed_error(url: str, call: str) -> HapticBridgeError:
    """The one error of a call on a closed device (thread and process mode)."""
    return HapticBridgeError(f"the device is closed: {call} needs an open device ({url!r}; "
                             f"open it again with hb.open)")


def record_options() -> tuple:
    """The keyword options of ``record()`` (the Recorder's; imported when first asked)."""
    from .record import Recorder
    return tuple(n for n, p in inspect.signature(Recorder).parameters.items() if p.kind is p.KEYWORD_ONLY)



def _model_from(url_model: Optional[str], model: Optional[DeviceModel]) -> DeviceModel:
    if model is not None:
        return model
    if url_model is None:
        return OMNI
    try:
        return MODELS[url_model.lower()]
    except KeyError:
        raise URLError(f"unknown device model {url_model!r}; known: {', '.join(MODELS)}") from None


class Device:
    """One haptic device behind a transport. Create it with ``hb.open(url)``.

    Units: SI in the base frame (m, m/s, rad, rad/s, N, N·m, s). Commands
    (``servo_*``) may be called from any thread; they take effect at the
    next servo tick. ``on_tick`` callbacks run on the servo thread (in
    lock-step, the thread that calls ``run``).
    """

    def __init__(self, transport: Transport, *, model: DeviceModel = OMNI,
                 calibration: Optional[Calibration] = None, rate_hz: float = 1000.0,
                 estimator: str = "steady", rt: bool = False, cpu: Optional[int] = None,
                 max_force: Optional[float] = None, read_timeout: Optional[float] = None,
                 user_budget_s: Optional[float] = None) -> None:
        if not (math.isfinite(rate_hz) and 10.0 <= rate_hz <= 10000.0):
            raise CommandError(f"rate_hz must be between 10 and 10000 Hz, got {rate_hz!r}")
        self.transport = transport
        self.model = model
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.rt, self.cpu = rt, cpu
        transport.configure(self.rate_hz)
        transport.open()
        try:
            self.calibration = calibration or Calibration.for_transport(transport)
            if user_budget_s is None:   # 0.5 ms; none in lock-step, where a wall-clock budget
                user_budget_s = 1e6 if transport.clock == Clock.VIRTUAL else 0.0005   # breaks determinism
            self.safety = Safety(model, max_force=max_force, user_budget_s=user_budget_s)
            self.controller = Controller(model, dt=self.period)
            self.estimator = JointEstimator(dt=self.period, model=model, mode=estimator)
            if read_timeout is None:
                read_timeout = max(0.05, 50 * self.period)
            self.pipeline = Pipeline(transport, model, self.calibration, self.estimator,
                                     self.controller, self.safety, read_timeout=read_timeout)
            idle = self.pipeline.between_ticks if transport.works_between_ticks() else None
            self.loop = ServoLoop(self.pipeline.step, period=self.period, rt=rt, cpu=cpu,
                                  on_error=self._on_loop_error, idle=idle)
            if transport.clock == Clock.DEVICE:   # periods between frames, compute without the wait
                self.pipeline.on_sample = self.loop.mark_sample
            transport.on_fault = self._on_transport_fault
            # the first sample now, before any tick: state() is a reading from the start
            self.pipeline.prime()
        except BaseException:
            transport.close()
            raise
        self._lock = threading.RLock()
        # held while a command is set (local methods, and a Server's compare-and-set: its
        # watchdog never overwrites a local command, nor takes one for the remote's)
        self._command_lock = threading.RLock()
        self._started = False
        self._closed = False
        self._servers: list = []     # net.server.Server instances serving this device (closed first)
        cleanup.track(self, "device", Device.close)    # closed (force zeroed) at interpreter exit

    # -- life cycle -----------------------------------------------------------
    @property
    def clock(self) -> Clock:
        """The transport's clock: Clock.HOST, VIRTUAL (lock-step), DEVICE or CALLBACK (a str)."""
        return Clock(self.transport.clock)

    @property
    def lockstep(self) -> bool:
        return self.transport.clock == Clock.VIRTUAL

    def start(self) -> "Device":
        """Start the servo loop (no-op in lock-step, where ``run`` drives time)."""
        with self._lock:
            self._check_open("start()")
            if self._started:
                return self
            clock = self.clock
            if clock in (Clock.HOST, Clock.DEVICE):
                self.loop.start_thread(clock)
            elif clock is Clock.CALLBACK:
                tick: Callable[..., Any] = self.loop.external(self.pipeline.process)
                try:
                    self.transport.start_clock(tick)
                except BaseException:
                    self.loop.stop()     # undo the loop's process-wide settings
                    raise
            self._started = True
            return self

    def stop(self) -> None:
        """Stop the servo loop and leave the motors at zero."""
        with self._lock:
            if not self._started:
                return
            clock = self.clock
            try:
                if clock is Clock.CALLBACK:
                    try:
                        self.transport.stop_clock()
                    finally:
                        self.loop.stop()      # restores gc and the switch interval
                elif clock in (Clock.HOST, Clock.DEVICE):
                    self.loop.stop()
            finally:
                self._started = False
                self.controller.free()
                try:
                    self.pipeline.zero_output()
                except Exception:  # noqa: BLE001 - the device may be gone; nothing more to zero
                    pass

    def close(self) -> None:
        """Stop, zero the force and close the transport. Idempotent."""
        with self._lock:
            if self._closed:
                return
            for server in list(self._servers):   # remote commanders first: they stop commanding
                try:
                    server.close()
                except Exception:  # noqa: BLE001 - a close must finish
                    pass
            try:
                self.stop()
                try:
                    self.pipeline.zero_output()
                except Exception:  # noqa: BLE001
                    pass
            finally:
                try:      # the reads stay those at close (state, measured_*, fault, stats)
                    self._final_stats = self._live_stats()
                except Exception as exc:  # noqa: BLE001 - a close must finish
                    self._final_stats = {"fault": self.safety.fault, "clock": self.clock,
                                         "error": f"no statistics at close: {type(exc).__name__}: {exc}"}
                self._closed = True
                cleanup.untrack(self)
                self.transport.close()

    def __enter__(self) -> "Device":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_open(self, call: str = "this call") -> None:
        """HapticBridgeError once the device is closed: commands, run/start, callbacks
        (on_tick, add_tap) and record() need an open device (the same in process mode);
        the reads (state, measured_*, fault, buttons, stats: frozen at close), info(),
        close(), stop() and the clean-ups remove_tap() and on_tick(None) do not."""
        if self._closed:
            raise closed_error(self.transport.url.text, call)

    def run(self, seconds: float) -> DeviceState:
        """Block until ``seconds`` of DEVICE time have passed (starts the loop if
        needed); in lock-step this runs the ticks in the calling thread, as fast
        as the CPU allows. Returns the state at the end."""
        if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds >= 0):
            raise CommandError(f"run() takes a finite, non-negative number of seconds, got {seconds!r}")
        self._check_open("run()")
        if self.lockstep:
            self._started = True
            n = int(round(seconds * self.rate_hz))
            if n:
                self.loop.run_virtual(n)
            return self.state()
        self.start()
        p = self.pipeline
        t_end = p.t + seconds
        wall_deadline = time.monotonic() + 2.0 * seconds + 2.0
        watch = self._progress_watch()
        # sleep through most of it unnotified (a notification every tick costs the servo
        # thread a futex wake-up), then wait for the ticks at the end
        speed = None      # device seconds per wall second (a replay may run faster), measured
        while True:
            t_dev, t_wall = p.t, time.monotonic()
            remaining = t_end - t_dev
            fast = 1.0 if speed is None or speed < 1.0 else speed
            if remaining < 20.0 * self.period * fast or t_wall > wall_deadline:
                break       # the last ~20 ticks: wait for them (notified)
            wait = 0.002 if speed is None else (remaining - 10.0 * self.period * fast) / fast
            time.sleep(min(0.05, wait))
            now = time.monotonic()
            if now > t_wall and p.t > t_dev:
                speed = (p.t - t_dev) / (now - t_wall)
            watch(now)
        p.wait_until(t_end, wall_deadline, watch)
        return self.state()

    def _progress_watch(self) -> Callable[[float], None]:
        """A check for ``run``: ``watch(now)`` raises DeviceLost once no tick has
        happened for 1 s of wall-clock time (monotonic seconds)."""
        p = self.pipeline
        last = [p.tick, time.monotonic()]

        def watch(now: float) -> None:
            if p.tick != last[0]:
                last[0], last[1] = p.tick, now
            elif now - last[1] > 1.0:
                raise DeviceLost(f"no servo tick for 1 s while running {self.transport.url.text!r}"
                                 f" (fault: {self.safety.fault})"
                                 ) from getattr(self.transport, "callback_error", None)
        return watch

    # -- reading --------------------------------------------------------------
    def state(self) -> DeviceState:
        """A consistent snapshot of the latest tick (SI units, base frame); once closed,
        the state at close (force and torque zeroed)."""
        p = self.pipeline
        with p.lock:   # copy plain floats under the lock; build arrays after releasing it
            o = p.observer      # the tick's scalars
            t, tick, buttons, fault, mode = o.t, o.tick, o.buttons, self.safety.fault, self.controller.mode
            measured = p.measured
            q, qd, pos, vel, g, f, tq, quat, raw = (tuple(p.q), tuple(p.qd), tuple(p.p), tuple(p.v),
                                                    tuple(p.gimbal), tuple(p.force), tuple(p.torque),
                                                    tuple(p.quat), tuple(p.raw))
        return DeviceState(t=t, tick=tick, q=_ro(q), qd=_ro(qd), position=_ro(pos), velocity=_ro(vel),
                           gimbal=_ro(g), buttons=int(buttons), force=_ro(f), torque=_ro(tq),
                           fault=fault, orientation=_ro(quat), raw=_ro(raw), mode=mode, measured=measured)

    def measured_js(self) -> np.ndarray:
        """Joint angles θ1, θ2, θ3 (rad; θ3 absolute from the horizontal)."""
        with self.pipeline.lock:
            values = tuple(self.pipeline.q)
        return _ro(values)

    def measured_jv(self) -> np.ndarray:
        """Joint velocities (rad/s)."""
        with self.pipeline.lock:
            values = tuple(self.pipeline.qd)
        return _ro(values)

    def measured_jf(self) -> np.ndarray:
        """Joint torques sent to the motors at the last tick (N·m)."""
        with self.pipeline.lock:
            values = tuple(self.pipeline.torque)
        return _ro(values)

    def measured_cp(self) -> np.ndarray:
        """Tip (gimbal centre) position (m, base frame)."""
        with self.pipeline.lock:
            values = tuple(self.pipeline.p)
        return _ro(values)

    def measured_cv(self) -> np.ndarray:
        """Tip velocity (m/s, base frame)."""
        with self.pipeline.lock:
            values = tuple(self.pipeline.v)
        return _ro(values)

    def measured_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Full stylus pose: (position (3,) m, orientation quaternion (x, y, z, w)), base frame."""
        with self.pipeline.lock:
            pos, quat = tuple(self.pipeline.p), tuple(self.pipeline.quat)
        return _ro(pos), _ro(quat)

    def measured_cf(self) -> np.ndarray:
        """The tip force commanded at the last tick, after safety (N, base frame)."""
        with self.pipeline.lock:
            values = tuple(self.pipeline.force)
        return _ro(values)

    @property
    def buttons(self) -> int:
        """The stylus buttons of the latest tick (bitmask)."""
        return int(self.pipeline.observer.buttons)

    @property
    def time(self) -> float:
        """Device time of the latest tick (s); once closed, at close. Cheap: a clock for
        code beside the loop (a teleop link's device-time impairment, a progress line)."""
        return float(self.pipeline.observer.t)

    @property
    def limits(self) -> Limits:
        """The command limits: max_force (N, every force is clamped to it), max_stiffness
        (N/m) and max_damping (N·s/m), the largest gains servo_cp takes."""
        ctl = self.controller
        return Limits(float(self.safety.max_force), float(ctl.max_stiffness), float(ctl.max_damping))

    @property
    def simulator(self) -> Any:
        """The simulated arm behind a ``mock://`` device (its physics: ``tip_position()``,
        ``tip_velocity()``, ``set_hand(hand)``, ``external_force``), for demos and tests;
        None for a real device or a replay."""
        return getattr(self.transport, "sim", None)

    @property
    def fault(self) -> Optional[str]:
        """The latched fault, or None."""
        return self.safety.fault

    def clear_fault(self) -> None:
        """Clear a latched fault; the device comes back in ``free`` mode (zero force)."""
        self._check_open("clear_fault()")
        with self._command_lock:
            self.pipeline.clear_fault()

    # -- commanding -----------------------------------------------------------
    # the commands' checks and calls are view.py's command_*, shared with the ServoView
    def servo_cf(self, force: Sequence[float]) -> None:
        """Command a tip force (N, base frame), clamped to the device's limit."""
        self._check_open("servo_cf()")
        with self._command_lock:
            command_cf(self.controller, self.safety, force)

    def servo_cp(self, position: Sequence[float], stiffness: Optional[float] = None,
                 damping: Optional[float] = None, clamp: bool = False, **options) -> None:
        """Move the tip to ``position`` (m, base frame) with a Cartesian impedance
        (``stiffness`` N/m, ``damping`` N·s/m; defaults within the nominal limits).

        Unreachable targets raise hb.UnreachableError (or, with ``clamp=True``,
        are projected onto the reachable set; ``clamp`` is a bool, anything else,
        0 and 1 too, is CommandError). Further ``options`` go to
        ``Controller.set_cp``: ``velocity`` (m/s feed-forward), ``speed`` and
        ``accel`` (approach limits), ``joint_stiffness``, ``joint_damping``; another
        option raises CommandError naming the accepted ones."""
        self._check_open("servo_cp()")
        with self.pipeline.lock:   # the present angles pick θ1 on the base axis (none before a reading)
            hint = tuple(self.pipeline.q) if self.pipeline.measured else None
        with self._command_lock:
            command_cp(self.controller, self.safety, position, hint, stiffness, damping, clamp, options)

    def servo_jp(self, q: Sequence[float], kp: Optional[float] = None, kd: Optional[float] = None,
                 **options) -> None:
        """Joint PD to the angles ``q`` (rad; θ3 absolute); ``kp`` N·m/rad, ``kd`` N·m·s/rad.
        Further ``options`` go to ``Controller.set_jp`` (``clamp``, ``velocity``, ``speed``, ``accel``);
        another option raises CommandError naming the accepted ones."""
        self._check_open("servo_jp()")
        with self._command_lock:
            command_jp(self.controller, self.safety, q, kp, kd, options)

    def servo_jf(self, torque: Sequence[float]) -> None:
        """Command joint torques directly (N·m), clamped to the motor limits."""
        self._check_open("servo_jf()")
        with self._command_lock:
            command_jf(self.controller, self.safety, torque)

    def free(self) -> None:
        """No force: the stylus moves freely."""
        self._check_open("free()")
        with self._command_lock:
            self.controller.free()

    def hold(self) -> None:
        """Hold the present pose."""
        self._check_open("hold()")
        with self.pipeline.lock:   # before the first tick: wherever that tick finds the arm
            q = tuple(self.pipeline.q) if self.pipeline.tick else None
        with self._command_lock:
            self.controller.hold(q)

    def on_tick(self, fn: Optional[Callable[[ServoView], Any]]) -> None:
        """Call ``fn(view)`` every tick on the servo thread; it returns a tip
        force (3 finite real numbers, N, base frame: a list, tuple or array) added
        to the command, or None. An exception, anything else returned (a str, a
        dict, NaN…) or repeated overruns latch a fault. ``view`` (a ServoView)
        reads the tick (the fields of DeviceState, live lists valid during the
        call) and commands: ``view.servo_cf/servo_cp/servo_jp/servo_jf/hold/free``
        are effective this tick (the Device's checks, FaultError while faulted).
        ``None`` removes the callback (also on a closed device: a clean-up)."""
        if fn is not None:
            self._check_open("on_tick()")
            if not callable(fn):
                raise CommandError(f"on_tick takes a callable or None, got {fn!r}")
        self.pipeline.user_fn = fn

    def add_tap(self, fn: Callable[[TickView], Any]) -> None:
        """Observe every tick on the servo thread, after its output is written:
        ``fn(view)``, ``view`` the read-only TickView (no commands; live lists valid
        during the call). An exception is counted in stats()["errors"], never stops the servo."""
        self._check_open("add_tap()")
        self.pipeline.add_tap(fn)

    def remove_tap(self, fn: Callable[[TickView], Any]) -> None:
        """Stop calling ``fn`` (also on a closed device: a clean-up)."""
        self.pipeline.remove_tap(fn)

    def add_input(self, fn: Callable[[], Any]) -> None:
        """Call ``fn()`` on the servo thread each tick, once the sample is read and before the
        controller runs: where a command from elsewhere is taken (a served device waits there,
        briefly, for a remote command in flight). An exception is counted in stats()["errors"],
        never stops the servo."""
        self._check_open("add_input()")
        self.pipeline.add_input(fn)

    def remove_input(self, fn: Callable[[], Any]) -> None:
        """Stop calling ``fn`` (also on a closed device)."""
        self.pipeline.remove_input(fn)

    # -- information ----------------------------------------------------------
    def stats(self) -> dict:
        """Servo timing statistics (see the README for the keys); once closed, those at close."""
        if self._closed:
            return dict(self._final_stats)
        return self._live_stats()

    def _live_stats(self) -> dict:
        s = self.loop.stats()
        p = self.pipeline
        s.update(p.compute_stats())
        s.update(read_timeouts=p.read_timeouts, user_overruns=self.safety.user_overruns,
                 errors=p.errors, fault=self.safety.fault, clock=self.clock)
        return s

    def info(self) -> DeviceInfo:
        return self.transport.info()

    def record(self, path, **options):
        """Record every tick to an MCAP file (a context manager); see hapticbridge.record."""
        self._check_open("record()")
        from .record import Recorder
        check_options("record", options, record_options())
        return Recorder(self, path, **options)

    def serve(self, *, listen: Sequence[str] = (), connect: Sequence[str] = (), namespace: str = "/omni",
              domain: Optional[int] = None, zenoh_config: Optional[str] = None,
              tls_ca: Optional[str] = None, tls_cert: Optional[str] = None, tls_key: Optional[str] = None,
              rate: Optional[float] = None, decimation: Optional[dict] = None,
              command_timeout: Optional[float] = 0.05, ramp: float = 0.02,
              node_name: str = "hapticbridge", commands: bool = True, insecure: bool = False,
              command_subjects: Sequence[str] = (), ros2dds: bool = False) -> Any:
        """Serve this device on Zenoh (the CRTK topics in ROS 2 form, the native state stream,
        remote commands with a watchdog): a ``net.server.Server``, closed with the device.
        ``listen``/``connect``: Zenoh endpoints; ``rate`` (Hz) or ``decimation`` ({topic: n}):
        fewer samples than the servo rate; ``command_timeout`` (s): a remote servo_* stream
        silent this long is ramped to zero force over ``ramp`` (s), then freed; ``insecure``: allow
        plaintext links off this machine; ``command_subjects``: the TLS certificate common names
        allowed to command (Zenoh access control); ``ros2dds``: also publish and take the CRTK
        topics on the plain keys zenoh-bridge-ros2dds routes (``omni/measured_cp``), for a
        DDS-based ROS 2 behind that bridge. See docs/network.md."""
        self._check_open("serve()")
        from .net.server import serve_device
        return serve_device(self, listen=listen, connect=connect, namespace=namespace, domain=domain,
                            zenoh_config=zenoh_config, tls_ca=tls_ca, tls_cert=tls_cert, tls_key=tls_key,
                            rate=rate, decimation=decimation, command_timeout=command_timeout, ramp=ramp,
                            node_name=node_name, commands=commands, insecure=insecure,
                            command_subjects=tuple(command_subjects), ros2dds=ros2dds)

    # what a Server (net/server.py) reads of the controller, through the facade
    def _active_command(self) -> Any:
        """The controller's active command (a target object, compared by identity: the remote
        commander's watchdog ramps down only a command the remote set)."""
        return self.controller.command

    def _default_gains(self) -> dict:
        """servo_cp's and servo_jp's default gains (the watchdog scales them toward 0)."""
        c = self.controller
        return {"stiffness": c.cp_stiffness, "damping": c.cp_damping,
                "joint_stiffness": c.cp_joint_stiffness, "joint_damping": c.cp_joint_damping,
                "kp": c.jp_kp, "kd": c.jp_kd}

    def _on_transport_fault(self, exc: BaseException) -> None:
        self.safety.latch(FaultKind.DEVICE, f"device fault: {type(exc).__name__}: {exc}")

    def _on_loop_error(self, exc: BaseException) -> bool:
        self.safety.latch(FaultKind.INTERNAL, f"servo loop error: {type(exc).__name__}: {exc}")
        try:
            self.pipeline.zero_output()
        except Exception:  # noqa: BLE001
            pass
        return True

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"fault={self.safety.fault!r}"
        return f"<Device {self.transport.url.text!r} clock={self.clock} {state}>"


def open_device(url: str = "mock://", *, model: Optional[DeviceModel] = None,
                calibration: Union[Calibration, str, "os.PathLike[str]", None] = None,
                rate_hz: Optional[float] = None, estimator: str = "steady", rt: bool = False,
                cpu: Optional[int] = None, process: bool = False, max_force: Optional[float] = None,
                start_timeout: Optional[float] = None, **unknown: NoReturn) -> "DeviceInterface":
    """Open the device at ``url`` (see the README for schemes and options).

    ``model``: the DeviceModel (default the URL's ``model=``, else the OMNI);
    ``rate_hz``: the servo rate (Hz); default the URL's own (``openhaptics:?rate=500``), else 1000;
    ``calibration``: a Calibration or a path to a JSON/TOML calibration file;
    ``estimator``: the joint estimator's mode; ``rt``, ``cpu``: SCHED_FIFO and the CPU of the
    servo thread; ``max_force`` (N): below the model's limit; ``process=True`` runs the servo
    loop in its own process (``start_timeout`` s to wait for it, default 30). An unknown
    keyword is a CommandError (and a type checker's error: ``**unknown`` takes nothing).
    Returns a Device (thread mode) or a ProcessDevice: both are DeviceInterfaces.
    ``zenoh:/NAMESPACE?connect=ENDPOINT`` opens a device served by another process
    (hapticbridge.net.remote.RemoteDevice, also a DeviceInterface; only ``model`` applies).
    """
    if isinstance(url, str) and url.strip().lower().startswith("zenoh:"):
        from .net.remote import open_remote       # zenoh loads when its session opens
        return open_remote(url, model=model, calibration=calibration, rate_hz=rate_hz, estimator=estimator,
                           rt=rt, cpu=cpu, process=process, max_force=max_force,
                           start_timeout=start_timeout, **unknown)
    if process:
        parsed = parse_url(url)       # a bad URL or option: URLError before the servo process starts
        transport_class(parsed.scheme).parse_options(parsed)
        from .process_device import ProcessDevice
        extra: dict = {} if start_timeout is None else {"start_timeout": start_timeout}
        return ProcessDevice(url, model=model, calibration=calibration, rate_hz=rate_hz,
                             estimator=estimator, rt=rt, cpu=cpu, max_force=max_force, **extra,
                             **unknown)
    parsed = parse_url(url)
    mdl = _model_from(parsed.get("model"), model)
    transport = transport_class(parsed.scheme)(parsed, mdl)
    bad = sorted(unknown) + ([] if start_timeout is None else ["start_timeout"])  # process mode's
    if bad:
        raise CommandError(f"unknown option(s) for open(): {', '.join(sorted(bad))}")
    cal = calibration
    if cal is not None and not isinstance(cal, Calibration):
        cal = Calibration.for_transport(transport, path=cal)
    if rate_hz is None:
        rate_hz = transport.url_rate_hz or 1000.0
    return Device(transport, model=mdl, calibration=cal, rate_hz=rate_hz, estimator=estimator,
                  rt=rt, cpu=cpu, max_force=max_force)
