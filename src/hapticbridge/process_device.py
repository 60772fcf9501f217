"""Process mode: the servo loop alone in its own process, same Device API.

For applications whose own threads would steal the GIL from a 1 kHz loop.
The child process opens the device and runs the servo thread; every tick it
publishes the state into a shared-memory block (a seqlock: the counter is
odd while a write is in progress), which ``state()`` and ``measured_*``
read without a round trip. Commands, stats and control go over a pipe and
are acknowledged, so errors (an unreachable target, a NaN) still raise in
the caller. ``on_tick`` callbacks run in the child: they are sent with
cloudpickle, so a function of the user's script (``__main__``), a lambda or a
closure travels by value (its code and a copy of what it uses) and a function
of an importable module by reference.
"""
from __future__ import annotations

import os
import pickle
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Any, Callable, Optional, Sequence

import numpy as np

from . import cleanup
from .control import MODE_NAMES
from .device import check_options, closed_error, record_options
from .errors import CommandError, DeviceLost, HapticBridgeError
from .model import DeviceModel
from .recording.layout import FIELDS
from .recording.ring import untrack_shared_memory
from .safety import quick_vector
from .stylus import stylus_quaternion_continuous
from .types import DeviceInfo, DeviceState, Limits, _ro

__all__ = ["ProcessDevice"]

# The state block: a seqlock counter (a double), then the recorded quantities of
# recording/layout.FIELDS that the state needs, in that order, all doubles. Not shared: the
# stylus orientation (the reader computes it from q and the gimbal: not on the servo's clock),
# the host clock, and the sample's raw details (seq, raw gimbal, status) that no read returns.
_NOT_SHARED = ("seq", "raw_gimbal", "orientation", "status", "host_t")
_SHARED = tuple(f for f in FIELDS if f.name not in _NOT_SHARED)
_LAYOUT = struct.Struct("<d" + "".join("d" * f.n for f in _SHARED))
_AT: dict[str, slice] = {}           # each quantity's place in the unpacked block
_i = 1
for _f in _SHARED:
    _AT[_f.name] = slice(_i, _i + _f.n)
    _i += _f.n
del _i, _f
_T, _TICK, _BUTTONS = _AT["t"].start, _AT["tick"].start, _AT["buttons"].start
_FAULT, _MODE = _AT["fault_code"].start, _AT["mode_code"].start
_Q, _QD, _P, _V = _AT["q"], _AT["qd"], _AT["position"], _AT["velocity"]
_G, _F, _TQ, _RAW = _AT["gimbal"], _AT["force"], _AT["torque"], _AT["raw"]

# A SIGTERM while the parent lives is a whole-group stop (systemd, ``docker stop``): the parent
# is stopping too and will close the servo process over the socket, so it keeps serving and
# leaves by itself only after this long (s) without a request from the parent.
_TERM_GRACE = 2.0
# The parent's own "leave now" (``ProcessDevice._kill``): unlike SIGTERM, no grace.
_STOP_NOW = signal.SIGUSR1


def _publisher_code() -> str:
    """The tap's source, written from ``_SHARED`` (one pack_into of the TickView's fields in
    block order: no loop, no allocation that outlives the call)."""
    values = ", ".join(f"*v.{f.name}" if f.n > 1 else f"v.{f.name}" for f in _SHARED)
    return ("def publish(v):\n"
            "    s = state[0] + 1\n"
            "    counter(buf, 0, s)\n"                   # odd: write in progress
            f"    pack(buf, 0, s, {values})\n"
            "    state[0] = s + 1\n"
            "    counter(buf, 0, s + 1)\n")              # even: consistent


def _publisher(buf: Any) -> Callable[[Any], None]:
    """The child's tap: writes the tick's TickView into the shared block ``buf``."""
    scope = {"buf": buf, "state": [0], "pack": _LAYOUT.pack_into,
             "counter": struct.Struct("<d").pack_into}
    exec(_publisher_code(), scope)      # noqa: S102 - our own source, from the layout
    return scope["publish"]


