"""replay:FILE.mcap plays a recording back through the whole pipeline."""
from __future__ import annotations

import json

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import record
from hapticbridge.cli import main


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """3 s of the simulated OMNI under a moving hand and a force, recorded from its first tick."""
    path = tmp_path_factory.mktemp("replay") / "session.mcap"
    with hb.open("mock://?realtime=0&hand=figure8&seed=4") as dev:
        with dev.record(path):
            dev.run(1.0)
            dev.servo_cf([0.2, 0.0, -0.3])
            dev.run(2.0)
    return path, record.load(path)


def test_lockstep_replay_reproduces_the_tip_positions(session):
    path, rec = session
    with hb.open(f"replay:{path}?realtime=0") as dev:
        assert dev.clock == "virtual"
        got = []
        dev.add_tap(lambda p: got.append((p.t, list(p.p), list(p.q), list(p.quat))))
        dev.run(len(rec) * 0.001)
    t = np.array([g[0] for g in got])
    pos = np.array([g[1] for g in got])
    q = np.array([g[2] for g in got])
    assert len(got) == len(rec)
    np.testing.assert_array_equal(t, rec.t)
    assert np.abs(pos - rec.position).max() <= 1e-9
    assert np.abs(q - rec.q).max() <= 1e-9
    assert np.abs(np.array([g[3] for g in got]) - rec.orientation).max() <= 1e-9


def test_replay_declares_the_recorded_units_and_identity(session):
    path, rec = session
    with hb.open(f"replay:{path}?realtime=0") as dev:
        tr = dev.transport
        assert (tr.joint_units, tr.gimbal_units, tr.torque_units) == ("counts", "counts", "model_Nm")
        assert tr.calibration_defaults()["joints"]["scales"] == rec.metadata["calibration"]["calibration"]["joints"]["scales"]
        info = dev.info()
        assert info.transport == "replay" and info.serial == "SIM-4"
        assert info.extra["ticks"] == len(rec) and info.extra["source_url"].startswith("mock://")


def test_end_of_recording_holds_the_last_tick_or_loops(session):
    path, rec = session
    n = len(rec)
    with hb.open(f"replay:{path}?realtime=0") as dev:
        dev.run((n + 50) * 0.001)
        assert dev.transport.finished
        np.testing.assert_array_equal(dev.state().raw, rec.raw[-1])
    with hb.open(f"replay:{path}?realtime=0&loop=1") as dev:
        seen = []
        dev.add_tap(lambda p: seen.append((p.t, list(p.raw))))
        dev.run((n + 10) * 0.001)
        assert not dev.transport.finished
    assert seen[n][1] == rec.raw[0].tolist()            # started again at the top
    assert np.all(np.diff([s[0] for s in seen]) > 0)     # with device time still increasing


def test_realtime_replay_runs_on_the_host_clock(session):
    path, rec = session
    with hb.open(f"replay:{path}?speed=20") as dev:
        assert dev.clock == "host"
        dev.run(0.2)
        tr = dev.transport
        assert tr.index > 0
        i = tr.index
        assert rec.raw[i].tolist() == list(dev.pipeline.sample.joints)


def test_bad_replay_urls_are_clear(tmp_path, session):
    path, _ = session
    with pytest.raises(hb.TransportError, match="no such recording"):
        hb.open(f"replay:{tmp_path}/missing.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    with pytest.raises(hb.TransportError, match="replay"):
        hb.open(f"replay:{tmp_path}/junk.mcap")
    with pytest.raises(hb.URLError, match="unknown option"):
        hb.open(f"replay:{path}?rate=3")
    with pytest.raises(hb.URLError, match="speed"):
        hb.open(f"replay:{path}?speed=-1")
    with pytest.raises(hb.TransportError, match="model"):
        hb.open(f"replay:{path}?model=touch")


# -- a looped replay across the wrap ----------------------------------------------------------
@pytest.fixture(scope="module")
def circle(tmp_path_factory):
    """1 s of the simulated OMNI under a hand moving in a circle, lock-step, from its first tick."""
    path = tmp_path_factory.mktemp("replay_loop") / "circle.mcap"
    with hb.open("mock://?realtime=0&hand=circle") as dev:
        with dev.record(path):
            dev.run(1.0)
    rec = record.load(path)
    jump = np.linalg.norm(rec.position[-1] - rec.position[0])
    assert jump > 0.010, f"the recording must end away from where it began ({jump * 1e3:.1f} mm)"
    return path, rec


def test_a_looped_lockstep_replay_restarts_the_estimate_at_the_wrap(circle):
    """The pose jumps from the last tick to the first: no velocity spike, no fault, and
    every pass after the wrap equals the first one."""
    path, rec = circle
    n = len(rec)
    with hb.open(f"replay:{path}?realtime=0&loop=1") as dev:
        got = []
        dev.add_tap(lambda p: got.append((p.t, list(p.p), list(p.v))))
        dev.run(2.5 * n * 0.001)
        assert dev.state().fault is None
    assert len(got) >= 2 * n + n // 2
    pos = np.array([g[1] for g in got])
    vel = np.array([g[2] for g in got])
    assert np.isfinite(vel).all()
    np.testing.assert_array_equal(vel[n], 0.0)               # the wrap tick: the estimate restarts at rest
    np.testing.assert_allclose(pos[n:2 * n], pos[:n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(pos[2 * n:], pos[:len(pos) - 2 * n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(vel[n:2 * n], vel[:n], rtol=0, atol=1e-9)
    speed = np.linalg.norm(vel, axis=1)
    assert speed[n - 5:n + 20].max() <= speed[:n].max() + 1e-9   # no jump across the wrap


def test_a_looped_replay_on_the_host_clock_does_not_fault_at_the_wrap(circle):
    path, rec = circle
    with hb.open(f"replay:{path}?loop=1") as dev:
        speeds = []
        dev.add_tap(lambda p: speeds.append(float(np.linalg.norm(p.v))))
        dev.run(1.3)                          # device time: one wrap, at 1 s
        assert dev.transport._laps >= 1
        assert dev.state().fault is None
    assert np.isfinite(speeds).all() and max(speeds) < 0.5   # m/s (the circle: 0.08; the jump read 2)


@pytest.mark.parametrize("options", ["?realtime=0&loop=1", "?loop=1&speed=4"])
def test_a_looped_replay_runs_on_from_the_command_line(circle, options, capsys):
    """``hapticbridge run replay:…?loop=1 --seconds 2.5``: 2.5 passes, exit 0, no fault."""
    path, rec = circle
    assert main(["run", f"replay:{path}{options}", "--seconds", "2.5", "--quiet", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["ended"] is None and got["state"]["fault"] is None
    assert got["state"]["t"] - rec.t[0] >= 2.5 - 0.002
