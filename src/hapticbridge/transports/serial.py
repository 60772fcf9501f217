"""``serial:`` — custom OMNI firmware over a serial line (firmware_protocol/PROTOCOL.md).

    serial:/dev/ttyACM0?baud=2000000        a device path (USB CDC ignores baud)
    serial:socket://127.0.0.1:5000          any pyserial URL (socket://, loop://, …)

Query options: ``FirmwareTransport.options`` (both ``serial:`` and ``can:``; serial
adds ``baud``), listed by ``hapticbridge info --options serial:``. ``rate`` is the
state stream's rate, and so the servo loop's (a tick a frame).

Device clock: ``read`` blocks until the next STATE frame. Silence longer than
``link_timeout`` raises DeviceLost (the facade latches a fault and zeroes
the output); a firmware watchdog trip or a device reboot raises
TransportError once. The link recovers by itself when frames flow again (an
I/O error makes ``read`` reopen the port, at most every 0.2 s); ``reconnect()``
forces a fresh connection and handshake.

Sequence: a STATE is used only when its ``seq`` and ``t_us`` advance together
(within 2 ms, or 2 periods) past the newest used frame and its time is not
ahead of the host's clock; duplicates, stale and out-of-sequence frames are
counted and dropped, and do not keep the link alive. Frames that arrive together
(a burst: the device or the host ran late) are served in order, one a read, at
most ``BURST`` late frames; a host that is still behind then goes to the newest. Three consecutive frames
of a new, self-consistent sequence whose seq and time disagree with the old
one resynchronise the stream (``resyncs``; the sample is marked
``discontinuity``); old frames of the stream (a replay) never do.

Link faults latch in the transport: a FAULT or STATUS_FAULT from the firmware
(DeviceFault), a mid-stream HELLO of another protocol major or another device
(ProtocolVersionError, TransportError), and on CAN a second host commanding
the node. The error is raised once (the
facade latches it) and every COMMAND written while latched is zero torque
with enable = 0, whatever the caller asks, until ``clear_fault()``: it sends
CONFIG with CLEAR_FAULT (after a HELLO fault also GET_INFO) and the latch
clears when the device acknowledges (a HELLO of the right major and identity);
a fault that persists latches again (PROTOCOL.md, section 4).

One port, one host: a device path is opened exclusively (pyserial's
``exclusive=True``, flock, on POSIX; not socket:// or loop:// URLs); a second
host gets TransportError "serial port … is in use by another program".

Units at this edge: encoder and gimbal counts, motor counts (``scale``
µN·m each): ``calibration_defaults()`` hands calibration the scales.
"""
from __future__ import annotations

import errno
import math
import os
import select
import time
from typing import ClassVar, Optional

from .. import protocol as P
from ..errors import CommandError, DeviceFault, DeviceLost, TransportError, URLError
from ..types import DeviceInfo, JOINT_COUNTS, MotorCommand, RawSample, TORQUE_COUNTS
from .base import Clock, Transport
from .options import MODEL, Option

__all__ = ["FirmwareTransport", "SerialTransport"]

_INFO_BITS = P.STATUS_MOTORS_ON | P.STATUS_BOOT   # informational status bits, not problems
#: consecutive frames of a new, self-consistent sequence that resynchronise the stream
RESYNC_FRAMES = 3
#: a burst (frames that came in one read: the device or the host ran late) is served in
#: order, oldest first, one frame a read: at most BURST late frames before the newest (the
#: host's lag stays under BURST periods); a host that is still behind then (it does not keep
#: up with the stream) goes to the newest frame and does not catch up for SUSPEND_READS reads
BURST = 4
SUSPEND_READS = 100

#: how far (s) a frame's device time may run ahead of the host clock (against the best
#: latency seen) before it counts as out of sequence: a bogus seq and t_us jump of one frame
_AHEAD_S = 0.25
#: seconds to wait for the device to acknowledge clear_fault() before the latch stands again
_CLEAR_TIMEOUT = 0.5


