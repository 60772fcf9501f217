"""Fuzzing the host's firmware-link state machine.

hypothesis drives a scripted device behind the real host: the Device facade's
own pipeline tick over a FirmwareTransport whose link is an in-memory byte pipe
(real frames both ways: protocol.encode, FrameDecoder; for the CAN flavour the
STATE counters cut to the CAN mapping's 8 and 24 bits). The device streams
STATE frames and answers GET_INFO and CONFIG; the inputs are random sequences
of valid frames, lost frames, duplicates and stale frames, out-of-sequence
frames (a bogus seq, a bogus time, a frame from the future), permanent
sequence jumps, time skips (OVERRUN), wraps of seq and t_us at 2**32, corrupt
bytes, HELLOs of another version or device, firmware FAULTs and STATUS_FAULT,
silences, and clear_fault. The invariant, after every tick:

- a fault is latched (in the facade, or in the transport) and the last command
  the device received is zero torque with enable = 0; or
- the link is healthy: a sample served as fresh is a frame of the device's true
  stream, newer than the one served before (never a duplicate, stale or bogus
  frame), unless the host reported a resynchronisation;

a HELLO of another major or device, a FAULT and a STATUS_FAULT always latch a
fault; and at the end, after a few more valid frames (and at most BURST more
ticks, a burst being served in order), the host follows the device's latest frame, or (at the latest one link timeout later) a fault is
latched. clear_fault on a healthy device clears the transport's latch.
"""
from __future__ import annotations

import time

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hapticbridge import protocol as P
from hapticbridge.device import Device
from hapticbridge.transports.base import parse_url
from hapticbridge.transports.serial import BURST, RESYNC_FRAMES, FirmwareTransport

LINK_TIMEOUT = 0.02
HELLO = P.Hello(1, 0, P.MODEL_OMNI, 0, 15000, 0xC0FFEE)
ENC = (0, 805, 836)          # the emulator's resting pose (counts): no guard trips
M32 = 0xFFFFFFFF


