"""The public facade on the simulated OMNI: life cycle, state, commands, faults."""
from __future__ import annotations

import math

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import kinematics as kin
from hapticbridge.transports.base import parse_url

LOCKSTEP = "mock://?realtime=0&seed=3"


def test_unknown_scheme_lists_the_known_ones():
    with pytest.raises(hb.URLError) as err:
        hb.open("bogus:thing")
    msg = str(err.value)
    for scheme in ("mock", "serial", "can", "openhaptics", "replay"):
        assert scheme in msg


@pytest.mark.parametrize("url", ["", "   ", "no-colon-here", ":x", 42])
def test_malformed_urls_raise_url_error(url):
    with pytest.raises(hb.URLError):
        hb.open(url)


def test_url_parsing_keeps_pyserial_urls_whole():
    u = parse_url("serial:socket://127.0.0.1:4000")
    assert (u.scheme, u.path, u.params) == ("serial", "socket://127.0.0.1:4000", {})
    u = parse_url("serial:/dev/ttyACM0?baud=2000000")
    assert u.path == "/dev/ttyACM0" and u.get("baud", type=int) == 2000000
    with pytest.raises(hb.URLError, match="baud"):
        u = parse_url("serial:/dev/ttyACM0?baud=fast")
        u.get("baud", type=int)


def test_unknown_open_option_is_refused():
    with pytest.raises(hb.CommandError, match="colour"):
        hb.open(LOCKSTEP, colour="red")


def test_lockstep_run_advances_device_time_exactly():
    with hb.open(LOCKSTEP) as dev:
        assert dev.lockstep
        st = dev.run(0.5)
        assert st.tick == 500
        assert st.t == pytest.approx(0.5, abs=1e-9)
        st = dev.run(0.25)
        assert st.tick == 750 and st.t == pytest.approx(0.75, abs=1e-9)
        s = dev.stats()
        assert s["ticks"] == 750


def test_state_is_consistent_with_kinematics():
    with hb.open(LOCKSTEP) as dev:
        st = dev.run(0.2)
        np.testing.assert_allclose(st.position, kin.fk(st.q), atol=1e-12)
        J = kin.jacobian(st.q)
        np.testing.assert_allclose(st.velocity, J @ st.qd, atol=1e-12)
        np.testing.assert_allclose(dev.measured_cp(), st.position)
        np.testing.assert_allclose(dev.measured_js(), st.q)
        np.testing.assert_allclose(dev.measured_cv(), st.velocity)
        pos, quat = dev.measured_pose()
        assert quat.shape == (4,) and math.isclose(float(np.linalg.norm(quat)), 1.0, rel_tol=1e-9)
        # snapshots are read-only copies
        with pytest.raises(ValueError):
            st.position[0] = 1.0


def test_lockstep_is_deterministic_for_a_seed():
    def trace(seed):
        with hb.open(f"mock://?realtime=0&seed={seed}&hand=circle") as dev:
            out = []
            for _ in range(5):
                out.append(dev.run(0.1).position.copy())
            return np.array(out)
    a, b, c = trace(1), trace(1), trace(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("bad", [[math.nan, 0, 0], [0, math.inf, 0], [1, 2], "abc", [[1, 2, 3]], None])
def test_bad_commands_raise_and_change_nothing(bad):
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.05)
        dev.servo_cf([0.1, 0.0, 0.0])
        for cmd in (dev.servo_cf, dev.servo_cp, dev.servo_jp, dev.servo_jf):
            with pytest.raises(hb.CommandError):
                cmd(bad)
        assert dev.state().mode == "cf"
        dev.run(0.01)
        np.testing.assert_allclose(dev.state().force, [0.1, 0.0, 0.0], atol=1e-12)


def test_unreachable_position_target_raises():
    with hb.open(LOCKSTEP) as dev:
        with pytest.raises(hb.UnreachableError):
            dev.servo_cp([1.0, 0.0, 0.135])


def test_force_over_the_limit_is_clamped():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.02)
        dev.servo_cf([0.0, 0.0, 50.0])
        st = dev.run(0.01)
        assert np.linalg.norm(st.force) == pytest.approx(dev.model.max_force, rel=1e-9)
        assert st.force[2] > 0
        assert np.all(np.abs(st.torque) <= np.array(dev.model.torque_limits) + 1e-12)


