"""``Recorder``: record every servo tick of a device to an MCAP file.

    with dev.record("session.mcap") as rec:   # or Recorder(dev, "session.mcap")
        dev.run(30.0)
    print(rec.summary)                        # ticks saved, dropped, bytes…

The servo thread only packs each tick into a preallocated shared-memory ring
(one ``struct.pack_into``, about 1 µs); a separate writer process (spawned,
not forked) drains the ring in batches, encodes, compresses and writes the
MCAP file, closing a chunk at least every ``flush_interval`` seconds. Ring
overflow is counted (``dropped``), written into the file and warned about.
A failing write (disk full…) stops the recording with a RecordingError on
``stop()``/exit; the servo loop is never disturbed by it.
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
import warnings
from typing import Any, Optional, Union

from .. import cleanup
from .reader import RecordingError
from .ring import SharedRing

__all__ = ["Recorder", "device_metadata"]


def _stop_at_exit(rec: Any) -> None:   # cleanup's closer: a recording's end at interpreter exit
    rec.stop(raise_on_error=False)


def _jsonable(obj: Any) -> Any:
    """Best effort plain-JSON form of metadata values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    elif hasattr(obj, "as_dict"):
        obj = obj.as_dict()
    elif hasattr(obj, "to_dict"):
        obj = obj.to_dict()
    try:
        json.dumps(obj, allow_nan=True)
        return obj
    except TypeError:
        if isinstance(obj, dict):
            return {str(k): _jsonable(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [_jsonable(v) for v in obj]
        if hasattr(obj, "tolist"):
            return obj.tolist()
        return repr(obj)


def device_metadata(dev: Any) -> dict:
    """The MCAP metadata records describing ``dev`` (device, model, calibration, layout)."""
    from .. import __version__
    transport = getattr(dev, "transport", None)
    info = _jsonable(dev.info())
    rate = getattr(dev, "rate_hz", None) or (1.0 / dev.period if getattr(dev, "period", None) else 1000.0)
    device = {
        "hapticbridge_version": __version__,
        "servo_rate_hz": float(rate),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "joint_units": getattr(transport, "joint_units", ""),
        "gimbal_units": getattr(transport, "gimbal_units", ""),
        "torque_units": getattr(transport, "torque_units", ""),
        "clock": getattr(transport, "clock", ""),
        "estimator": getattr(getattr(dev, "estimator", None), "mode", ""),
    }
    for k, v in info.items():
        device[k] = v
    cal = getattr(dev, "calibration", None)
    return {
        "device": device,
        "model": _jsonable(dev.model),
        "calibration": {"calibration": _jsonable(cal)} if cal is not None else {},
    }


def _lock_output(path: str) -> int:
    """An exclusive lock (flock) on the recording file ``path``, taken before it is
    truncated; the open descriptor that holds it. A second recording of the same
    file is refused with a RecordingError instead of tearing the first one. A path
    that is not a regular file (a device such as /dev/null, a FIFO) is not locked."""
    import fcntl
    import stat
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise RecordingError(f"cannot write {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        return fd    # /dev/null, /dev/full, a FIFO: nothing to tear, and one lock for all who use it
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise RecordingError(f"{path} is being recorded by another process; choose another file "
                             f"or wait until that recording ends") from None
    return fd


class Recorder:
    """Record ``dev`` to ``path`` (MCAP); a context manager, or ``start()``/``stop()``.

    Options: ``capacity`` ring slots (16384: 16 s at 1 kHz of slack for the
    writer); ``viz_every`` ticks between Foxglove pose/tf/joint messages
    (10; 0 = none; ``/omni/state`` always has every tick); ``compression``
    "zstd" | "lz4" | "none"; ``flush_interval`` seconds between chunk closes
    (≤ 1); ``max_file_bytes`` stop with an error past this size;
    ``start_timeout`` seconds to wait for the writer process; ``profile``
    "default" (the topics above) or "ros2" (the CRTK topics as ROS 2 CDR
    messages that ``ros2 bag info/play`` read, under ``namespace``, default
    "/omni"; ``viz_every`` does not apply: see recording/ros2.py).
    """

    def __init__(self, dev: Any, path: Union[str, "os.PathLike[str]"], *, capacity: int = 16384,
                 viz_every: int = 10, compression: str = "zstd", flush_interval: float = 0.5,
                 max_file_bytes: Optional[int] = None, start_timeout: float = 60.0,
                 chunk_size: int = 4 << 20, profile: str = "default",
                 namespace: Optional[str] = None) -> None:
        from .ros2 import DEFAULT_NAMESPACE, check_namespace, check_profile
        if not hasattr(dev, "add_tap"):
            raise TypeError(f"Recorder needs a Device (thread mode, with add_tap), got {dev!r}")
        if not (isinstance(flush_interval, (int, float)) and 0.01 <= flush_interval <= 1.0):
            raise ValueError(f"flush_interval must be between 0.01 and 1 s, got {flush_interval!r}")
        if max_file_bytes is not None and (not isinstance(max_file_bytes, int) or max_file_bytes < 4096):
            raise ValueError(f"max_file_bytes must be an int >= 4096, got {max_file_bytes!r}")
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be one of zstd, lz4, none, got {compression!r}")
        if not isinstance(viz_every, int) or viz_every < 0:
            raise ValueError(f"viz_every must be an int >= 0 (0: no Foxglove topics), got {viz_every!r}")
        self.profile = check_profile(profile)
        if namespace is not None and self.profile != "ros2":
            raise ValueError(f"namespace applies to profile='ros2' (the default profile's topics are "
                             f"fixed), got namespace={namespace!r} with profile={profile!r}")
        self.namespace = check_namespace(DEFAULT_NAMESPACE if namespace is None else namespace)
        self.dev = dev
        self.path = os.fspath(path)
        if os.path.isdir(self.path):
            raise RecordingError(f"{self.path} is a directory; give a file name ending in .mcap")
        self.capacity = capacity
        self.viz_every = viz_every
        self.compression = compression
        self.flush_interval = float(flush_interval)
        self.max_file_bytes = max_file_bytes
        self.start_timeout = start_timeout
        self.chunk_size = chunk_size
        self.ring: Optional[SharedRing] = None
        self.proc: Optional[subprocess.Popen] = None
        self._conn: Any = None
        self._tap: Any = None
        self._lock_fd: Optional[int] = None
        self._lock = threading.Lock()
        self.summary: Optional[dict] = None
        self.error: Optional[str] = None
        self.started_at_tick: Optional[int] = None

    # -- life cycle ---------------------------------------------------------------
    def start(self) -> "Recorder":
        """Spawn the writer process, wait until the file is open, install the tap."""
        with self._lock:
            if self.ring is not None:
                return self
            lock_fd = _lock_output(self.path)   # before anything touches the file
            try:
                meta = device_metadata(self.dev)
                ring = SharedRing(self.capacity)
            except BaseException:
                os.close(lock_fd)
                raise
            t0 = float(self.dev.time)
            epoch_ns, host_t0 = time.time_ns(), time.perf_counter()   # the wall clock ~ the tap's clock
            sink_options = dict(metadata=meta, epoch_ns=epoch_ns, t0=t0,
                                compression=self.compression, chunk_size=self.chunk_size)
            if self.profile == "ros2":
                sink_options.update(profile="ros2", namespace=self.namespace, host_t0=host_t0)
            else:
                sink_options.update(viz_every=self.viz_every)
            cfg = {"ring": ring.name, "capacity": self.capacity, "path": os.path.abspath(self.path),
                   "sink_options": sink_options, "flush_interval": self.flush_interval,
                   "max_file_bytes": self.max_file_bytes, "owner_pid": os.getpid()}
            # a fresh interpreter (not fork: the servo thread; not multiprocessing
            # spawn: it would re-run the user's __main__ script)
            env = dict(os.environ)  # find this very package even when it is not installed
            pkg_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
            env["PYTHONPATH"] = os.pathsep.join(x for x in (pkg_root, env.get("PYTHONPATH", "")) if x)
            try:   # the writer inherits the lock: it holds as long as either of us lives
                proc = subprocess.Popen([sys.executable, "-m", "hapticbridge.recording.writer"],
                                        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, close_fds=True,
                                        pass_fds=(lock_fd,), env=env)
            except BaseException:
                os.close(lock_fd)
                ring.close()
                raise
            assert proc.stdin is not None      # stdin=PIPE
            try:
                proc.stdin.write((json.dumps(cfg, allow_nan=True) + "\n").encode())
                proc.stdin.flush()
            except OSError:
                pass
            deadline = time.monotonic() + self.start_timeout
            while ring.status == "starting" and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.005)
            status = ring.status
            if status != "running":
                msg = ring.error or (f"the writer process exited with code {proc.returncode}"
                                     if proc.poll() is not None else
                                     f"the writer process did not start within {self.start_timeout} s")
                if proc.poll() is None:
                    proc.kill()
                proc.wait()
                ring.close()
                os.close(lock_fd)
                raise RecordingError(msg)
            parent_conn = proc.stdin
            self.ring, self.proc, self._conn, self._lock_fd = ring, proc, parent_conn, lock_fd
            self._tap = ring.make_tap()
            self.started_at_tick = int(self.dev.state().tick)
            self.dev.add_tap(self._tap)
            cleanup.track(self, "recording", _stop_at_exit)
            return self

    def _remove_tap(self) -> None:
        if self._tap is None:
            return
        self.dev.remove_tap(self._tap)
        self._tap = None

    def poll(self) -> dict:
        """Progress now: ticks recorded, saved, dropped, bytes, status; on a
        writer error, detaches from the servo loop and records the error."""
        ring = self.ring
        if ring is None:
            return dict(self.summary or {})
        status = ring.status
        out = {"status": status, "ticks": ring.head, "saved": ring.saved, "dropped": ring.dropped,
               "backlog": ring.head - ring.saved - ring.dropped, "bytes": ring.file_bytes,
               "chunks": ring.flushes, "path": self.path}
        proc = self.proc
        if status == "error" or (proc is not None and proc.poll() is not None and status != "finished"):
            code = proc.returncode if proc is not None else None
            self.error = ring.error or f"the writer process died (exit code {code})"
            out["error"] = self.error
            self._remove_tap()
        return out

    @property
    def ticks(self) -> int:
        """Ticks handed to the recorder so far."""
        return self.ring.head if self.ring is not None else (self.summary or {}).get("ticks", 0)

    @property
    def dropped(self) -> int:
        """Ticks lost to ring overflow so far (never silent: also in the file and the summary)."""
        return self.ring.dropped if self.ring is not None else (self.summary or {}).get("dropped", 0)

    def stop(self, *, raise_on_error: bool = True, timeout: float = 120.0) -> dict:
        """Detach, let the writer drain the ring and finish the file; the summary dict.

        Raises RecordingError if the writer failed (disk full…)."""
        with self._lock:
            if self.ring is None:
                if self.error and raise_on_error:
                    raise RecordingError(self.error)
                return dict(self.summary or {})
            ring, proc = self.ring, self.proc
            assert proc is not None             # set with the ring in start()
            self._remove_tap()
            try:
                stats = _jsonable(self.dev.stats())
            except Exception as exc:  # noqa: BLE001
                stats = {"error": repr(exc)}
            final = {"servo_timing": stats,
                     "recording": {"ticks_offered": ring.head, "stopped_utc":
                                   time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}}
            try:
                self._conn.write((json.dumps(final, allow_nan=True) + "\n").encode())
                self._conn.flush()
            except (OSError, ValueError):
                pass
            ring.request_stop()
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                if ring.status != "error":
                    ring.set_error(f"the writer process did not finish within {timeout} s")
            status = ring.status
            self.summary = {"path": self.path, "ticks": ring.head, "saved": ring.saved,
                            "dropped": ring.dropped, "bytes": ring.file_bytes, "chunks": ring.flushes,
                            "status": status, "servo_timing": stats}
            if status != "finished":
                self.error = ring.error or f"the writer process exited with code {proc.returncode}"
                self.summary["error"] = self.error
            try:
                self._conn.close()
            except OSError:
                pass
            ring.close()
            if self._lock_fd is not None:
                os.close(self._lock_fd)
            self.ring = self.proc = self._conn = self._lock_fd = None
            cleanup.untrack(self)
        if self.summary["dropped"]:
            warnings.warn(f"recording {self.path}: {self.summary['dropped']} tick(s) lost to ring "
                          f"overflow (the writer fell behind; raise capacity=)", RuntimeWarning, stacklevel=2)
        if self.error and raise_on_error:
            raise RecordingError(self.error)
        return dict(self.summary)

    def __enter__(self) -> "Recorder":
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.stop(raise_on_error=exc_type is None)

    def __repr__(self) -> str:
        state = "recording" if self.ring is not None else ("failed" if self.error else "stopped")
        return f"<Recorder {self.path!r} {state}>"


