"""mock:// on the simulated OMNI: lock-step determinism, real-time advance, URL options."""
from __future__ import annotations

import time

import pytest

from hapticbridge.calibration import Calibration
from hapticbridge.errors import TransportError, URLError
from hapticbridge.transports.base import parse_url, transport_class
from hapticbridge.types import MotorCommand, RawSample


def make(url: str):
    u = parse_url(url)
    return transport_class(u.scheme)(u)


def run_lockstep(url: str, seconds: float, torque=(0.0, 0.0, 0.0)):
    tr = make(url)
    tr.open()
    s, cmd = RawSample(), MotorCommand()
    cmd.values[:] = torque
    cmd.enable = True
    trace = []
    for _ in range(round(seconds / tr.period)):
        assert tr.read(s) is True
        trace.append((s.t, s.seq, tuple(s.joints), tuple(s.gimbal), s.buttons))
        tr.write(cmd)
    tr.close()
    return tr, trace


def test_lockstep_ten_seconds_of_device_time():
    tr, trace = run_lockstep("mock://?realtime=0&seed=1&hand=circle", 10.0)
    assert tr.clock == "virtual"
    assert trace[-1][0] == pytest.approx(10.0, abs=1e-9)
    assert [row[1] for row in trace] == list(range(1, 10001))
    assert all(isinstance(c, int) for c in trace[-1][2] + trace[-1][3])
    # the circle hand moved the arm: many distinct encoder readings
    assert len({row[2] for row in trace}) > 1000


def test_lockstep_is_deterministic_for_a_seed_and_differs_between_seeds():
    _, a = run_lockstep("mock://?realtime=0&seed=5&hand=figure8", 1.0)
    _, b = run_lockstep("mock://?realtime=0&seed=5&hand=figure8", 1.0)
    _, c = run_lockstep("mock://?realtime=0&seed=6&hand=figure8", 1.0)
    assert a == b
    assert [r[2] for r in a] != [r[2] for r in c]     # tremor differs: joints differ
    assert [r[3] for r in a] != [r[3] for r in c]     # potentiometer noise differs


@pytest.mark.realtime
def test_realtime_mode_follows_the_wall_clock():
    tr = make("mock://?seed=2")
    assert tr.clock == "host"
    tr.open()
    s = RawSample()
    tr.read(s)
    t_first = s.t
    time.sleep(0.03)
    assert tr.read(s) is True
    assert s.t > t_first + 0.01          # it advanced with the wall clock (timing not asserted)
    tr.close()


@pytest.mark.realtime
def test_between_ticks_simulates_the_next_period_so_the_read_only_hands_it_over():
    tr = make("mock://?seed=2&hand=circle")
    assert tr.works_between_ticks()
    tr.open()
    s, cmd = RawSample(), MotorCommand()
    cmd.values[:] = [0.0, 0.05, 0.0]
    cmd.enable = True
    tr.read(s)
    tr.write(cmd)
    t_read, seq0 = s.t, s.seq
    tr.between_ticks()
    t_ahead = tr.sim.t
    period, h = tr.period, tr.period / tr.sim.substeps
    # half a sub-step short of one period after the read (plus the time the read itself took)
    assert t_ahead == pytest.approx(t_read + period - 0.5 * h, abs=0.5 * h + 1e-4)
    assert tr.sim.t - tr._sim_t0 <= time.perf_counter() - tr._wall0 + period   # never a period ahead
    assert tr.sim.applied_torque == (0.0, 0.05, 0.0)      # with the torque just written
    tr.between_ticks()
    assert tr.sim.t == t_ahead                             # once per read, never further ahead
    # at the next deadline the read hands the sample over (catching up only the loop's lateness)
    time.sleep(max(0.0, t_ahead - t_read))
    assert tr.read(s) is True and s.t >= t_ahead and s.seq == seq0 + 1
    assert tuple(s.joints) == tuple(tr.sim.encoder_counts())
    assert not make("mock://?realtime=0").works_between_ticks()   # lock-step: the read steps
    tr.close()


