"""The firmware link under faults: sequence jumps and stale
frames, a HELLO of another version mid-stream, the firmware's own faults, and a
second host on one port or one CAN node. Over a real pty (the emulator in a child
process, or a scripted device on os.openpty) and python-can's virtual bus."""
from __future__ import annotations

import itertools
import os
import threading
import time
import tty

import can
import pytest

import hapticbridge as hb
from hapticbridge import protocol as P
from hapticbridge.errors import DeviceLost, TransportError
from hapticbridge.transports.base import parse_url
from hapticbridge.transports.can import CanTransport
from hapticbridge.transports.serial import BURST, RESYNC_FRAMES, SUSPEND_READS, SerialTransport
from hapticbridge.types import MotorCommand, RawSample
from link_helpers import pump

SCALE = P.DEFAULT_TORQUE_SCALE * 1e-6   # N·m per motor count
# generous: a loaded machine must not trip them where a test does not mean to
OPTS = "watchdog_ms=1000&link_timeout=1.0"
_channels = itertools.count()


def wait_for(cond, what, timeout=10.0):
    """Poll ``cond`` until true (a hang guard, not a timing assertion)."""
    guard = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < guard, f"timed out waiting for {what}"
        time.sleep(0.01)


@pytest.fixture(scope="module")
def emu():
    with hb.emulate("pty", seed=7, hand="still") as e:
        yield e


def run_until(dev, cond, what, timeout=20.0):
    """Run the device until ``cond()`` (a loaded host may be far behind the device's
    stream: frames buffered before an injection still come first)."""
    guard = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < guard, f"timed out waiting for {what}"
        dev.run(0.05)


def _enabled(emu):
    return emu.status()["enabled_commands"]


def assert_no_enabled_command_lands(emu, n=100):
    """After a latch: once the device has taken ``n`` more commands (those in flight
    before the latch among them), ``n`` more commands bring no enabled one."""
    c0 = emu.status()["commands"]
    wait_for(lambda: emu.status()["commands"] >= c0 + n, f"{n} commands")
    st = emu.status()
    wait_for(lambda: emu.status()["commands"] >= st["commands"] + n, f"{n} more commands")
    after = emu.status()
    assert after["enabled_commands"] == st["enabled_commands"]
    assert not after["motors_on"] and after["applied_torque"] == [0.0, 0.0, 0.0]


# -- 1. sequence ------------------------------------------------------------------------
def test_one_frame_with_a_seq_jump_of_2_30_is_dropped_and_the_link_goes_on(emu):
    with hb.open(f"{emu.url}?{OPTS}") as dev:
        dev.run(0.1)
        dev.servo_jf([0.0, 0.0, 0.03])
        dev.run(0.05)
        emu.inject("seq_jump", n=2**30, frames=1)
        # on the old host: DeviceLost (fault: None), every later frame taken for stale
        run_until(dev, lambda: dev.transport.out_of_sequence, "the bogus frame")
        s = dev.run(0.3)
        st = dev.transport.link_stats()
        assert s.fault is None and st["out_of_sequence"] == 1 and st["resyncs"] == 0
        n = _enabled(emu)
        dev.run(0.1)
        assert _enabled(emu) > n                 # commands still flow to the device
        assert emu.status()["applied_torque"][2] == pytest.approx(dev.state().torque[2], abs=0.005)


def test_a_permanent_seq_jump_resynchronises_after_a_few_frames(emu):
    with hb.open(f"{emu.url}?{OPTS}") as dev:
        dev.run(0.1)
        before = dev.state().t
        emu.inject("seq_jump", n=2**30, frames=0)      # the device's counter jumps for good
        run_until(dev, lambda: dev.transport.resyncs, "the resynchronisation")
        s = dev.run(0.1)
        st = dev.transport.link_stats()
        assert s.fault is None and st["resyncs"] == 1 and st["out_of_sequence"] == RESYNC_FRAMES - 1
        assert s.t > before and dev.transport._seq >= 2**30    # time monotonic, the new seq followed
        n = _enabled(emu) + emu.status()["commands"]
        dev.run(0.1)
        assert _enabled(emu) + emu.status()["commands"] > n