def test_exception_in_on_tick_zeroes_output_and_latches_a_fault():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.02)
        dev.servo_cf([0.0, 0.0, 1.0])
        calls = []

        def bad(view):
            calls.append(view.tick)
            if len(calls) > 3:
                raise RuntimeError("user bug")
            return (0.0, 0.0, 0.0)

        dev.on_tick(bad)
        st = dev.run(0.05)
        assert st.fault is not None and "user bug" in st.fault and "RuntimeError" in st.fault
        np.testing.assert_array_equal(st.torque, [0.0, 0.0, 0.0])
        np.testing.assert_array_equal(st.force, [0.0, 0.0, 0.0])
        assert len(calls) == 4          # not called again while faulted
        assert dev.transport.sim.applied_torque == (0.0, 0.0, 0.0)
        with pytest.raises(hb.FaultError):
            dev.servo_cf([0.0, 0.0, 1.0])
        dev.on_tick(None)
        dev.clear_fault()
        assert dev.state().fault is None
        dev.servo_cf([0.0, 0.0, 0.5])
        assert dev.run(0.01).force[2] == pytest.approx(0.5)


def test_non_finite_force_from_on_tick_latches():
    with hb.open(LOCKSTEP) as dev:
        dev.on_tick(lambda view: (math.nan, 0.0, 0.0))
        st = dev.run(0.01)
        assert st.fault and "non-finite" in st.fault
        np.testing.assert_array_equal(st.torque, [0.0, 0.0, 0.0])


def test_on_tick_force_is_applied_through_the_jacobian_transpose():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.02)
        dev.on_tick(lambda view: (0.2, -0.1, 0.3))
        st = dev.run(0.01)
        J = kin.jacobian(st.q)
        np.testing.assert_allclose(st.force, [0.2, -0.1, 0.3])
        # torque of the last tick was computed at the angles of that tick: all three joints, exactly
        tau = J.T @ st.force
        assert np.min(np.abs(tau)) > 0.005 and np.max(np.abs(J - J.T)) > 0.05   # τ = 0 or J·F would fail
        np.testing.assert_allclose(st.torque, tau, rtol=0, atol=1e-12)


def test_context_manager_always_leaves_zero_torque():
    dev = hb.open(LOCKSTEP)
    sim = dev.transport.sim
    with pytest.raises(KeyboardInterrupt):
        with dev:
            dev.servo_cf([0.0, 0.0, 2.0])
            dev.run(0.05)
            assert any(abs(t) > 0 for t in sim.applied_torque)
            raise KeyboardInterrupt
    assert dev.transport.is_open is False
    assert dev.transport.last_command_enabled is False
    assert all(v == 0.0 for v in dev.transport.last_command_values)
    with pytest.raises(hb.HapticBridgeError):
        dev.run(0.1)


@pytest.mark.realtime
def test_realtime_loop_runs_for_a_second_and_stats_are_consistent():
    with hb.open("mock://") as dev:
        st = dev.run(1.0)
        s = dev.stats()
    assert st.t >= 0.99
    assert s["ticks"] > 0                          # it ran (how often is not asserted: shared machine)
    assert s["ticks"] + s["missed"] >= 0.9 * st.t * 1000 * 0.5
    assert 0 < s["period_p50_us"] <= s["period_p99_us"] <= s["period_p999_us"] <= s["period_max_us"]
    assert 0 < s["compute_p50_us"] <= s["compute_p99_us"]
    assert s["rate_hz"] > 0
    # the simulated device's physics ran between ticks (its own figures), the bridge's part inside
    assert s["idle_work_p50_us"] is not None and s["idle_work_p50_us"] <= s["idle_work_max_us"]
    assert s["pipeline_p50_us"] is not None
    for key in ("ticks", "rate_hz", "period_p50_us", "period_p99_us", "period_p999_us",
                "period_max_us", "missed", "compute_p50_us", "compute_p99_us"):
        assert key in s


def _push_up(view):  # module level: picklable for the servo process
    return (0.0, 0.0, 0.4)


@pytest.mark.slow
def test_process_mode_serves_the_same_api():
    with hb.open(LOCKSTEP, process=True) as dev:
        st = dev.run(0.2)
        assert st.tick == 200 and st.t == pytest.approx(0.2)
        np.testing.assert_allclose(dev.measured_cp(), kin.fk(dev.measured_js()), atol=1e-12)
        with pytest.raises(hb.CommandError):
            dev.servo_cf([math.nan, 0, 0])
        with pytest.raises(hb.UnreachableError):
            dev.servo_cp([1.0, 0.0, 0.0])
        dev.on_tick(_push_up)
        st = dev.run(0.01)
        assert st.force[2] == pytest.approx(0.4)
        assert dev.stats()["process"] is True


