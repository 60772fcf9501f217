"""One servo tick, end to end: transport → calibration → estimator → kinematics
→ controller (+ user tick) → safety → calibration⁻¹ → transport.

Everything here runs on the servo thread 1000 times a second, so it is plain
floats on preallocated lists: nothing allocated in a tick outlives it. The
per-tick values are attributes updated in place (SI, base frame); the code
beside the tick sees them through the servo-thread views of view.py: ``on_tick``
callbacks get a ServoView (reads, and commands effective this tick), taps a
read-only TickView (the recorder, the teleop I/O wake-up), neither the Pipeline.
"""
from __future__ import annotations

import threading
from math import nan
from time import monotonic, perf_counter_ns
from typing import Any, Callable, Optional

from .calibration import Calibration
from .control import Controller
from .errors import DeviceFault, DeviceLost
from .estimation import JointEstimator
from .kinematics import fk_jacobian_fast
from .model import DeviceModel
from .safety import FaultKind, Safety
from .timing import Histogram
from .transports.base import Transport
from .types import MotorCommand, RawSample

__all__ = ["Pipeline", "TickView", "ServoView"]

#: the bridge's own per-tick work is histogrammed in 0.1 µs bins up to 1 ms
_BIN_NS = 100
_BINS = 10000

from .stylus import stylus_quaternion_continuous
from .view import ServoView, TickView


def _scalar(name: str, doc: str) -> Any:
    """A Pipeline attribute kept in its TickView ``observer`` (one place for the tick's scalars)."""
    return property(lambda self: getattr(self.observer, name),
                    lambda self, value: setattr(self.observer, name, value), doc=doc)


