"""End to end over a real pseudo-terminal: the firmware emulator in a separate
process, the serial transport (and the device facade) in this one."""
from __future__ import annotations

import re
import subprocess
import sys
import time

import pytest

import hapticbridge as hb
from hapticbridge import protocol as P
from hapticbridge.errors import DeviceLost, TransportError
from hapticbridge.transports.base import parse_url, transport_class
from link_helpers import pump

SCALE = P.DEFAULT_TORQUE_SCALE * 1e-6   # N·m per motor count


@pytest.fixture(scope="module")
def emu():
    with hb.emulate("pty", seed=3) as e:
        yield e


def connect(url: str, **opts):
    # generous defaults: a loaded CI machine must not trip them where a test does not mean to
    query = "&".join(f"{k}={v}" for k, v in {"watchdog_ms": 300, "link_timeout": 0.5, **opts}.items())
    t = transport_class("serial")(parse_url(f"{url}?{query}"))
    t.open()
    return t


@pytest.mark.slow
def test_cli_prints_the_url_first(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "hapticbridge", "emulate", "pty", "--seconds", "0.2"],
                            stdout=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline().strip()
    finally:
        proc.wait(20)
        proc.stdout.close()
    assert re.fullmatch(r"serial:/dev/pts/\d+", first), first
    assert proc.returncode == 0


def test_streams_at_1khz_of_device_time_for_two_seconds(emu):
    t = connect(emu.url, watchdog_ms=0)          # 0: no firmware watchdog while we only stream
    try:
        assert t.hello.major == P.PROTOCOL_MAJOR and t.hello.counts_per_rev == 15000
        assert t.info().serial == "00C0FFEE" and t.clock == "device"
        samples, errors = pump(t, 2000)
        assert errors == []
        assert samples[-1].t - samples[0].t >= 1.999 - 1e-9
        for s in samples:       # the device clock: one frame per millisecond, exactly
            assert s.t - samples[0].t == pytest.approx(0.001 * (s.seq - samples[0].seq), abs=2e-6)
        stats = t.link_stats()
        assert stats["lost"] == 0 and stats["decoder"]["errors"] == 0
        assert stats["frames"] >= 2000
    finally:
        t.close()


def test_commanded_torques_are_applied_and_move_the_arm(emu):
    t = connect(emu.url)
    try:
        before, _ = pump(t, 20)
        samples, errors = pump(t, 150, values=(4000, -700, 250), enable=True)
        assert errors == []
        st = emu.status()
        assert st["motors_on"]
        assert st["applied_torque"] == pytest.approx([4000 * SCALE, -700 * SCALE, 250 * SCALE])
        assert samples[-1].joints[0] > before[-1].joints[0] + 20   # +0.08 N·m beats the waist's stiction
        pump(t, 5)                                                # enable = 0: motors off
        assert emu.status()["applied_torque"] == [0.0, 0.0, 0.0]
    finally:
        t.close()


def test_watchdog_trips_and_rearms_only_deliberately(emu):
    t = connect(emu.url, watchdog_ms=200)     # a loaded host can stall 60 ms: not the trip tested
    try:
        pump(t, 30, values=(1000, 0, 0), enable=True)
        trips = emu.status()["watchdog_trips"]
        _, errors = pump(t, 500, write=False)            # the host goes quiet for 0.5 s
        assert any("watchdog of" in str(e) for e in errors)
        assert t.last_fault is not None and t.last_fault.code == P.FAULT_WATCHDOG
        assert t.last_fault.detail > 200_000                 # µs without a command
        st = emu.status()
        assert st["tripped"] and st["watchdog_trips"] == trips + 1
        assert st["applied_torque"] == [0.0, 0.0, 0.0]
        pump(t, 30, values=(1000, 0, 0), enable=True)     # commands alone do not re-enable
        assert emu.status()["tripped"] and emu.status()["applied_torque"] == [0.0, 0.0, 0.0]
        pump(t, 3, enable=False)                           # enable = 0 re-arms
        assert not emu.status()["tripped"]
        pump(t, 30, values=(1000, 0, 0), enable=True)
        assert emu.status()["applied_torque"] == pytest.approx([1000 * SCALE, 0.0, 0.0])
    finally:
        t.close()