@pytest.mark.slow
def test_process_mode_state_matches_thread_mode_field_by_field():
    """Lock-step is deterministic: the same ticks in the servo process and in this one
    give the same state, every field (the shared-memory layout and the orientation,
    computed by the reader in process mode)."""
    url = "mock://?realtime=0&seed=4&hand=circle"
    states, extras = [], []
    for process in (False, True):
        with hb.open(url, process=process) as dev:
            dev.servo_cf([0.1, -0.2, 0.3])
            st = dev.run(0.25)
            states.append(st)
            extras.append((dev.measured_cf(), dev.measured_jf(), dev.measured_pose()[1], dev.buttons))
    a, b = states
    for field in ("t", "tick", "buttons", "mode"):
        assert getattr(a, field) == getattr(b, field), field
    for field in ("q", "qd", "position", "velocity", "gimbal", "force", "torque", "raw", "orientation"):
        np.testing.assert_allclose(getattr(b, field), getattr(a, field), rtol=0, atol=1e-12, err_msg=field)
    (fa, ja, oa, ba), (fb, jb, ob, bb) = extras
    np.testing.assert_allclose(fb, fa, atol=1e-12)
    np.testing.assert_allclose(jb, ja, atol=1e-12)
    np.testing.assert_allclose(ob, oa, atol=1e-12)
    assert ba == bb
    assert np.linalg.norm(a.force) > 0.3 and np.linalg.norm(a.torque) > 0.0


@pytest.mark.slow
def test_process_mode_records_in_the_servo_process(tmp_path):
    from hapticbridge.record import load
    out = tmp_path / "proc.mcap"
    with hb.open(LOCKSTEP, process=True) as dev:
        dev.run(0.1)
        with dev.record(out) as rec:
            dev.run(0.5)
            last = dev.state()
    assert rec.summary["ticks"] == 500 and rec.summary["dropped"] == 0
    data = load(out)
    assert len(data.t) == 500
    np.testing.assert_array_equal(np.diff(data.tick), 1)
    np.testing.assert_allclose(data.position[-1], last.position, atol=0)


def test_query_values_may_hold_slashes():
    u = parse_url("openhaptics:Device2?lib=/opt/OpenHaptics/lib/libHD.so&rate=1000")
    assert u.path == "Device2" and u.params == {"lib": "/opt/OpenHaptics/lib/libHD.so", "rate": "1000"}
    assert parse_url("serial:rfc2217://host:7000?x").path == "rfc2217://host:7000?x"


def test_device_faults_found_by_the_transport_latch():
    with hb.open(LOCKSTEP) as dev:
        dev.servo_cf([0.0, 0.0, 1.0])
        dev.run(0.01)
        dev.transport.report_fault(RuntimeError("amplifier over temperature"))
        st = dev.run(0.01)
        assert "amplifier over temperature" in st.fault
        np.testing.assert_array_equal(st.torque, 0.0)


def _exit_now(view):
    raise SystemExit(3)


def test_system_exit_in_on_tick_zeroes_the_motors_in_lockstep():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.02)
        dev.servo_cf([0.0, 0.0, 1.0])
        dev.run(0.02)
        assert dev.transport.last_command_enabled
        dev.on_tick(_exit_now)
        with pytest.raises(SystemExit):
            dev.run(0.1)
        assert dev.fault and "SystemExit" in dev.fault
        assert dev.transport.last_command_enabled is False
        assert all(v == 0.0 for v in dev.transport.last_command_values)


@pytest.mark.realtime
def test_system_exit_in_on_tick_on_the_servo_thread_is_never_silent():
    with hb.open("mock://") as dev:
        dev.run(0.05)
        dev.servo_cf([0.0, 0.0, 1.0])
        dev.run(0.05)
        dev.on_tick(_exit_now)
        with pytest.raises(hb.DeviceLost):
            dev.run(2.0)                   # the servo thread ended: no more ticks
        assert dev.fault and "SystemExit" in dev.fault
        assert dev.transport.last_command_enabled is False
        assert all(v == 0.0 for v in dev.transport.last_command_values)


def test_readme_api_snippet_runs_and_settles(capsys):
    from pathlib import Path
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start = readme.index("    import hapticbridge as hb\n")
    end = readme.index("- `hb.open(url", start)
    code = "\n".join(line[4:] for line in readme[start:end].splitlines())
    exec(compile(code, "README.md", "exec"), {})
    lines = capsys.readouterr().out.splitlines()
    assert float(lines[1]) < 0.001