def _portable(exc: BaseException) -> BaseException:
    """The exception itself when it survives pickling, else a HapticBridgeError naming it."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - e.g. exceptions whose __init__ takes other arguments
        return HapticBridgeError(f"{type(exc).__name__}: {exc}")


def _leave(*_) -> None:
    sys.exit(0)                  # through ``finally``: forces zeroed, device closed


class _Grace:
    """The servo process's SIGTERM: at once when its parent is gone; else (the whole group is
    being stopped) a deadline of ``_TERM_GRACE`` s of the parent's silence (SIGALRM), paused
    while a request runs, so the parent's own clean-up (stats, a recording's end, close) is served."""

    def __init__(self) -> None:
        self.parent = os.getppid()
        self.asked = False
        self.busy = False

    def on_term(self, *_) -> None:
        if os.getppid() != self.parent:
            _leave()
        self.asked = True
        if not self.busy:
            signal.setitimer(signal.ITIMER_REAL, _TERM_GRACE)

    def pause(self) -> None:
        self.busy = True
        signal.setitimer(signal.ITIMER_REAL, 0)

    def resume(self) -> None:
        self.busy = False
        if self.asked:
            signal.setitimer(signal.ITIMER_REAL, _TERM_GRACE)


def _child_main(url: str, options: dict, shm_name: str, conn) -> None:
    """Entry point of the servo process: open, serve commands until told to close.

    Messages are (request id, name, args, kwargs); replies (request id, status, value)."""
    from .device import open_device
    grace = _Grace()
    signal.signal(signal.SIGTERM, grace.on_term)
    signal.signal(signal.SIGALRM, _leave)             # the grace is over
    signal.signal(_STOP_NOW, _leave)
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C is the application's to handle
    shm = shared_memory.SharedMemory(name=shm_name)
    untrack_shared_memory(shm)       # the parent owns (and unlinks) the block
    dev: Any = None     # the servo process's Device (thread mode)
    pub: Any = None
    try:
        try:
            dev = open_device(url, **options)
        except SystemExit:
            raise
        except BaseException as exc:  # report the open error to the parent
            conn.send((0, "error", _portable(exc)))
            return
        assert shm.buf is not None
        pub = _publisher(shm.buf)
        dev.add_tap(pub)
        dev.pipeline.observe(pub)     # the state at open
        conn.send((0, "ok", dev.info()))
        recorders: dict = {}
        servers: dict = {}
        while True:
            try:
                rid, name, payload = conn.recv()
            except EOFError:  # the parent died: zero and leave
                break
            grace.pause()
            try:
                args, kwargs = pickle.loads(payload)   # e.g. an on_tick function from a test module
            except SystemExit:
                raise
            except BaseException as exc:  # noqa: BLE001
                conn.send((rid, "error", HapticBridgeError(
                    f"{name}: the servo process could not unpickle the arguments: "
                    f"{type(exc).__name__}: {exc}")))
                grace.resume()
                continue
            if name == "close":       # the reads at close go back with the reply (frozen there)
                dev.close()
                dev.pipeline.observe(pub)   # the state at close (force, torque zeroed), as in thread mode
                conn.send((rid, "ok", {"fault": dev.fault, "stats": dev.stats()}))
                break
            result: Any
            try:
                if name == "record_start":          # the Recorder lives beside the pipeline
                    rec = dev.record(*args, **kwargs).start()
                    recorders[id(rec)] = rec
                    result = id(rec)
                elif name == "record_stop":
                    result = recorders.pop(args[0]).stop(**kwargs)
                elif name == "record_poll":
                    result = recorders[args[0]].poll()
                elif name == "serve_start":         # the Server lives beside the pipeline too
                    srv = dev.serve(*args, **kwargs)
                    servers[id(srv)] = srv
                    result = (id(srv), srv.endpoints)
                elif name == "serve_status":
                    result = servers[args[0]].status()
                elif name == "serve_stop":
                    srv = servers.pop(args[0])
                    srv.close()
                    result = srv.status()
                elif name == "attribute":
                    result = getattr(dev, args[0])
                else:
                    result = getattr(dev, name)(*args, **kwargs)
                if name == "start":
                    result = None  # the child's Device (not picklable); the parent returns itself
                elif name in ("state", "run"):
                    result = result.as_dict() if result is not None else None
                elif name in ("measured_js", "measured_cp", "measured_cv"):
                    result = result.tolist()
                conn.send((rid, "ok", result))
            except SystemExit:        # a signal's: leave
                raise
            except BaseException as exc:  # noqa: BLE001 - every error goes back to the caller
                conn.send((rid, "error", _portable(exc)))
            grace.resume()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        for sig in (signal.SIGTERM, signal.SIGALRM, _STOP_NOW):
            signal.signal(sig, signal.SIG_IGN)     # let the device close
        if dev is not None:
            dev.close()
        pub = None  # release the buffer view before closing
        shm.close()


class ProcessDevice:
    """A Device whose servo loop runs in a child process (``hb.open(url, process=True)``)."""

    def __init__(self, url: str, start_timeout: float = 30.0, **options) -> None:
        self._shm = shared_memory.SharedMemory(create=True, size=_LAYOUT.size)
        assert self._shm.buf is not None
        self._shm.buf[:_LAYOUT.size] = bytes(_LAYOUT.size)
        parent_sock, child_sock = socket.socketpair()
        self._conn = Connection(parent_sock.detach())
        self._lock = threading.Lock()
        self._closed = False
        self._frozen: Optional[tuple] = None     # the state block at close
        self._final: dict = {}                   # the fault and stats at close
        self._next_id = 0
        self.url = url
        # a fresh interpreter running this module (not multiprocessing's spawn, which would
        # re-run the application's own script in the child when it lacks a __main__ guard)
        fd = child_sock.fileno()
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "hapticbridge.process_device",
                                           self._shm.name, str(fd)], pass_fds=[fd])
        except BaseException:
            child_sock.close()
            self._shm.close()
            self._shm.unlink()
            raise
        child_sock.close()
        try:
            self._conn.send(list(sys.path))      # the child imports what the parent can
            self._conn.send((url, options))
            if not self._conn.poll(start_timeout):
                raise DeviceLost(f"the servo process did not start within {start_timeout} s")
            _, status, value = self._conn.recv()
        except BaseException:
            self._kill()
            raise
        if status == "error":
            self._kill()
            raise value
        self._info: DeviceInfo = value
        self._quat = [0.0, 0.0, 0.0, 1.0]
        self._quat_lock = threading.Lock()
        try:
            self._model = self._call("attribute", "model")     # the resolved DeviceModel
            self._limits: Limits = self._call("attribute", "limits")
        except BaseException:
            self._kill()
            raise
        self.model: DeviceModel = self._model
        cleanup.track(self, "device", ProcessDevice.close)   # closed at interpreter exit

    # -- plumbing -------------------------------------------------------------
    def _call(self, name: str, *args, **kwargs):
        """One acknowledged request. Replies carry the request's id, so a reply left
        over from an interrupted call (Ctrl-C in ``recv``) is recognised and dropped."""
        with self._lock:
            if self._closed:
                raise closed_error(self.url, args[0] if name == "attribute" else f"{name}()")
            self._next_id += 1
            rid = self._next_id
            payload = _pack(name, args, kwargs)
            try:
                self._conn.send((rid, name, payload))
                while True:
                    got, status, value = self._conn.recv()
                    if got == rid:
                        break
            except (EOFError, OSError, BrokenPipeError) as exc:
                raise DeviceLost(f"the servo process is gone ({exc})") from None
        if status == "error":
            raise value
        return value

    def _snapshot(self, call: str = "state()") -> tuple:
        if self._closed:
            if self._frozen is None:    # the state block was unreadable at close
                raise closed_error(self.url, call)
            return self._frozen
        return self._read_block()

    def _read_block(self) -> tuple:
        """The state block, consistent (the seqlock's counter even and unchanged)."""
        buf = self._shm.buf
        assert buf is not None      # None only after the block is closed
        for _ in range(1000):
            v = _LAYOUT.unpack_from(buf, 0)
            if int(v[0]) % 2 == 0 and struct.unpack_from("<d", buf, 0)[0] == v[0]:
                return v
            time.sleep(0)
        raise DeviceLost("the servo process holds its state block mid-write (stuck?)")

    def _orientation(self, v: tuple) -> np.ndarray:
        """The stylus quaternion of a snapshot, from its joint and gimbal angles (continuous
        with the previous reading, like Pipeline.quat)."""
        with self._quat_lock:
            q, g = _Q.start, _G.start
            return _ro(stylus_quaternion_continuous(self._quat, v[q], v[q + 1], v[q + 2],
                                                    v[g], v[g + 1], v[g + 2],
                                                    self._model))

    def _kill(self) -> None:
        """Stop the servo process now (through its ``finally``), SIGKILL if it does not within 2 s."""
        if self._proc.poll() is None:
            self._proc.send_signal(_STOP_NOW)     # SIGTERM would wait out its grace
            try:
                self._proc.wait(2)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._shm.close()
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass

    # -- the Device API -------------------------------------------------------
    def start(self) -> "ProcessDevice":
        self._call("start")
        return self

    def stop(self) -> None:
        """Stop the servo loop (zero force); a no-op once closed, as close() is."""
        if self._closed:
            return
        self._call("stop")

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            cleanup.untrack(self)
            try:
                self._conn.send((-1, "close", pickle.dumps(((), {}))))
                deadline = time.monotonic() + 10
                while self._conn.poll(max(0.0, deadline - time.monotonic())):
                    got, status, value = self._conn.recv()
                    if got == -1:
                        if status == "ok" and isinstance(value, dict):
                            self._final = value
                        break
            except (EOFError, OSError, BrokenPipeError):
                pass
        try:
            self._proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        self._freeze()
        self._kill()

    def _freeze(self) -> None:
        """Keep the last state block (the servo process has published its state at close),
        so state(), measured_*, buttons, fault and stats() read it once closed."""
        try:
            self._frozen = self._read_block()
        except Exception:  # noqa: BLE001 - stuck mid-write: the reads raise the closed error
            self._frozen = None
        if "fault" not in self._final and self._frozen is not None and self._frozen[_FAULT]:
            self._final["fault"] = (f"fault code {int(self._frozen[_FAULT])} (the servo process gave "
                                    f"no final state at close)")

    def __enter__(self) -> "ProcessDevice":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def clock(self) -> str:
        return self._info.clock

    @property
    def lockstep(self) -> bool:
        return self._info.clock == "virtual"

    @property
    def time(self) -> float:
        """Device time of the latest tick (s, from shared memory); once closed, at close."""
        return float(self._snapshot("time")[_T])

    @property
    def limits(self) -> Limits:
        """The command limits (the servo process's): max_force (N), max_stiffness (N/m),
        max_damping (N·s/m)."""
        return self._limits

    @property
    def simulator(self) -> None:
        """None: a ``mock://`` device's simulated arm lives in the servo process."""
        return None

    @property
    def buttons(self) -> int:
        return int(self._snapshot("buttons")[_BUTTONS])

    def run(self, seconds: float) -> DeviceState:
        """Lock-step: the child runs the ticks. Otherwise the parent watches device time in
        shared memory, so other threads' commands are not held up meanwhile."""
        if self._closed:
            raise closed_error(self.url, "run()")
        if self.lockstep:
            self._call("run", seconds)
            return self.state()
        if not (isinstance(seconds, (int, float)) and seconds >= 0 and seconds == seconds):
            raise CommandError(f"run() takes a finite, non-negative number of seconds, got {seconds!r}")
        self.start()
        t_end = self._snapshot()[_T] + seconds
        deadline = time.monotonic() + 2.0 * seconds + 2.0
        last_tick, last_progress = -1, time.monotonic()
        while True:
            v = self._snapshot()
            now = time.monotonic()
            if v[_T] >= t_end - 0.0005 or now > deadline:
                break
            if v[_TICK] != last_tick:
                last_tick, last_progress = v[_TICK], now
            elif now - last_progress > 1.0:
                raise DeviceLost(f"no servo tick for 1 s while running {self.url!r} (fault: {self.fault})")
            if self._proc.poll() is not None:
                raise DeviceLost("the servo process is gone")
            time.sleep(0.002)
        return self.state()

    def state(self) -> DeviceState:
        """The latest tick's state (from shared memory); once closed, the state at close."""
        v = self._snapshot()
        fault = None
        if self._closed:
            fault = self._final.get("fault")
        elif v[_FAULT]:
            fault = self._call("attribute", "fault")
        mode = MODE_NAMES.get(int(v[_MODE]), str(int(v[_MODE])))
        measured = v[_Q.start] == v[_Q.start]      # NaN joint angles: no reading yet (see Pipeline.prime)
        return DeviceState(t=v[_T], tick=int(v[_TICK]), q=_ro(v[_Q]), qd=_ro(v[_QD]),
                           position=_ro(v[_P]), velocity=_ro(v[_V]), gimbal=_ro(v[_G]),
                           orientation=self._orientation(v), buttons=int(v[_BUTTONS]),
                           force=_ro(v[_F]), torque=_ro(v[_TQ]), raw=_ro(v[_RAW]), fault=fault,
                           mode=mode, measured=measured)

    def measured_js(self) -> np.ndarray:
        return _ro(self._snapshot("measured_js()")[_Q])

    def measured_jv(self) -> np.ndarray:
        return _ro(self._snapshot("measured_jv()")[_QD])

    def measured_cp(self) -> np.ndarray:
        return _ro(self._snapshot("measured_cp()")[_P])

    def measured_cv(self) -> np.ndarray:
        return _ro(self._snapshot("measured_cv()")[_V])

    def measured_pose(self) -> tuple[np.ndarray, np.ndarray]:
        v = self._snapshot("measured_pose()")
        return _ro(v[_P]), self._orientation(v)

    def measured_jf(self) -> np.ndarray:
        return _ro(self._snapshot("measured_jf()")[_TQ])

    def measured_cf(self) -> np.ndarray:
        return _ro(self._snapshot("measured_cf()")[_F])

    @property
    def fault(self) -> Optional[str]:
        """The latched fault, or None; once closed, the fault at close."""
        if self._closed:
            if self._frozen is None and "fault" not in self._final:
                raise closed_error(self.url, "fault")
            return self._final.get("fault")
        return self._call("attribute", "fault")

    def clear_fault(self) -> None:
        self._call("clear_fault")

    def servo_cf(self, force: Sequence[float]) -> None:
        self._call("servo_cf", _plain(force))

    def servo_cp(self, position: Sequence[float], stiffness: Optional[float] = None,
                 damping: Optional[float] = None, clamp: bool = False, **options) -> None:
        self._call("servo_cp", _plain(position), stiffness=stiffness, damping=damping, clamp=clamp,
                   **options)

    def servo_jp(self, q: Sequence[float], kp: Optional[float] = None, kd: Optional[float] = None,
                 **options) -> None:
        self._call("servo_jp", _plain(q), kp=kp, kd=kd, **options)

    def servo_jf(self, torque: Sequence[float]) -> None:
        self._call("servo_jf", _plain(torque))

    def free(self) -> None:
        self._call("free")

    def hold(self) -> None:
        self._call("hold")

    def on_tick(self, fn: Optional[Callable]) -> None:
        """``fn`` runs in the servo process, sent there by value (cloudpickle): any function,
        lambda or closure of the script works; what it captures is a copy living in the servo
        process. One holding a lock, socket, open file or device raises CommandError.
        ``None`` removes it (also on a closed device: a clean-up, as in thread mode)."""
        if fn is None and self._closed:
            return
        self._call("on_tick", fn)

    def stats(self) -> dict:
        """The servo process's statistics (as Device.stats, plus process=True); once closed,
        those at close."""
        if self._closed:
            if "stats" not in self._final:
                raise closed_error(self.url, "stats() (the servo process gave none at close)")
            s = dict(self._final["stats"])
        else:
            s = self._call("stats")
        s["process"] = True
        return s

    def info(self) -> DeviceInfo:
        return self._info

    def record(self, path, **options) -> "_RemoteRecording":
        """Record every tick to an MCAP file; the recorder runs in the servo process.
        An unknown option is a CommandError here, as in thread mode (not at ``start()``)."""
        import os
        if self._closed:
            raise closed_error(self.url, "record()")
        check_options("record", options, record_options())
        return _RemoteRecording(self, os.path.abspath(os.fspath(path)), options)

    def serve(self, *, listen: Sequence[str] = (), connect: Sequence[str] = (), namespace: str = "/omni",
              domain: Optional[int] = None, zenoh_config: Optional[str] = None,
              tls_ca: Optional[str] = None, tls_cert: Optional[str] = None, tls_key: Optional[str] = None,
              rate: Optional[float] = None, decimation: Optional[dict] = None,
              command_timeout: Optional[float] = 0.05, ramp: float = 0.02,
              node_name: str = "hapticbridge", commands: bool = True, insecure: bool = False,
              command_subjects: Sequence[str] = (), ros2dds: bool = False) -> Any:
        """Serve the device on Zenoh from the servo process (as ``Device.serve``: the server
        runs there, beside the pipeline, and its publisher process beside it): a handle with
        ``endpoints``, ``status()`` and ``close()``, closed with the device."""
        import os
        from .net.server import ServerProxy
        if self._closed:
            raise closed_error(self.url, "serve()")
        cfg = None if zenoh_config is None else os.path.abspath(os.fspath(zenoh_config))
        tls = [None if f is None else os.path.abspath(os.fspath(f)) for f in (tls_ca, tls_cert, tls_key)]
        key, endpoints = self._call("serve_start", listen=tuple(listen), connect=tuple(connect),
                                    namespace=namespace, domain=domain, zenoh_config=cfg,
                                    tls_ca=tls[0], tls_cert=tls[1], tls_key=tls[2], rate=rate,
                                    decimation=None if decimation is None else dict(decimation),
                                    command_timeout=command_timeout, ramp=ramp, node_name=node_name,
                                    commands=commands, insecure=insecure,
                                    command_subjects=tuple(command_subjects), ros2dds=ros2dds)
        return ServerProxy(self._call, key, endpoints, lambda: self._closed)

    def __repr__(self) -> str:
        return f"<ProcessDevice {self.url!r} pid={self._proc.pid}>"

    def __reduce__(self):
        # e.g. an on_tick function of the script that uses the global ``dev``
        raise TypeError("the device itself cannot go to its servo process (read the view passed to "
                        "the on_tick function instead of calling the device)")


def _pack(name: str, args: tuple, kwargs: dict) -> bytes:
    """A request's arguments as bytes for the servo process: plain pickle, or cloudpickle
    when a callable is among them (by value for ``__main__``, lambdas and closures, as joblib
    and dask send functions). CommandError when something cannot be sent at all."""
    fn = next((v for v in (*args, *kwargs.values()) if callable(v)), None)
    try:
        if fn is None:
            return pickle.dumps((args, kwargs))
        import cloudpickle
        return cloudpickle.dumps((args, kwargs))
    except Exception as exc:  # noqa: BLE001 - TypeError, PicklingError, RecursionError…
        why = f"{type(exc).__name__}: {exc}"
        if fn is None:
            raise CommandError(f"{name}: the arguments cannot be sent to the servo process "
                               f"(process=True): {why}") from None
        what = getattr(fn, "__qualname__", type(fn).__name__)
        raise CommandError(f"{name}: {what} cannot be sent to the servo process (process=True): {why}; "
                           f"something it uses (a global, a closed-over variable, a default) cannot "
                           f"leave this process (a lock, socket, open file, device): create it inside "
                           f"the function, or open the device with process=False") from None


def _plain(values) -> object:
    """A vector of real numbers as plain floats (picklable, no numpy needed in the child);
    anything else as it is, so the child's Device checks it in its order (closed, fault,
    then the vector: a set, str or dict is the same CommandError as in thread mode)."""
    v = quick_vector(values)
    return values if v is None else list(v)


class _RemoteRecording:
    """``ProcessDevice.record``: a Recorder started and stopped in the servo process."""

    def __init__(self, dev: ProcessDevice, path: str, options: dict) -> None:
        self.dev, self.path, self.options = dev, path, options
        self.key: Optional[int] = None
        self.summary: Optional[dict] = None

    def start(self) -> "_RemoteRecording":
        self.key = self.dev._call("record_start", self.path, **self.options)
        return self

    def poll(self) -> dict:
        return self.dev._call("record_poll", self.key)

    def stop(self, **options: Any) -> dict:
        if self.key is not None:
            key, self.key = self.key, None
            self.summary = self.dev._call("record_stop", key, **options)
        return dict(self.summary or {})

    def __enter__(self) -> "_RemoteRecording":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _main(argv: list) -> None:
    """``python -m hapticbridge.process_device SHM_NAME FD``: the servo process."""
    conn = Connection(int(argv[1]))
    sys.path[:] = conn.recv()
    url, options = conn.recv()
    _child_main(url, options, argv[0], conn)


if __name__ == "__main__":
    _main(sys.argv[1:])
