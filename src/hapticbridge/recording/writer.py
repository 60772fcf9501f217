"""The MCAP side of a recording: ``McapSink`` turns batches of tick records
into MCAP messages; ``writer_main`` is the writer process that drains the
shared-memory ring into a sink.

Topics:
- ``/omni/state``  hapticbridge.OmniState (protobuf), one message per tick, every field;
- ``/omni/pose``   foxglove.PoseInFrame: stylus pose in frame "base";
- ``/tf``          foxglove.FrameTransform base → stylus (the 3D panel);
- ``/omni/joints`` foxglove.JointStates: arm and gimbal joints, arm efforts.
The three Foxglove topics are written every ``viz_every`` ticks (default 10:
100 Hz at a 1 kHz servo rate; 1 = every tick); ``/omni/state`` always holds
every tick. Log times are wall-clock nanoseconds at the recording's start
plus device time elapsed since then.

Written with the foxglove-sdk's MCAP writer (zstd chunks, message indexes,
statistics, summary). Chunks are closed every ``flush_interval`` seconds
(default 0.5 s) and every ``flush_ticks`` ticks (default 1000; a chunk never
holds more), and written through to the OS, so a killed process loses at
most that much.
"""
from __future__ import annotations

import json
import logging
import os
import re
import time
from typing import Optional, Union

import numpy as np

from .foxglove_pb import JOINT_NAMES, frame_transform, joint_states, pose_in_frame, timestamp
from .layout import FIELDS, PROTO_SIZE, STATE_PROTO_TEXT, STATE_SCHEMA_NAME, encode_states, state_schema

__all__ = ["McapSink", "writer_main", "TOPIC_STATE", "TOPIC_POSE", "TOPIC_TF", "TOPIC_JOINTS",
           "JOINT_NAMES"]

TOPIC_STATE = "/omni/state"
TOPIC_POSE = "/omni/pose"
TOPIC_TF = "/tf"
TOPIC_JOINTS = "/omni/joints"


_COMPRESSION = ("zstd", "lz4", "none")


