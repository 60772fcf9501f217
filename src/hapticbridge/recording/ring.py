"""A preallocated shared-memory ring of tick records: one writer (the servo
thread), one reader (the writer process).

Layout: a 512-byte header, then ``capacity`` slots of ``SLOT_SIZE`` bytes.
The servo side packs one slot per tick with a single ``Struct.pack_into``
and then publishes the new head (count of ticks written). The reader copies
a range of slots and checks afterwards that the servo side had not started
to overwrite them (``head`` not more than ``capacity - 1`` ahead); slots it
could not save are counted as dropped, never silently lost.
"""
from __future__ import annotations

import struct
from multiprocessing import shared_memory
from time import perf_counter
from typing import Callable, Optional

import numpy as np

from .layout import SLOT_DTYPE, SLOT_SIZE, SLOT_STRUCT

__all__ = ["SharedRing", "HEADER_SIZE", "STATUS", "open_shared_memory"]

HEADER_SIZE = 512
_U64 = struct.Struct("<Q")
_I64 = struct.Struct("<q")
# header offsets (bytes); the head sits alone in the first cache line
_HEAD = 0          # written by the servo side: ticks written so far
_STATUS = 64       # written by the writer process: see STATUS
_SAVED = 72        # writer: ticks saved to the file
_DROPPED = 80      # writer: ticks lost to ring overflow
_STOP = 88         # written by the owner: 1 = drain and finish
_FLUSHES = 96      # writer: chunks flushed
_BYTES = 104       # writer: bytes written to the file so far
_ERROR = 128       # writer: UTF-8 error message, up to 384 bytes
_ERROR_LEN = HEADER_SIZE - _ERROR

STATUS = {"starting": 0, "running": 1, "finished": 2, "error": 3}


def untrack_shared_memory(shm: shared_memory.SharedMemory) -> None:
    """Keep an attaching process's resource tracker from unlinking the block
    when that process exits (Python < 3.13 registers attachers too)."""
    try:
        from multiprocessing import resource_tracker
        # the private name is the one registered (with its "/" on POSIX); shm.name drops it
        resource_tracker.unregister(getattr(shm, "_name"), "shared_memory")  # noqa: B009
    except Exception:  # noqa: BLE001 - best effort; only affects clean-up warnings
        pass


def open_shared_memory(name: Optional[str], size: int) -> tuple[shared_memory.SharedMemory, bool]:
    """(block, created): a new block of ``size`` bytes when ``name`` is None, else the named
    one attached (untracked: its creator frees it), ValueError when it is smaller than ``size``."""
    if name is None:
        return shared_memory.SharedMemory(create=True, size=size), True
    shm = shared_memory.SharedMemory(name=name)
    untrack_shared_memory(shm)
    if shm.size < size:
        got = shm.size
        shm.close()
        raise ValueError(f"shared memory {name!r} is {got} bytes, expected {size}")
    return shm, False


