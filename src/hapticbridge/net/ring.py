"""The servo tick's side of serving: a preallocated ring of tick records.

One writer (a tap on the servo thread), one reader. Each slot is one
``recording.layout.SLOT_STRUCT`` record, packed by one ``pack_into`` per tick,
with ``index`` = the tick number (``TickView.tick``) and ``host_t`` = the wall
clock (``time.time()``, s) of the tick: exactly the bytes of the native
``hapticbridge/<domain>/<ns>/state`` stream. The slot of tick ``n`` is
``n % capacity``; a reader that fell more than ``capacity`` ticks behind finds a
row whose index is not the one it wants and counts it dropped, never blocks the
tick.

``TickRing`` lives in the process (its tap wakes a reader thread with a lock
release, as teleop/io.py's ``kick``); ``SharedTickRing`` lives in shared memory,
for ``Device.serve``'s publisher process, and its tap wakes nobody (the reader
polls). The shared ring's consistency check (a row's index read before and after
its copy) relies on stores becoming visible in program order, as on x86-64; on a
weakly ordered CPU (ARM) a torn row is possible, if rare.
"""
from __future__ import annotations

import struct
import threading
import time
from typing import Any, Callable, Optional

from ..recording.layout import FIELDS, SLOT_SIZE, SLOT_STRUCT
from ..stylus import stylus_quaternion_continuous

__all__ = ["TickRing", "ROW", "ROW_SIZE", "fill_orientation"]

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


def fill_orientation(row: bytes, quat: list, model: Any) -> tuple[bytes, tuple]:
    """A row packed without its orientation (``make_tap(orientation=False)``) with the stylus
    quaternion computed from its joint and gimbal angles, continuous with ``quat`` (the
    previous one, updated in place; as Pipeline.quat). Returns (row bytes, unpacked values)."""
    v = SLOT_STRUCT.unpack(row)
    q, g = ROW["q"].start, ROW["gimbal"].start
    stylus_quaternion_continuous(quat, v[q], v[q + 1], v[q + 2], v[g], v[g + 1], v[g + 2], model)
    row = row[:_OR_AT] + _ORIENTATION.pack(*quat) + row[_OR_AT + 32:]
    return row, SLOT_STRUCT.unpack(row)