class Pipeline:
    """The tick of one device. Build it once; call ``step()`` (own clock) or
    ``process(sample, cmd)`` (callback clocks) every servo period."""

    def __init__(self, transport: Transport, model: DeviceModel, calibration: Calibration,
                 estimator: JointEstimator, controller: Controller, safety: Safety,
                 *, read_timeout: float = 0.05, stale_limit: int = 20) -> None:
        self.transport = transport
        self.model = model
        self.calibration = calibration
        self.estimator = estimator
        self.controller = controller
        self.safety = safety
        self.read_timeout = read_timeout
        #: callback clocks (the vendor scheduler calls us whatever the device did): consecutive
        #: ticks without a fresh sample before the link is declared lost; 0 = no check
        self.stale_limit = stale_limit if transport.clock == "callback" else 0
        self.stale = 0
        self.lock = threading.RLock()
        self._acquire, self._release = self.lock.acquire, self.lock.release   # the tick's: no ``with``
        self.tick_event = threading.Condition(self.lock)
        self.waiting = 0        # threads waiting on tick_event (wait_until)
        # per-tick values, updated in place (the scalars t, tick, seq, buttons, fault_code and
        # mode_code live in ``observer``, the taps' TickView, written there by the tick)
        self.raw = [0.0, 0.0, 0.0]
        self.q = estimator.q
        self.qd = estimator.qd
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.J = (0.0,) * 9
        self.gimbal = [0.0, 0.0, 0.0]
        self._quat = [0.0, 0.0, 0.0, 1.0]
        self._quat_of = 0       # the tick it was computed for (none yet: 0, 0, 0, 1)
        self._calls = 0         # ticks processed (the orientation's cache key)
        self.force = [0.0, 0.0, 0.0]
        self.force_requested = [0.0, 0.0, 0.0]   # controller + on_tick, before the safety clamp
        self.torque = [0.0, 0.0, 0.0]
        self.extra_torque = [0.0, 0.0, 0.0]
        # bookkeeping
        self.sample = RawSample()
        self.cmd = MotorCommand()
        self.taps: tuple = ()   # replaced whole by add_tap/remove_tap: safe to iterate
        self.inputs: tuple = ()  # the same, add_input/remove_input
        self.user_fn: Optional[Callable] = None
        self.commanded = False  # set by the ServoView's commands: recompute this tick's output
        self.observer = TickView(self)       # what taps get (read-only): holds the tick's scalars
        self.view = ServoView(self)          # what on_tick callbacks get
        self.initialised = False
        #: whether the state holds a reading of the device (``prime`` at open, or a tick); until
        #: then the joint and tip values are NaN, never zeros that look like a pose
        self.measured = False
        self._unmeasured()
        self._read = transport.read   # step's read (``prime`` hands a lock-step tick its sample)
        self.read_timeouts = 0
        self.errors = 0
        self.last_error: Optional[BaseException] = None
        #: histogram of process() durations: the bridge's compute, without transport I/O
        self.compute_histogram = Histogram(_BINS + 1, bin_ns=_BIN_NS, rounded=False)
        self.on_sample: Optional[Callable[[float], None]] = None   # device clocks: the servo's mark_sample

    # the tick's scalars, kept in ``observer`` (read and written here off the hot path)
    t = _scalar("t", "device time of the latest tick (s)")
    tick = _scalar("tick", "ticks processed")
    seq = _scalar("seq", "transport sequence number of the latest sample (-1: none)")
    buttons = _scalar("buttons", "button bitmask of the latest tick")
    fault_code = _scalar("fault_code", "latched fault code written by the latest tick (0: none)")
    mode_code = _scalar("mode_code", "the controller mode code that ran at the latest tick")

    @property
    def quat(self) -> list:
        """The stylus orientation (x, y, z, w, base frame) of the latest tick, computed
        when first read in a tick (most ticks nobody reads it); its sign follows the
        previous reading (q ≡ −q), so a stream read every tick (the recorder) is
        continuous, and occasional readings keep a consistent hemisphere. The list is
        live: copy it (``tuple(p.quat)``) outside the servo thread, as ``state()`` does."""
        with self.lock:     # the servo thread (taps) and application threads (state()) both read it
            if self._quat_of != self._calls:
                q, g = self.q, self.gimbal
                stylus_quaternion_continuous(self._quat, q[0], q[1], q[2], g[0], g[1], g[2], self.model)
                self._quat_of = self._calls
            return self._quat

    # -- the first reading -----------------------------------------------------
    def _unmeasured(self) -> None:
        """No reading yet: joint and tip values NaN (velocities too), force and torque zero."""
        for a in (self.q, self.qd, self.p, self.v, self.gimbal, self.raw):
            a[0] = a[1] = a[2] = nan

    def prime(self) -> bool:
        """Read the device's first sample at open, before the servo loop runs, so the
        state is a measurement from the start: joints, tip, gimbal, buttons and the
        device time of that sample, velocities 0, tick 0, no output written.

        A lock-step (virtual clock) transport advances one period a read: its sample
        is then the one the first tick processes, so lock-step runs, tick counts and
        replays are unchanged, and the state at open is dated one period before it
        (the device time before the first tick, 0 on ``mock://?realtime=0``): every
        tick, the first too, advances device time by one period. Other clocks read a
        sample of their own now and the first tick reads afresh (and restarts the
        estimate: time passes before the loop starts). No fresh sample within ``read_timeout`` (a device-clocked link still
        silent) leaves the state unmeasured (NaN) until the first tick; a transport
        error latches a fault, as it would in the first tick. Returns ``measured``."""
        virtual = self.transport.clock == "virtual"
        sample = self.sample if virtual else RawSample()
        if not self._read_or_fault(self.transport.read, sample):
            return False
        with self.lock:
            q1, q2, q3 = self.calibration.read_sample(sample, self.raw, self.gimbal)
            self.estimator.reset((q1, q2, q3))      # the first tick restarts it (initialised False)
            q = self.q
            r = fk_jacobian_fast(q[0], q[1], q[2], self.model)
            p, v = self.p, self.v
            p[0], p[1], p[2] = r[0], r[1], r[2]
            v[0] = v[1] = v[2] = 0.0
            self.J = r[3:]
            self.seq, self.buttons = sample.seq, sample.buttons
            # lock-step: the device time at open is one period before the first tick's sample,
            # so that every tick, the first too, advances device time by one period
            self.t = sample.t - self.transport.period if virtual else sample.t
            self._calls += 1        # the orientation of this reading
            self.measured = True
        if virtual:
            self._read = self._read_primed
        return True

    def _read_primed(self, sample: RawSample, timeout: Optional[float] = None) -> bool:
        """Lock-step: the first tick's read is the sample ``prime`` read at open."""
        self._read = self.transport.read
        return sample.fresh

    def _read_or_fault(self, read, sample: RawSample) -> Optional[bool]:
        """``read(sample, read_timeout)``: whether the sample is fresh, or None after a
        transport failure, which latches a fault (link_lost for DeviceLost) and zeroes the output."""
        try:
            return read(sample, self.read_timeout)
        except DeviceLost as exc:
            self._fault_io(FaultKind.LINK_LOST, exc)
        except Exception as exc:  # noqa: BLE001 - any transport failure is a fault, never silent
            self._fault_io(FaultKind.TRANSPORT, exc)
        return None

    # -- the tick -------------------------------------------------------------
    def step(self) -> bool:
        """Read, process and write one tick (host, virtual and device clocks).

        Returns True when a fresh sample was processed. Never raises for a
        device problem: it latches a fault and keeps the output at zero.
        """
        sample, cmd = self.sample, self.cmd
        fresh = self._read_or_fault(self._read, sample)
        if fresh is None:
            return False
        if not fresh:
            self.read_timeouts += 1
            if self.transport.clock == "device":
                return False
        if self.on_sample is not None:
            self.on_sample(sample.t)
        for fn in self.inputs:   # commands from elsewhere, taken before the controller runs
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - an input never stops the servo
                self.errors += 1
                self.last_error = exc
        try:
            self.process(sample, cmd, False)
        finally:   # also when process re-raises SystemExit/KeyboardInterrupt: cmd is zero then
            try:
                self.transport.write(cmd)
            except Exception as exc:  # noqa: BLE001
                self._fault_io(FaultKind.TRANSPORT, exc)
        self.run_taps()     # once the output is written: a tap's work (a wake-up) never delays it
        return True

    def between_ticks(self) -> None:
        """The servo loop's idle hook: let the transport work between ticks
        (a simulated device's physics); a failure latches a fault like an I/O error."""
        try:
            self.transport.between_ticks()
        except Exception as exc:  # noqa: BLE001 - any transport failure is a fault, never silent
            self._fault_io(FaultKind.TRANSPORT, exc)

    def process(self, sample: RawSample, cmd: MotorCommand, taps: bool = True) -> None:
        """Turn one RawSample into one MotorCommand (vendor units both), then call the
        taps (``taps=False``: the caller does, once it has written the output: ``step``).

        One function on purpose: on the servo thread every call costs cache
        misses, so the stages are inline here and call each module once
        (calibration in and out, estimator, kinematics, safety, controller)."""
        start = perf_counter_ns()
        o = self.observer       # the tick's scalars: written here, read by the views
        self._acquire()
        try:
            try:
                cal, est, safety = self.calibration, self.estimator, self.safety
                if sample.fresh:
                    self.stale = 0
                elif self.stale_limit:
                    self.stale += 1
                    if self.stale >= self.stale_limit and not safety.faulted:
                        safety.latch(FaultKind.LINK_LOST,
                                     f"link lost: no fresh sample for {self.stale} ticks")
                t_prev = o.t
                o.t = t = sample.t
                o.seq = sample.seq
                o.buttons = sample.buttons
                o.status = sample.status
                # calibration: raw readings → model joint and gimbal angles (rad)
                q1, q2, q3 = cal.read_sample(sample, self.raw, self.gimbal)
                self._calls += 1        # the orientation (``quat``) is computed when read
                # estimator; dt is the true interval (a device-clocked link hands over the
                # newest frame after a late tick); a discontinuity (a looped replay's wrap)
                # restarts it on this sample at rest, so the jump is not taken for motion
                dt = t - t_prev
                if self.initialised and not sample.discontinuity and dt < 0.1:
                    est.update(q1, q2, q3, dt if dt > 0.0 else None)
                else:   # also after a gap of 0.1 s or more: the jump is no motion of one period
                    est.reset((q1, q2, q3))
                    self.initialised = self.measured = True
                q, qd = est.q, est.qd
                # kinematics: tip position, Jacobian, tip velocity J·q̇
                r = fk_jacobian_fast(q[0], q[1], q[2], self.model)
                p, v = self.p, self.v
                p[0], p[1], p[2] = r[0], r[1], r[2]
                self.J = J = r[3:]
                d0, d1, d2 = qd[0], qd[1], qd[2]
                v[0] = r[3] * d0 + r[4] * d1 + r[5] * d2
                v[1] = r[6] * d0 + r[7] * d1 + r[8] * d2
                v[2] = r[9] * d0 + r[10] * d1 + r[11] * d2
                # guards, controller, the user's tick
                force, extra = self.force, self.extra_torque
                safety.check_state(p, v)
                o.mode_code = self.controller.compute(q, qd, p, v, J, force, extra)
                if self.user_fn is not None:
                    self.commanded = False
                    user = safety.guard_user(self.user_fn, self.view)
                    if self.commanded:   # the callback commanded (ServoView): effective this tick
                        o.mode_code = self.controller.compute(q, qd, p, v, J, force, extra)
                    if user is not None:   # None: no force, an overrun (dropped) or a fault (latched)
                        f0 = force[0] + user[0]
                        f1 = force[1] + user[1]
                        f2 = force[2] + user[2]
                        s = f0 + f1 + f2
                        if s - s == 0.0:       # finite: the usual path
                            force[0] = f0
                            force[1] = f1
                            force[2] = f2
                        else:   # inf/NaN: two huge finite forces overflowed their sum (halved, the
                            # same direction, still far beyond max_force: limit_output clamps it
                            # like any huge force), or the controller's is non-finite (latched there)
                            force[0] = 0.5 * force[0] + 0.5 * user[0]
                            force[1] = 0.5 * force[1] + 0.5 * user[1]
                            force[2] = 0.5 * force[2] + 0.5 * user[2]
                fr = self.force_requested
                fr[0], fr[1], fr[2] = force[0], force[1], force[2]
                # output: clamps, τ = Jᵀ·F + extra, motor units
                torque = self.torque
                if safety.limit_output(force, extra, J, torque):
                    cal.torque_to_motor(torque[0], torque[1], torque[2], cmd.values)
                    cmd.enable = True
                else:
                    cmd.zero()
                    cmd.enable = False
                cmd.seq = sample.seq
                o.fault_code = safety.fault_code
            except BaseException as exc:  # noqa: BLE001 - a bug must zero the output, not kill the loop
                self._internal_fault(exc, cmd)
            o.tick += 1
            self.compute_histogram.record(perf_counter_ns() - start)
            if self.waiting:
                self.tick_event.notify_all()
        finally:
            self._release()
        if taps:
            self.run_taps()

    def run_taps(self) -> None:
        """Call each tap with the read-only view of the tick just processed."""
        o = self.observer
        for tap in self.taps:   # a tuple, replaced (never mutated) by add/remove_tap
            try:
                tap(o)
            except Exception as exc:  # noqa: BLE001 - a tap never stops the servo
                self.errors += 1
                self.last_error = exc

    def _internal_fault(self, exc: BaseException, cmd: MotorCommand) -> None:
        """A bug in the tick (lock held): latch, zero the output; SystemExit and
        KeyboardInterrupt are re-raised once the output is zero."""
        self.errors += 1
        self.last_error = exc
        self.safety.latch(FaultKind.INTERNAL, f"internal error in the tick: {type(exc).__name__}: {exc}")
        self.fault_code = self.safety.fault_code
        f, tq = self.force, self.torque
        f[0] = f[1] = f[2] = tq[0] = tq[1] = tq[2] = 0.0
        cmd.zero()
        cmd.enable = False
        if not isinstance(exc, Exception):   # SystemExit, KeyboardInterrupt: zeroed, then honoured
            self.tick += 1
            self.tick_event.notify_all()
            raise exc

    def _fault_io(self, kind: FaultKind, exc: BaseException) -> None:
        label = kind.label.replace('_', ' ')
        if isinstance(exc, DeviceFault):   # the firmware's own fault (overcurrent, encoder…)
            kind, label = FaultKind.DEVICE, "firmware fault"
        with self.lock:
            self.errors += 1
            self.last_error = exc
            self.safety.latch(kind, f"{label}: {exc}")
            self.fault_code = self.safety.fault_code
            f, t = self.force, self.torque
            f[0] = f[1] = f[2] = t[0] = t[1] = t[2] = 0.0
            self.cmd.zero()
            self.cmd.enable = False
            self.tick_event.notify_all()
        try:
            self.transport.write(self.cmd)
        except Exception:  # noqa: BLE001 - the link is gone; the firmware watchdog takes over
            pass

    def compute_stats(self) -> dict:
        """Percentiles of the bridge's own work per tick (µs): calibration to motor
        command, without the transport's I/O (nor a simulated device's physics)."""
        values = self.compute_histogram.percentiles_us((0.5, 0.99, 0.999))
        return {f"pipeline_{key}_us": v for key, v in zip(("p50", "p99", "p999"), values)}

    def add_tap(self, fn: Callable[[TickView], None]) -> None:
        """Call ``fn(view)`` after every tick, the output written (``view`` the read-only
        TickView; copy-on-write: safe from any thread)."""
        with self.lock:
            self.taps = self.taps + (fn,)

    def remove_tap(self, fn: Callable[[TickView], None]) -> None:
        with self.lock:
            self.taps = tuple(t for t in self.taps if t is not fn)

    def add_input(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` on the servo thread each tick, once the sample is read and before
        it is processed: where a command from elsewhere is taken (net/server: a remote
        command in flight is waited for, briefly, so that this tick applies it). An
        exception is counted in ``errors``, never stops the servo."""
        with self.lock:
            self.inputs = self.inputs + (fn,)

    def remove_input(self, fn: Callable[[], None]) -> None:
        with self.lock:
            self.inputs = tuple(t for t in self.inputs if t is not fn)

    def observe(self, fn: Callable[[TickView], None]) -> None:
        """Call ``fn(view)`` now, outside a tick (at open, at close), with the read-only
        view of the latest state, as a tap would see it."""
        with self.lock:
            fn(self.observer)

    def wait_until(self, t_end: float, wall_deadline: float, watch: Callable[[float], None]) -> None:
        """Block the calling thread until device time reaches ``t_end`` (s, half a period's
        tolerance) or the monotonic clock ``wall_deadline``, notified by the ticks meanwhile
        (only while someone waits: a notification costs the servo thread a wake-up);
        ``watch(now)`` is called at least every 50 ms and may raise."""
        o = self.observer
        with self.tick_event:
            self.waiting += 1
            try:
                while o.t < t_end - 0.5 * self.transport.period:
                    now = monotonic()
                    if now > wall_deadline:
                        break
                    watch(now)
                    self.tick_event.wait(0.05)
            finally:
                self.waiting -= 1

    def clear_fault(self) -> None:
        """Clear a latched fault (transport and safety) between ticks; the controller
        comes back in ``free`` mode (zero force) and the stale-sample count restarts."""
        with self.lock:
            self.controller.free()
            self.transport.clear_fault()
            self.safety.clear()
            self.fault_code = 0
            self.stale = 0

    def zero_output(self) -> None:
        """Write one zero, motors-off command (used on stop and close)."""
        with self.lock:
            self.cmd.zero()
            self.cmd.enable = False
            f, t = self.force, self.torque
            f[0] = f[1] = f[2] = t[0] = t[1] = t[2] = 0.0
        self.transport.write(self.cmd)