class _WriteErrors(logging.Handler):
    """Catches the write errors the foxglove-sdk writer reports through logging
    (``Channel.log`` does not raise) so the sink can raise them."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.first: Optional[str] = None

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if self.first is None and "error" in msg.lower():
            self.first = msg


def _as_oserror(message: str, path: Optional[str] = None) -> OSError:
    """An OSError with the errno of a foxglove-sdk error text (``code: 28``);
    when the text has none, the errno of a one-byte probe write to ``path``."""
    import errno as _errno
    m = re.search(r"code: (\d+)", message)
    if m:
        code = int(m.group(1))
        return OSError(code, os.strerror(code))
    if "StorageFull" in message or "No space" in message:
        return OSError(_errno.ENOSPC, os.strerror(_errno.ENOSPC))
    if path is not None:
        try:  # the file is broken already; the probe byte lands after its torn tail
            with open(path, "ab", buffering=0) as f:
                f.write(b"\0")
        except OSError as exc:
            return OSError(exc.errno, exc.strerror)
    return OSError(_errno.EIO, message)


class McapSink:
    """Write tick records (ring slots, see layout.SLOT_DTYPE) to an MCAP file
    with the foxglove-sdk MCAP writer.

    ``metadata``: name → {str: JSON-able} records written first (device,
    model, calibration…; the field layout is added). ``epoch_ns`` and ``t0``
    map device time to log time: ``log_time = epoch_ns + (t - t0)·1e9``.
    Write errors (disk full…) raise OSError from ``write_batch``/``flush``.
    """

    def __init__(self, output: Union[str, os.PathLike], *, metadata: Optional[dict] = None,
                 epoch_ns: Optional[int] = None, t0: float = 0.0, viz_every: int = 10,
                 compression: str = "zstd", chunk_size: int = 4 << 20) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions
        from foxglove.messages import FrameTransform, JointStates, PoseInFrame

        from .. import __version__
        if not isinstance(viz_every, int) or viz_every < 0:
            raise ValueError(f"viz_every must be an int >= 0 (0: no Foxglove topics), got {viz_every!r}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {', '.join(_COMPRESSION)}, got {compression!r}")
        self.path = os.fspath(output)
        self.viz_every = viz_every
        self.epoch_ns = time.time_ns() if epoch_ns is None else int(epoch_ns)
        self.t0 = float(t0)
        self.count = 0
        self.durable = 0     # ticks in the chunks closed without an error
        self._durable_end = 0  # where the file ended after them (the next chunk starts there)
        self._closing: Optional[int] = None   # ticks of the chunk being closed, while it is
        self.viz_count = 0
        self.flushes = 0
        self.first_tick: Optional[int] = None
        self.last_tick: Optional[int] = None
        self._errors = _WriteErrors()
        log = logging.getLogger("foxglove")
        log.addHandler(self._errors)
        self._propagate = log.propagate
        log.propagate = False   # reported as OSError here, not printed once per message
        comp = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[compression]
        self._ctx = ctx = foxglove.Context()
        # a directory that does not exist, or a path we may not write: a clear OSError now
        with open(self.path, "wb"):
            pass
        self._writer = foxglove.open_mcap(self.path, allow_overwrite=True, context=ctx,
                                          writer_options=MCAPWriteOptions(
                                              compression=comp, chunk_size=chunk_size,
                                              compression_threads=0, profile="",
                                              compression_level=1 if compression == "zstd" else 0))
        units = {f.name: f.unit for f in FIELDS if f.unit}
        self._state = foxglove.Channel(
            TOPIC_STATE, schema=foxglove.Schema(name=STATE_SCHEMA_NAME, encoding="protobuf", data=state_schema()),
            message_encoding="protobuf", context=ctx,
            metadata={"units": json.dumps(units, ensure_ascii=False), "frame": "base",
                      "writer": f"hapticbridge {__version__}"})
        self._pose, self._tf, self._joints = (
            foxglove.Channel(topic, schema=foxglove.Schema(name=sch.name, encoding=sch.encoding, data=bytes(sch.data)),
                             message_encoding="protobuf", context=ctx)
            for topic, sch in ((TOPIC_POSE, PoseInFrame.get_schema()), (TOPIC_TF, FrameTransform.get_schema()),
                               (TOPIC_JOINTS, JointStates.get_schema())))
        layout = {"fields": [{"name": f.name, "n": f.n, "unit": f.unit, "doc": f.doc} for f in FIELDS],
                  "frame": "base (z up; see the device model)", "proto": STATE_PROTO_TEXT}
        for name, data in dict(metadata or {}, layout=layout).items():
            self._native(self._writer.write_metadata, name, _strings(data))
        self.flush()

    def _check(self) -> None:
        if self._errors.first is not None:
            raise _as_oserror(self._errors.first, self.path)

    def _native(self, fn, *args):
        """Call the native writer; its RuntimeError becomes the OSError behind it."""
        try:
            return fn(*args)
        except RuntimeError as exc:
            self._check()
            raise _as_oserror(str(exc), self.path) from None

    @property
    def bytes_written(self) -> int:
        return file_size(self.path)

    def write_batch(self, slots: np.ndarray) -> None:
        """Append tick records (SLOT_DTYPE array, in tick order) as messages."""
        n = len(slots)
        if not n:
            return
        blob = encode_states(slots).tobytes()
        log = log_times(self.epoch_ns, slots["t"], self.t0)
        log_l = log.tolist()
        put = self._state.base.log   # the sdk's native log, without its Python type dispatch
        S = PROTO_SIZE
        for i in range(n):
            put(blob[i * S:(i + 1) * S], log_l[i])
        if self.viz_every:
            sel = np.flatnonzero(slots["tick"] % self.viz_every == 0)
            if len(sel):
                self._write_viz(slots[sel], log[sel].tolist())
        if self.first_tick is None:
            self.first_tick = int(slots["tick"][0])
        self.last_tick = int(slots["tick"][-1])
        self.count += n
        self._check()

    def _write_viz(self, rows: np.ndarray, log_times: list) -> None:
        """The Foxglove pose, transform and joint messages of the selected ticks."""
        P, O = rows["position"].tolist(), rows["orientation"].tolist()
        Q, QD, TAU, G = rows["q"].tolist(), rows["qd"].tolist(), rows["torque"].tolist(), rows["gimbal"].tolist()
        pose, tf, joints = self._pose.base.log, self._tf.base.log, self._joints.base.log
        for k, lt in enumerate(log_times):
            p, o, ts = P[k], O[k], timestamp(lt)
            pose(pose_in_frame(ts, p, o), lt)
            tf(frame_transform(ts, p, o), lt)
            joints(joint_states(ts, Q[k], QD[k], TAU[k], G[k]), lt)
        self.viz_count += len(log_times)

    def flush(self) -> None:
        """Close the open chunk and push everything to the OS (no fsync)."""
        self._closing = self.count
        self._native(self._writer.flush)
        self._check()
        self.flushes += 1
        self.durable, self._durable_end = self.count, self.bytes_written
        self._closing = None

    def readable_ticks(self) -> int:
        """After a failed write (disk full…): the ticks a reader finds in the file. Those of
        the last successful flush, plus the ticks of any chunk after it that reached the disk
        whole (chunks also close by themselves, and a failed flush may have written its chunk
        and failed after it); read back from the file, at most one flush's worth."""
        if self._closing is None and self.count == self.durable:
            return self.durable
        from mcap.records import Channel, Message
        from mcap.stream_reader import StreamReader
        n = self.durable
        try:
            with open(self.path, "rb") as f:
                state = None
                for rec in StreamReader(f).records:       # the first chunk names the channels
                    if isinstance(rec, Channel) and rec.topic == TOPIC_STATE:
                        state = rec.id
                        break
                if state is None:
                    return 0
                f.seek(self._durable_end)
                for rec in StreamReader(f, skip_magic=True).records:   # whole chunks only
                    if isinstance(rec, Message) and rec.channel_id == state:
                        n += 1
        except Exception:  # noqa: BLE001 - the torn tail: what came before it counts
            pass
        return n

    def close(self, metadata: Optional[dict] = None) -> None:
        """Write closing metadata (timing statistics…), the summary, and close the file."""
        try:
            for name, data in (metadata or {}).items():
                self._native(self._writer.write_metadata, name, _strings(data))
            self._closing = self.count   # the last chunk goes first
            self._native(self._writer.close)
        finally:
            self._release_logging()
        self._check()

    def _release_logging(self) -> None:
        log = logging.getLogger("foxglove")
        log.removeHandler(self._errors)
        log.propagate = self._propagate

    def abandon(self) -> None:
        """After an error: close what can be closed, raise nothing."""
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001
            pass
        self._release_logging()


