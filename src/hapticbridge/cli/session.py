"""What every long-running subcommand (demo, run, record, teleop sides) shares.

- ``seconds(text)``: the argparse type of ``--seconds`` (a positive, finite
  number of seconds; anything else is refused, exit 2);
- ``StatusLine``: a status line refreshed in place on a terminal, a line a
  second otherwise; the line is a callable, evaluated only when it is shown;
- ``run_for(dev, seconds, each)``: run whole servo ticks (at least one) of
  device time, in steps, stopping early on Ctrl-C or SIGTERM;
- ``terminate_gracefully()``: Ctrl-C (SIGINT) and SIGTERM (systemd, ``docker
  stop``, job runners) stop the command's loop at its next step: the device is
  closed, the file finished, the summary printed, exit 0. Neither is raised
  inside a servo tick (a lock-step run ticks in the main thread, where a raised
  KeyboardInterrupt would latch a fault); a second one interrupts at once.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
import time
from typing import Callable, Iterator, Optional

from ..errors import HapticBridgeError

__all__ = ["seconds", "StatusLine", "run_for", "terminate_gracefully", "stop_requested", "graceful", "Stopped"]


def seconds(text: str) -> float:
    """argparse type: a positive, finite duration in seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a positive, finite number of seconds, got {text!r}")
    return value


class StatusLine:
    """A status line on stderr: refreshed in place (every 0.2 s) on a terminal,
    one line a second otherwise; nothing with ``quiet``.

    ``show(line)`` takes a callable returning the text: it is called only when
    the line is actually written (reading statistics is not free)."""

    def __init__(self, quiet: bool, stream=None) -> None:
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.last: Optional[float] = None
        self.shown = False

    def show(self, line: Callable[[], str], force: bool = False) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if not force and self.last is not None and now - self.last < (0.2 if self.tty else 1.0):
            return
        self.last = now
        text = line()
        self.stream.write(("\r\x1b[K" + text) if self.tty else text + "\n")
        self.stream.flush()
        self.shown = True

    def done(self) -> None:
        """End the line in place on a terminal (before a summary is printed)."""
        if self.tty and self.shown:
            self.stream.write("\n")
            self.stream.flush()
        self.shown = False


class Stopped(HapticBridgeError):
    """Raised by ``run_for`` when the device time stopped advancing."""


def run_for(dev, duration: Optional[float], each: Callable[[], None] = lambda: None, *,
            step: float = 0.1, room: Callable[[], float] = lambda: math.inf) -> float:
    """Run ``duration`` seconds of device time (None: until stopped) in steps of
    ``step`` s, calling ``each()`` after every step; stops early on Ctrl-C or
    SIGTERM. ``duration`` is rounded to whole servo periods, at least one (so
    a lock-step run always advances). ``room()`` is the most device time the
    device has left (s; the rest of a replay): no step goes past it, and the
    run ends when it is used up.

    Returns the device time run (s). Raises ``Stopped`` when a step did not
    advance the device time (a lost link without a fault…)."""
    from ..errors import DeviceLost
    period = getattr(dev, "period", None) or 1e-3
    target = None if duration is None else max(1, round(duration / period)) * period
    st = dev.state()
    t0 = st.t
    t = t0
    try:
        with graceful():
            while target is None or t - t0 < target - 0.5 * period:
                left = min(step if target is None else min(step, target - (t - t0)), room())
                if stop_requested() or left < 0.5 * period:
                    break
                try:
                    st = dev.run(max(period, left))
                except DeviceLost as exc:         # no tick for a second
                    raise Stopped(str(exc)) from None
                if st.t <= t:
                    raise Stopped(f"device time stopped advancing at t = {st.t:.3f} s")
                t = st.t
                each()
    except KeyboardInterrupt:
        pass
    return t - t0


# -- SIGTERM as Ctrl-C ---------------------------------------------------------------
_term = threading.Event()
_loops = [0]


def stop_requested() -> bool:
    """True once Ctrl-C or SIGTERM asked the running command to stop."""
    return _term.is_set()


def _on_stop_signal(signum, frame) -> None:
    if not _term.is_set():
        _term.set()
        if _loops[0]:
            return          # inside graceful(): the loop stops at its next step
    raise KeyboardInterrupt   # nothing polls (start-up, a second signal): interrupt now


@contextlib.contextmanager
def terminate_gracefully() -> Iterator[None]:
    """While inside, Ctrl-C and SIGTERM stop the command's loop at its next step (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _term.clear()
    previous = {sig: signal.signal(sig, _on_stop_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _term.clear()


@contextlib.contextmanager
def graceful() -> Iterator[None]:
    """A stretch (a command's loop and its clean-up) during which Ctrl-C or SIGTERM
    only sets ``stop_requested()``: the loop stops at its next step and the clean-up
    runs to its end; outside, or on a second signal, it raises KeyboardInterrupt."""
    _loops[0] += 1
    try:
        yield
    finally:
        _loops[0] -= 1