class FakeDevice:
    """The device end of the pipe: decodes the host's bytes, answers, queues frames."""

    def __init__(self, seq0: int, t0: int) -> None:
        self.dec = P.FrameDecoder()
        self.out = bytearray()
        self.commands: list = []
        self.hello = HELLO                 # what GET_INFO answers
        self.n = 0                         # frames of the true stream so far
        self.seq_off = seq0                # seq = n + seq_off (mod 2**32)
        self.t_off = t0                    # t_us = n * 1000 + t_off (mod 2**32)
        self.status = 0                    # STATUS_FAULT while a firmware fault is latched
        self.persist = False               # its cause remains after CLEAR_FAULT
        self.overrun = False
        self.epoch = 0                     # true frames of this epoch may be served (after a jump)
        self.emitted: dict = {}            # id → (epoch, n) of every true frame sent

    def feed(self, data: bytes) -> None:
        for m in self.dec.feed(data):
            if type(m) is P.Command:
                self.commands.append(m)
            elif type(m) is P.GetInfo:
                self.send(self.hello)
            elif type(m) is P.Config:
                if m.flags & P.CONFIG_CLEAR_FAULT and not self.persist:
                    self.status = 0
                self.send(P.Config(m.rate_hz, m.watchdog_us, 0))

    def send(self, msg) -> None:
        self.out += P.encode(msg)

    def frame(self, n: int, seq=None, t=None, status=None, ident=None) -> P.State:
        seq = (n + self.seq_off) & M32 if seq is None else seq & M32
        t = (n * 1000 + self.t_off) & M32 if t is None else t & M32
        ident = n if ident is None else ident
        return P.State(seq, t, *ENC, ident % 4096, (ident // 4096) % 4096, 2048, 0,
                       self.status if status is None else status)

    def next_true(self) -> None:
        self.n += 1
        status = self.status | (P.STATUS_OVERRUN if self.overrun else 0)
        self.overrun = False
        self.send(self.frame(self.n, status=status))
        self.emitted[self.n] = (self.epoch, self.n)


class MemLink(FirmwareTransport):
    """The host's state machine under test, its link an in-memory pipe to ``FakeDevice``."""

    scheme = "serial"

    def __init__(self, device: FakeDevice) -> None:
        super().__init__(parse_url(f"serial:mem?link_timeout={LINK_TIMEOUT}&watchdog_ms=0"))
        self.dev = device
        self._dec = P.FrameDecoder()

    def _open_link(self) -> None:
        self._dec.reset()

    def _close_link(self) -> None:
        pass

    def _send(self, msg) -> None:
        self.dev.feed(P.encode(msg))

    def _send_command(self, seq, m1, m2, m3, enable) -> None:
        self.dev.feed(P.encode_command(seq, m1, m2, m3, self.scale, enable))

    def _poll(self, timeout: float) -> list:
        if self.dev.n == 0 and self.is_open:
            self.dev.next_true()          # streaming from the first read after the handshake
        data, self.dev.out = bytes(self.dev.out), bytearray()
        return self._dec.feed(data) if data else []


class MemCanLink(MemLink):
    """The same, with the CAN mapping's short counters: seq mod 2**8, t_us mod 2**24."""

    scheme = "can"
    seq_bits = 8
    time_bits = 24

    def _poll(self, timeout: float) -> list:
        return [m._replace(seq=m.seq & 0xFF, t_us=m.t_us & 0xFFFFFF) if type(m) is P.State else m
                for m in super()._poll(timeout)]


u32 = st.integers(0, M32)
events = st.lists(st.one_of(
    st.tuples(st.just("frames"), st.integers(1, 4)),
    st.tuples(st.just("drop"), st.integers(1, 200)),            # lost frames (≤ 0.2 s of them)
    st.tuples(st.just("dup"), st.integers(0, 4)),               # frame n - k again (k = 0: duplicate)
    st.tuples(st.just("bogus_seq"), st.integers(64, 2**32 - 64)),
    st.tuples(st.just("bogus_time"), st.integers(10_000, 2**31 - 1)),   # µs
    st.tuples(st.just("future"), st.integers(1000, 1_000_000)),         # frames ahead, time agreeing
    st.tuples(st.just("jump"), st.integers(64, 2**32 - 64)),    # the device's seq jumps for good
    st.tuples(st.just("skip"), st.integers(1, 200)),            # the device skips deadlines (OVERRUN)
    st.tuples(st.just("corrupt"), st.integers(0, 40)),
    st.tuples(st.just("garbage"), st.binary(min_size=1, max_size=40)),
    st.tuples(st.just("hello"), st.sampled_from(["v2", "v2_for_good", "other", "same"])),
    st.tuples(st.just("fault"), st.sampled_from([P.FAULT_OVERCURRENT, P.FAULT_OVERTEMP, P.FAULT_ENCODER,
                                                  P.FAULT_BAD_COMMAND, 0x123, 99])),
    st.tuples(st.just("status_fault"), st.booleans()),          # persisting or not
    st.tuples(st.just("silence"), st.just(0)),
    st.tuples(st.just("clear"), st.just(0)),
), max_size=25)


def _last_command_is_zero(dev: FakeDevice) -> bool:
    c = dev.commands[-1] if dev.commands else None
    return c is not None and (c.motor1, c.motor2, c.motor3, c.enable) == (0, 0, 0, False)


def _served_id(sample) -> int:
    return int(sample.gimbal[0]) + 4096 * int(sample.gimbal[1])


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.sampled_from(["serial", "can"]), st.sampled_from([0, 2**32 - 40, None]), u32, events)
def test_the_link_state_machine_holds_its_invariant(flavour, seq0, t0, evs):
    if seq0 is None:
        seq0 = t0 ^ 0x5A5A5A5A
    if flavour == "can":      # offsets that stay out of sequence in 8 and 24 bits
        wrap = {"bogus_seq": lambda a: 64 + a % 129, "jump": lambda a: 64 + a % 129,
                "bogus_time": lambda a: 10_000 + a % (2**24 - 20_000)}
        evs = [(k, wrap[k](a)) if k in wrap else (k, a) for k, a in evs]
        if any(k == "jump" for k, _ in evs):    # two seq offsets may sum to 0 mod 256: the
            evs = [e for e in evs if e[0] != "bogus_seq"]   # "bogus" frame then is the valid one
    fake = FakeDevice(seq0, t0)
    link = (MemCanLink if flavour == "can" else MemLink)(fake)
    dev = Device(link, read_timeout=0.0)
    try:
        pipe, safety = dev.pipeline, dev.safety
        must_fault = False          # a HELLO/FAULT/STATUS_FAULT the host must have latched
        served_last = None          # (epoch, n) of the last true frame served
        resyncs = link.resyncs
        dev.servo_cf([0.0, 0.0, 1.0])        # enabled, non-zero torque while healthy

        def tick(k=2):
            nonlocal served_last, resyncs
            for _ in range(k):
                fresh = pipe.step()
                if safety.faulted or link.latched:
                    assert _last_command_is_zero(fake), (link.latched, safety.fault, fake.commands[-1:])
                if must_fault:
                    assert safety.faulted, "a HELLO/FAULT the host must latch left it running"
                if fresh and not safety.faulted:
                    s = pipe.sample
                    sid = _served_id(s)
                    if link.resyncs != resyncs:           # a new sequence: anything emitted may start it
                        resyncs = link.resyncs
                        served_last = fake.emitted.get(sid, served_last)
                        continue
                    assert s.gimbal[2] == 2048 and sid in fake.emitted, \
                        "served a frame the device never streamed as valid"
                    got = fake.emitted[sid]
                    assert served_last is None or got > served_last, f"served {got} after {served_last}"
                    served_last = got

        tick()
        for kind, arg in evs:
            if kind == "frames":
                for _ in range(arg):
                    fake.next_true()
            elif kind == "drop":
                fake.n += arg
            elif kind == "dup":
                k = fake.n - arg
                if (fake.epoch, k) in fake.emitted.values() and k in fake.emitted:
                    fake.send(fake.frame(k))
            elif kind == "bogus_seq":
                fake.send(fake.frame(fake.n + 1, seq=fake.n + 1 + fake.seq_off + arg, ident=4095))
            elif kind == "bogus_time":
                fake.send(fake.frame(fake.n + 1, t=(fake.n + 1) * 1000 + fake.t_off + arg, ident=4095))
            elif kind == "future":
                fake.send(fake.frame(fake.n + 1 + arg, ident=4095))
            elif kind == "jump":
                fake.seq_off += arg
                fake.epoch += 1
            elif kind == "skip":          # the next frame comes k deadlines late, flagged OVERRUN
                fake.t_off += arg * 1000
                fake.overrun = True
                fake.next_true()
            elif kind == "corrupt":
                b = bytearray(P.encode(fake.frame(fake.n + 1, ident=4095)))
                i = arg % (len(b) - 1)
                b[i] = (b[i] ^ 0x5A) or 1          # one byte flipped, never a delimiter: the CRC refuses it
                fake.out += b
            elif kind == "garbage":
                fake.out += arg + b"\x00"
            elif kind == "hello":
                h = {"v2": HELLO._replace(major=2), "v2_for_good": HELLO._replace(major=2),
                     "other": HELLO._replace(serial=0xBAD), "same": HELLO}[arg]
                fake.send(h)
                if arg == "v2_for_good":
                    fake.hello = h
                must_fault = must_fault or arg != "same"
            elif kind == "fault":
                fake.send(P.Fault(arg, 2))
                must_fault = True
            elif kind == "status_fault":
                fake.status, fake.persist = P.STATUS_FAULT, arg
                fake.next_true()          # the status bit on a valid frame: latched once it is used
            elif kind == "silence":
                time.sleep(LINK_TIMEOUT * 1.3)
            elif kind == "clear":
                dev.clear_fault()
                dev.servo_cf([0.0, 0.0, 1.0])
                bad = fake.hello != HELLO or fake.persist
                must_fault = False
                tick(1)                   # CLEAR_FAULT (and GET_INFO) out, the answers in
                for _ in range(RESYNC_FRAMES):    # frames after them tell the device's state
                    fake.next_true()      # (after a jump, the last of them is the first used)
                    tick(1)
                if bad:
                    must_fault = True     # it must latch again: the device is still not right
                    continue
            if kind not in ("status_fault",):
                tick()
        # the end: a few valid frames; the host follows the latest, or a fault is latched
        for _ in range(RESYNC_FRAMES + 1):
            fake.next_true()
            tick(1)
        if fake.status:
            must_fault = True
        if must_fault:
            assert safety.faulted
        if not safety.faulted:
            if _served_id(pipe.sample) != fake.n:
                tick(BURST)        # a burst being served: at most BURST late frames, then the newest
            if _served_id(pipe.sample) != fake.n:
                time.sleep(LINK_TIMEOUT * 1.3)       # not following: it must be lost by now
                tick(1)
                assert safety.faulted, "neither following the device nor faulted"
        if safety.faulted or link.latched:
            assert _last_command_is_zero(fake)
        # clear_fault on a device that is fine again clears the transport's latch
        must_fault = False
        if not (fake.hello != HELLO or fake.persist):
            fake.status = 0
            dev.clear_fault()
            tick(1)
            fake.next_true()
            tick(2)
            assert link.latched is None, link.latched
    finally:
        dev.close()


@pytest.mark.parametrize("seq0", [0, 2**32 - 3])
def test_the_fuzz_harness_runs_a_clean_stream_without_fault(seq0):
    """The harness itself: a clean stream (wrapping at 2**32) is followed, commands enabled."""
    fake = FakeDevice(seq0, 2**32 - 2500)
    link = MemLink(fake)
    dev = Device(link, read_timeout=0.0)
    try:
        dev.servo_cf([0.0, 0.0, 1.0])
        for _ in range(20):
            fake.next_true()
            assert dev.pipeline.step()
        assert dev.fault is None and _served_id(dev.pipeline.sample) == fake.n
        c = fake.commands[-1]
        assert c.enable and (c.motor1, c.motor2, c.motor3) != (0, 0, 0)
        assert link.lost == 0 and link.stale == 0
    finally:
        dev.close()