def test_lockstep_readings_are_the_simulators_own_for_the_seed():
    """mock:// draws nothing from the simulator's random stream but the readings
    themselves: the same seed driven directly gives the same samples."""
    from hapticbridge.sim.hand import hand_by_name
    from hapticbridge.sim.omni import SimulatedOmni
    _, trace = run_lockstep("mock://?realtime=0&seed=9&hand=circle", 0.3, torque=(0.0, 0.02, -0.01))
    sim = SimulatedOmni(seed=9)
    sim.set_hand(hand_by_name("circle", sim.tip_position(), 0.02))
    direct = []
    for k in range(len(trace)):
        sim.step(0.001, (0.0, 0.0, 0.0) if k == 0 else (0.0, 0.02, -0.01))
        direct.append((tuple(sim.encoder_counts()), tuple(sim.gimbal_counts())))
    assert [(row[2], row[3]) for row in trace] == direct


@pytest.mark.realtime
def test_realtime_mode_drops_a_long_stall_instead_of_replaying_it():
    from hapticbridge.transports.mock import MAX_CATCHUP
    tr = make("mock://?hand=none")
    tr.open()
    s = RawSample()
    tr.read(s)
    t_before = s.t
    time.sleep(MAX_CATCHUP + 0.1)
    tr.read(s)
    assert 0.5 * MAX_CATCHUP < s.t - t_before <= MAX_CATCHUP + 1e-9   # capped, whole sub-steps
    assert tr.dropped_time > 0.05
    tr.close()


def test_calibration_of_the_mock_reads_the_true_angles():
    tr = make("mock://?realtime=0&hand=none")
    cal = Calibration.for_transport(tr)
    tr.open()
    s = RawSample()
    for _ in range(50):
        tr.read(s)
    q = cal.joints_to_q(s.joints)
    res = tr.model.rad_per_count
    assert all(abs(a - b) <= 0.5 * res + 1e-12 for a, b in zip(q, tr.sim.q))
    g = cal.gimbal_to_angles(s.gimbal)
    assert all(abs(a - b) < 5 * tr.model.gimbal_rad_per_count for a, b in zip(g, tr.sim.gimbal))


def test_commands_reach_the_simulation_and_disable_zeroes_them():
    tr = make("mock://?realtime=0&hand=none")
    tr.open()
    s, cmd = RawSample(), MotorCommand()
    tr.read(s)
    cmd.values[:] = [0.1, -2.0, 0.0]
    cmd.enable = True
    tr.write(cmd)
    tr.read(s)
    assert tr.sim.applied_torque == (0.1, -tr.model.torque_limits[1], 0.0)   # saturated
    cmd.enable = False
    tr.write(cmd)
    tr.read(s)
    assert tr.sim.applied_torque == (0.0, 0.0, 0.0)
    tr.close()
    assert tr.last_command_enabled is False
    with pytest.raises(TransportError):
        tr.read(s)


def test_noise_options_reach_the_simulator_and_the_model_comes_from_open():
    import hapticbridge as hb
    tr = make("mock://?realtime=0&encoder_noise=2&gimbal_noise=0")
    assert tr.sim.encoder_noise == 2.0 and tr.sim.gimbal_noise == 0.0
    assert len({tr.sim.encoder_counts() for _ in range(20)}) > 1       # noisy encoders
    assert len({tr.sim.gimbal_counts() for _ in range(20)}) == 1       # quiet potentiometers
    with hb.open("mock://?realtime=0&model=touch") as dev:
        assert dev.transport.sim.model.name == "TOUCH"


@pytest.mark.parametrize("url", ["mock://?encoder_noise=-1", "mock://?hand=banana", "mock://?q0=1,2",
                                 "mock://?q0=0,3,0", "mock://?realtime=maybe", "mock://?seed=x", "mock://?colour=red",
                                 "mock://?substeps=0", "mock://?tremor=-1"])
def test_bad_url_options_are_clear_errors(url):
    with pytest.raises(URLError):
        make(url)
