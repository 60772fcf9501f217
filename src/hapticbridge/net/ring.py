"""The servo tick's side of serving: a preallocated ring of tick records in shared memory.

One writer (a tap on the servo thread), one reader (``Device.serve``'s publisher process).
Each slot is one ``recording.layout.SLOT_STRUCT`` record, packed by one ``pack_into``
per tick, with ``index`` = the tick number (``TickView.tick``) and ``host_t`` = the wall
clock (``time.time()``, s) of the tick: exactly the bytes of the native
``hapticbridge/<domain>/<ns>/state`` stream. The slot of tick ``n`` is
``n % capacity``; a reader that fell more than ``capacity`` ticks behind finds a row
whose index is not the one it wants and counts it dropped, never blocks the tick. The
tap wakes nobody: the reader polls ``head``. The consistency check (a row's index read
before and after its copy) relies on stores becoming visible in program order, as on
x86-64; on a weakly ordered CPU (ARM) a torn row is possible, if rare.
"""
from __future__ import annotations

import struct
import time
from typing import Any, Callable, Optional

from ..recording.layout import FIELDS, SLOT_SIZE, SLOT_STRUCT
from ..stylus import stylus_quaternion_continuous

__all__ = ["SharedTickRing", "ROW", "ROW_SIZE", "COUNTERS"]

ROW_SIZE = SLOT_SIZE

#: each field's place in a row unpacked by SLOT_STRUCT (index 0 is the row's index = tick)
ROW: dict[str, slice] = {}
_i = 1
for _f in FIELDS:
    ROW[_f.name] = slice(_i, _i + _f.n)
    _i += _f.n
del _i, _f


_ORIENTATION = struct.Struct("<4d")
_OR_AT = 8 * ROW["orientation"].start      # byte offset of the quaternion in a row
_UNPACK_FROM = SLOT_STRUCT.unpack_from
_INDEX = struct.Struct("<q")
_Q, _G = ROW["q"].start, ROW["gimbal"].start


#: header of a SharedTickRing (bytes before the rows); each field 8 bytes, little-endian
SHARED_HEADER = 1024
_H_HEAD = 0            # i64, the tap: one past the newest tick written (0: none yet)
_H_FIRST = 8           # i64, the tap: the first tick written (-1: none yet)
# the publisher process's counters (for Server.status()), from offset 64
COUNTERS = ("published", "rows", "dropped", "publish_errors", "pid", "state")
_H_COUNTERS = 64
_H_CPU = 128           # f64, the publisher process's CPU time so far (s)
_H_SENT = 192          # i64, the publisher: commands sent to the serving process (repeats not counted)
_H_TEXT = 256          # UTF-8, NUL-terminated: the last publish error (up to 383 bytes)
_H_IO_ERROR = 640      # UTF-8, NUL-terminated: the publisher's own fatal error (up to 383 bytes)
_TEXT_LEN = 384
_I64X6 = struct.Struct("<6q")
_F64 = struct.Struct("<d")


#: shared-memory blocks whose close failed (still in use): kept until exit, not collected
_UNCLOSED: list = []


