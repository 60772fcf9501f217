"""The servo tick's side of a teleop Link: take the newest received packet, post the outgoing state.

A side (leader.py, follower.py) never calls its Link from the servo tick.
It talks to a ``LinkIO`` through two slots:

- received: an immutable tuple ``(n, packet, remote_session, last_rx)``
  whose reference is swapped by whoever polled the link; the tick compares
  ``n`` with the last one it took (``take()``), so it allocates nothing;
- outgoing: ``post(...)`` stores one tuple of plain floats (the state of this
  tick) for the sender to encode and send.

Two modes, chosen by the endpoint (``mode="auto"``):

- ``"thread"`` (a ``UdpEndpoint`` on a device with its own clock): an I/O
  thread owns the Link. After every tick a servo tap (``kick``, run once
  the tick's output is written) releases a lock the thread waits on; the
  thread then runs while the servo thread sleeps: it sends the posted state
  (HMAC, sendto) and reads at most ``max_batch`` datagrams (the Link checks
  size and magic before the HMAC), publishing the newest accepted packet.
  Under a flood the rest waits in the socket or is dropped by the kernel at
  the full buffer (``kernel_dropped``, Linux), never read on the servo
  thread; once the Link has its peer its socket is connected to it, and
  the kernel drops other senders' datagrams before they are queued or wake
  anyone. Nothing in the tick makes a system call or wakes a thread: on a
  loaded 2-core machine a wake-up from inside ``on_tick`` (a pipe write, a
  lock release) let the scheduler preempt the tick for milliseconds, and a
  thread on a fixed cadence of its own took the GIL in the middle of ticks
  (tools/bench_teleop_cli.py). Cost: a packet is read after the tick
  following its arrival, up to one period later than a poll in the tick.
- ``"tick"`` (memory endpoints, lock-step devices): the same slots, pumped
  by the tick itself: ``take()`` polls the Link, ``post()`` sends at once.
  Lock-step runs stay deterministic.

The Link is not thread-safe: in thread mode only the I/O thread calls it
(its handshake included); other threads read ``counters`` (a dict copy).
"""
from __future__ import annotations

import threading
import time
from typing import Any, Callable, Generic, Optional, Tuple, TypeVar

from .link import Link, UdpEndpoint
from .packet import Packet

__all__ = ["LinkIO", "MAX_BATCH", "FLOOD_BATCH", "IO_MODES"]

#: datagrams read per wake of the I/O thread (the rest waits in, or is dropped by, the kernel):
#: ~5 µs each (recvfrom, size/magic/HMAC), so a flooded wake stays well inside the ~700 µs the
#: servo thread sleeps between ticks, also when a loaded machine makes it 2-3x slower
MAX_BATCH = 32
#: datagrams read per wake while a flood lasts (the last wake's batch came back full): the
#: servo's timing before the link's (the leader gets through less often; the follower holds)
FLOOD_BATCH = 8
IO_MODES = ("auto", "thread", "tick")
WAKES = ("tap", "cadence")
#: the received slot: (packets taken so far, newest packet, its remote session, last_rx)
_T = TypeVar("_T")
_RxSlot = Tuple[int, Optional[Packet], Optional[int], float]
_NO_RX: _RxSlot = (0, None, None, -float("inf"))


