"""The serial transport: pyserial URLs (socket://), handshake and versioning,
option and command validation, calibration scales, TCP unplug and auto-reconnect."""
from __future__ import annotations

import math
import socket
import threading
import time

import pytest

import hapticbridge as hb
from hapticbridge import protocol as P
from hapticbridge.calibration import Calibration
from hapticbridge.errors import CommandError, DeviceLost, TransportError, URLError
from hapticbridge.transports.base import parse_url
from hapticbridge.transports.serial import BURST, SerialTransport
from hapticbridge.types import MotorCommand, RawSample
from link_helpers import pump


class FakeDevice:
    """A scripted device on a TCP socket: answers GET_INFO with ``hello`` (or stays silent)."""

    def __init__(self, hello=None):
        self.hello = hello
        self.received = []
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.url = f"serial:socket://127.0.0.1:{self.srv.getsockname()[1]}"
        self._stop = False
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        self.srv.settimeout(5)
        try:
            conn, _ = self.srv.accept()
        except OSError:
            return
        conn.settimeout(0.05)
        dec = P.FrameDecoder()
        while not self._stop:
            try:
                data = conn.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                break
            for msg in dec.feed(data):
                self.received.append(msg)
                if isinstance(msg, P.GetInfo) and self.hello is not None:
                    conn.sendall(P.encode(self.hello))
        conn.close()

    def close(self):
        self._stop = True
        self.srv.close()
        self.thread.join(2)


def test_a_device_of_another_major_version_is_refused_before_any_command():
    dev = FakeDevice(P.Hello(2, 1, P.MODEL_OMNI, 0, 15000, 42))
    try:
        t = SerialTransport(parse_url(dev.url + "?connect_timeout=3"))
        with pytest.raises(P.ProtocolVersionError, match=r"2\.1.*1\.0"):
            t.open()
        assert not t.is_open
        time.sleep(0.1)
        assert any(isinstance(m, P.GetInfo) for m in dev.received)
        assert not any(isinstance(m, (P.Command, P.Config)) for m in dev.received)
    finally:
        dev.close()


def test_a_silent_port_fails_to_open_with_a_clear_error():
    dev = FakeDevice(None)
    try:
        t = SerialTransport(parse_url(dev.url + "?connect_timeout=0.3"))
        with pytest.raises(TransportError, match="no HELLO .* within 0.3 s"):
            t.open()
    finally:
        dev.close()


def test_a_missing_port_is_a_transport_error():
    t = SerialTransport(parse_url("serial:/dev/does-not-exist-hb"))
    with pytest.raises(TransportError, match="cannot open serial port"):
        t.open()


@pytest.mark.parametrize("url, error", [
    ("serial:", URLError),
    ("serial:/dev/ttyACM0?scale=0", URLError),
    ("serial:/dev/ttyACM0?scale=200", URLError),
    ("serial:/dev/ttyACM0?link_timeout=-1", URLError),
    ("serial:/dev/ttyACM0?baud=fast", URLError),
    ("serial:/dev/ttyACM0?watchdog_ms=-5", URLError),
])
def test_bad_options_are_refused(url, error):
    with pytest.raises(error):
        SerialTransport(parse_url(url))


def test_calibration_reads_the_transport_scales():
    t = SerialTransport(parse_url("serial:/dev/ttyACM0?scale=25"))
    assert t.joint_units == "counts" and t.torque_units == "counts" and t.gimbal_units == "counts"
    cal = Calibration.for_transport(t)
    out = [0.0, 0.0, 0.0]
    cal.torque_to_motor(0.02, -0.01, 0.0, out)
    assert out == [800, -400, 0]                       # 0.02 N·m / 25 µN·m per count
    q = cal.joints_to_q([3750, -3750, 0])              # 15000 counts per revolution
    assert q[0] == pytest.approx(math.pi / 2) and q[1] == pytest.approx(-math.pi / 2)


@pytest.fixture(scope="module")
def tcp_emu():
    with hb.emulate("tcp:127.0.0.1:0", seed=5) as e:
        yield e


def _open(url, **opts):
    q = "&".join(f"{k}={v}" for k, v in {"watchdog_ms": 300, "link_timeout": 0.5, **opts}.items())
    t = SerialTransport(parse_url(f"{url}?{q}"))
    t.open()
    return t


def test_socket_url_streams_and_applies_commands(tcp_emu):
    assert tcp_emu.url.startswith("serial:socket://127.0.0.1:")
    t = _open(tcp_emu.url)
    try:
        frames, errors = pump(t, 100, values=(-1000, 500, 0), enable=True)
        s = frames[-1]
        assert errors == [] and s.seq >= 99
        assert tcp_emu.status()["applied_torque"] == pytest.approx([-0.02, 0.01, 0.0])
    finally:
        t.close()
    time.sleep(0.05)
    assert tcp_emu.status()["applied_torque"] == [0.0, 0.0, 0.0]   # close() sends motors off