class SharedTickRing:
    """``capacity`` rows in a ``multiprocessing.shared_memory`` block, with a header: the tap's
    ``head`` and ``first``, and the reading process's counters (``COUNTERS``, its CPU time and
    two texts). The servo process creates it (``SharedTickRing(capacity)``) and installs
    ``make_tap()``, which packs the row and then the head: nothing wakes the reader, which
    polls ``head`` (a wake-up across processes costs the servo thread a system call and an
    interrupt of the other CPU each tick; a poll costs it nothing). The publisher process
    attaches with ``SharedTickRing(capacity, name=...)`` and reads rows with ``read`` and
    ``read_filled``."""

    def __init__(self, capacity: int = 4096, *, name: Optional[str] = None,
                 clock: Callable[[], float] = time.time) -> None:
        from ..recording.ring import open_shared_memory
        if not isinstance(capacity, int) or capacity < 16:
            raise ValueError(f"ring capacity must be an int >= 16 rows, got {capacity!r}")
        size = SHARED_HEADER + capacity * ROW_SIZE
        self.shm, self.owner = open_shared_memory(name, size)
        self.name = self.shm.name
        mem = self.shm.buf
        assert mem is not None
        self.mem: memoryview = mem
        if self.owner:
            # every page touched now, not by the servo thread's first lap (a page fault and a
            # page zeroed in the kernel every 13 ticks of its first 4 s)
            mem[:size] = bytes(size)
            _INDEX.pack_into(mem, _H_FIRST, -1)
        self.capacity = capacity
        self.view = mem[SHARED_HEADER:size]      # the rows
        self.clock = clock

    @property
    def head(self) -> int:
        return _INDEX.unpack_from(self.mem, _H_HEAD)[0]

    @head.setter
    def head(self, value: int) -> None:
        _INDEX.pack_into(self.mem, _H_HEAD, value)

    @property
    def first(self) -> Optional[int]:
        v = _INDEX.unpack_from(self.mem, _H_FIRST)[0]
        return None if v < 0 else v

    @first.setter
    def first(self, value: Optional[int]) -> None:
        _INDEX.pack_into(self.mem, _H_FIRST, -1 if value is None else value)

    def make_tap(self, orientation: bool = False) -> Callable[[Any], None]:
        """The servo thread's tap: the row (its orientation NaN unless ``orientation``: the
        publisher computes it), then ``first`` (once) and ``head``; no wake-up."""
        pack = SLOT_STRUCT.pack_into
        pack_i = _INDEX.pack_into
        mem = self.mem
        cap = self.capacity
        size = ROW_SIZE
        base = SHARED_HEADER
        clock = self.clock
        nan = float("nan")
        started = [False]

        def tap(p: Any) -> None:
            n = p.tick
            pack(mem, base + (n % cap) * size, n,
                 p.t, n, p.seq, *p.raw, *p.raw_gimbal, *p.q, *p.qd, *p.p, *p.v, *p.gimbal,
                 nan, nan, nan, nan, p.buttons, *p.force, *p.torque, p.fault_code, p.mode_code, p.status,
                 clock())
            if not started[0]:
                started[0] = True
                pack_i(mem, _H_FIRST, n)
            pack_i(mem, _H_HEAD, n + 1)

        def tap_orientation(p: Any) -> None:
            n = p.tick
            pack(mem, base + (n % cap) * size, n,
                 p.t, n, p.seq, *p.raw, *p.raw_gimbal, *p.q, *p.qd, *p.p, *p.v, *p.gimbal,
                 *p.quat, p.buttons, *p.force, *p.torque, p.fault_code, p.mode_code, p.status, clock())
            if not started[0]:
                started[0] = True
                pack_i(mem, _H_FIRST, n)
            pack_i(mem, _H_HEAD, n + 1)

        return tap_orientation if orientation else tap

    def read(self, n: int) -> Optional[bytes]:
        """The row of tick ``n`` (its 320 bytes), or None when it was overwritten (the reader
        fell ``capacity`` ticks behind) or never written."""
        off = (n % self.capacity) * ROW_SIZE
        raw = bytes(self.view[off:off + ROW_SIZE])
        if int.from_bytes(raw[:8], "little", signed=True) != n:
            return None
        return raw

    def read_filled(self, n: int, quat: list, model: Any) -> Optional[tuple[bytes, tuple]]:
        """The row of tick ``n`` with its stylus quaternion (the tap leaves it NaN) computed
        from the row's joint and gimbal angles, continuous with ``quat`` (the previous one,
        updated in place; as Pipeline.quat): (row bytes, the values as unpacked, their
        orientation still NaN), or None as ``read``. The servo process's memory is only read
        (the row copied, checked to be tick ``n`` before and after the copy)."""
        off = (n % self.capacity) * ROW_SIZE
        row = bytearray(self.view[off:off + ROW_SIZE])
        if _INDEX.unpack_from(self.view, off)[0] != n:   # overwritten while copied (or never written)
            return None
        v = _UNPACK_FROM(row, 0)
        if v[0] != n:
            return None
        stylus_quaternion_continuous(quat, v[_Q], v[_Q + 1], v[_Q + 2], v[_G], v[_G + 1], v[_G + 2], model)
        _ORIENTATION.pack_into(row, _OR_AT, quat[0], quat[1], quat[2], quat[3])
        return bytes(row), v

    # -- remote commands in flight --------------------------------------------------------
    def count_sent(self) -> int:
        """The publisher: one more command for the serving process; its number (the new count)."""
        n = _INDEX.unpack_from(self.mem, _H_SENT)[0] + 1
        _INDEX.pack_into(self.mem, _H_SENT, n)
        return n

    @property
    def sent(self) -> int:
        return _INDEX.unpack_from(self.mem, _H_SENT)[0]

    def sent_reader(self) -> Callable[[], int]:
        """A fast ``sent`` for the servo thread."""
        unpack, mem = _INDEX.unpack_from, self.mem
        return lambda: unpack(mem, _H_SENT)[0]

    # -- the publisher's counters ---------------------------------------------------------
    def counters(self) -> dict:
        """The publisher's counters (``COUNTERS``), CPU time (s) and texts, as last written."""
        out: dict = dict(zip(COUNTERS, _I64X6.unpack_from(self.mem, _H_COUNTERS)))
        out["cpu_s"] = _F64.unpack_from(self.mem, _H_CPU)[0]
        out["last_publish_error"] = self._text(_H_TEXT)
        out["io_error"] = self._text(_H_IO_ERROR)
        return out

    def set_counters(self, published: int, rows: int, dropped: int, publish_errors: int, pid: int,
                     state: int, cpu_s: float) -> None:
        _I64X6.pack_into(self.mem, _H_COUNTERS, published, rows, dropped, publish_errors, pid, state)
        _F64.pack_into(self.mem, _H_CPU, cpu_s)

    def set_text(self, which: str, text: Optional[str]) -> None:
        """``which``: "last_publish_error" or "io_error"."""
        off = _H_TEXT if which == "last_publish_error" else _H_IO_ERROR
        data = (text or "").encode("utf-8", "replace")[:_TEXT_LEN - 1]
        self.mem[off:off + len(data) + 1] = data + b"\0"

    def _text(self, off: int) -> Optional[str]:
        raw = bytes(self.mem[off:off + _TEXT_LEN]).split(b"\0", 1)[0]
        return raw.decode("utf-8", "replace") or None

    def close(self) -> None:
        """Detach (and free the block if this side created it). A buffer still in use (a tap
        in the middle of its pack) is waited for, briefly; a block that cannot be closed stays
        mapped until exit (kept referenced), its name unlinked all the same."""
        for _ in range(50):
            try:
                self.view.release()
                self.mem.release()
                self.shm.close()
                break
            except BufferError:
                time.sleep(0.001)
        else:
            _UNCLOSED.append(self.shm)
        if self.owner:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