def log_times(epoch_ns: int, t: np.ndarray, t0: float) -> np.ndarray:
    """Log times (int64 ns) of the device times ``t`` (s): ``epoch_ns + (t - t0)·1e9``,
    rounded, never below 0 (the default and the ros2 profile)."""
    log = epoch_ns + np.rint((t - t0) * 1e9).astype(np.int64)
    np.maximum(log, 0, out=log)
    return log


def file_size(path: str) -> int:
    """Bytes in the file at ``path`` so far; 0 if it cannot be read (a sink's ``bytes_written``)."""
    try:
        return os.path.getsize(path)
    except OSError:
        return 0


def _strings(data: dict) -> dict:
    return {str(k): v if isinstance(v, str) else json.dumps(v, default=str) for k, v in data.items()}


def _describe(exc: BaseException, path: str) -> str:
    import errno
    if isinstance(exc, OSError):
        if exc.errno == errno.ENOSPC:
            return f"disk full while writing {path}: recording stopped ({exc.strerror})"
        if exc.errno == errno.EFBIG:
            return f"file size limit reached while writing {path}: recording stopped ({exc.strerror})"
        return f"cannot write {path}: {exc.strerror or exc} (errno {exc.errno}); recording stopped"
    return f"recording to {path} failed: {type(exc).__name__}: {exc}"


def make_sink(path: str, sink_options: dict):
    """The sink of the options' ``profile``: "default" (McapSink) or "ros2" (ros2.Ros2Sink)."""
    options = dict(sink_options)
    profile = options.pop("profile", "default")
    if profile == "ros2":
        from .ros2 import Ros2Sink
        return Ros2Sink(path, **options)
    return McapSink(path, **options)