def test_a_can_gap_longer_than_half_the_8_bit_seq_is_counted_right():
    ch = f"hblf{next(_channels)}"
    with hb.emulate(f"can:virtual:{ch}?node=1") as emu:
        t = CanTransport(parse_url(f"{emu.url}&watchdog_ms=0&link_timeout=0.5"))
        t.open()
        try:
            before, _ = pump(t, 20)
            emu.inject("drop", n=200)        # seq mod 256 alone would unwrap this as -56
            samples, errors = pump(t, 50)
            assert errors == [] and t.lost == 200 and t.link_stats()["stale"] == 0
            for s in samples:                # the unwrapped seq agrees with the device time
                assert s.t - before[0].t == pytest.approx(0.001 * (s.seq - before[0].seq), abs=2e-6)
        finally:
            t.close()


class PtyDevice:
    """A scripted device on a real pseudo-terminal: answers GET_INFO and CONFIG from a
    thread, records the host's messages; the test writes STATE frames itself (raw bytes)."""

    def __init__(self, hello=P.Hello(1, 0, P.MODEL_OMNI, 0, 15000, 0x1234)):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.hello = hello
        self.received = []
        self._stop = False
        self._lock = threading.Lock()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        import select
        dec = P.FrameDecoder()
        while not self._stop:
            r, _, _ = select.select([self.master], [], [], 0.02)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                break
            for msg in dec.feed(data):
                self.received.append(msg)
                if isinstance(msg, P.GetInfo):
                    self.write(P.encode(self.hello))
                elif isinstance(msg, P.Config):
                    self.write(P.encode(P.Config(msg.rate_hz, msg.watchdog_us, 0)))

    def write(self, data: bytes):
        with self._lock:
            os.write(self.master, data)

    def state(self, seq, status=0, t_us=None):
        """STATE number ``seq`` (t = seq ms, encoders say which frame it is). Returns once the
        host's end can read it: the pty hands bytes over asynchronously, so frames written
        back to back could otherwise reach the host's reads split at any point (the tests that
        write a burst need it whole; the host does not read while the test writes)."""
        t_us = seq * 1000 if t_us is None else t_us
        data = P.encode(P.State(seq & 0xFFFFFFFF, t_us & 0xFFFFFFFF, seq % 1000, 7, 0,
                                2048, 2048, 2048, 0, status))
        before = self._readable()
        self.write(data)
        guard = time.monotonic() + 2.0           # a hang guard, not a timing assertion
        while self._readable() < before + len(data) and time.monotonic() < guard:
            time.sleep(0.0005)

    def _readable(self) -> int:
        """Bytes waiting on the host's end (the slave side) of the pty."""
        import fcntl
        import struct
        import termios
        return struct.unpack("i", fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0"))[0]

    def commands(self):
        return [m for m in self.received if isinstance(m, P.Command)]

    def close(self):
        self._stop = True
        self.thread.join(2)
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def ptydev():
    d = PtyDevice()
    yield d
    d.close()


def _host(path, **opts):
    q = "&".join(f"{k}={v}" for k, v in {"watchdog_ms": 0, "link_timeout": 1.0, **opts}.items())
    t = SerialTransport(parse_url(f"serial:{path}?{q}"))
    t.open()
    return t


def test_duplicate_and_stale_frames_are_not_served_and_are_counted(ptydev):
    """seqs 10, 10, 9, 11: the duplicate and the stale frame are dropped, counted."""
    t = _host(ptydev.path)
    s = RawSample()
    try:
        got = []
        for seq in (10, 10, 9, 11):
            ptydev.state(seq)
            if t.read(s, 0.15):
                got.append((s.seq, s.joints[0]))
        assert got == [(10, 10), (11, 11)]
        st = t.link_stats()
        assert st["duplicates"] == 1 and st["stale"] == 1 and st["frames"] == 2 and st["lost"] == 0
    finally:
        t.close()


def test_wrapping_seq_and_time_are_followed_across_2_32(ptydev):
    t = _host(ptydev.path)
    s = RawSample()
    try:
        seqs = []
        for seq in range(2**32 - 3, 2**32 + 3):
            ptydev.state(seq)
            assert t.read(s, 0.5)
            seqs.append(s.seq)
        assert seqs == list(range(seqs[0], seqs[0] + 6))       # unwrapped: no freeze at 2**32
        assert t.link_stats()["stale"] == 0 and t.lost == 0
    finally:
        t.close()


def _served(t, s, n, timeout=0.5):
    """n reads: (seq, encoder 1) of each frame served, None for a read that served none."""
    return [(s.seq, s.joints[0]) if t.read(s, timeout) else None for _ in range(n)]


@pytest.mark.parametrize("burst, want, skipped", [
    ((11, 12), [11, 12], 0),               # two frames in one read: both served, in order
    ((11, 12, 13, 14), [11, 12, 13, 14], 0),
    ((11, 12, 13, 14, 15, 16), [13, 14, 15, 16], 2),   # longer than BURST: the oldest go
    ((11, 13), [13], 1),                   # a gap: the older frame is not served late
])
def test_a_burst_of_frames_is_served_in_order(ptydev, burst, want, skipped):
    """A device (or host) that ran late delivers frames in a burst: the host used to serve
    only the newest, a sample lost each time. Now the burst's last BURST frames are each
    served, oldest first; the frames arrived before the first read (no timing in the test)."""
    t = _host(ptydev.path)
    s = RawSample()
    try:
        ptydev.state(10)
        assert t.read(s, 0.5) and s.seq == 10
        for seq in burst:
            ptydev.state(seq)
        got = _served(t, s, len(want))
        assert got == [(q, q) for q in want]
        assert abs(s.t - want[-1] * 1e-3 + 10e-3) < 1e-9         # each frame with its own device time
        assert t.link_stats()["skipped"] == skipped
        assert t.link_stats()["lost"] == (1 if burst == (11, 13) else 0)
        assert BURST == 4
    finally:
        t.close()


def test_a_resync_drops_a_burst_of_the_old_stream_even_when_its_seq_continues(ptydev):
    """A burst of the old stream is unread when a new sequence (device time 5 s back) takes
    over, and the new sequence's seq happens to continue the old one's: the burst's frame
    is not served (its time would be the old stream's), the first frame served after it is
    the new sequence's, flagged as a discontinuity, and time never runs backwards."""
    t = _host(ptydev.path)
    s = RawSample()
    try:
        for seq in range(5, 10):
            ptydev.state(seq)
            assert t.read(s, 0.5)
        ptydev.state(10)
        ptydev.state(11)                          # a burst, unread
        for k, seq in enumerate((10, 11, 12)):    # a new sequence: time 5 s back, seq 12 = 11 + 1
            ptydev.state(seq, t_us=(10 + k) * 1000 - 5_000_000)
        before = (s.seq, s.t)
        got = [(s.seq, s.t, s.discontinuity) for _ in range(3) if t.read(s, 0.05)]
        assert t.link_stats()["resyncs"] == 1
        assert got and got[0][2], got                 # the resync frame comes first, flagged
        seqs, times = [before[0]] + [g[0] for g in got], [before[1]] + [g[1] for g in got]
        assert all(b > a for a, b in zip(seqs, seqs[1:])) and all(b > a for a, b in zip(times, times[1:]))
    finally:
        t.close()


def test_a_host_that_stays_behind_goes_to_the_newest_and_stops_catching_up(ptydev):
    """A burst is served one frame a read while newer frames keep coming; after BURST late
    frames the host is still behind (it does not keep up with the stream): it goes to the
    newest frame, and for SUSPEND_READS reads it serves only the newest, as before bursts
    were served. Its lag behind the newest frame it has stays under BURST frames."""
    t = _host(ptydev.path)
    s = RawSample()
    try:
        ptydev.state(10)
        assert t.read(s, 0.5)
        for seq in (11, 12, 13):
            ptydev.state(seq)
        newest, got, lags = 13, [], []
        for _ in range(5):               # one new frame arrives while the host works on each
            got += [q for q, _ in _served(t, s, 1)]
            lags.append(newest - got[-1])
            newest += 1
            ptydev.state(newest)
        assert got == [11, 12, 13, 14, 17]          # 15 and 16 superseded after BURST late frames
        assert max(lags) < BURST
        ptydev.state(19)
        ptydev.state(20)
        assert _served(t, s, 1) == [(20, 20)]      # suspended: a burst is not served late
        assert t.link_stats()["skipped"] == 4      # 15, 16, 18, 19
        assert SUSPEND_READS >= 10
    finally:
        t.close()


def test_frames_that_are_never_in_sequence_do_not_keep_the_link_alive(ptydev):
    """The link timeout counts used frames only: a stream of duplicates is DeviceLost."""
    t = _host(ptydev.path, link_timeout=0.1)
    s = RawSample()
    try:
        ptydev.state(100)
        assert t.read(s, 0.5)
        errors = []
        guard = time.monotonic() + 10
        while not errors:
            assert time.monotonic() < guard, "no DeviceLost while only duplicates arrive"
            ptydev.state(100)                          # the same frame, over and over
            try:
                t.read(s, 0.01)
            except DeviceLost as exc:
                errors.append(exc)
        assert "none in sequence" in str(errors[0]) and t.duplicates > 0
    finally:
        t.close()


# -- 2. HELLO of another version mid-stream ---------------------------------------------
def test_a_hello_of_protocol_2_mid_stream_latches_and_zeroes_the_motors(emu):
    with hb.open(f"{emu.url}?{OPTS}") as dev:
        dev.run(0.1)
        dev.servo_jf([0.0, 0.0, 0.03])
        run_until(dev, lambda: emu.status()["applied_torque"][2] > 0.02, "the torque")
        emu.inject("hello", major=2, minor=0)
        wait_for(lambda: dev.fault is not None, "the fault")
        assert "protocol 2.0" in dev.fault and "refusing to drive the motors" in dev.fault
        assert_no_enabled_command_lands(emu)
        # the device answers GET_INFO as 1.0 again: clear_fault re-arms it
        dev.clear_fault()
        dev.servo_jf([0.0, 0.0, 0.03])
        run_until(dev, lambda: dev.transport.latched is None, "the device's HELLO 1.0")
        run_until(dev, lambda: emu.status()["applied_torque"][2] > 0.02, "the torque again")
        assert dev.fault is None


def test_a_hello_of_another_device_mid_stream_latches(emu):
    with hb.open(f"{emu.url}?{OPTS}") as dev:
        dev.run(0.1)
        emu.inject("hello", major=P.PROTOCOL_MAJOR, minor=0, serial=0xBAD)
        wait_for(lambda: dev.fault is not None, "the fault")
        assert "another device answered" in dev.fault and "00000BAD" in dev.fault


# -- 3. the firmware's own faults ---------------------------------------------------------
@pytest.mark.parametrize("code, detail, words", [
    (P.FAULT_OVERCURRENT, 2, "firmware fault: overcurrent on motor 2"),
    (P.FAULT_ENCODER, 3, "firmware fault: encoder fault on joint 3"),
    (P.FAULT_OVERTEMP, 1, "firmware fault: overtemperature on motor 1"),
])
def test_a_firmware_fault_latches_naming_its_reason_and_zeroes_the_output(emu, code, detail, words):
    with hb.open(f"{emu.url}?{OPTS}") as dev:
        dev.run(0.1)
        dev.servo_jf([0.0, 0.0, 0.03])
        dev.run(0.1)
        emu.inject("fault", code=code, detail=detail)
        wait_for(lambda: dev.fault is not None, "the fault")
        assert dev.fault.startswith(words), dev.fault
        assert dev.pipeline.fault_code == hb.safety.FAULT_CODES["device"]
        assert_no_enabled_command_lands(emu)
        assert dev.transport.link_stats()["firmware_faults"] >= 1
        # clear_fault sends CONFIG with CLEAR_FAULT: the device and the host re-arm
        dev.clear_fault()
        dev.servo_jf([0.0, 0.0, 0.03])
        run_until(dev, lambda: dev.transport.latched is None, "the CONFIG echo")
        run_until(dev, lambda: emu.status()["applied_torque"][2] > 0.02, "the torque again")
        assert dev.fault is None and emu.status()["fault_code"] == 0


def test_the_status_bit_alone_latches_and_a_fault_that_persists_latches_again(emu):
    with hb.open(f"{emu.url}?{OPTS}") as dev:
        dev.run(0.1)
        emu.inject("fault", code=P.FAULT_OVERCURRENT, detail=1, persist=True, message=False)
        wait_for(lambda: dev.fault is not None, "the fault")
        assert "STATUS_FAULT" in dev.fault
        dev.clear_fault()                            # the cause remains: FAULT again, latched again
        dev.servo_jf([0.0, 0.0, 0.03])
        wait_for(lambda: dev.fault is not None, "the second fault")
        assert "overcurrent on motor 1" in dev.fault
        assert_no_enabled_command_lands(emu)
    emu.inject("reboot")                            # leave the module's emulator healthy
    time.sleep(0.05)


def test_the_transport_alone_forces_zero_while_latched(ptydev):
    """Whatever its caller writes, a latched transport sends zero torque, enable 0."""
    t = _host(ptydev.path)
    s, c = RawSample(), MotorCommand()
    try:
        ptydev.state(1)
        assert t.read(s, 0.5)
        ptydev.write(P.encode(P.Fault(P.FAULT_OVERCURRENT, 3)))
        ptydev.state(2, status=P.STATUS_FAULT)
        with pytest.raises(hb.errors.DeviceFault, match="overcurrent on motor 3"):
            t.read(s, 0.5)
        ptydev.state(3, status=P.STATUS_FAULT)
        assert t.read(s, 0.5) and s.seq == 3                 # raised once; the link still reads
        c.values[:] = [5000, 5000, 5000]
        c.enable = True
        t.write(c)
        wait_for(lambda: ptydev.commands(), "a command")
        time.sleep(0.05)
        last = ptydev.commands()[-1]
        assert (last.motor1, last.motor2, last.motor3, last.enable) == (0, 0, 0, False)
        assert t.latched and "overcurrent" in t.latched
    finally:
        t.close()


# -- 4. one port, two hosts ---------------------------------------------------------------
def test_a_second_host_on_the_same_pty_is_refused_and_the_first_keeps_working(emu):
    path = emu.url.partition(":")[2]
    with hb.open(f"{emu.url}?{OPTS}") as dev:
        dev.run(0.1)
        with pytest.raises(TransportError, match=f"serial port {path} is in use by another program"):
            hb.open(f"{emu.url}?{OPTS}")
        dev.servo_jf([0.0, 0.0, 0.03])
        run_until(dev, lambda: emu.status()["applied_torque"][2] > 0.02, "the first host's torque")
        assert dev.fault is None
    with hb.open(f"{emu.url}?{OPTS}") as dev:      # once the first closed, the port is free
        assert dev.run(0.05).fault is None


def test_a_second_host_on_a_can_node_is_refused_and_a_foreign_command_latches():
    ch = f"hblf{next(_channels)}"
    with hb.emulate(f"can:virtual:{ch}?node=2", hand="still") as emu:   # held: no fall at boot
        with hb.open(f"{emu.url}&{OPTS}") as dev:
            dev.run(0.1)
            with pytest.raises(TransportError, match="already commanded by another host"):
                hb.open(f"{emu.url}&{OPTS}")
            assert dev.run(0.1).fault is None        # refused before it sent anything
            other = can.Bus(interface="virtual", channel=ch)
            try:                                      # a host that does not look first
                (arb, data), = P.can_encode(P.Command(0, 1000, 0, 0, 20, True), 2)
                other.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            finally:
                other.shutdown()
            wait_for(lambda: dev.fault is not None, "the fault")
            assert "another host is commanding CAN node 2" in dev.fault