def test_survives_corrupted_byte_bursts_both_ways(emu):
    t = connect(emu.url)
    try:
        pump(t, 20, values=(800, 0, 0), enable=True)
        rx_before = emu.status()["rx"]
        lost_before = t.lost
        emu.inject("garbage", n=3000)
        emu.inject("corrupt", n=25)
        t._write(bytes(range(1, 256)) * 8)                # host → device garbage, no delimiter
        t._write(b"\x00" + bytes([7, 1, 2, 3, 4, 5, 6]) + b"\x00")   # a frame with a bad CRC
        samples, errors = pump(t, 300, values=(800, 0, 0), enable=True)
        assert errors == []
        dec = t.link_stats()["decoder"]
        assert dec["errors"] >= 25 and t.lost - lost_before >= 25   # corrupted states: lost, counted
        rx = emu.status()["rx"]
        assert rx["errors"] > rx_before["errors"]
        assert emu.status()["applied_torque"] == pytest.approx([800 * SCALE, 0.0, 0.0])
        assert samples[-1].seq > samples[0].seq
    finally:
        t.close()


def test_dropped_frames_are_counted_by_sequence_gaps(emu):
    t = connect(emu.url)
    try:
        pump(t, 10)
        before = t.lost
        emu.inject("drop", n=7)
        pump(t, 100)
        assert t.lost - before == 7
    finally:
        t.close()


def test_unplug_raises_device_lost_then_recovers(emu):
    t = connect(emu.url, link_timeout=0.1)
    try:
        pump(t, 20, values=(600, 0, 0), enable=True)
        emu.inject("unplug", seconds=0.6)
        samples, errors = pump(t, 40, values=(600, 0, 0), enable=True)
        kinds = [type(e) for e in errors]
        assert DeviceLost in kinds                                # silence → lost
        assert any("watchdog of" in str(e) for e in errors)          # and the firmware cut the motors
        assert kinds.index(DeviceLost) < [i for i, e in enumerate(errors) if "watchdog of" in str(e)][0]
        pump(t, 3, enable=False)                                   # the host re-arms
        pump(t, 20, values=(600, 0, 0), enable=True)
        assert emu.status()["applied_torque"] == pytest.approx([600 * SCALE, 0.0, 0.0])
        times = [s.t for s in samples]
        assert times == sorted(times)
    finally:
        t.close()


def test_stall_then_reconnect(emu):
    t = connect(emu.url, link_timeout=0.1)
    try:
        pump(t, 10)
        emu.inject("stall", seconds=0.3)
        _, errors = pump(t, 10)
        assert any(isinstance(e, DeviceLost) for e in errors)
        t.reconnect()                                              # a fresh handshake
        assert t.reconnects == 1 and t.is_open
        _, errors = pump(t, 50)
        assert errors == []
    finally:
        t.close()


def test_reboot_is_reported_once_and_time_stays_monotonic(emu):
    t = connect(emu.url)
    try:
        before, _ = pump(t, 20)
        emu.inject("reboot")
        after, errors = pump(t, 50)
        assert sum("rebooted" in str(e) for e in errors) == 1 and t.reboots == 1
        assert after[0].t > before[-1].t and all(b.t > a.t for a, b in zip(after, after[1:]))
        st = emu.status()
        assert st["reboots"] >= 1 and not st["booting"]          # the host reconfigured it
    finally:
        t.close()


def test_the_device_facade_runs_on_the_emulator(emu):
    with hb.open(emu.url + "?watchdog_ms=150&link_timeout=0.25") as dev:
        assert dev.clock == "device"
        s0 = dev.run(0.2)
        assert s0.t >= 0.2 - 0.001 and s0.fault is None    # run() allows half a period
        dev.servo_jf([0.08, 0.0, 0.0])
        dev.run(0.2)
        st = dev.state()
        applied = emu.status()["applied_torque"]
        assert applied[0] == pytest.approx(st.torque[0], abs=0.005)
        assert applied[0] > 0.05 and st.q[0] > s0.q[0]
        emu.inject("unplug", seconds=0.4)                        # the facade latches a fault
        guard = time.monotonic() + 10
        while dev.state().fault is None:
            assert time.monotonic() < guard
            time.sleep(0.02)
        assert emu.status()["applied_torque"][0] == 0.0 or emu.status()["tripped"]


def test_bad_emulator_urls_and_faults_are_refused(emu):
    from hapticbridge.errors import URLError
    for url in ("", "usb:0", "tcp:127.0.0.1:notaport", "can:virtual"):
        with pytest.raises(URLError):
            hb.emulate(url, process=False)
    # the CAN emulator's bus options are the can: transport's (node, bitrate), checked alike
    for url, match in (("can:virtual:x?node=16", "node"), ("can:virtual:x?bar=2", "unknown option"),
                       ("can:virtual:x?bitrate=fast", "bitrate")):
        with pytest.raises(URLError, match=match):
            hb.emulate(url, process=False)
    with pytest.raises(URLError, match="virtual"):
        hb.emulate("can:virtual:x", process=True)
    with pytest.raises(ValueError, match="unknown fault"):
        emu.inject("explode")


