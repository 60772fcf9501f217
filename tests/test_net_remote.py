"""hb.open("zenoh:/omni?connect=..."): a served device with the local API (net/remote.py).

A realtime ``mock://`` device is served in this process (``dev.serve(listen=...)`` on a
free loopback port, multicast scouting off) and opened again as a RemoteDevice: the
same API behaviour as a local device where it applies. Every wait has a deadline;
nothing asserts a rate or a latency.
"""
from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import kinematics as kin
from hapticbridge.errors import NotLocal, TransportError
from hapticbridge.net.remote import RemoteDevice
from hapticbridge.net.session import NetOptions, free_port, open_session
from hapticbridge.safety import FaultKind
from hapticbridge.sim.hand import StillHand

DEADLINE = 5.0
pytestmark = pytest.mark.slow      # a served device runs a publisher process
#: the served device's command watchdog (s): longer than the contract's 50 ms default, so that
#: a loaded test machine's scheduling stalls cannot make the keepalive look late
WATCHDOG = 0.5


def wait_for(cond, what: str, deadline: float = DEADLINE):
    end = time.monotonic() + deadline
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError(f"timed out after {deadline} s waiting for {what}")


@contextlib.contextmanager
def serving(url: str = "mock://?seed=7&tremor=0", **serve_kw):
    """A realtime device served on a free loopback port: (device, server, remote URL). The
    simulated hand holds the stylus still (left alone, a freed arm falls; on a loaded machine
    its late ticks can then trip the velocity guard); a test that moves the arm lets go."""
    port = free_port()
    dev = hb.open(url)
    try:
        serve_kw.setdefault("command_timeout", WATCHDOG)
        if "connect" not in serve_kw:
            serve_kw["listen"] = (f"tcp/127.0.0.1:{port}",)
        srv = dev.serve(**serve_kw)
        dev.start()
        yield dev, srv, f"zenoh:/omni?connect=tcp/127.0.0.1:{port}"
    finally:
        dev.close()


@pytest.fixture(scope="module")
def served():
    with serving() as s:
        yield s


@pytest.fixture
def remote(served):
    dev, srv, url = served
    if dev.fault:
        dev.clear_fault()
    dev.free()
    r = hb.open(url)
    try:
        yield r
    finally:
        r.close()
        if dev.fault:
            dev.clear_fault()
        dev.free()
        dev.simulator.set_hand(StillHand(dev.simulator.tip_position()))


def test_open_gives_a_remote_device_interface(remote, served):
    dev, _, url = served
    assert isinstance(remote, RemoteDevice) and isinstance(remote, hb.DeviceInterface)
    assert remote.model is dev.model is hb.OMNI
    assert remote.limits == dev.limits
    assert remote.clock == "host" and not remote.lockstep and remote.simulator is None
    assert remote.rate_hz == pytest.approx(dev.rate_hz) and remote.period == pytest.approx(dev.period)
    info = remote.info()
    assert (info.transport, info.url, info.model, info.clock) == ("zenoh", url, "OMNI", "host")
    assert info.serial == dev.info().serial and info.extra["served_url"] == "mock://?seed=7&tremor=0"
    assert remote.start() is remote
    with pytest.raises(hb.CommandError, match="differs from the served device's"):
        hb.open(url, model=hb.TOUCH)


def test_state_is_one_tick_with_every_field(remote):
    st = remote.state()
    assert isinstance(st, hb.DeviceState)
    assert isinstance(st.t, float) and isinstance(st.tick, int) and st.tick > 0
    for name, n in (("q", 3), ("qd", 3), ("position", 3), ("velocity", 3), ("gimbal", 3), ("force", 3),
                    ("torque", 3), ("orientation", 4), ("raw", 3)):
        a = getattr(st, name)
        assert isinstance(a, np.ndarray) and a.shape == (n,) and a.dtype == float, name
        with pytest.raises(ValueError):
            a[0] = 1.0                                   # read-only, as a local state
    assert isinstance(st.buttons, int) and st.fault is None and st.mode == "free" and st.measured
    # one consistent tick: the position is the forward kinematics of that tick's angles
    np.testing.assert_allclose(st.position, kin.fk(st.q), atol=1e-12)
    assert math.isclose(float(np.linalg.norm(st.orientation)), 1.0, rel_tol=1e-9)
    pos, quat = remote.measured_pose()
    assert pos.shape == (3,) and quat.shape == (4,)
    for read in (remote.measured_js, remote.measured_jv, remote.measured_jf, remote.measured_cp,
                 remote.measured_cv, remote.measured_cf):
        assert read().shape == (3,)
    assert isinstance(remote.buttons, int) and isinstance(remote.time, float)