class FirmwareTransport(Transport):
    """What the serial and CAN links share: handshake, sequence and clock
    unwrapping, loss and fault accounting, link timeout, motor command packing.

    Subclasses implement ``_open_link``, ``_close_link``, ``_send(msg)`` and
    ``_poll(timeout) -> list of messages`` (raising DeviceLost on I/O errors).
    """

    clock = Clock.DEVICE
    rate_clock = "the device's frames"
    #: the link's speed setting, as an error message names it
    line_rate: ClassVar[str] = "line rate"
    joint_units = JOINT_COUNTS
    gimbal_units = "counts"
    torque_units = TORQUE_COUNTS
    seq_bits = 32
    time_bits = 32
    #: the options of both links (serial: adds baud, can: node and bitrate)
    options: ClassVar[tuple[Option, ...]] = (
        Option("rate", int, None, "the state stream's rate (Hz), which clocks the servo loop", low=1,
               default_text="the servo rate"),
        Option("watchdog_ms", float, P.DEFAULT_WATCHDOG_US / 1000, "the firmware's command watchdog "
                                                                   "(ms)", low=0.0),
        Option("link_timeout", float, 0.02, "seconds of silence before the link counts as lost",
               low=0.0, low_exclusive=True),
        Option("scale", int, P.DEFAULT_TORQUE_SCALE, "µN·m per motor count", low=1, high=127),
        Option("connect_timeout", float, 2.0, "seconds to wait for the device's HELLO", low=0.0),
        MODEL,
    )

    def __init__(self, url, model=None) -> None:
        from ..model import OMNI
        super().__init__(url, model or OMNI)
        o = self.opts
        self._rate_opt: Optional[int] = o["rate"]
        self.url_rate_hz = None if self._rate_opt is None else float(self._rate_opt)  # the servo's too
        self.watchdog_us = int(round(o["watchdog_ms"] * 1000))
        self.link_timeout: float = o["link_timeout"]
        self.scale: int = o["scale"]
        self.connect_timeout: float = o["connect_timeout"]
        self._t_us = 0                          # newest device time (µs), unwrapped
        self._t_origin: Optional[int] = None    # device µs that reads as t = 0 (first frame)
        self.hello: Optional[P.Hello] = None
        self.config_ack: Optional[P.Config] = None
        self.last_fault: Optional[P.Fault] = None
        self.faults: list = []           # every FAULT received (bounded)
        self._reset_stream()
        self.frames = 0        # STATE frames received
        self.lost = 0          # STATE frames missing (sequence gaps)
        self.skipped = 0       # STATE frames superseded before read() took them
        self.watchdog_trips = 0
        self.reboots = 0
        self.reconnects = 0
        self.clamped = 0       # motor values beyond int16, clamped
        self.duplicates = 0    # STATE frames repeating the newest used seq (dropped)
        self.stale = 0         # STATE frames older than the newest used one (dropped)
        self.out_of_sequence = 0   # STATE frames whose seq and t_us disagree, or from the future
        self.resyncs = 0       # times the stream was resynchronised onto a new sequence
        self.firmware_faults = 0   # FAULT messages (not watchdog, reboot) and STATUS_FAULT latches
        self._latched: Optional[TransportError] = None   # a latched link fault: output forced to zero
        self._latch_ack = "config"
        self._latch_raised = False      # raised to the caller since it latched (or since a failed clear)
        self._clear_request = False     # clear_fault() asked; the reading thread acts on it
        self._clearing: Optional[tuple] = None   # (what acknowledges it: "config"/"hello", deadline)
        self._lost_since: Optional[float] = None
        self._last_reopen = 0.0
        self._raise_once: Optional[TransportError] = None
        self._hb_counter = 0
        self._hb_sent = 0.0
        self.heartbeat_rtts: list = []        # HEARTBEAT round trips (s), see send_heartbeat()

    # -- subclass hooks ------------------------------------------------------------
    def _open_link(self) -> None:
        raise NotImplementedError

    def _close_link(self) -> None:
        raise NotImplementedError

    def _send(self, msg) -> None:
        raise NotImplementedError

    def _send_command(self, seq: int, m1: int, m2: int, m3: int, enable: bool) -> None:
        self._send(P.Command(seq & 0xFFFFFFFF, m1, m2, m3, self.scale, enable))

    def _poll(self, timeout: float) -> list:
        raise NotImplementedError

    # -- connection ------------------------------------------------------------------
    @property
    def rate_hz(self) -> int:
        return self._rate_opt or int(round(1.0 / self.period))

    def _reset_stream(self) -> None:
        self._newest: Optional[P.State] = None
        # a burst's frames older than _newest, oldest first, each (seq, device µs, frame), served
        # before it; _catching: the last read served one (the next read looks for newer first);
        # _episode: held frames served since the host last served its newest; _suspend: reads
        # left with no catch-up (after a burst that did not drain)
        self._held: list = []
        self._catching = False
        self._episode = 0
        self._suspend = 0
        self._seq: Optional[int] = None
        self._last_rx = time.perf_counter()    # the newest USED frame (the link timeout's)
        self._unused = 0                       # frames dropped since then (the DeviceLost message)
        self._cand: Optional[tuple] = None     # (seq, t_us, host s) of a new sequence being watched
        self._cand_n = 0
        self._offset = math.inf                # min(host µs − device µs) of used frames
        self._discontinuity = False
        self._period_us = 1e6 / self.rate_hz
        self._tol_us = max(2000.0, 2.0 * self._period_us)
        self._seq_mask = (1 << self.seq_bits) - 1
        self._t_mask = (1 << self.time_bits) - 1
        self._tripped = False
        # until the device shows a STATE without STATUS_BOOT (it applied our CONFIG), BOOT
        # flags are the old news of frames already on the wire, not a new reboot
        self._booting = True

    def open(self) -> None:
        if self.is_open:
            return
        self._latched = None          # a deliberate (re)connection starts clean
        self._clearing = None
        self._clear_request = False
        self._open_link()
        try:
            self._handshake()
        except BaseException:
            self._close_link()
            raise
        self.is_open = True

    def _handshake(self) -> None:
        self._reset_stream()
        self.hello = self.config_ack = None
        cfg = P.Config(self.rate_hz, self.watchdog_us, P.CONFIG_CLEAR_FAULT)
        deadline = time.perf_counter() + self.connect_timeout
        next_ask = 0.0
        while self.hello is None or self.config_ack is None:
            now = time.perf_counter()
            if now >= deadline:
                raise TransportError(
                    f"no {'HELLO' if self.hello is None else 'CONFIG acknowledgement'} from the "
                    f"device at {self.url.text!r} within {self.connect_timeout:g} s: is it running "
                    f"hapticbridge firmware protocol {P.PROTOCOL_MAJOR}.x (at this {self.line_rate})?")
            if now >= next_ask:
                if self.hello is None:
                    self._send(P.GetInfo())
                else:
                    self._send(cfg)
                next_ask = now + 0.2
            for msg in self._poll(min(0.05, deadline - now)):
                t = type(msg)
                if t is P.Hello:
                    P.check_version(msg)   # a major mismatch drives no motors
                    self.hello = msg
                    self._send(cfg)
                    next_ask = time.perf_counter() + 0.2
                elif t is P.Config and self.hello is not None:
                    self.config_ack = msg
                elif t is P.Fault:
                    self._record_fault(msg)
        if self.config_ack.rate_hz != self.rate_hz:
            raise TransportError(f"the device at {self.url.text!r} refused a {self.rate_hz} Hz stream "
                                 f"(it runs at {self.config_ack.rate_hz} Hz)")
        self._reset_stream()

    def reconnect(self) -> None:
        """Close the link and open it again with a fresh handshake (after an unplug)."""
        self._close_link()
        self.is_open = False
        self.reconnects += 1
        self.open()

    def close(self) -> None:
        if not self.is_open:
            return
        try:
            self._send_command(0, 0, 0, 0, False)
        except Exception:  # noqa: BLE001 - the link may be gone already
            pass
        self._close_link()
        self.is_open = False

    # -- incoming ----------------------------------------------------------------------
    def _record_fault(self, msg: P.Fault) -> None:
        self.last_fault = msg
        if len(self.faults) < 1000:
            self.faults.append(msg)

    def _handle(self, msg) -> None:
        t = type(msg)
        if t is P.State:
            self._on_state(msg)
        elif t is P.Fault:
            self._record_fault(msg)
            if msg.code == P.FAULT_REBOOT:
                self._on_reboot()
            elif msg.code != P.FAULT_WATCHDOG:    # the watchdog: STATUS_WATCHDOG raises, enable=0 re-arms
                self.firmware_faults += 1
                self._latch(DeviceFault(f"{P.fault_text(msg.code, msg.detail)} (FAULT {msg.code} "
                                        f"from {self.url.text!r})", msg.code, msg.detail))
        elif t is P.Heartbeat:
            if msg.counter == self._hb_counter and self._hb_sent:
                self.heartbeat_rtts.append(time.perf_counter() - self._hb_sent)
                self._hb_sent = 0.0
        elif t is P.Hello:
            self._on_hello(msg)
        elif t is P.Config:
            self.config_ack = msg
            if self._clearing is not None and self._clearing[0] == "config":
                self._clearing = None     # frames after the acknowledgement tell the device's state
                self._latched = None

    def _on_hello(self, h: P.Hello) -> None:
        """A HELLO mid-stream: a reboot announces itself so; another major or another
        device latches a fault (its counts and torques are not the ones calibrated)."""
        ref = self.hello
        if h.major != P.PROTOCOL_MAJOR:
            was = f"{ref.major}.{ref.minor}" if ref is not None else "?"
            self._latch(P.ProtocolVersionError(
                f"the device at {self.url.text!r} announced firmware protocol {h.major}.{h.minor} in "
                f"the middle of the session (it connected as {was}; this hapticbridge speaks "
                f"{P.PROTOCOL_VERSION}): refusing to drive the motors"), ack="hello")
            return
        if ref is not None and (h.model, h.counts_per_rev, h.serial) != (ref.model, ref.counts_per_rev,
                                                                          ref.serial):
            self._latch(TransportError(
                f"another device answered on {self.url.text!r}: HELLO of serial {h.serial:08X}, "
                f"model {h.model}, {h.counts_per_rev} counts/rev where {ref.serial:08X}, model "
                f"{ref.model}, {ref.counts_per_rev} counts/rev connected: refusing to drive the motors"),
                ack="hello")
            return
        self.hello = h
        if self._clearing is not None and self._clearing[0] == "hello":
            self._clearing = None         # the device is back to the one we calibrated
            self._latched = None

    def _latch(self, exc: TransportError, ack: str = "config") -> None:
        """Latch a link fault (the first one stands): raised once by ``read``, and every
        COMMAND is zero torque with enable = 0 until ``clear_fault`` clears it, when the
        device answers CLEAR_FAULT (``ack`` "config") or GET_INFO (``ack`` "hello")."""
        if self._latched is not None and self._clearing is None:
            if ack == "hello":           # clearing must then also see the right HELLO
                self._latch_ack = ack
            return
        # (a fault while a clear is under way: the clear failed, this one stands, raised again)
        self._latched = exc
        self._latch_ack = ack
        self._latch_raised = False
        self._clearing = None
        try:
            self._send_command(self._seq or 0, 0, 0, 0, False)   # motors off now, not at the next tick
        except Exception:  # noqa: BLE001 - the link may be gone; the firmware watchdog takes over
            pass

    @property
    def latched(self) -> Optional[str]:
        """The latched link fault (its message), or None."""
        exc = self._latched
        return None if exc is None else str(exc)

    def clear_fault(self) -> None:
        """The application cleared its fault (``Device.clear_fault``, any thread): the reading
        thread sends CONFIG with CLEAR_FAULT (after a HELLO fault also GET_INFO); a latched link
        fault clears when the device acknowledges, and stands again (raised) if it does not."""
        self._clear_request = True

    def _start_clear(self) -> None:
        self._clear_request = False
        latched = self._latched
        if latched is None:
            return
        try:
            self._send(P.Config(self.rate_hz, self.watchdog_us, P.CONFIG_CLEAR_FAULT))
            kind = self._latch_ack
            if kind == "hello":
                self._send(P.GetInfo())
        except Exception:  # noqa: BLE001 - no link: the latch stands (raised again)
            self._latch_raised = False
            return
        self._clearing = (kind, time.perf_counter() + _CLEAR_TIMEOUT)

    def _on_reboot(self) -> None:
        if self._seq is None or self._booting:
            return
        self._booting = True
        self.reboots += 1
        self._seq = None
        self._cand = None
        self._raise_once = TransportError(
            f"the device at {self.url.text!r} rebooted (motors off); the link was reconfigured")
        try:
            self._send(P.Config(self.rate_hz, self.watchdog_us, P.CONFIG_CLEAR_FAULT))
        except Exception:  # noqa: BLE001
            pass

    def _relate(self, seq0: int, t0: int, st: P.State) -> tuple:
        """``st``'s (seq, t_us) unwrapped against a frame (seq0, t0), and whether the two
        counters advance together (seq × period ≈ t_us; an OVERRUN frame may skip time)."""
        t = P.unwrap(t0, st.t_us, self.time_bits)
        dt = t - t0
        per = self._period_us
        if st.status & P.STATUS_OVERRUN:       # the device skipped deadlines: time ran on alone
            seq = P.unwrap(seq0, st.seq, self.seq_bits)
            ds = seq - seq0
            return seq, t, ds > 0 and dt >= ds * per - self._tol_us
        # the short CAN seq is unwrapped where the device time says it should be
        seq = P.unwrap(seq0 + int(round(dt / per)), st.seq, self.seq_bits)
        ds = seq - seq0
        err = dt - ds * per
        tol = self._tol_us + abs(ds) * per * 0.004
        return seq, t, -tol <= err <= tol

    def _on_state(self, st: P.State) -> None:
        now = time.perf_counter()
        if st.status & P.STATUS_BOOT:
            if self.config_ack is not None:
                self._on_reboot()
        else:
            self._booting = False
        prev = self._seq
        if prev is None:
            seq = st.seq
            if self._t_origin is None:       # the very first frame: device time 0
                self._t_origin = self._t_us = st.t_us
            else:
                t_us = P.unwrap(self._t_us, st.t_us, self.time_bits)
                if t_us <= self._t_us:       # the device rebooted: keep time monotonic
                    self._t_origin += t_us - self._t_us - int(1e6 / self.rate_hz)
                self._t_us = t_us
                self._discontinuity = True
            self._offset = math.inf
        elif ((st.seq - prev) & self._seq_mask == 1 and not st.status & P.STATUS_OVERRUN
              and -self._tol_us <= ((st.t_us - self._t_us) & self._t_mask) - self._period_us
              <= self._tol_us):
            # the usual case, allocation-free: the next frame, one period later (it cannot
            # be ahead of the host's clock: the frame before was not, and one period passed)
            seq = prev + 1
            held_t = self._t_us
            self._t_us += (st.t_us - self._t_us) & self._t_mask
            self._cand = None
            newest = self._newest
            if newest is not None and not self._suspend:
                # a burst: the unserved frame before this one is kept and served first (the
                # oldest of a burst longer than BURST is superseded)
                held = self._held
                held.append((prev, held_t, newest))
                if len(held) >= BURST:
                    del held[0]
                    self.skipped += 1
                self._newest = None
        else:
            seq, t_us, ok = self._relate(prev, self._t_us, st)
            if ok and seq > prev and (now * 1e6 - t_us) < self._offset - _AHEAD_S * 1e6:
                ok = False                   # device time ahead of the host's: a bogus jump
            if ok and seq > prev:
                self.lost += seq - prev - 1
                self._t_us = t_us
                self._cand = None
            else:
                self._unused += 1
                if ok:        # an old frame of this stream (never served: a replay is not news)
                    if seq == prev:
                        self.duplicates += 1
                    else:
                        self.stale += 1
                    return
                # seq and time disagree with the stream: a bogus frame, or a new sequence?
                c = self._cand
                n = 1
                if c is not None:       # it continues the candidate, no faster than the host's clock
                    cs, ct, cok = self._relate(c[0], c[1], st)
                    if cok and cs > c[0] and ct - c[1] <= (now - c[2] + _AHEAD_S) * 1e6:
                        n = self._cand_n + 1
                if n == 1:
                    cs, ct = st.seq, st.t_us
                self._cand, self._cand_n = (cs, ct, now), n
                if n < RESYNC_FRAMES:
                    self.out_of_sequence += 1
                    return
                # resynchronise: host time goes on by the host's elapsed time (≥ one period)
                self.resyncs += 1
                self._cand = None
                if self._held:        # a burst of the old stream is not news (its seq may
                    self.skipped += len(self._held)     # even continue into the new one's)
                    self._held.clear()
                bridge = max(self._period_us, (now - self._last_rx) * 1e6)
                self._t_origin += ct - self._t_us - int(bridge)
                self._t_us = ct
                seq = cs
                self._offset = math.inf
                self._discontinuity = True
        self._seq = seq
        self._last_rx = now
        self._unused = 0
        off = now * 1e6 - self._t_us
        if off < self._offset:
            self._offset = off
        self.frames += 1
        if self._newest is not None:
            self.skipped += 1
        if self._held and (prev is None or seq != prev + 1):
            # a gap or a new sequence: the burst's older frames are not news any more
            self.skipped += len(self._held)
            self._held.clear()
        self._newest = st
        status = st.status
        tripped = bool(status & P.STATUS_WATCHDOG)
        if tripped and not self._tripped:
            self.watchdog_trips += 1
            self._raise_once = TransportError(
                f"the firmware watchdog of {self.url.text!r} tripped (no command for "
                f"{self.watchdog_us / 1000:g} ms): motors are off until a command with enable=0 re-arms it")
        self._tripped = tripped
        if status & P.STATUS_FAULT and self._latched is None:
            self.firmware_faults += 1
            f = self.last_fault
            if f is not None and f.code not in (P.FAULT_WATCHDOG, P.FAULT_REBOOT):
                why, code, detail = (f"{P.fault_text(f.code, f.detail)} (FAULT {f.code}; the device "
                                     f"still reports it)"), f.code, f.detail
            else:
                why, code, detail = "the device reports a latched fault (STATUS_FAULT)", 0, 0
            self._latch(DeviceFault(f"{why}, from {self.url.text!r}", code, detail))

    def read(self, sample: RawSample, timeout: Optional[float] = None) -> bool:
        """Block until the next STATE (True), or ``timeout`` (False); DeviceLost after
        ``link_timeout`` without a usable frame; TransportError once after a watchdog trip
        or reboot, and once when a link fault latches (DeviceFault for the firmware's)."""
        if not self.is_open:
            raise TransportError(f"{self.url.text!r} is not open")
        perf = time.perf_counter
        now = perf()
        deadline = now + (self.link_timeout if timeout is None else timeout)
        polled_late = False
        if self._clear_request:
            self._start_clear()
        clearing = self._clearing
        if clearing is not None and now > clearing[1]:     # not acknowledged: the latch stands
            self._clearing = None
            self._latch_raised = False
        while True:
            exc = self._latched
            if exc is not None and not self._latch_raised:
                self._latch_raised = True
                self._newest = None
                self._held.clear()
                self._catching = False
                self._episode = 0
                raise exc
            exc = self._raise_once
            if exc is not None:
                self._raise_once = None
                self._newest = None
                self._held.clear()
                self._catching = False
                self._episode = 0
                raise exc
            if self._catching and not polled_late:
                # serving a burst: anything newer since the last read? (then the rest of the
                # burst is superseded, as any unserved frame is: a host that stays behind skips)
                polled_late = True
                for m in self._poll_or_lost(0.0, deadline):
                    self._handle(m)
                continue
            held = self._held
            st = self._newest
            if held and self._episode >= BURST:
                # BURST late frames served and still behind: this host does not keep up with
                # the stream, so it goes to the newest frame and stops catching up for a while
                self.skipped += len(held)
                held.clear()
                self._suspend = SUSPEND_READS
            if held:
                # a burst (frames that came in one read: the device or this host ran late):
                # its frames in order, one a read, so a burst costs no sample and a host that
                # keeps up is on the newest frame again a fraction of a period later
                seq, t_us, st = held.pop(0)
                self._catching = True
                self._episode += 1
            elif st is not None:
                self._catching = False
                self._episode = 0
                if self._suspend:
                    self._suspend -= 1
                self._newest = None
                seq, t_us = self._seq, self._t_us
            if st is not None:
                self._lost_since = None
                sample.t = (t_us - self._t_origin) * 1e-6
                sample.seq = seq
                j, g = sample.joints, sample.gimbal
                j[0], j[1], j[2] = st.enc1, st.enc2, st.enc3
                g[0], g[1], g[2] = st.gimbal1, st.gimbal2, st.gimbal3
                sample.buttons = st.buttons
                sample.status = st.status & ~_INFO_BITS
                sample.fresh = True
                sample.discontinuity = self._discontinuity
                self._discontinuity = False
                return True
            now = perf()
            lost_at = self._last_rx + self.link_timeout
            if self._lost_since is not None:
                lost_at = now + (deadline - now)      # already lost: wait the whole timeout
            wait_until = min(deadline, lost_at)
            if now >= wait_until:
                if not polled_late:        # look at what is already waiting before giving up
                    polled_late = True
                    for m in self._poll_or_lost(0.0, deadline):
                        self._handle(m)
                    continue
                if now >= lost_at:
                    if self._lost_since is None:
                        self._lost_since = now
                    sample.fresh = False
                    why = ("unplugged or stalled?" if not self._unused else
                           f"{self._unused} frames arrived but none in sequence (duplicates "
                           f"{self.duplicates}, stale {self.stale}, out of sequence "
                           f"{self.out_of_sequence} so far)")
                    raise DeviceLost(f"no usable state frame from {self.url.text!r} for "
                                     f"{now - self._last_rx:.3f} s (link_timeout "
                                     f"{self.link_timeout:g} s): {why}")
                sample.fresh = False
                return False
            for m in self._poll_or_lost(wait_until - now, deadline):
                self._handle(m)

    def _poll_or_lost(self, timeout: float, deadline: float) -> list:
        try:
            return self._poll(timeout)
        except DeviceLost:
            self._try_reopen()
            if self._lost_since is None:
                self._lost_since = time.perf_counter()
            rest = deadline - time.perf_counter()
            if rest > 0:
                time.sleep(min(rest, 0.2))
            raise

    def _try_reopen(self) -> None:
        now = time.perf_counter()
        if now - self._last_reopen < 0.2:
            return
        self._last_reopen = now
        try:
            self._close_link()
        except Exception:  # noqa: BLE001
            pass
        try:
            self._open_link()
            self._handshake()
            self.reconnects += 1
        except Exception:  # noqa: BLE001 - still unplugged: keep trying on later reads
            try:
                self._close_link()
            except Exception:  # noqa: BLE001
                pass

    # -- outgoing ----------------------------------------------------------------------
    def write(self, cmd: MotorCommand) -> None:
        """Send one COMMAND: ``cmd.values`` are motor counts (rounded, clamped to int16);
        zero torque with enable = 0 while a link fault is latched."""
        if self._latched is not None:
            self._send_command(cmd.seq if cmd.seq >= 0 else 0, 0, 0, 0, False)
            return
        v = cmd.values
        a, b, c = v[0], v[1], v[2]
        if not (-math.inf < a < math.inf and -math.inf < b < math.inf and -math.inf < c < math.inf):
            raise CommandError(f"motor command must be finite counts, got {list(v)!r}")
        m1, m2, m3 = int(round(a)), int(round(b)), int(round(c))
        if not (-32767 <= m1 <= 32767 and -32767 <= m2 <= 32767 and -32767 <= m3 <= 32767):
            self.clamped += 1
            m1 = max(-32767, min(32767, m1))
            m2 = max(-32767, min(32767, m2))
            m3 = max(-32767, min(32767, m3))
        seq = cmd.seq if cmd.seq >= 0 else 0
        self._send_command(seq, m1, m2, m3, bool(cmd.enable))

    def send_heartbeat(self) -> None:
        """Send a HEARTBEAT; its round trip lands in ``heartbeat_rtts`` (s) when the echo arrives."""
        self._hb_counter = (self._hb_counter + 1) & 0xFFFFFFFF
        self._hb_sent = time.perf_counter()
        self._send(P.Heartbeat(self._hb_counter, 0))

    # -- identity and calibration ----------------------------------------------------
    def calibration_defaults(self) -> dict:
        cpr = float(self.hello.counts_per_rev) if self.hello else float(self.model.counts_per_rev)
        return {"joints": {"counts_per_rev": [cpr, cpr, cpr]},
                "torque": {"scales": [1e6 / self.scale] * 3, "limits": [32767.0] * 3}}

    def info(self) -> DeviceInfo:
        h = self.hello
        extra = {"counts_per_rev": h.counts_per_rev if h else None,
                 "capabilities": h.capabilities if h else None,
                 "rate_hz": self.rate_hz, "watchdog_ms": self.watchdog_us / 1000,
                 "torque_scale_uNm_per_count": self.scale}
        return DeviceInfo(url=self.url.text, transport=self.scheme,
                          model=P.MODEL_NAMES.get(h.model, "unknown") if h else self.model.name,
                          serial=f"{h.serial:08X}" if h else "",
                          firmware=f"protocol {h.major}.{h.minor}" if h else "",
                          vendor="hapticbridge firmware protocol", clock=self.clock, extra=extra)

    def link_stats(self) -> dict:
        """Counters: frames used, lost (seq gaps), skipped, duplicates, stale, out of
        sequence, resyncs, watchdog trips, reboots, reconnects, faults, the latched link
        fault (or None), decoder errors."""
        return {"frames": self.frames, "lost": self.lost, "skipped": self.skipped,
                "duplicates": self.duplicates, "stale": self.stale,
                "out_of_sequence": self.out_of_sequence, "resyncs": self.resyncs,
                "watchdog_trips": self.watchdog_trips, "reboots": self.reboots,
                "reconnects": self.reconnects, "clamped": self.clamped,
                "faults": len(self.faults), "firmware_faults": self.firmware_faults,
                "latched": self.latched, "decoder": self._decoder_counters()}

    def _decoder_counters(self) -> dict:
        return {}