def test_the_emulator_names_its_models_from_the_one_models_table():
    """model.MODELS is the one table of models by name: the device facade, the kin CLI and
    the emulator all use it (each had its own copy)."""
    from hapticbridge import device, model
    from hapticbridge.cli import kin
    assert device.MODELS is model.MODELS and kin.MODELS is model.MODELS
    for name, m in model.MODELS.items():
        with hb.emulate("pty", process=False, model=name.upper()) as e:
            assert e.core.model is m
    from hapticbridge.errors import URLError
    with pytest.raises(URLError, match="omni, touch"):
        hb.emulate("pty", process=False, model="falcon")


def test_the_split_modules_keep_the_old_import_path():
    """The firmware logic, the links and the child process are modules of their own; every
    name hapticbridge.sim.emulator exported is still importable there, the same object."""
    from hapticbridge.sim import emulator, emulator_process, firmware, links
    assert emulator.FirmwareCore is firmware.FirmwareCore
    assert emulator.EmulatorProcess is emulator_process.EmulatorProcess
    assert emulator.serve_forever is emulator_process.serve_forever
    for name in ("emulate", "Emulator", "EmulatorProcess", "FirmwareCore", "FAULT_KINDS", "HANDS",
                 "serve_forever"):
        assert name in emulator.__all__ and hasattr(emulator, name)
    with hb.emulate("pty", process=False) as e:
        assert isinstance(e.link, links.SerialLink) and isinstance(e.link.stream, links.ByteLink)


@pytest.mark.slow
def test_a_simulated_hand_moves_the_stylus_in_a_child_process():
    with hb.emulate("pty", hand="circle", seed=1) as e:
        t = connect(e.url)
        try:
            samples, errors = pump(t, 600)                 # 0.6 s of a 0.5 Hz, 2 cm circle
            assert errors == []
            waist = [s.joints[0] for s in samples]
            assert max(waist) - min(waist) > 20            # the hand swings the waist
        finally:
            t.close()
    with pytest.raises(TransportError, match="did not start"):
        hb.emulate("pty", hand="octopus")


# -- the firmware thread's schedule, in virtual time -----------------------------------------
class _VirtualLink:
    """A byte stream on a virtual clock: ``wait`` advances it by the timeout plus the wake-up's
    lateness (``late_ns`` pops the next one, default 30 µs); ``send`` keeps the frames."""

    def __init__(self, clock: list, late_ns: list, stop, frames: int) -> None:
        self.clock, self.late_ns, self.stop, self.frames = clock, late_ns, stop, frames
        self.decoder = P.FrameDecoder()
        self.states: list = []          # (virtual ns when sent, State)
        self.waits = 0
        self.down = False

    def wait(self, timeout: float) -> None:
        self.waits += 1
        self.clock[0] += int(timeout * 1e9) + (self.late_ns.pop(0) if self.late_ns else 30_000)

    def recv(self) -> bytes:
        return b""

    def send(self, data: bytes) -> bool:
        for m in self.decoder.feed(data):
            if type(m) is P.State:
                self.states.append((self.clock[0], m))
        if len(self.states) >= self.frames:
            self.stop.set()
        return True

    def unplug(self, down: bool) -> None:
        self.down = down

    def close(self) -> None:
        pass


def test_the_firmware_schedule_is_absolute_and_a_late_wake_skips_no_frame(monkeypatch):
    """The send schedule, driven on a virtual clock: it sleeps (waking on input) until spin_us
    before each deadline, then yields (time.sleep(0), never a timed sleep past the deadline);
    no frame leaves before its deadline. A wake-up 2.5 periods late sends every frame it
    missed at once, each sampled at its own deadline: none skipped."""
    emu = hb.emulate("pty", process=False, spin_us=100)
    emu.close()                               # its real thread stops; we run its loop ourselves
    emu._stop.clear()
    clock = [10_000_000_000]

    def perf() -> int:                        # every look at the clock costs 2 µs of virtual time
        clock[0] += 2_000
        return clock[0]

    sleeps: list = []

    def no_sleep(seconds: float) -> None:
        sleeps.append(seconds)
        clock[0] += max(int(seconds * 1e9), 0) + 50_000

    late = [30_000] * 5 + [2_500_000]          # the 6th wake-up comes 2.5 ms late
    from hapticbridge.sim.links import SerialLink
    link = _VirtualLink(clock, late, emu._stop, frames=12)
    emu.link = SerialLink(link, url="virtual")        # the serial framing over the virtual stream
    monkeypatch.setattr(time, "sleep", no_sleep)
    emu.core.boot(clock[0])
    emu._loop(emu.core, [], perf)
    assert all(s == 0 for s in sleeps)         # yields only: no timed sleep past a deadline
    t_us = [st.t_us for _, st in link.states]
    seqs = [st.seq for _, st in link.states]
    assert seqs == list(range(seqs[0], seqs[0] + 12))
    assert [b - a for a, b in zip(t_us, t_us[1:])] == [1000] * 11     # each at its own deadline
    sent = [ns for ns, _ in link.states]
    boot = emu.core.boot_ns
    for (ns, st) in link.states:               # never before its deadline
        assert ns >= boot + st.t_us * 1000
    gaps = [b - a for a, b in zip(sent, sent[1:])]
    assert sum(1 for g in gaps if g < 100_000) >= 2    # the catch-up: frames back to back
    assert link.waits >= 8


