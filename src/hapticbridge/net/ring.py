"""The servo tick's side of serving: a preallocated in-process ring of tick records.

One writer (a tap on the servo thread), one reader (the server's I/O thread).
Each slot is one ``recording.layout.SLOT_STRUCT`` record, packed by one
``pack_into`` per tick, with ``index`` = the tick number (``TickView.tick``) and
``host_t`` = the wall clock (``time.time()``, s) of the tick: exactly the bytes
of the native ``hapticbridge/<domain>/<ns>/state`` stream. The slot of tick
``n`` is ``n % capacity``; a reader that fell more than ``capacity`` ticks behind
finds a row whose index is not the one it wants and counts it dropped, never
blocks the tick. After packing, the tap wakes the I/O thread as teleop/io.py's
``kick`` does (a lock release, after the tick's output is written).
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
        self.buf = bytearray(capacity * ROW_SIZE)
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
