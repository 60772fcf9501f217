"""The CAN transport against the emulator on python-can's virtual bus (in-process):
the pty scenarios again, several nodes on one bus, and every frame on the bus
decoded with cantools against firmware_protocol/omni.dbc."""
from __future__ import annotations

import itertools
from pathlib import Path

import can
import cantools
import pytest

import hapticbridge as hb
from hapticbridge import protocol as P
from hapticbridge.errors import DeviceLost, TransportError, URLError
from hapticbridge.transports.base import parse_url
from hapticbridge.transports.can import CanTransport
from link_helpers import pump

DBC = cantools.database.load_file(str(Path(__file__).resolve().parent.parent / "firmware_protocol" / "omni.dbc"))
SCALE = P.DEFAULT_TORQUE_SCALE * 1e-6
_channels = itertools.count()


@pytest.fixture
def channel():
    return f"hbtest{next(_channels)}"


def _open(url, **opts):
    q = "&".join(f"{k}={v}" for k, v in {"watchdog_ms": 200, "link_timeout": 0.3, **opts}.items())
    t = CanTransport(parse_url(f"{url}{'&' if '?' in url else '?'}{q}"))
    t.open()
    return t


def test_streams_and_unwraps_the_short_can_counters(channel):
    with hb.emulate(f"can:virtual:{channel}?node=1") as emu:
        t = _open(emu.url)
        try:
            assert t.hello.major == P.PROTOCOL_MAJOR and t.info().extra["node"] == 1
            samples, errors = pump(t, 600)                 # seq wraps at 256 twice on the wire
            assert errors == []
            assert samples[-1].seq - samples[0].seq >= 599
            for s in samples:
                assert s.t - samples[0].t == pytest.approx(0.001 * (s.seq - samples[0].seq), abs=2e-6)
            assert t.lost == 0 and t.link_stats()["decoder"]["errors"] == 0
        finally:
            t.close()


def test_torques_watchdog_and_rearm(channel):
    with hb.emulate(f"can:virtual:{channel}?node=2") as emu:
        t = _open(emu.url, watchdog_ms=60)
        try:
            pump(t, 50, values=(3000, -1000, 500), enable=True)
            assert emu.status()["applied_torque"] == pytest.approx([3000 * SCALE, -1000 * SCALE, 500 * SCALE])
            _, errors = pump(t, 200, write=False)
            assert any("watchdog of" in str(e) for e in errors)
            assert t.last_fault.code == P.FAULT_WATCHDOG and emu.status()["tripped"]
            pump(t, 20, values=(3000, 0, 0), enable=True)
            assert emu.status()["applied_torque"] == [0.0, 0.0, 0.0]
            pump(t, 3)
            pump(t, 20, values=(3000, 0, 0), enable=True)
            assert emu.status()["applied_torque"] == pytest.approx([3000 * SCALE, 0.0, 0.0])
        finally:
            t.close()


def test_survives_garbage_frames_and_unplug(channel):
    with hb.emulate(f"can:virtual:{channel}?node=3") as emu:
        t = _open(emu.url, link_timeout=0.1)
        try:
            pump(t, 20)
            emu.inject("garbage", n=400)
            emu.inject("corrupt", n=10)
            junk = can.Bus(interface="virtual", channel=channel)
            for i in range(50):           # junk from a third party: bad DLCs, unknown IDs
                junk.send(can.Message(arbitration_id=0x100 + 3 if i % 2 else 0x7F3, data=bytes(i % 8),
                                      is_extended_id=False))
            junk.shutdown()
            samples, errors = pump(t, 200)
            assert errors == []
            assert t.link_stats()["decoder"]["errors"] >= 10 and t.lost >= 10
            assert emu.status()["rx"]["errors"] >= 25          # the junk COMMANDs were refused
            assert emu.status()["applied_torque"] == [0.0, 0.0, 0.0]
            emu.inject("unplug", seconds=0.4)
            _, errors = pump(t, 30)
            assert any(isinstance(e, DeviceLost) for e in errors)
        finally:
            t.close()