class ServoSlot(Generic[_T]):
    """The servo side's received slot and wake bell, shared by ``LinkIO`` and ``ZenohLink``.

    The I/O side stores ``_rx = (n, item, remote_session, last_rx)`` (a new ``n`` per item
    accepted); the servo tick takes the newest with ``take``. Without an I/O thread
    (``_pump_on_take``) ``take`` first reads what is waiting with ``_pump()``. ``kick``
    releases ``_bell``, the binary semaphore the I/O thread waits on (locked = idle)."""

    _rx: Tuple[int, Optional[_T], Optional[int], float]
    _taken: int
    _pump_on_take: bool
    _bell: threading.Lock
    _clock: Callable[[], float]
    _thread: Optional[threading.Thread]
    _stop: bool
    session: Optional[int]
    last_rx: float

    def _pump(self) -> Any:
        raise NotImplementedError

    def take(self) -> Optional[_T]:
        """The newest item (packet or state) accepted since the last call, or None (servo
        thread; no allocation). ``session`` and ``last_rx`` are those of the item returned."""
        if self._pump_on_take:
            self._pump()
        rx = self._rx
        if rx[0] == self._taken:
            return None
        self._taken = rx[0]
        self.session = rx[2]
        self.last_rx = rx[3]
        return rx[1]

    def silence(self) -> float:
        """Seconds (link clock) since the item last taken arrived; inf before the first."""
        return self._clock() - self.last_rx

    def kick(self, _view: Any = None) -> None:
        """Wake the I/O thread (a servo tap: after the tick's output is written)."""
        if self._bell.locked():
            try:
                self._bell.release()
            except RuntimeError:      # released meanwhile by another caller
                pass

    # -- the I/O thread (``_run``, the subclass's) ------------------------------------------
    def _run(self) -> None:
        raise NotImplementedError

    def _start_io(self, name: str) -> None:
        """Start the I/O thread ``name`` running ``_run`` (the caller checked it is not running)."""
        self._stop = False
        if not self._bell.locked():
            self._bell.acquire()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _stop_io(self, timeout: float) -> bool:
        """Stop the I/O thread and wait up to ``timeout`` (s) for it; False if none ran."""
        th = self._thread
        if th is None:
            return False
        self._stop = True
        self.kick()
        th.join(timeout)
        self._thread = None
        return True

    @property
    def running(self) -> bool:
        """Whether the I/O thread is alive."""
        th = self._thread
        return th is not None and th.is_alive()


