"""Network impairment: delay, jitter, loss, reordering and duplication.

An ``Impairment`` sits on the sending side of a link: ``submit(data, now)``
schedules each datagram for delivery at ``now + delay + jitter`` (or drops
it, or schedules it twice), and ``due(now)`` hands back the ones whose time
has come, in delivery order. ``now`` is whatever clock the caller runs on:
the wall clock for UDP, the device time for lock-step tests, where the
delays are then exact and a run is a pure function of ``seed``.
"""
from __future__ import annotations

import heapq
import random
from math import isfinite
from typing import Optional, Union

__all__ = ["Impairment"]


def _check(value: float, name: str, hi: Optional[float] = None) -> float:
    v = float(value)
    if not isfinite(v) or v < 0.0 or (hi is not None and v > hi):
        rng = f"in [0, {hi}]" if hi is not None else ">= 0"
        raise ValueError(f"{name} must be a finite number {rng}, got {value!r}")
    return v


class Impairment:
    """Impair one direction of a link (all times in seconds, probabilities 0..1).

    ``delay``: fixed one-way delay; ``jitter``: extra delay drawn uniformly in
    [0, jitter] per packet (packets may overtake each other); ``loss``:
    probability a packet is dropped; ``reorder``: probability a packet is held
    back by a further ``reorder_gap`` so later ones overtake it;
    ``duplicate``: probability a packet is delivered twice (the copy up to
    ``reorder_gap`` later). ``seed`` makes the sequence reproducible.
    """

    def __init__(self, delay: float = 0.0, jitter: float = 0.0, loss: float = 0.0,
                 reorder: float = 0.0, duplicate: float = 0.0, *, reorder_gap: float = 0.005,
                 seed: int = 0) -> None:
        self.delay = _check(delay, "delay (s)")
        self.jitter = _check(jitter, "jitter (s)")
        self.loss = _check(loss, "loss probability", 1.0)
        self.reorder = _check(reorder, "reorder probability", 1.0)
        self.duplicate = _check(duplicate, "duplicate probability", 1.0)
        self.reorder_gap = _check(reorder_gap, "reorder_gap (s)")
        self._rng = random.Random(seed)
        self._queue: list = []
        self._order = 0
        self.submitted = self.dropped = self.duplicated = self.reordered = self.delivered = 0

    @property
    def active(self) -> bool:
        """Whether this impairs anything at all."""
        return bool(self.delay or self.jitter or self.loss or self.reorder or self.duplicate)

    def __len__(self) -> int:
        return len(self._queue)

    def _push(self, when: float, data: bytes) -> None:
        self._order += 1
        heapq.heappush(self._queue, (when, self._order, data))

    def submit(self, data: Union[bytes, bytearray], now: float) -> None:
        """Schedule ``data`` (copied) for delivery, sent at time ``now``."""
        self.submitted += 1
        rnd = self._rng.random
        if self.loss and rnd() < self.loss:
            self.dropped += 1
            return
        when = now + self.delay
        if self.jitter:
            when += self.jitter * rnd()
        if self.reorder and rnd() < self.reorder:
            when += self.reorder_gap
            self.reordered += 1
        data = bytes(data)
        self._push(when, data)
        if self.duplicate and rnd() < self.duplicate:
            self.duplicated += 1
            self._push(when + self.reorder_gap * rnd(), data)

    def due(self, now: float) -> list:
        """The datagrams whose delivery time is ≤ ``now``, in delivery order."""
        q = self._queue
        out = []
        while q and q[0][0] <= now + 1e-12:
            out.append(heapq.heappop(q)[2])
        self.delivered += len(out)
        return out

    def clear(self) -> None:
        """Forget every packet in flight."""
        self._queue.clear()

    def __repr__(self) -> str:
        return (f"Impairment(delay={self.delay}, jitter={self.jitter}, loss={self.loss}, "
                f"reorder={self.reorder}, duplicate={self.duplicate})")
