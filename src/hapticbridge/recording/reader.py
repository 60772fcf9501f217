"""Read a hapticbridge MCAP recording into numpy arrays.

``load(path)`` walks the file record by record with the mcap library's
stream reader, so a file whose writer was killed (no summary, a torn last
chunk) still loads: everything up to the last complete chunk is returned
and ``Recording.truncated`` is True. Every chunk's CRC is checked: a damaged
chunk (a flipped bit on disk) is skipped, never loaded, and reading goes on
with the next one; ``Recording.damaged`` says what was skipped (its ticks show
in ``gaps``) and ``load`` warns (``RecordingDamagedWarning``).
"""
from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Dict, Iterator, Union

import numpy as np

from ..errors import HapticBridgeError, RecordingError  # noqa: F401 - re-exported
from .layout import FIELDS, PROTO_SIZE, STATE_SCHEMA_NAME, decode_states
from .writer import TOPIC_STATE

__all__ = ["Recording", "load", "RecordingError", "RecordingDamagedWarning"]


class RecordingDamagedWarning(UserWarning):
    """A recording had damaged chunks; they were skipped (``Recording.damaged``)."""


@dataclass
class Recording:
    """One recording as arrays, one row per servo tick (SI units, base frame).

    Columns (see ``FIELDS`` / ``units``): t (s), tick, seq, raw, raw_gimbal
    (transport units), q (rad), qd (rad/s), position (m), velocity (m/s),
    gimbal (rad), orientation (x, y, z, w), buttons, force (N), torque (N·m),
    fault_code, mode_code, status; host_t (s, host monotonic clock at the
    tick: its differences are the real servo periods); log_time (ns since
    the Unix epoch).
    ``metadata``: name → dict (device, model, calibration, servo_timing,
    recording). ``truncated``: the file ended early (killed writer).
    ``damaged``: one description per part skipped because it failed its CRC
    (or did not decompress); empty for an intact file.
    """

    path: str
    t: np.ndarray
    tick: np.ndarray
    seq: np.ndarray
    raw: np.ndarray
    raw_gimbal: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    gimbal: np.ndarray
    orientation: np.ndarray
    buttons: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    fault_code: np.ndarray
    mode_code: np.ndarray
    status: np.ndarray
    host_t: np.ndarray
    log_time: np.ndarray
    sequence: np.ndarray
    metadata: dict = field(default_factory=dict)
    truncated: bool = False
    damaged: list = field(default_factory=list)
    units: dict = field(default_factory=lambda: {f.name: f.unit for f in FIELDS})

    def __len__(self) -> int:
        return len(self.t)

    @property
    def periods(self) -> np.ndarray:
        """Device-time differences between consecutive ticks (s)."""
        return np.diff(self.t)

    @property
    def gaps(self) -> int:
        """Ticks missing from the file (0 for a complete recording)."""
        if len(self.tick) < 2:
            return 0
        return int(self.tick[-1] - self.tick[0] + 1 - len(self.tick))

    def columns(self) -> dict:
        """Field name → array, in layout order."""
        return {f.name: getattr(self, f.name) for f in FIELDS}


def _meta_value(v: str):
    try:
        return json.loads(v)
    except (TypeError, ValueError):
        return v


def iter_records(f: BinaryIO, damaged: list) -> Iterator:
    """The records of an MCAP stream in file order, with every chunk's CRC checked here: a
    chunk that fails it (or does not decompress) is skipped and described in ``damaged``, and
    reading goes on with the next chunk. A torn tail ends the iteration with an exception."""
    from mcap.records import Chunk, DataEnd
    from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

    records = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=1 << 30).records
    n = 0
    while True:
        try:
            rec = next(records)
        except StopIteration:
            return
        except CRCValidationError as exc:
            if not isinstance(exc.record, DataEnd):
                raise
            if not damaged:      # the skipped chunks explain it; else a record outside them is bad
                damaged.append(f"the data section fails its CRC ({exc}): a record outside the chunks "
                               f"is damaged")
            yield exc.record
            return
        if isinstance(rec, Chunk):
            n += 1
            try:
                inner = breakup_chunk(rec, validate_crc=True)
            except Exception as exc:  # noqa: BLE001 - CRC mismatch, bad compressed data
                damaged.append(f"chunk {n} (log times {rec.message_start_time}..{rec.message_end_time} ns, "
                               f"{len(rec.data)} bytes) is damaged and was skipped: {type(exc).__name__}: {exc}")
                continue
            yield from inner
        else:
            yield rec