class LinkIO(ServoSlot[Packet]):
    """Exchange states with the peer at the other end of ``link`` for one side's servo tick.

    ``mode``: "auto" (an I/O thread for a ``UdpEndpoint`` unless ``lockstep``),
    "thread" or "tick" (see the module doc); ``max_batch``: datagrams read per
    wake of the I/O thread, ``flood_batch`` while the previous wake found more
    waiting; ``idle_timeout`` (s): the I/O thread's longest wait (delayed
    datagrams of an Impairment are sent by then at the latest);
    ``wake``: "tap" (the servo tap ``kick`` wakes the thread after each tick;
    the side installs it) or "cadence" (the thread runs every ``idle_timeout``
    on its own, asynchronous to the ticks; measured worse, kept for comparison).
    """

    def __init__(self, link: Link, *, mode: str = "auto", lockstep: bool = False,
                 max_batch: int = MAX_BATCH, flood_batch: int = FLOOD_BATCH, idle_timeout: float = 0.001,
                 wake: str = "tap") -> None:
        if mode not in IO_MODES:
            raise ValueError(f"mode must be one of {', '.join(IO_MODES)}, got {mode!r}")
        if wake not in WAKES:
            raise ValueError(f"wake must be one of {', '.join(WAKES)}, got {wake!r}")
        if not (isinstance(max_batch, int) and max_batch >= 1):
            raise ValueError(f"max_batch must be an int >= 1, got {max_batch!r}")
        if mode == "auto":
            mode = "thread" if isinstance(link.endpoint, UdpEndpoint) and not lockstep else "tick"
        if mode == "thread" and not isinstance(link.endpoint, UdpEndpoint):
            raise ValueError("an I/O thread needs the link on a UdpEndpoint")
        self.link = link
        self.mode = mode
        self.threaded = mode == "thread"
        self.max_batch = max_batch
        self.flood_batch = max(1, min(int(flood_batch), max_batch))
        self.idle_timeout = float(idle_timeout)
        self.wake = wake
        self._clock = link.clock
        self._rx: _RxSlot = _NO_RX   # (n, packet, remote_session, last_rx): the received slot
        self._taken = 0
        self._tx: Optional[Tuple[Any, ...]] = None   # the posted state, or None
        self._sent: Optional[Tuple[Any, ...]] = None   # the last one sent
        self.session: Optional[int] = None   # the remote session of the packet last taken
        self.last_rx = -float("inf")         # link clock at its arrival
        self.polls = 0                       # Link.poll calls
        self.floods = 0                      # batches that came back full (more was waiting: a flood)
        self.error: Optional[BaseException] = None   # what stopped the I/O thread, if anything
        self._thread: Optional[threading.Thread] = None
        self._stop = False
        self._bell = threading.Lock()        # a binary semaphore the thread waits on: locked = idle
        self._pump_on_take = not self.threaded   # take() reads the waiting packets itself

    # -- the servo tick's side -----------------------------------------------------------
    def post(self, t, position, velocity, force, orientation, energy_in, buttons, flags) -> None:
        """Hand over this tick's state (SI units) to be sent (servo thread)."""
        p, v, f, o = position, velocity, force, orientation
        tx = (t, p[0], p[1], p[2], v[0], v[1], v[2], f[0], f[1], f[2], o[0], o[1], o[2], o[3],
              energy_in, buttons, flags)
        self._tx = tx
        if not self.threaded:
            self._send(tx)          # the I/O thread is woken by kick(), a tap after the tick

    # -- pumping (the I/O thread, or the tick in "tick" mode) -----------------------------
    def _send(self, tx) -> None:
        self._sent = tx
        self.link.send(tx[0], (tx[1], tx[2], tx[3]), (tx[4], tx[5], tx[6]), (tx[7], tx[8], tx[9]),
                       orientation=(tx[10], tx[11], tx[12], tx[13]), energy_in=tx[14],
                       buttons=tx[15], flags=tx[16])

    def _poll(self, max_datagrams: Optional[int] = None) -> None:
        link = self.link
        self.polls += 1
        pkt = link.poll() if max_datagrams is None else link.poll(max_datagrams)
        if pkt is not None:
            last_rx = getattr(link, "last_rx", None)
            if last_rx is None:
                last_rx = self._clock() - link.silence()
            self._rx = (self._rx[0] + 1, pkt, link.remote_session, last_rx)

    _pump = _poll    # what take() calls without an I/O thread (tick mode)

    # -- the I/O thread --------------------------------------------------------------------
    def start(self) -> "LinkIO":
        """Start the I/O thread (thread mode; a no-op in tick mode)."""
        if self.threaded and self._thread is None:
            self._start_io("hapticbridge-teleop-io")
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the I/O thread; the Link is the caller's again. Idempotent."""
        self._stop_io(timeout)

    @property
    def kernel_dropped(self) -> Optional[int]:
        """Datagrams the kernel dropped at this socket's full buffer (Linux), else None."""
        drops = getattr(self.link.endpoint, "kernel_drops", None)
        return drops() if drops is not None else None

    def _run(self) -> None:
        acquire, timeout = self._bell.acquire, self.idle_timeout
        mono = time.monotonic
        batch = self.max_batch
        next_t = mono() + timeout
        try:
            while not self._stop:
                if self.wake == "tap":
                    acquire(True, timeout)      # the tick's wake (or, without ticks, the timeout)
                else:                           # a fixed cadence of its own
                    now = mono()
                    if next_t > now:
                        acquire(True, next_t - now)
                    next_t += timeout
                    if next_t < now:
                        next_t = now + timeout
                if self._stop:
                    break
                tx = self._tx
                if tx is not None and tx is not self._sent:
                    self._send(tx)
                self._poll(batch)           # at most batch datagrams; the kernel keeps or drops the rest
                if self.link.endpoint.full:   # more was waiting: a flood; read less until it ends
                    self.floods += 1
                    batch = self.flood_batch
                else:
                    batch = self.max_batch
        except BaseException as exc:  # noqa: BLE001 - kept for status(); the side sees silence
            self.error = exc

    def status(self) -> dict:
        """The I/O figures for display (any thread)."""
        return {"io": self.mode, "io_polls": self.polls, "io_floods": self.floods,
                "kernel_dropped": self.kernel_dropped,
                "io_error": (f"{type(self.error).__name__}: {self.error}" if self.error else None)}