def test_nodes_share_a_bus_without_crosstalk(channel):
    with hb.emulate(f"can:virtual:{channel}?node=1") as e1, hb.emulate(f"can:virtual:{channel}?node=2") as e2:
        t1, t2 = _open(e1.url), _open(e2.url)
        try:
            for _ in range(40):
                pump(t1, 1, values=(2000, 0, 0), enable=True)
                pump(t2, 1, values=(0, 0, -2000), enable=True)
            assert e1.status()["applied_torque"] == pytest.approx([2000 * SCALE, 0.0, 0.0])
            assert e2.status()["applied_torque"] == pytest.approx([0.0, 0.0, -2000 * SCALE])
            assert t1.link_stats()["decoder"]["other_nodes"] > 0      # it heard node 2 and ignored it
        finally:
            t1.close()
            t2.close()


def test_every_frame_on_the_bus_decodes_with_the_dbc(channel):
    sniffer = can.Bus(interface="virtual", channel=channel)
    frames = []
    try:
        with hb.emulate(f"can:virtual:{channel}?node=1") as emu:
            t = _open(emu.url, watchdog_ms=30)
            try:
                pump(t, 30, values=(1234, -567, 89), enable=True)
                pump(t, 80, write=False)                   # a watchdog FAULT on the bus
                t.send_heartbeat()
                emu.inject("reboot")                         # HELLO and FAULT(REBOOT)
                _, errors = pump(t, 60)
                assert t.reboots == 1 and sum("rebooted" in str(e) for e in errors) == 1
            finally:
                t.close()
        while (m := sniffer.recv(0.0)) is not None:
            frames.append(m)
    finally:
        sniffer.shutdown()
    names = set()
    ours = P.CanDecoder(1)
    latest: dict = {}                     # frame name → its DBC-decoded signals
    groups = {"STATE_C": ("STATE_A", "STATE_B", "STATE_C"), "HELLO_B": ("HELLO_A", "HELLO_B")}
    checked = 0
    for m in frames:
        msg_def = DBC.get_message_by_frame_id(m.arbitration_id)    # KeyError if not in the DBC
        latest[msg_def.name] = DBC.decode_message(m.arbitration_id, m.data)
        names.add(msg_def.name)
        mine = ours.feed(m.arbitration_id, bytes(m.data))
        if mine is not None:       # a complete message: the DBC's view of its frames agrees
            merged = {}
            for part in groups.get(msg_def.name, (msg_def.name,)):
                merged.update(latest[part])
            for field, value in mine._asdict().items():
                assert merged[field] == int(value), (msg_def.name, field)
            checked += 1
    assert {"STATE_A", "STATE_B", "STATE_C", "COMMAND", "CONFIG", "CONFIG_ACK", "HELLO_A", "HELLO_B",
            "GET_INFO", "FAULT", "HEARTBEAT", "HEARTBEAT_HOST"} <= names
    assert ours.errors == 0 and checked > 100


def test_bad_can_urls_are_refused():
    for url in ("can:virtual", "can:virtual:x?node=16", "can:virtual:x?scale=0"):
        with pytest.raises(URLError):
            CanTransport(parse_url(url))


def test_no_device_on_the_bus_is_a_clear_error_naming_the_bitrate(channel):
    with pytest.raises(TransportError, match=r"no HELLO .* \(at this bitrate\)\?") as ei:
        _open(f"can:virtual:{channel}", connect_timeout=0.2)
    assert "baud" not in str(ei.value)


def test_the_device_facade_runs_over_can(channel):
    # a hand holds the stylus, as a user would: the arm does not drop onto its stops at boot
    with hb.emulate(f"can:virtual:{channel}?node=4", hand="still") as emu:
        with hb.open(emu.url + "&watchdog_ms=200&link_timeout=0.3") as dev:
            assert dev.clock == "device" and dev.info().extra["node"] == 4
            s0 = dev.run(0.2)
            assert s0.t >= 0.2 - 0.001 and s0.fault is None    # run() allows half a period
            dev.servo_jf([0.0, 0.0, 0.06])
            dev.run(0.2)
            assert emu.status()["applied_torque"][2] == pytest.approx(dev.state().torque[2], abs=0.005)
            assert emu.status()["applied_torque"][2] > 0.04