class TickRing:
    """``capacity`` rows of SLOT_STRUCT in one bytearray (allocated once).

    ``make_tap()`` gives the servo thread's tap; the reader calls ``wait(timeout)``
    then ``read(n)`` for each tick from its last one up to ``head``."""

    def __init__(self, capacity: int = 4096, *, clock: Callable[[], float] = time.time) -> None:
        if not isinstance(capacity, int) or capacity < 16:
            raise ValueError(f"ring capacity must be an int >= 16 rows, got {capacity!r}")
        self.capacity = capacity
        self.buf: Any = bytearray(capacity * ROW_SIZE)
        self.view = memoryview(self.buf)
        self.clock = clock
        #: one past the newest tick written (0: none yet); written by the tap only
        self.head = 0
        #: the first tick written (None: none yet)
        self.first: Optional[int] = None
        self.bell = threading.Lock()      # a binary semaphore: locked = the reader is idle
        self.bell.acquire()

    def make_tap(self, orientation: bool = True) -> Callable[[Any], None]:
        """A ``tap(view)`` for ``Device.add_tap``: packs the TickView into the tick's row
        (one pack_into, nothing allocated that outlives the call) and wakes the reader.
        ``orientation=False`` leaves the stylus quaternion out (NaN): computing it is most
        of the tap's work, and the reader can do it from the row's joint and gimbal angles
        (``fill_orientation``), off the servo thread."""
        pack = SLOT_STRUCT.pack_into
        buf = self.buf
        cap = self.capacity
        size = ROW_SIZE
        clock = self.clock
        bell = self.bell
        locked, release = bell.locked, bell.release
        ring = self
        nan = float("nan")

        def tap(p: Any) -> None:
            n = p.tick
            pack(buf, (n % cap) * size, n,
                 p.t, n, p.seq, *p.raw, *p.raw_gimbal, *p.q, *p.qd, *p.p, *p.v, *p.gimbal,
                 *p.quat, p.buttons, *p.force, *p.torque, p.fault_code, p.mode_code, p.status, clock())
            if ring.first is None:
                ring.first = n
            ring.head = n + 1
            if locked():
                try:
                    release()
                except RuntimeError:      # released meanwhile (close)
                    pass

        def tap_no_orientation(p: Any) -> None:
            n = p.tick
            pack(buf, (n % cap) * size, n,
                 p.t, n, p.seq, *p.raw, *p.raw_gimbal, *p.q, *p.qd, *p.p, *p.v, *p.gimbal,
                 nan, nan, nan, nan, p.buttons, *p.force, *p.torque, p.fault_code, p.mode_code, p.status,
                 clock())
            if ring.first is None:
                ring.first = n
            ring.head = n + 1
            if locked():
                try:
                    release()
                except RuntimeError:
                    pass

        return tap if orientation else tap_no_orientation

    def wake(self) -> None:
        """Wake the reader (close)."""
        if self.bell.locked():
            try:
                self.bell.release()
            except RuntimeError:
                pass

    def wait(self, timeout: float) -> None:
        """The reader: block until the next tap (or ``timeout`` s)."""
        self.bell.acquire(True, timeout)

    def read(self, n: int) -> Optional[bytes]:
        """The row of tick ``n`` (its 320 bytes), or None when it was overwritten (the reader
        fell ``capacity`` ticks behind) or never written."""
        off = (n % self.capacity) * ROW_SIZE
        raw = bytes(self.view[off:off + ROW_SIZE])    # one copy (the GIL: never half a pack)
        if int.from_bytes(raw[:8], "little", signed=True) != n:
            return None
        return raw

    def read_filled(self, n: int, quat: list, model: Any) -> Optional[tuple[bytes, tuple]]:
        """``fill_orientation(read(n), ...)`` in one unpack and one copy: the row of tick ``n``
        unpacked in place, its stylus quaternion (continuous with ``quat``, updated in place)
        written into the ring's row, then the row copied out. Returns (row bytes, the values
        as unpacked: their orientation the NaN the tap wrote, ``quat`` holds it), or None
        when the row was overwritten or never written (as ``read``)."""
        off = (n % self.capacity) * ROW_SIZE
        buf = self.buf
        v = _UNPACK_FROM(buf, off)
        if v[0] != n:
            return None
        stylus_quaternion_continuous(quat, v[_Q], v[_Q + 1], v[_Q + 2], v[_G], v[_G + 1], v[_G + 2], model)
        _ORIENTATION.pack_into(buf, off + _OR_AT, quat[0], quat[1], quat[2], quat[3])
        raw = bytes(self.view[off:off + ROW_SIZE])    # one copy (the GIL: never half a pack)
        if raw[:8] != _INDEX.pack(n):      # overwritten meanwhile (the tap wrote tick n + capacity)
            return None
        return raw, v

    def close(self) -> None:
        self.wake()
        try:
            self.view.release()
        except (BufferError, ValueError):
            pass


# -- the ring in shared memory: the servo process writes, the publisher process reads -----------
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


class SharedTickRing(TickRing):
    """A TickRing in a ``multiprocessing.shared_memory`` block, with a header: the tap's
    ``head`` and ``first``, and the reading process's counters (``COUNTERS``, its CPU time and
    two texts). The servo process creates it (``SharedTickRing(capacity)``) and installs
    ``make_tap()``, which packs the row and then the head: nothing wakes the reader, which
    polls ``head`` (a wake-up across processes costs the servo thread a system call and an
    interrupt of the other CPU each tick; a poll costs it nothing). The publisher process
    attaches with ``SharedTickRing(capacity, name=...)``; rows and reads are TickRing's."""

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
        self.view = mem[SHARED_HEADER:size]
        self.buf = self.view          # TickRing's reads take a buffer: the rows' region
        self.clock = clock
        self.bell = threading.Lock()  # unused across processes (wait() polls); close() wakes nothing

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

    def read_filled(self, n: int, quat: list, model: Any) -> Optional[tuple[bytes, tuple]]:
        """As TickRing.read_filled, on a copy: the servo process's memory is only read here
        (the row copied, checked to be tick ``n`` before and after the copy, the orientation
        written into the copy)."""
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

    def wake(self) -> None:
        """Nothing to wake: the reader polls."""

    def wait(self, timeout: float) -> None:
        """The reader: sleep ``timeout`` s (it polls ``head``)."""
        time.sleep(timeout)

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
