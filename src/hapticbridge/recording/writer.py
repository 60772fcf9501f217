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

Chunks are closed every ``flush_interval`` seconds (default 0.5 s) and
written through to the OS, so a killed process loses at most that much.
"""
from __future__ import annotations

import json
import os
import time
from typing import IO, Optional, Union

import numpy as np

from .layout import FIELDS, PROTO_SIZE, STATE_PROTO_TEXT, STATE_SCHEMA_NAME, encode_states, state_schema

__all__ = ["McapSink", "writer_main", "TOPIC_STATE", "TOPIC_POSE", "TOPIC_TF", "TOPIC_JOINTS",
           "JOINT_NAMES"]

TOPIC_STATE = "/omni/state"
TOPIC_POSE = "/omni/pose"
TOPIC_TF = "/tf"
TOPIC_JOINTS = "/omni/joints"
JOINT_NAMES = ("waist", "shoulder", "elbow", "yaw", "pitch", "roll")


def _compression(name: str):
    from mcap.writer import CompressionType
    table = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    try:
        return table[name.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"compression must be one of {', '.join(table)}, got {name!r}") from None


class McapSink:
    """Write tick records (ring slots, see layout.SLOT_DTYPE) to an MCAP file.

    ``metadata``: name → {str: str} records written first (device, model,
    calibration…). ``epoch_ns`` and ``t0`` map device time to log time:
    ``log_time = epoch_ns + (t - t0)·1e9``.
    """

    def __init__(self, output: Union[str, os.PathLike, IO[bytes]], *, metadata: Optional[dict] = None,
                 epoch_ns: Optional[int] = None, t0: float = 0.0, viz_every: int = 10,
                 compression: str = "zstd", chunk_size: int = 4 << 20) -> None:
        from mcap.writer import Writer
        from foxglove.messages import FrameTransform, JointStates, PoseInFrame

        from .. import __version__
        if not isinstance(viz_every, int) or viz_every < 0:
            raise ValueError(f"viz_every must be an int >= 0 (0: no Foxglove topics), got {viz_every!r}")
        self._own = not hasattr(output, "write")
        self.stream = open(output, "wb") if self._own else output
        self.path = str(output) if self._own else getattr(output, "name", "<stream>")
        self.viz_every = viz_every
        self.epoch_ns = time.time_ns() if epoch_ns is None else int(epoch_ns)
        self.t0 = float(t0)
        self.count = 0
        self.viz_count = 0
        self.flushes = 0
        self.first_tick: Optional[int] = None
        self.last_tick: Optional[int] = None
        w = self.writer = Writer(self.stream, chunk_size=chunk_size, compression=_compression(compression))
        w.start(profile="", library=f"hapticbridge {__version__}")
        sid = w.register_schema(STATE_SCHEMA_NAME, "protobuf", state_schema())
        units = {f.name: f.unit for f in FIELDS if f.unit}
        self.cid_state = w.register_channel(TOPIC_STATE, "protobuf", sid,
                                            metadata={"units": json.dumps(units, ensure_ascii=False),
                                                      "frame": "base", "proto": STATE_PROTO_TEXT})
        self.cids = {}
        for topic, cls in ((TOPIC_POSE, PoseInFrame), (TOPIC_TF, FrameTransform), (TOPIC_JOINTS, JointStates)):
            sch = cls.get_schema()
            self.cids[topic] = w.register_channel(
                topic, sch.encoding, w.register_schema(sch.name, sch.encoding, bytes(sch.data)))
        layout = {"fields": [{"name": f.name, "n": f.n, "unit": f.unit, "doc": f.doc} for f in FIELDS],
                  "frame": "base (z up; see the device model)", "proto": STATE_PROTO_TEXT}
        for name, data in dict(metadata or {}, layout=layout).items():
            w.add_metadata(name, {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in data.items()})
        self.flush()

    @property
    def bytes_written(self) -> int:
        try:
            return self.stream.tell()
        except (OSError, ValueError):
            return 0

    def write_batch(self, slots: np.ndarray) -> None:
        """Append tick records (SLOT_DTYPE array, in tick order) as messages."""
        n = len(slots)
        if not n:
            return
        blob = encode_states(slots).tobytes()
        log = self.epoch_ns + np.rint((slots["t"] - self.t0) * 1e9).astype(np.int64)
        np.maximum(log, 0, out=log)
        log_l = log.tolist()
        idx = (slots["index"] & 0xFFFFFFFF).tolist()
        add = self.writer.add_message
        cid = self.cid_state
        S = PROTO_SIZE
        for i in range(n):
            lt = log_l[i]
            add(cid, lt, blob[i * S:(i + 1) * S], lt, idx[i])
        if self.viz_every:
            ticks = slots["tick"]
            for i in np.flatnonzero(ticks % self.viz_every == 0).tolist():
                self._write_viz(slots[i], log_l[i])
        if self.first_tick is None:
            self.first_tick = int(slots["tick"][0])
        self.last_tick = int(slots["tick"][-1])
        self.count += n

    def _write_viz(self, rec, log_time: int) -> None:
        from foxglove.messages import (FrameTransform, JointState, JointStates, Pose, PoseInFrame,
                                       Quaternion, Timestamp, Vector3)
        ts = Timestamp(sec=log_time // 1_000_000_000, nsec=log_time % 1_000_000_000)
        p, o = rec["position"].tolist(), rec["orientation"].tolist()
        pos = Vector3(x=p[0], y=p[1], z=p[2])
        rot = Quaternion(x=o[0], y=o[1], z=o[2], w=o[3])
        add = self.writer.add_message
        add(self.cids[TOPIC_POSE], log_time, PoseInFrame(
            timestamp=ts, frame_id="base", pose=Pose(position=pos, orientation=rot)).encode(), log_time)
        add(self.cids[TOPIC_TF], log_time, FrameTransform(
            timestamp=ts, parent_frame_id="base", child_frame_id="stylus",
            translation=pos, rotation=rot).encode(), log_time)
        q, qd, g, tau = rec["q"].tolist(), rec["qd"].tolist(), rec["gimbal"].tolist(), rec["torque"].tolist()
        joints = [JointState(name=JOINT_NAMES[i], position=q[i], velocity=qd[i], effort=tau[i]) for i in range(3)]
        joints += [JointState(name=JOINT_NAMES[3 + i], position=g[i]) for i in range(3)]
        add(self.cids[TOPIC_JOINTS], log_time, JointStates(timestamp=ts, joints=joints).encode(), log_time)
        self.viz_count += 1

    def flush(self) -> None:
        """Close the open chunk and push everything to the OS (no fsync)."""
        self.writer.flush()
        self.flushes += 1

    def close(self, metadata: Optional[dict] = None) -> None:
        """Write closing metadata (timing statistics…), the summary, and close the file."""
        w = self.writer
        for name, data in (metadata or {}).items():
            w.add_metadata(name, {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in data.items()})
        w.finish()
        self.stream.flush()
        if self._own:
            self.stream.close()


def _describe(exc: BaseException, path: str) -> str:
    import errno
    if isinstance(exc, OSError):
        if exc.errno == errno.ENOSPC:
            return f"disk full while writing {path}: recording stopped ({exc.strerror})"
        if exc.errno == errno.EFBIG:
            return f"file size limit reached while writing {path}: recording stopped ({exc.strerror})"
        return f"cannot write {path}: {exc.strerror or exc} (errno {exc.errno}); recording stopped"
    return f"recording to {path} failed: {type(exc).__name__}: {exc}"


def writer_main(ring_name: str, capacity: int, path: str, sink_options: dict, final_source=None,
                flush_interval: float = 0.5, poll_interval: float = 0.01,
                max_file_bytes: Optional[int] = None, owner_pid: Optional[int] = None) -> None:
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
    try:
        if max_file_bytes:
            import resource
            import signal
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
            resource.setrlimit(resource.RLIMIT_FSIZE, (int(max_file_bytes), resource.RLIM_INFINITY))
        sink = McapSink(path, **sink_options)
        ring.set_status("running")
        last_flush = time.monotonic()
        orphan = False
        while True:
            stop = ring.stop_requested
            if not orphan and owner_pid is not None and os.getppid() != owner_pid:
                orphan = True
            recs, lost = ring.read_available(max_count=capacity // 2)
            dropped += lost
            if len(recs):
                sink.write_batch(recs)
                saved += len(recs)
            now = time.monotonic()
            if now - last_flush >= flush_interval:
                sink.flush()
                last_flush = now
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
        ring.set_progress(saved, dropped, sink.flushes if sink else 0, sink.bytes_written if sink else 0)
        ring.set_error(_describe(exc, path))
        if sink is not None:
            try:
                sink.stream.close()
            except OSError:
                pass
    finally:
        ring.close()


def _process_main() -> None:
    """``python -m hapticbridge.recording.writer``: the writer process.

    Reads one JSON line of configuration from stdin, then (after the stop
    request) one JSON line of closing metadata. Ignores Ctrl-C: the owner
    stops it cleanly.
    """
    import signal
    import sys
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cfg = json.loads(sys.stdin.readline())

    def final_source():
        line = sys.stdin.readline()
        return json.loads(line) if line.strip() else {}

    writer_main(cfg["ring"], cfg["capacity"], cfg["path"], cfg["sink_options"], final_source,
                cfg["flush_interval"], cfg.get("poll_interval", 0.01), cfg.get("max_file_bytes"),
                cfg["owner_pid"])


if __name__ == "__main__":
    _process_main()