class SharedRing:
    """The ring in a ``multiprocessing.shared_memory`` block.

    Create it with ``SharedRing(capacity)`` in the owner, attach with
    ``SharedRing.attach(name, capacity)`` in the writer process.
    """

    def __init__(self, capacity: int = 16384, *, name: Optional[str] = None) -> None:
        if not isinstance(capacity, int) or capacity < 16:
            raise ValueError(f"ring capacity must be an int >= 16 slots, got {capacity!r}")
        self.capacity = capacity
        size = HEADER_SIZE + capacity * SLOT_SIZE
        self.shm, self.owner = open_shared_memory(name, size)
        self.name = self.shm.name
        buf = self.shm.buf
        assert buf is not None   # None only after shm.close()
        self.buf: memoryview = buf
        if self.owner:
            buf[:HEADER_SIZE] = bytes(HEADER_SIZE)
        self.slots = np.ndarray((capacity,), dtype=SLOT_DTYPE, buffer=self.buf, offset=HEADER_SIZE)
        self.tail = 0  # reader side: next index to read

    @classmethod
    def attach(cls, name: str, capacity: int) -> "SharedRing":
        return cls(capacity, name=name)

    # -- header fields ------------------------------------------------------------
    def _get(self, off: int) -> int:
        return _U64.unpack_from(self.buf, off)[0]

    def _set(self, off: int, value: int) -> None:
        _U64.pack_into(self.buf, off, value)

    head = property(lambda self: self._get(_HEAD), doc="ticks written by the servo side")
    saved = property(lambda self: self._get(_SAVED), doc="ticks the writer saved")
    dropped = property(lambda self: self._get(_DROPPED), doc="ticks lost to overflow")
    flushes = property(lambda self: self._get(_FLUSHES), doc="chunks flushed to the file")
    file_bytes = property(lambda self: self._get(_BYTES), doc="bytes written to the file")
    stop_requested = property(lambda self: bool(self._get(_STOP)))

    @property
    def status(self) -> str:
        code = self._get(_STATUS)
        return next((k for k, v in STATUS.items() if v == code), f"unknown({code})")

    def set_status(self, status: str) -> None:
        self._set(_STATUS, STATUS[status])

    def set_progress(self, saved: int, dropped: int, flushes: int, nbytes: int) -> None:
        self._set(_SAVED, saved)
        self._set(_DROPPED, dropped)
        self._set(_FLUSHES, flushes)
        self._set(_BYTES, nbytes)

    def request_stop(self) -> None:
        self._set(_STOP, 1)

    @property
    def error(self) -> str:
        raw = bytes(self.buf[_ERROR:HEADER_SIZE]).split(b"\0", 1)[0]
        return raw.decode("utf-8", "replace")

    def set_error(self, message: str) -> None:
        data = message.encode("utf-8")[:_ERROR_LEN - 1]
        self.buf[_ERROR:_ERROR + len(data) + 1] = data + b"\0"
        self.set_status("error")

    # -- the servo side -----------------------------------------------------------
    def make_tap(self) -> Callable:
        """A ``tap(view)`` for ``Device.add_tap`` (a TickView): packs the tick's values
        (see layout.FIELDS) into the next slot and publishes the head.
        One pack_into, no allocation that outlives the call."""
        pack = SLOT_STRUCT.pack_into
        clock = perf_counter
        pack_head = _U64.pack_into
        buf = self.buf
        mask_cap = self.capacity
        n = self.head

        def tap(p) -> None:
            nonlocal n
            pack(buf, HEADER_SIZE + (n % mask_cap) * SLOT_SIZE, n,
                 p.t, p.tick, p.seq, *p.raw, *p.raw_gimbal, *p.q, *p.qd, *p.p, *p.v, *p.gimbal,
                 *p.quat, p.buttons, *p.force, *p.torque, p.fault_code, p.mode_code, p.status, clock())
            n += 1
            pack_head(buf, 0, n)

        return tap

    # -- the reader side ----------------------------------------------------------
    def read_available(self, max_count: Optional[int] = None) -> tuple[np.ndarray, int]:
        """Copy the slots written since the last call: (records, newly dropped).

        Records come out in tick order, as a fresh SLOT_DTYPE array.
        """
        cap = self.capacity
        head = self.head
        start = self.tail
        lost = 0
        if head - start > cap - 1:           # overwritten (or being overwritten) already
            lost += head - (cap - 1) - start
            start = head - (cap - 1)
        end = head if max_count is None else min(head, start + max_count)
        if end <= start:
            self.tail = max(self.tail, start)
            return self.slots[:0].copy(), lost
        a, b = start % cap, end % cap
        if a < b:
            out = self.slots[a:b].copy()
        else:
            out = np.concatenate((self.slots[a:], self.slots[:b]))
        head_after = self.head
        first_safe = head_after - (cap - 1)   # slots below this may have been overwritten meanwhile
        if first_safe > start:
            cut = min(first_safe - start, len(out))
            lost += cut
            out = out[cut:]
            start += cut
        self.tail = end
        if len(out) and (out["index"][0] != start or out["index"][-1] != end - 1):
            # never expected: the layout or the servo side misbehaved; keep what is consistent
            good = out["index"] == np.arange(start, end)
            lost += int((~good).sum())
            out = out[good]
        return out, lost

    def close(self) -> None:
        """Detach (and free the block if this side created it)."""
        self.slots = np.empty(0, dtype=SLOT_DTYPE)  # release the view before closing the mapping
        try:
            self.buf.release()
        except (AttributeError, BufferError, ValueError):
            pass
        try:
            self.shm.close()
        except BufferError:
            return
        if self.owner:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
