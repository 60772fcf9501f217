"""``serial:`` — custom OMNI firmware over a serial line (firmware_protocol/PROTOCOL.md).

    serial:/dev/ttyACM0?baud=2000000        a device path (USB CDC ignores baud)
    serial:socket://127.0.0.1:5000          any pyserial URL (socket://, loop://, …)

Query options (both ``serial:`` and ``can:``): ``rate`` state stream rate (Hz;
the servo loop, a tick a frame, runs at it; default: the servo rate), ``watchdog_ms`` firmware watchdog (default 10),
``link_timeout`` seconds of silence before the link counts as lost (default
0.02), ``scale`` µN·m per motor count (default 20), ``connect_timeout``
seconds to wait for the device's HELLO (default 2).

Device clock: ``read`` blocks until the next STATE frame. Silence longer than
``link_timeout`` raises DeviceLost (the facade latches a fault and zeroes
the output); a firmware watchdog trip or a device reboot raises
TransportError once. The link recovers by itself when frames flow again (an
I/O error makes ``read`` reopen the port, at most every 0.2 s); ``reconnect()``
forces a fresh connection and handshake.

Units at this edge: encoder and gimbal counts, motor counts (``scale``
µN·m each): ``calibration_defaults()`` hands calibration the scales.
"""
from __future__ import annotations

import math
import select
import time
from typing import Optional

from .. import protocol as P
from ..errors import CommandError, DeviceLost, TransportError, URLError
from ..types import DeviceInfo, JOINT_COUNTS, MotorCommand, RawSample, TORQUE_COUNTS
from .base import Transport

__all__ = ["FirmwareTransport", "SerialTransport"]

_INFO_BITS = P.STATUS_MOTORS_ON | P.STATUS_BOOT   # informational status bits, not problems