def load(path: Union[str, os.PathLike]) -> Recording:
    """Load a recording (``/omni/state`` of a hapticbridge MCAP file, or the CRTK topics of
    a ``profile="ros2"`` one: recording/ros2.load_ros2) into arrays.

    Robust to a truncated tail: returns every complete chunk before it and
    sets ``truncated``. A chunk that fails its CRC is skipped (its ticks are
    missing: ``gaps``), listed in ``damaged`` and warned about
    (RecordingDamagedWarning). Raises RecordingError if the file is not MCAP
    or holds no ``/omni/state`` channel.
    """
    from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema

    path = os.fspath(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot open recording {path}: {exc.strerror or exc}") from exc
    schemas, chunks, log_times, seqs = {}, [], [], []
    state_cid = None
    metadata: dict = {}
    truncated = True
    damaged: list = []
    ros2 = False
    with f:
        try:
            for rec in iter_records(f, damaged):
                if isinstance(rec, Header) and rec.profile == "ros2":
                    ros2 = True          # a ROS 2 form recording (recording/ros2.py)
                    break
                if isinstance(rec, Message):
                    if rec.channel_id == state_cid:
                        chunks.append(rec.data)
                        log_times.append(rec.log_time)
                        seqs.append(rec.sequence)
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    if rec.topic == TOPIC_STATE:
                        sch = schemas.get(rec.schema_id)
                        if sch is None or sch.name != STATE_SCHEMA_NAME:
                            raise RecordingError(f"{path}: {TOPIC_STATE} has schema "
                                                 f"{getattr(sch, 'name', None)!r}, expected {STATE_SCHEMA_NAME}")
                        state_cid = rec.id
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = {k: _meta_value(v) for k, v in rec.metadata.items()}
                elif isinstance(rec, (DataEnd, Footer)):
                    truncated = False
                    break
        except RecordingError:
            raise
        except Exception as exc:  # noqa: BLE001 - a torn tail: keep what was complete
            if not schemas and state_cid is None and not metadata:
                raise RecordingError(f"{path} is not a readable MCAP file: {type(exc).__name__}: {exc}") from exc
    if ros2:
        from .ros2 import load_ros2
        return load_ros2(path)
    if damaged:
        warnings.warn(f"{path}: {len(damaged)} damaged part(s) skipped: {damaged[0]}"
                      + (" (and more: Recording.damaged)" if len(damaged) > 1 else ""),
                      RecordingDamagedWarning, stacklevel=2)
    if state_cid is None and "layout" not in metadata:   # ours (the layout) with no tick yet: 0 ticks
        raise RecordingError(f"{path} holds no {TOPIC_STATE} channel: not a hapticbridge recording")
    bad = [i for i, c in enumerate(chunks) if len(c) != PROTO_SIZE]
    if bad:
        raise RecordingError(f"{path}: {len(bad)} {TOPIC_STATE} message(s) of unexpected size "
                             f"(first at message {bad[0]}: {len(chunks[bad[0]])} bytes, expected {PROTO_SIZE})")
    try:
        arr = decode_states(b"".join(chunks), len(chunks))
    except ValueError as exc:
        raise RecordingError(f"{path}: {exc}") from exc
    cols: Dict[str, Any] = {fd.name: np.array(arr[fd.name]) for fd in FIELDS}   # the columns
    for fd in FIELDS:
        if fd.kind != "f8":
            cols[fd.name] = cols[fd.name].astype(np.int64)
    return Recording(path=path, log_time=np.array(log_times, dtype=np.int64),
                     sequence=np.array(seqs, dtype=np.int64), metadata=metadata,
                     truncated=truncated, damaged=damaged, **cols)