def test_bad_commands_are_refused_and_big_ones_clamped(tcp_emu):
    t = _open(tcp_emu.url)
    try:
        pump(t, 5)
        c = MotorCommand()
        c.values[:] = [float("nan"), 0.0, 0.0]
        c.enable = True
        with pytest.raises(CommandError):
            t.write(c)
        c.values[:] = [1e9, -1e9, 3.4]
        t.write(c)
        assert t.clamped == 1
        time.sleep(0.05)
        assert tcp_emu.status()["applied_torque"] == pytest.approx([32767 * 20e-6, -32767 * 20e-6, 3 * 20e-6])
    finally:
        t.close()


def test_tcp_unplug_is_lost_then_reconnected_automatically(tcp_emu):
    t = _open(tcp_emu.url, link_timeout=0.1)
    try:
        pump(t, 20)
        tcp_emu.inject("unplug", seconds=0.3)       # the emulator drops the connection
        _, errors = pump(t, 30)
        assert any(isinstance(e, DeviceLost) for e in errors)
        assert t.reconnects >= 1                    # read() reopened the socket by itself
        _, errors = pump(t, 30)
        assert errors == []
    finally:
        t.close()


def test_delayed_frames_arrive_in_order_and_are_not_lost(tcp_emu):
    """20 frames held back 30 ms (the frames behind them queue up, then come in a burst): they
    reach the host ≥ 30 ms later than the others (against the device time they carry), and
    every frame of the stream is used exactly once: none lost, none taken as stale or a
    duplicate, each delivered or skipped for a newer one."""
    t = _open(tcp_emu.url)
    try:
        last = pump(t, 10)[0][-1].seq
        # the counters and the newest used seq at one instant (a frame of a burst may be used
        # after ``last`` was returned: counting from ``last`` took it for a lost one)
        before = {k: getattr(t, k) for k in ("frames", "lost", "stale", "duplicates", "out_of_sequence", "_seq")}
        tcp_emu.inject("delay", seconds=0.03, n=20)
        s, c = RawSample(), MotorCommand()
        seqs, times, guard = [], [], time.monotonic() + 20
        while len(seqs) < 150:
            assert time.monotonic() < guard
            if t.read(s, 0.05):
                times.append(time.perf_counter() - s.t)      # arrival − device time (+ offset)
                seqs.append(s.seq)
                c.seq = s.seq
                t.write(c)
        assert all(b > a for a, b in zip([last] + seqs, seqs))          # increasing, no repeat
        assert max(times) - min(times) >= 0.02       # the delay happened (30 ms, less the fastest transit)
        # each seq used once, up to the newest used (a burst's last frames may be still unserved)
        assert t.frames - before["frames"] == t._seq - before["_seq"] and t._seq - seqs[-1] < BURST
        assert (t.lost, t.stale, t.duplicates, t.out_of_sequence) == (
            before["lost"], before["stale"], before["duplicates"], before["out_of_sequence"])
    finally:
        t.close()


def test_a_loopback_url_is_not_mistaken_for_a_device():
    t = SerialTransport(parse_url("serial:loop://?connect_timeout=0.2"))
    with pytest.raises(TransportError, match="no HELLO"):
        t.open()                      # it hears only its own GET_INFO echoed back


@pytest.mark.slow
def test_a_descheduled_write_is_not_a_write_timeout(monkeypatch):
    """pyserial's write() raised 'Write timeout' after a complete write when the thread
    lost the CPU for write_timeout inside it (a loaded machine): the host took it for a
    lost device. Here pyserial's clock jumps 0.2 s at every reading, as such a stall does."""
    import serial.serialutil as su
    clock = [time.monotonic()]

    def jumping():
        clock[0] += 0.2
        return clock[0]

    with hb.emulate("pty", seed=3) as emu:
        t = _open(emu.url)       # a watchdog a loaded machine's own stalls do not trip (the subject is pyserial's clock)
        try:
            monkeypatch.setattr(su.Timeout, "TIME", staticmethod(jumping))
            samples, errors = pump(t, 20, values=(100, 0, 0), enable=True)
        finally:
            monkeypatch.undo()
            t.close()
    assert errors == [] and len(samples) == 20


def test_a_device_that_reads_nothing_is_lost_after_the_write_timeout():
    """A full output buffer that stays full (the device stopped reading) is DeviceLost
    with a message that says so, and no partial frame is left unreported."""
    import os
    master, slave = os.openpty()
    try:
        t = SerialTransport(parse_url(f"serial:{os.ttyname(slave)}"))
        t._open_link()                 # the link alone: nobody answers a handshake here
        try:
            with pytest.raises(DeviceLost, match="took nothing for 0.1 s"):
                for _ in range(1000):  # a pty buffers a few KiB; nobody reads the master
                    t._write(b"\x55" * 4096)
        finally:
            t._close_link()
    finally:
        os.close(master)
        os.close(slave)