class FirmwareTransport(Transport):
    """What the serial and CAN links share: handshake, sequence and clock
    unwrapping, loss and fault accounting, link timeout, motor command packing.

    Subclasses implement ``_open_link``, ``_close_link``, ``_send(msg)`` and
    ``_poll(timeout) -> list of messages`` (raising DeviceLost on I/O errors).
    """

    clock = "device"
    rate_clock = "the device's frames"
    joint_units = JOINT_COUNTS
    gimbal_units = "counts"
    torque_units = TORQUE_COUNTS
    seq_bits = 32
    time_bits = 32

    def __init__(self, url, model=None) -> None:
        from ..model import OMNI
        super().__init__(url, model or OMNI)
        g = url.get
        self._rate_opt = g("rate", None, int)
        self.url_rate_hz = None if self._rate_opt is None else float(self._rate_opt)  # the servo's too
        self.watchdog_us = int(round(g("watchdog_ms", P.DEFAULT_WATCHDOG_US / 1000, float) * 1000))
        self.link_timeout = g("link_timeout", 0.02, float)
        self.scale = g("scale", P.DEFAULT_TORQUE_SCALE, int)
        self.connect_timeout = g("connect_timeout", 2.0, float)
        if not 1 <= self.scale <= 127:
            raise CommandError(f"{url.text!r}: scale must be 1..127 µN·m per count, got {self.scale}")
        if not (math.isfinite(self.link_timeout) and self.link_timeout > 0):
            raise CommandError(f"{url.text!r}: link_timeout must be positive seconds")
        if self.watchdog_us < 0:
            raise CommandError(f"{url.text!r}: watchdog_ms must be ≥ 0")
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
        self._lost_since: Optional[float] = None
        self._last_reopen = 0.0
        self._raise_once: Optional[Exception] = None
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
        self._seq: Optional[int] = None
        self._last_rx = time.perf_counter()
        self._tripped = False
        # until the device shows a STATE without STATUS_BOOT (it applied our CONFIG), BOOT
        # flags are the old news of frames already on the wire, not a new reboot
        self._booting = True

    def open(self) -> None:
        if self.is_open:
            return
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
                    f"hapticbridge firmware protocol {P.PROTOCOL_MAJOR}.x (at this baud rate)?")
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
        elif t is P.Heartbeat:
            if msg.counter == self._hb_counter and self._hb_sent:
                self.heartbeat_rtts.append(time.perf_counter() - self._hb_sent)
                self._hb_sent = 0.0
        elif t is P.Hello:
            self.hello = msg
        elif t is P.Config:
            self.config_ack = msg

    def _on_reboot(self) -> None:
        if self._seq is None or self._booting:
            return
        self._booting = True
        self.reboots += 1
        self._seq = None
        self._raise_once = TransportError(
            f"the device at {self.url.text!r} rebooted (motors off); the link was reconfigured")
        try:
            self._send(P.Config(self.rate_hz, self.watchdog_us, P.CONFIG_CLEAR_FAULT))
        except Exception:  # noqa: BLE001
            pass

    def _on_state(self, st: P.State) -> None:
        self._last_rx = time.perf_counter()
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
        else:
            seq = P.unwrap(prev, st.seq, self.seq_bits)
            gap = seq - prev - 1
            if gap > 0:
                self.lost += gap
            elif gap < 0:      # a duplicate or a stale frame: ignore it
                return
            self._t_us = P.unwrap(self._t_us, st.t_us, self.time_bits)
        self._seq = seq
        self.frames += 1
        if self._newest is not None:
            self.skipped += 1
        self._newest = st
        tripped = bool(st.status & P.STATUS_WATCHDOG)
        if tripped and not self._tripped:
            self.watchdog_trips += 1
            self._raise_once = TransportError(
                f"the firmware watchdog of {self.url.text!r} tripped (no command for "
                f"{self.watchdog_us / 1000:g} ms): motors are off until a command with enable=0 re-arms it")
        self._tripped = tripped

    def read(self, sample: RawSample, timeout: Optional[float] = None) -> bool:
        """Block until the next STATE (True), or ``timeout`` (False); DeviceLost after
        ``link_timeout`` of silence; TransportError once after a watchdog trip or reboot."""
        if not self.is_open:
            raise TransportError(f"{self.url.text!r} is not open")
        perf = time.perf_counter
        now = perf()
        deadline = now + (self.link_timeout if timeout is None else timeout)
        polled_late = False
        while True:
            exc = self._raise_once
            if exc is not None:
                self._raise_once = None
                self._newest = None
                raise exc
            st = self._newest
            if st is not None:
                self._newest = None
                self._lost_since = None
                sample.t = (self._t_us - self._t_origin) * 1e-6
                sample.seq = self._seq
                j, g = sample.joints, sample.gimbal
                j[0], j[1], j[2] = st.enc1, st.enc2, st.enc3
                g[0], g[1], g[2] = st.gimbal1, st.gimbal2, st.gimbal3
                sample.buttons = st.buttons
                sample.status = st.status & ~_INFO_BITS
                sample.fresh = True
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
                    raise DeviceLost(f"no state frame from {self.url.text!r} for "
                                     f"{now - self._last_rx:.3f} s (link_timeout "
                                     f"{self.link_timeout:g} s): unplugged or stalled?")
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
        """Send one COMMAND: ``cmd.values`` are motor counts (rounded, clamped to int16)."""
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
        """Counters: frames, lost, skipped, decoder errors, watchdog trips, reboots, reconnects."""
        return {"frames": self.frames, "lost": self.lost, "skipped": self.skipped,
                "watchdog_trips": self.watchdog_trips, "reboots": self.reboots,
                "reconnects": self.reconnects, "clamped": self.clamped,
                "faults": len(self.faults), "decoder": self._decoder_counters()}

    def _decoder_counters(self) -> dict:
        return {}


class SerialTransport(FirmwareTransport):
    """The firmware protocol over pyserial (any port or pyserial URL), ``baud`` default 2 Mbaud."""

    scheme = "serial"

    def __init__(self, url, model=None) -> None:
        super().__init__(url, model)
        if not url.path:
            raise CommandError(f"{url.text!r}: give a port, e.g. serial:/dev/ttyACM0 or "
                               f"serial:socket://host:port")
        self.port = url.path
        self.baud = url.get("baud", 2_000_000, int)
        self._ser = None
        self._fd = None
        self.low_latency = False
        self._decoder = P.FrameDecoder()

    def _open_link(self) -> None:
        import serial
        try:
            ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0, write_timeout=0.1)
        except (serial.SerialException, OSError, ValueError) as exc:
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

    def _write(self, data: bytes) -> None:
        ser = self._ser
        if ser is None:
            raise DeviceLost(f"serial port {self.port!r} is closed")
        try:
            ser.write(data)
        except Exception as exc:  # noqa: BLE001 - pyserial raises SerialException/OSError/timeout
            raise DeviceLost(f"write to {self.port!r} failed: {exc}") from exc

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