def writer_main(ring_name: str, capacity: int, path: str, sink_options: dict, final_source=None,
                flush_interval: float = 0.5, poll_interval: float = 0.01,
                max_file_bytes: Optional[int] = None, owner_pid: Optional[int] = None,
                flush_ticks: int = 1000) -> None:
    """Drain the ring ``ring_name`` into the MCAP file ``path`` (the writer process's job).

    Stops when the owner requests it (after the ring is empty), or when the
    owner process died (after saving what the ring still holds). Any error
    is reported in the ring header (status "error" and a message).
    ``final_source()`` returns the closing metadata (called after a stop
    request). ``max_file_bytes`` caps the file size (RLIMIT_FSIZE: the
    write past it fails with EFBIG).
    """
    from .ring import SharedRing
    ring = SharedRing.attach(ring_name, capacity)
    sink = None
    saved = dropped = 0
    orphan = False
    try:
        if max_file_bytes:
            import resource
            import signal
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
            resource.setrlimit(resource.RLIMIT_FSIZE, (int(max_file_bytes), resource.RLIM_INFINITY))
        sink = make_sink(path, sink_options)
        ring.set_status("running")
        last_flush = time.monotonic()
        unflushed = 0
        orphan = False
        while True:
            stop = ring.stop_requested
            if not orphan and owner_pid is not None and os.getppid() != owner_pid:
                orphan = True
            # never more than a chunk's room: a chunk holds at most flush_ticks ticks
            recs, lost = ring.read_available(max_count=min(capacity // 2, flush_ticks - unflushed))
            dropped += lost
            if len(recs):
                sink.write_batch(recs)
                saved += len(recs)
                unflushed += len(recs)
            now = time.monotonic()
            # a chunk closes every flush_interval of wall time AND every flush_ticks ticks (1 s of
            # device time at 1 kHz), so a lock-step run, faster than real time, is chunked too
            if now - last_flush >= flush_interval or unflushed >= flush_ticks:
                sink.flush()
                last_flush = now
                unflushed = 0
            ring.set_progress(saved, dropped, sink.flushes, sink.bytes_written)
            if (stop or orphan) and ring.tail >= ring.head:
                break
            if not len(recs):
                time.sleep(poll_interval)
        final = {}
        if not orphan and final_source is not None:
            final = dict(final_source() or {})
        final["recording"] = dict(final.get("recording", {}), ticks_saved=saved, ticks_dropped=dropped,
                                  first_tick=sink.first_tick, last_tick=sink.last_tick,
                                  ended="owner process died" if orphan else "owner stopped")
        sink.close(final)
        ring.set_progress(saved, dropped, sink.flushes, os.path.getsize(path) if os.path.exists(path) else 0)
        ring.set_status("finished")
    except BaseException as exc:  # noqa: BLE001 - reported through the ring, never silent
        if sink is not None:
            sink.abandon()
        # saved: what the file holds (a torn last chunk is skipped by readers)
        ring.set_progress(sink.readable_ticks() if sink else 0, dropped, sink.flushes if sink else 0,
                          sink.bytes_written if sink else 0)
        ring.set_error(_describe(exc, path))
    finally:
        if orphan:   # nobody is left to free the shared memory: the writer does
            try:
                ring.shm.unlink()
            except (FileNotFoundError, AttributeError):
                pass
        ring.close()


def _process_main() -> None:
    """``python -m hapticbridge.recording.writer``: the writer process.

    Reads one JSON line of configuration from stdin, then (after the stop
    request) one JSON line of closing metadata. Ignores Ctrl-C: the owner
    stops it cleanly. Runs at nice +10 (``nice`` in the configuration).
    """
    import signal
    import sys
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # the owner stops it cleanly, or it finishes
    signal.signal(signal.SIGTERM, signal.SIG_IGN)   # alone once the owner is gone (systemd signals all)
    cfg = json.loads(sys.stdin.readline())
    try:  # yield the CPU to the servo loop: the ring gives the writer seconds of slack
        os.nice(int(cfg.get("nice", 10)))
    except (OSError, AttributeError):
        pass

    def final_source():
        line = sys.stdin.readline()
        return json.loads(line) if line.strip() else {}

    writer_main(cfg["ring"], cfg["capacity"], cfg["path"], cfg["sink_options"], final_source,
                cfg["flush_interval"], cfg.get("poll_interval", 0.01), cfg.get("max_file_bytes"),
                cfg["owner_pid"], cfg.get("flush_ticks", 1000))
    sys.stdout.flush()
    os._exit(0)  # no interpreter finalisation: the native writer is closed already


if __name__ == "__main__":
    _process_main()