def _when_set(emu, key: str, timeout: float = 10.0):
    """``emu.status()[key]`` once the firmware thread has set it (it starts after the URL is out)."""
    deadline = time.monotonic() + timeout
    value = emu.status()[key]
    while value in (None, False) and time.monotonic() < deadline:
        time.sleep(0.01)
        value = emu.status()[key]
    return value


@pytest.mark.slow
def test_the_firmware_thread_asks_for_a_1us_timer_slack():
    """Its sleeps end within 1 µs of when they should (Linux's default slack: 50 µs, eaten
    out of the spin before each deadline); status() reports what the thread read back."""
    if not sys.platform.startswith("linux"):
        pytest.skip("timer slack is a Linux setting")
    with hb.emulate("pty", process=False) as emu:
        assert _when_set(emu, "timer_slack_ns") == 1000
    with hb.emulate("pty") as emu:             # the CLI's emulator process too
        assert _when_set(emu, "timer_slack_ns") == 1000


def _slice_ns(tid: int = 0):
    """The EEVDF slice a thread asked for (sched_getattr's sched_runtime, ns), or None."""
    import ctypes
    import platform
    import struct
    nr = {"x86_64": 315, "aarch64": 275}.get(platform.machine())
    if nr is None:
        return None
    buf = ctypes.create_string_buffer(56)
    if ctypes.CDLL(None, use_errno=True).syscall(nr, tid, buf, 56, 0) != 0:
        return None
    return struct.unpack("IIQiIQQQ", buf.raw[:48])[5]


def _short_slice_supported() -> bool:
    """request_short_slice works here (Linux ≥ 6.12 reads the slice back), tried in a thread."""
    import threading
    from hapticbridge.servo import SHORT_SLICE_NS, request_short_slice
    got = []
    t = threading.Thread(target=lambda: got.append(request_short_slice() and _slice_ns() == SHORT_SLICE_NS))
    t.start()
    t.join()
    return bool(got and got[0])


def test_a_short_slice_keeps_the_policy_and_the_nice_value():
    """request_short_slice changes only the slice: a niced thread stays niced (resetting nice to 0
    would need a privilege, or raise a user's `nice` job), a SCHED_FIFO thread is left alone."""
    import os
    import threading
    from hapticbridge.servo import request_short_slice
    if not _short_slice_supported():
        pytest.skip("no EEVDF slice requests here (Linux < 6.12 or another machine)")
    out = {}

    def niced():
        os.setpriority(os.PRIO_PROCESS, 0, 5)          # this thread only (Linux)
        out["ok"] = request_short_slice()
        out["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
        out["policy"] = os.sched_getscheduler(0)
        out["slice"] = _slice_ns()
    t = threading.Thread(target=niced)
    t.start()
    t.join()
    assert out == {"ok": True, "nice": 5, "policy": os.SCHED_OTHER, "slice": 100_000}


@pytest.mark.slow
def test_the_firmware_thread_and_the_device_clocked_servo_thread_ask_for_a_short_slice():
    """Each wakes once a frame to run a fraction of a period; on a busy machine, behind a
    CPU-bound task's slice (1.4 ms on 2 CPUs), a wake-up a period late let the next frame
    supersede this one. With 0.1 ms slices they preempt it: both threads ask for one."""
    if not _short_slice_supported():
        pytest.skip("no EEVDF slice requests here (Linux < 6.12 or another machine)")
    with hb.emulate("pty", process=False) as emu:
        assert _when_set(emu, "short_slice") is True
        assert _slice_ns(emu._thread.native_id) == 100_000
        with hb.open(emu.url + "?watchdog_ms=300&link_timeout=0.5") as dev:
            dev.run(0.05)
            assert dev.stats()["short_slice"] is True
            assert _slice_ns(dev.loop.native_id) == 100_000
    with hb.emulate("pty") as emu:               # the CLI's emulator process too
        assert _when_set(emu, "short_slice") is True