class SerialTransport(FirmwareTransport):
    """The firmware protocol over pyserial (any port or pyserial URL), ``baud`` default 2 Mbaud."""

    scheme = "serial"
    line_rate = "baud rate"
    options = FirmwareTransport.options + (
        Option("baud", int, 2_000_000, "the line's baud rate (a USB CDC device ignores it)", low=1),)

    def __init__(self, url, model=None) -> None:
        super().__init__(url, model)
        if not url.path:
            raise URLError(f"{url.text!r}: give a port, e.g. serial:/dev/ttyACM0 or "
                           f"serial:socket://host:port")
        self.port = url.path
        self.baud: int = self.opts["baud"]
        self._ser = None
        self._fd = None
        self._wfd: Optional[int] = None
        self.low_latency = False
        self._decoder = P.FrameDecoder()

    def _open_link(self) -> None:
        import serial
        # a device path is opened exclusively (flock on POSIX): a second host on the same
        # port would command the same motors; URL handlers (socket://, loop://) have no lock
        kw = {"exclusive": True} if os.name == "posix" and "://" not in self.port else {}
        try:
            ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0, write_timeout=0.1,
                                        **kw)
        except (serial.SerialException, OSError, ValueError) as exc:
            if kw and getattr(exc, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY):
                raise TransportError(
                    f"serial port {self.port} is in use by another program (opened exclusively): "
                    f"two hosts must not command one device; close the other one first") from exc
            raise DeviceLost(f"cannot open serial port {self.port!r}: {exc}") from exc
        try:
            ser.set_low_latency_mode(True)    # FTDI and friends: 1 ms latency timer
            self.low_latency = True
        except (AttributeError, OSError, ValueError, NotImplementedError):
            self.low_latency = False
        try:
            ser.reset_input_buffer()
        except Exception:  # noqa: BLE001 - not every URL handler supports it
            pass
        self._ser = ser
        try:
            self._fd = ser.fileno()
        except Exception:  # noqa: BLE001
            self._fd = None
        # a POSIX port is written on its non-blocking fd directly: pyserial's write()
        # raises 'Write timeout' after a complete write when the thread was descheduled
        # for write_timeout inside it (a loaded machine), and costs a select() a command
        self._wfd = self._fd if kw and type(ser).__module__ == "serial.serialposix" else None
        self._decoder.reset()
        # a leading delimiter resynchronises a device that saw half a frame
        self._write(b"\x00")

    def _close_link(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001
                pass

    WRITE_TIMEOUT = 0.1   # seconds a full output buffer may stay full before the device counts as lost

    def _write(self, data: bytes) -> None:
        ser = self._ser
        if ser is None:
            raise DeviceLost(f"serial port {self.port!r} is closed")
        fd = self._wfd
        if fd is None:
            try:
                ser.write(data)
            except Exception as exc:  # noqa: BLE001 - pyserial raises SerialException/OSError/timeout
                raise DeviceLost(f"write to {self.port!r} failed: {exc}") from exc
            return
        try:
            n = os.write(fd, data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            raise DeviceLost(f"write to {self.port!r} failed: {exc}") from exc
        if n != len(data):
            self._write_rest(fd, memoryview(data)[n:])

    def _write_rest(self, fd: int, rest: memoryview) -> None:
        """The tail of a partial write: wait for room in the port's output buffer; a device
        that takes nothing for ``WRITE_TIMEOUT`` s (a full buffer, not a late thread) is lost."""
        deadline = time.perf_counter() + self.WRITE_TIMEOUT
        while rest:
            try:
                left = deadline - time.perf_counter()
                if not select.select([], [fd], [], max(left, 0.0))[1]:
                    raise DeviceLost(
                        f"write to {self.port!r} timed out: the device took nothing for "
                        f"{self.WRITE_TIMEOUT:g} s ({len(rest)} bytes not sent)")
                n = os.write(fd, rest)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                raise DeviceLost(f"write to {self.port!r} failed: {exc}") from exc
            if n:
                rest = rest[n:]
                deadline = time.perf_counter() + self.WRITE_TIMEOUT   # progress: the device reads

    def _send(self, msg) -> None:
        self._write(P.encode(msg))

    def _send_command(self, seq, m1, m2, m3, enable) -> None:
        self._write(P.encode_command(seq, m1, m2, m3, self.scale, enable))

    def _poll(self, timeout: float) -> list:
        ser = self._ser
        if ser is None:
            raise DeviceLost(f"serial port {self.port!r} is closed")
        try:
            n = ser.in_waiting
            if not n:
                if timeout <= 0:
                    return []
                if self._fd is not None:
                    r, _, _ = select.select([self._fd], [], [], timeout)
                    if not r:
                        return []
                    n = ser.in_waiting
                else:                       # no fileno: let pyserial wait
                    ser.timeout = timeout
                    first = ser.read(1)
                    ser.timeout = 0
                    if not first:
                        return []
                    return self._decoder.feed(first + ser.read(ser.in_waiting))
            data = ser.read(n if n > 1 else 4096)   # in bulk, never byte by byte
        except Exception as exc:  # noqa: BLE001 - SerialException, OSError: unplugged
            raise DeviceLost(f"serial port {self.port!r} failed: {exc}") from exc
        if not data:
            return []
        return self._decoder.feed(data)

    def _decoder_counters(self) -> dict:
        return self._decoder.counters()

    def info(self) -> DeviceInfo:
        base = super().info()
        base.extra.update(port=self.port, baud=self.baud, low_latency=self.low_latency)
        return base
