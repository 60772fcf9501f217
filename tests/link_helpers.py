"""Shared by the firmware-link tests (serial, CAN, emulator): a tiny servo loop."""
from __future__ import annotations

import time

from hapticbridge.errors import TransportError
from hapticbridge.types import MotorCommand, RawSample


def pump(t, n, values=(0, 0, 0), enable=False, write=True):
    """Tick on n fresh state frames, answering each with one command (a tiny servo loop).
    Returns the samples and the transport errors raised on the way (DeviceLost included)."""
    s, c = RawSample(), MotorCommand()
    out, errors = [], []
    guard = time.monotonic() + 20.0 + 0.01 * n      # a hang guard, not a timing assertion
    while len(out) < n:
        assert time.monotonic() < guard, f"no progress after {len(out)} frames, errors {errors[-3:]}"
        try:
            fresh = t.read(s, 0.05)
        except TransportError as exc:
            errors.append(exc)
            continue
        if fresh:
            out.append(s.copy())
            if write:
                c.values[:] = list(values)
                c.enable, c.seq = enable, s.seq
                t.write(c)
    return out, errors