def test_run_waits_for_the_served_device_time(remote):
    t0 = remote.state().t
    st = remote.run(0.2)
    assert st.t >= t0 + 0.2 - remote.period
    assert remote.time >= st.t
    with pytest.raises(hb.CommandError):
        remote.run(-1.0)
    with pytest.raises(hb.CommandError):
        remote.run(math.nan)


def test_servo_cf_moves_the_device_and_measured_cf_reports_it(remote, served):
    dev = served[0]
    p0 = remote.run(0.05).position
    dev.simulator.set_hand(StillHand(p0, stiffness=300.0, damping=5.0))
    remote.servo_cf([0.0, 0.0, 1.5])
    wait_for(lambda: remote.state().mode == "cf", "the remote command applied")
    st = wait_for(lambda: (lambda s: s if s.position[2] > p0[2] + 0.002 else None)(remote.state()),
                  "the tip pushed up (1.5 N against a 300 N/m hand: ~5 mm)")
    np.testing.assert_allclose(remote.measured_cf(), [0.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(st.force, [0.0, 0.0, 1.5], atol=1e-12)
    assert dev.state().mode == "cf"
    # over the limit: clamped by the serving side's safety, as locally
    remote.servo_cf([0.0, 0.0, 50.0])
    wait_for(lambda: abs(np.linalg.norm(remote.measured_cf()) - dev.limits.max_force) < 1e-9,
             "the force clamped to max_force")


def test_servo_cp_to_a_reachable_point_gets_there(remote, served):
    served[0].simulator.set_hand(None)                # nobody holds the stylus
    goal = remote.run(0.05).position + np.array([0.02, 0.01, 0.02])
    remote.servo_cp(goal)
    wait_for(lambda: np.linalg.norm(remote.measured_cp() - goal) < 1.5e-3, "the tip at the target")
    assert remote.state().mode == "cp" and remote.fault is None


def test_hold_holds_and_free_frees(remote, served):
    dev = served[0]
    goal = remote.run(0.05).position + np.array([0.0, 0.02, 0.01])
    dev.simulator.set_hand(None)                       # nobody holds the stylus
    remote.servo_cp(goal)
    wait_for(lambda: (lambda st: np.linalg.norm(st.position - goal) < 1.5e-3 and np.linalg.norm(st.velocity) < 0.005)
             (remote.state()), "the tip settled at the target")
    remote.hold()
    wait_for(lambda: remote.state().mode == "hold", "hold applied")
    held = remote.measured_cp()
    remote.run(2 * WATCHDOG)                          # no keepalive for hold: it is not a stream
    assert remote.state().mode == "hold"
    assert np.linalg.norm(remote.measured_cp() - held) < 3e-3    # held (free, it would fall)
    remote.free()
    wait_for(lambda: remote.state().mode == "free", "free applied")
    st = remote.run(0.02)
    np.testing.assert_array_equal(st.force, [0.0, 0.0, 0.0])
    assert dev.state().mode == "free"


@pytest.mark.parametrize("bad", [[math.nan, 0, 0], [0, math.inf, 0], [1, 2], "abc", [[1, 2, 3]], None])
def test_bad_commands_raise_the_local_errors_and_send_nothing(remote, served, bad):
    srv = served[1]
    refused = srv.status()["command_errors"]
    remote.servo_cf([0.1, 0.0, 0.0])
    wait_for(lambda: remote.state().mode == "cf", "the first command applied")
    sent = remote.stats()["link"]["commands_sent"]
    for cmd in (remote.servo_cf, remote.servo_cp, remote.servo_jp, remote.servo_jf):
        with pytest.raises(hb.CommandError):
            cmd(bad)
    assert remote.stats()["link"]["commands_sent"] == sent
    remote.run(0.05)
    np.testing.assert_allclose(remote.state().force, [0.1, 0.0, 0.0], atol=1e-12)
    assert srv.status()["command_errors"] == refused


def test_options_gains_and_reachability_are_checked_here(remote, served):
    srv = served[1]
    refused = srv.status()["command_errors"]
    with pytest.raises(hb.UnreachableError):
        remote.servo_cp([1.0, 0.0, 0.135])
    with pytest.raises(hb.UnreachableError):
        remote.servo_jp([3.0, 0.0, 0.0])
    with pytest.raises(hb.CommandError, match="colour"):
        remote.servo_cp(remote.measured_cp(), colour="red")
    with pytest.raises(hb.CommandError):
        remote.servo_cp(remote.measured_cp(), stiffness=1e9)
    with pytest.raises(hb.CommandError):
        remote.servo_cp(remote.measured_cp(), clamp=1)
    assert remote.stats()["link"]["commands_sent"] == 0
    # clamp=True projects it (as locally), and options reach the serving device
    remote.servo_cp([1.0, 0.0, 0.135], clamp=True, stiffness=200.0, speed=0.1)
    wait_for(lambda: remote.state().mode == "cp", "the clamped target applied")
    assert srv.status()["command_errors"] == refused        # the server took what was checked here


def test_a_fault_latched_on_the_server_shows_remotely_and_refuses_commands(remote, served):
    dev = served[0]
    remote.servo_cf([0.0, 0.0, 0.5])
    wait_for(lambda: remote.state().mode == "cf", "the command applied")
    dev.safety.latch(FaultKind.INTERNAL, "a test fault on the serving side")
    wait_for(lambda: remote.fault, "the fault seen remotely")
    wait_for(lambda: "a test fault on the serving side" in (remote.fault or ""), "the fault's text")
    st = remote.state()
    assert st.fault and "test fault" in st.fault
    np.testing.assert_array_equal(st.force, [0.0, 0.0, 0.0])
    for cmd in (remote.servo_cf, remote.servo_cp, remote.servo_jp, remote.servo_jf):
        with pytest.raises(hb.FaultError, match="latched fault"):
            cmd(remote.measured_cp() if cmd == remote.servo_cp else [0.0, 0.0, 0.0])
    remote.clear_fault()
    assert remote.fault is None and dev.fault is None
    assert remote.state().mode == "free"              # back in free mode, as locally
    remote.servo_cf([0.0, 0.0, 0.2])                  # and commands work again
    wait_for(lambda: remote.state().mode == "cf", "a command after clear_fault")


def test_keepalive_keeps_the_command_past_the_watchdog(remote, served):
    srv = served[1]
    remote.servo_cf([0.0, 0.0, 0.3])
    wait_for(lambda: remote.state().mode == "cf", "the command applied")
    remote.run(2 * WATCHDOG)
    assert remote.state().mode == "cf" and srv.status()["commander"] == "remote"
    assert remote.stats()["link"]["keepalives_sent"] > 0
    remote.stop()                                      # as a local stop: free when it returns
    assert remote.state().mode == "free" and remote.stats()["link"]["keepalives_sent"] > 0
    assert srv.status()["commander"] in ("remote", "none")   # freed, not timed out


def test_without_keepalive_the_server_watchdog_ramps_to_free(served):
    dev, srv, url = served
    with hb.open(url + "&keepalive=0") as r:
        r.servo_cf([0.0, 0.0, 0.3])
        wait_for(lambda: srv.status()["commander"] == "silent", "the watchdog")
        wait_for(lambda: r.state().mode == "free", "the force ramped to zero, then free")
        assert r.stats()["link"]["keepalives_sent"] == 0


def test_on_tick_and_serve_are_local_only(remote):
    with pytest.raises(NotLocal, match="on_tick runs on the servo thread") as ei:
        remote.on_tick(lambda view: None)
    assert isinstance(ei.value, RuntimeError) and "state()" in str(ei.value) and hb.NotLocal is NotLocal
    remote.on_tick(None)                               # removing nothing: a no-op
    with pytest.raises(NotLocal, match="already served"):
        remote.serve(listen=("tcp/127.0.0.1:0",))


def test_stats_are_the_servers_with_link_figures(remote, served):
    remote.run(0.2)
    s = remote.stats()
    for key in ("ticks", "rate_hz", "period_p99_us", "missed", "serve"):
        assert key in s, key
    assert s["serve"]["endpoints"] and s["fault"] is None
    link = s["link"]
    assert link["received"] > 0 and isinstance(link["lost"], int) and link["lost"] >= 0
    for key in ("latency_p50_us", "latency_p99_us", "latency_max_us"):
        assert isinstance(link[key], float) and link[key] >= 0.0, key
    assert link["latency_p50_us"] <= link["latency_p99_us"] <= link["latency_max_us"]


@pytest.mark.slow
def test_record_writes_the_received_stream(remote, tmp_path):
    from hapticbridge import record
    path = tmp_path / "remote.mcap"
    with remote.record(path) as rec:
        remote.run(0.3)
    assert rec.summary["status"] == "finished" and rec.summary["saved"] > 0
    got = record.load(path)
    assert len(got.t) == rec.summary["saved"]
    assert np.all(np.diff(got.tick) > 0) and np.all(np.diff(got.t) > 0)
    np.testing.assert_allclose(got.position, [kin.fk(q) for q in got.q], atol=1e-12)
    assert got.metadata["device"]["transport"] == "zenoh"
    with pytest.raises(hb.CommandError, match="unknown option"):
        remote.record(tmp_path / "x.mcap", colour="red")


@pytest.mark.slow
def test_the_record_command_records_a_remote_device(served, tmp_path):
    from hapticbridge import record
    from hapticbridge.cli import main
    out = tmp_path / "cli.mcap"
    assert main(["record", served[2], "--seconds", "0.3", "-o", str(out), "--quiet"]) == 0
    got = record.load(out)
    assert len(got.t) > 0 and got.t[-1] - got.t[0] > 0.2 and np.all(np.diff(got.tick) > 0)


def test_closed_remote_device_gives_a_clear_error_and_keeps_its_last_reads(served):
    r = hb.open(served[2])
    r.servo_cf([0.0, 0.0, 0.2])
    wait_for(lambda: r.state().mode == "cf", "the command applied")
    r.close()
    r.close()                                          # idempotent
    wait_for(lambda: served[0].state().mode == "free", "closing freed what it commanded")
    for call in (lambda: r.servo_cf([0, 0, 0]), lambda: r.run(0.1), r.hold, r.free, r.clear_fault,
                 lambda: r.record("x.mcap")):
        with pytest.raises(hb.HapticBridgeError, match="the device is closed"):
            call()
    st = r.state()                                     # the state at close, as a local device
    assert st.tick > 0 and r.stats()["link"]["received"] > 0 and r.fault is None
    import threading
    left = [t.name for t in threading.enumerate() if t.name.startswith(("hapticbridge-remote-rx",
                                                                        "hapticbridge-keepalive"))]
    assert left == []                                  # its threads ended with it


def test_a_server_that_leaves_is_device_lost_before_the_timeout():
    """Its liveliness token goes with it: a silent stream is then lost at once, not after 60 s."""
    with serving() as (dev, srv, url):
        r = hb.open(url + "&timeout=60")
        try:
            r.run(0.05)
            srv.close()
            t0 = time.monotonic()
            with pytest.raises(hb.DeviceLost, match="'hapticbridge' .* left"):
                r.run(120.0)
            assert time.monotonic() - t0 < 30.0
            assert "link_lost" in r.fault and "liveliness token is gone" in r.fault
            with pytest.raises(hb.DeviceLost):
                r.state()
            with pytest.raises(hb.DeviceLost):
                r.servo_cf([0.0, 0.0, 0.1])
            assert "link_lost" in r.stats()["fault"]
        finally:
            r.close()
        assert "link_lost" in r.fault                  # kept at close


def test_a_remote_listening_for_a_server_in_another_namespace_and_domain():
    """The server connects to the remote (listen=), under /lab/arm in ROS domain 3."""
    port = free_port()
    with serving(namespace="/lab/arm", domain=3, connect=(f"tcp/127.0.0.1:{port}",)) as (dev, srv, _):
        with hb.open(f"zenoh:/lab/arm?listen=tcp/127.0.0.1:{port}&domain=3&timeout=10") as r:
            assert r.info().extra["namespace"] == "/lab/arm" and r.info().extra["domain"] == 3
            r.servo_cf([0.0, 0.0, 0.4])
            wait_for(lambda: dev.state().mode == "cf", "the command through the other namespace")
        with pytest.raises(TransportError, match="no state"):     # nothing served as /omni there
            hb.open(f"zenoh:/omni?listen=tcp/127.0.0.1:{port}&domain=3&timeout=0.5")


def test_a_decimated_state_stream_is_not_counted_as_lost():
    with serving(decimation={"state": 3}) as (dev, srv, url):
        with hb.open(url) as r:
            ticks: list = []
            r.add_tap(lambda view: ticks.append(view.tick))
            r.run(0.3)
            r.remove_tap(ticks.append)                    # not the tap: nothing removed
            link = r.stats()["link"]
            assert link["received"] > 10 and link["lost"] == 0
            got = list(ticks)
            assert got and all(b - a == 3 for a, b in zip(got, got[1:])) and got[0] % 3 == 0


@pytest.mark.parametrize("url, namespace, params", [
    ("zenoh:", "/omni", {}), ("zenoh:/omni", "/omni", {}), ("zenoh://omni", "/omni", {}),
    ("zenoh:/lab/arm/?timeout=2", "/lab/arm", {"timeout": "2"}), ("zenoh:/", "/", {}),
    ("zenoh:/omni?connect=tcp/127.0.0.1:1&connect=tcp/127.0.0.1:2",
     "/omni", {"connect": "tcp/127.0.0.1:1,tcp/127.0.0.1:2"}),
])
def test_url_parsing(url, namespace, params):
    from hapticbridge.net.remote import is_remote_url, parse_remote_url
    u = parse_remote_url(url)
    assert (u.scheme, u.path, u.params) == ("zenoh", namespace, params) and is_remote_url(url.upper())


def test_the_root_namespace():
    with serving(namespace="/") as (dev, srv, url):
        with hb.open(url.replace("zenoh:/omni?", "zenoh:/?")) as r:
            assert r.namespace == "/" and r.run(0.05).tick > 0
            r.servo_cf([0.0, 0.0, 0.2])
            wait_for(lambda: dev.state().mode == "cf", "a command under the root namespace")


def test_a_served_device_that_never_ticked_is_named_so_at_open():
    port = free_port()
    with hb.open("mock://?realtime=0") as dev:          # lock-step, never run by its owner
        dev.serve(listen=(f"tcp/127.0.0.1:{port}",))
        with pytest.raises(TransportError, match="no tick within .* although its server answers"):
            hb.open(f"zenoh:/omni?connect=tcp/127.0.0.1:{port}&timeout=2")


def test_url_and_open_options_are_checked():
    with pytest.raises(hb.URLError, match="connect=ENDPOINT"):
        hb.open("zenoh:/omni")
    with pytest.raises(hb.URLError, match="colour"):
        hb.open("zenoh:/omni?connect=tcp/127.0.0.1:7447&colour=red")
    with pytest.raises(hb.URLError, match="timeout"):
        hb.open("zenoh:/omni?connect=tcp/127.0.0.1:7447&timeout=0")
    with pytest.raises(hb.URLError):
        hb.open("zenoh:/omni?connect=tcp127.0.0.1")
    with pytest.raises(hb.CommandError, match="rt=True: an option of the process that serves"):
        hb.open("zenoh:/omni?connect=tcp/127.0.0.1:7447", rt=True)
    with pytest.raises(hb.CommandError, match="unknown option"):
        hb.open("zenoh:/omni?connect=tcp/127.0.0.1:7447", bogus=1)
    from hapticbridge.net.session import NetError
    with pytest.raises(NetError, match="without mutual TLS"):     # refused before any packet is sent
        hb.open("zenoh:/omni?connect=tcp/192.0.2.1:7447")


def test_nothing_served_there_is_a_transport_error_within_the_timeout():
    t0 = time.monotonic()
    with pytest.raises(TransportError, match="no state"):
        hb.open(f"zenoh:/omni?connect=tcp/127.0.0.1:{free_port()}&timeout=0.2")
    assert time.monotonic() - t0 < 10.0


def test_info_options_lists_the_zenoh_options(capsys):
    from hapticbridge.cli import main
    from hapticbridge.transports.options import ZENOH_OPTIONS
    assert main(["info", "--options", "zenoh:/omni?timeout=2"]) == 0
    out = capsys.readouterr().out
    rows = {ln.split()[0]: ln for ln in out.splitlines()[2:] if ln.startswith("  ") and ln.split()}
    assert [n for n in rows if n != "this"] == [o.name for o in ZENOH_OPTIONS]
    assert "timeout=2.0" in out


def test_a_served_device_that_stops_ticking_is_not_lost_but_run_says_so():
    """operating_state keeps coming while the served device does not tick: state() is the
    last tick (no DeviceLost), and run() tells that no tick comes although the server answers."""
    with serving() as (dev, srv, url):
        r = hb.open(url + "&timeout=0.8")
        try:
            r.run(0.05)
            dev.stop()
            time.sleep(0.2)
            last = r.time                                  # the last tick received
            time.sleep(1.2)                                # longer than the timeout without a tick
            assert r.state().t == last and r.fault is None
            with pytest.raises(hb.DeviceLost, match="although its server answers"):
                r.run(5.0)
            dev.start()
            st = r.run(0.1)                                # ticking again: run works again
            assert st.t > last
        finally:
            r.close()


def test_the_command_line_takes_the_url(served, capsys):
    import json

    from hapticbridge.cli import main
    url = served[2]
    assert main(["info", url, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["info"]["transport"] == "zenoh" and out["info"]["model"] == "OMNI" and out["rate_hz"] > 0
    assert main(["run", url, "--seconds", "0.2", "--hold", "--quiet", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # as with a local device, the command's stop at the end frees what it held
    assert out["state"]["mode"] == "free" and out["state"]["fault"] is None and out["stats"]["link"]["received"]
    assert served[0].state().mode == "free" and out["state"]["t"] > 0.2


@contextlib.contextmanager
def fake_server(timeout: float):
    """A plain zenoh session publishing the contract's state key and answering ``info`` (no
    Server), and a remote device linked to it (keepalive off, ``timeout`` s): yields
    (session, put, remote, p0), ``put(tick, payload=None, publisher=None)`` one state sample
    (the arm still at p0) with its attachment."""
    import json
    import threading

    from hapticbridge.net import ros2
    from hapticbridge.net.server import native_key
    from hapticbridge.recording.layout import FIELDS, SLOT_STRUCT
    port = free_port()
    session = open_session(NetOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    try:
        pub = session.declare_publisher(native_key(0, "/omni", "state"))
        info = {"info": {"url": "mock://", "transport": "mock", "model": "OMNI", "clock": "host"},
                "model": "OMNI", "limits": {"max_force": 3.3, "max_stiffness": 2800.0, "max_damping": 20.0},
                "period": 0.001, "clock": "host", "url": "mock://", "command_timeout": 0.05, "version": "x"}
        q = session.declare_queryable(native_key(0, "/omni", "info"),
                                      lambda query: query.reply(query.key_expr, json.dumps(info)))
        q0 = [0.0, 0.35, 0.35]
        p0 = list(kin.fk(q0))

        def slot(tick: int) -> bytes:
            values = {"t": tick * 0.001, "tick": tick, "seq": tick, "raw": [0.0] * 3, "raw_gimbal": [0.0] * 3,
                      "q": q0, "qd": [0.0] * 3, "position": p0, "velocity": [0.0] * 3, "gimbal": [0.0] * 3,
                      "orientation": [0.0, 0.0, 0.0, 1.0], "buttons": 1, "force": [0.0] * 3,
                      "torque": [0.0] * 3, "fault_code": 0, "mode_code": 0, "status": 0, "host_t": time.time()}
            flat = [tick]
            for f in FIELDS:
                v = values[f.name]
                flat.extend(v if isinstance(v, list) else [v])
            return SLOT_STRUCT.pack(*flat)

        def put(tick: int, payload=None, publisher=None) -> None:
            (publisher or pub).put(payload if payload is not None else slot(tick),
                                   attachment=ros2.encode_attachment(tick, time.time_ns(), b"\0" * 16))

        stop = threading.Event()

        def first_ticks() -> None:          # until the remote's subscription is linked
            while not stop.is_set():
                put(1)
                time.sleep(0.01)
        feeder = threading.Thread(target=first_ticks, daemon=True)
        feeder.start()
        try:
            r = hb.open(f"zenoh:/omni?connect=tcp/127.0.0.1:{port}&keepalive=0&timeout={timeout:g}")
        finally:
            stop.set()
            feeder.join()
        try:
            yield session, put, r, p0
        finally:
            r.close()
        q.undeclare()
        pub.undeclare()
    finally:
        session.close()


def test_the_contract_stream_from_any_publisher_counts_gaps_and_bad_samples():
    """A plain zenoh session publishing the contract's keys (no Server): ticks 1-3 then 7-8
    are 3 lost, a sample of the wrong size is counted as bad, not read; latency from the
    attachment's source timestamp."""
    with fake_server(1) as (_session, put, r, p0):
        for tick in (2, 3, 7, 8):
            put(tick)
        put(9, b"\0" * 17)                              # not a state slot
        put(10)
        wait_for(lambda: r.state().tick == 10, "the last sample")
        link = r.stats()["link"]
        assert link["lost"] == 3 + 1 and link["bad_samples"] == 1     # 4-6 and the bad 9
        assert link["latency_samples"] > 0 and link["latency_max_us"] >= 0.0
        st = r.state()
        assert st.buttons == 1 and st.mode == "free" and st.fault is None
        np.testing.assert_allclose(st.position, p0)
        assert "error" in r.stats()                     # no stats queryable there: said so
        # a stream that stops without its node leaving (no token here): lost after the timeout
        t0 = time.monotonic()
        with pytest.raises(hb.DeviceLost, match=r"nothing from .* for [0-9.]+ s \(timeout 1 s\)"):
            r.run(60.0)
        assert time.monotonic() - t0 < 30.0 and "link_lost" in r.fault


def test_another_nodes_token_leaving_the_namespace_is_not_the_server_leaving():
    """Only the serving session's node token (its zid: the info reply's replier) leaving is the
    server gone: a foreign peer's node of the same name in the namespace may come and go."""
    from hapticbridge.net import ros2
    with serving() as (dev, srv, url):
        r = hb.open(url + "&timeout=60&keepalive=0")
        try:
            r.run(0.02)
            # another session's node token (its zid in the key), a client of the server's session (routed by it)
            key = ros2.node_token(0, "1234abcd", 0, "/omni", "hapticbridge")
            other = open_session(NetOptions(mode="client", connect=tuple(srv.endpoints)))
            token = other.liveliness().declare_token(key)

            def seen() -> bool:
                return any(rep.ok is not None for rep in r._session.liveliness().get(key, timeout=0.5))
            wait_for(seen, "the foreign token at the remote")
            token.undeclare()
            wait_for(lambda: not seen(), "the foreign token gone at the remote")
            time.sleep(0.1)                                  # its DELETE reached the subscriber
            assert r._gone is None                           # not taken for the server leaving
            assert r.fault is None and r.run(0.02).tick > 0
            other.close()
        finally:
            r.close()


def test_a_reordered_older_state_or_a_wildcard_key_state_is_counted_not_taken():
    """A state sample whose tick is not past the newest is counted as reordered and does not
    replace it; one put on a wildcard key overlapping the state key is a bad sample."""
    with fake_server(5) as (session, put, r, _p0):
        wild = session.declare_publisher("hapticbridge/0/omni/*")
        put(10)
        wait_for(lambda: r.state().tick == 10, "tick 10")
        before = r.stats()["link"]
        put(5)                                          # older: reordered
        put(50, publisher=wild)                         # a wildcard key: bad
        put(11)
        wait_for(lambda: r.state().tick == 11, "tick 11")
        link = r.stats()["link"]
        assert link["reordered"] == before["reordered"] + 1
        assert link["bad_samples"] == before["bad_samples"] + 1
        put(6)
        wait_for(lambda: r.stats()["link"]["reordered"] == before["reordered"] + 2, "the second reordered")
        assert r.state().tick == 11                     # the newest stays
        wild.undeclare()
