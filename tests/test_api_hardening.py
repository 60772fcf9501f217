"""What the public API does with odd input.

10. an ``on_tick`` result is a force only when it is 3 finite real numbers (a
    list, tuple or array of shape (3,)); anything else latches bad_user_force;
11. a huge finite force is clamped to max_force like any other (no norm overflow);
12. unknown keyword options and non-vector types raise CommandError; a flag
    (clamp=) is a bool; a closed device (thread and process mode) refuses every
    command, callback and record() with the one "device is closed" error, and
    its reads (state, measured_*, fault, buttons, stats) give those at close;
13. the state right after open is a reading of the device (never zeros that look
    like a pose), or says it is not one (measured False, NaN).
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import kinematics as kin
from hapticbridge import record
from hapticbridge.control import Controller
from hapticbridge.errors import CommandError, HapticBridgeError
from hapticbridge.safety import FAULT_CODES, Safety, SphereWorkspace, validate_vector
from hapticbridge.transports.base import REGISTRY, parse_url, register
from hapticbridge.types import RawSample
from hapticbridge.transports.mock import MockTransport

LOCKSTEP = "mock://?realtime=0&seed=3"
MAX_F = 3.3


# -- 10: what an on_tick function may return --------------------------------------------------
def _gen():
    yield from (0.1, 0.2, 0.3)


BAD_RESULTS = [
    ("123", "str"),
    (b"\x01\x02\x03", "bytes"),
    (bytearray(b"\x01\x02\x03"), "bytearray"),
    ({0: 1, 1: 2, 2: 3}, "dict"),
    ({1.0, 2.0, 3.0}, "set"),
    (frozenset((1.0, 2.0, 3.0)), "frozenset"),
    ((True, False, True), "element 0 is not a number: True"),
    ((np.bool_(True), 0.0, 0.0), "element 0 is not a number"),
    (np.array([True, False, True]), "dtype bool"),
    ((1j, 0.0, 0.0), "element 0 is not a number: 1j"),
    ((np.complex128(1.0), 0.0, 0.0), "element 0 is not a number"),
    (np.array([1.0, 0.0, 0.0], dtype=complex), "dtype complex"),
    ([1.0, 2.0], "expected 3 numbers, got 2"),
    ((1.0, 2.0, 3.0, 4.0), "expected 3 numbers, got 4"),
    (np.zeros((1, 3)), "expected shape (3,)"),
    (np.zeros(4), "expected shape (3,)"),
    ((0.1, "0.2", 0.3), "element 1 is not a number"),
    (3.0, "got 3.0"),
    ((math.nan, 0.0, 0.0), "non-finite"),
    ((0.0, math.inf, 0.0), "non-finite"),
    (np.array([0.0, 0.0, math.nan]), "non-finite"),
    (range(3), None),          # a sequence of 3 numbers: accepted (below, not here)
]


@pytest.mark.parametrize("out, fragment", [b for b in BAD_RESULTS if b[1] is not None] + [
    (_gen, "generator")], ids=lambda v: type(v).__name__ if not isinstance(v, str) else v[:20])
def test_an_on_tick_result_that_is_not_three_finite_numbers_latches_bad_user_force(out, fragment):
    if out is _gen:
        out = None
        fn = lambda view: _gen()         # noqa: E731 - a fresh generator every tick
    else:
        fn = lambda view, out=out: out   # noqa: E731
    with hb.open(LOCKSTEP) as dev:
        dev.on_tick(fn)
        st = dev.run(0.005)
        assert dev.safety.fault_code == FAULT_CODES["bad_user_force"], st.fault
        assert fragment in st.fault
        assert "on_tick" in st.fault
        np.testing.assert_array_equal(st.force, 0.0)
        np.testing.assert_array_equal(st.torque, 0.0)
        assert dev.transport.last_command_enabled is False
        assert dev.transport.last_command_values == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("out", [(0.1, -0.2, 0.3), [0.1, -0.2, 0.3], (0, 0, 1), np.array([0.1, -0.2, 0.3]),
                                 np.array([0, 0, 1]), (np.float32(0.5), np.int64(0), 0.0), range(3),
                                 np.array([0.1, -0.2, 0.3], dtype=object)],
                         ids=lambda v: type(v).__name__)
def test_three_real_numbers_are_a_force(out):
    with hb.open(LOCKSTEP) as dev:
        dev.on_tick(lambda view: out)
        st = dev.run(0.005)
        assert st.fault is None
        want = np.array([float(x) for x in out])
        want = want * min(1.0, MAX_F / np.linalg.norm(want))
        np.testing.assert_allclose(st.force, want, rtol=1e-12)


def test_the_fast_path_returns_the_force_itself_and_the_slow_one_the_same_values():
    s = Safety(user_budget_s=1.0)
    f = (0.1, -0.2, 0.3)
    assert s.guard_user(lambda st: f, None) is f                 # no copy on the hot path
    assert s.guard_user(lambda st: [0.1, -0.2, 0.3], None) == f
    assert s.guard_user(lambda st: np.array(f), None) == f
    assert s.guard_user(lambda st: (0, 1, 2), None) == (0.0, 1.0, 2.0)
    assert s.guard_user(lambda st: None, None) is None
    # finite numbers whose sum overflows take the slow path and are a force all the same
    assert s.guard_user(lambda st: (1e308, 1e308, 0.0), None) == (1e308, 1e308, 0.0)
    assert not s.faulted


# -- 11: a huge finite force is clamped, not taken for a non-finite one -----------------------
@pytest.mark.parametrize("force", [(1e300, 0.0, 0.0), (0.0, -1e200, 1e200), (1.7e308, 1.7e308, -1.7e308),
                                   (1e155, 0.0, 0.0)])
def test_servo_cf_with_a_huge_finite_force_is_clamped_to_max_force(force):
    with hb.open(LOCKSTEP) as dev:
        dev.servo_cf(force)
        st = dev.run(0.005)
        assert st.fault is None
        assert np.linalg.norm(st.force) == pytest.approx(MAX_F, rel=1e-12)
        direction = np.array(force) / np.max(np.abs(force))
        direction /= np.linalg.norm(direction)
        np.testing.assert_allclose(st.force, MAX_F * direction, rtol=1e-12, atol=1e-15)
        assert dev.transport.last_command_enabled and any(dev.transport.last_command_values)


def test_a_huge_on_tick_force_is_clamped_too():
    with hb.open(LOCKSTEP) as dev:
        dev.on_tick(lambda view: (0.0, 0.0, -1e300))
        st = dev.run(0.005)
        assert st.fault is None
        np.testing.assert_allclose(st.force, (0.0, 0.0, -MAX_F), rtol=1e-12)


def test_the_clamps_and_guards_name_finite_numbers_finitely():
    s = Safety()
    assert s.clamp_force(1e300, 0.0, 0.0) == pytest.approx((MAX_F, 0.0, 0.0), rel=1e-12)
    F, tq = [1e300, 1e300, 0.0], [0.0, 0.0, 0.0]
    J = tuple(kin.jacobian((0.0, 0.35, 0.35)).ravel())
    assert s.limit_output(F, (0.0, 0.0, 0.0), J, tq)
    assert math.hypot(*F) == pytest.approx(MAX_F) and all(map(math.isfinite, tq))
    assert not s.faulted
    # a real non-finite force still latches bad_output
    assert s.clamp_force(math.inf, 0.0, 0.0) == (0.0, 0.0, 0.0)
    assert s.fault_code == FAULT_CODES["bad_output"]
    # the velocity guard reports a huge tip speed as a number, not as inf
    s2 = Safety()
    assert not s2.check_state((0.17, 0.0, 0.05), (1e200, 1e200, 0.0))
    assert s2.fault_code == FAULT_CODES["velocity"] and "inf" not in s2.fault
    assert "inf" not in SphereWorkspace((0.0, 0.0, 0.0), 0.1).describe(1e200, 1e200, 0.0)


def test_a_cp_velocity_feed_forward_beyond_reason_is_refused_not_overflowed():
    c = Controller()
    p = kin.fk((0.0, 0.35, 0.35))
    with pytest.raises(CommandError, match="max_feedforward_speed"):
        c.set_cp(*p, velocity=(1e300, 0.0, 0.0))
    c.set_cp(*p, velocity=(0.5, 0.0, 0.0))            # a fast stream is fine
    with hb.open(LOCKSTEP) as dev:
        with pytest.raises(CommandError, match="velocity"):
            dev.servo_cp(dev.state().position, velocity=(0.0, 1e300, 0.0))
        assert dev.run(0.005).fault is None


# -- 12: options and vector types ---------------------------------------------------------------
@pytest.mark.parametrize("bad", [{0.01, 0.02, 0.03}, {0: 0.1, 1: 0.0, 2: 0.0}, "0.1", b"abc", (x for x in (1.0, 2.0, 3.0)),
                                 {}.values(), (True, 0.0, 0.0), (1j, 0.0, 0.0), np.array([1j, 0, 0])],
                         ids=lambda v: type(v).__name__)
def test_a_vector_must_be_a_sequence_or_an_array_of_reals(bad):
    with pytest.raises(CommandError, match="^servo_cf force: "):
        validate_vector(bad, "servo_cf force")
    with hb.open(LOCKSTEP) as dev:
        for call in (dev.servo_cf, dev.servo_jf, dev.servo_cp, dev.servo_jp):
            with pytest.raises(CommandError):
                call(bad)
        assert dev.controller.mode == "free" and dev.fault is None


def test_unknown_servo_options_are_a_command_error_naming_the_accepted_ones():
    with hb.open(LOCKSTEP) as dev:
        p, q = dev.state().position, dev.state().q
        with pytest.raises(CommandError) as ei:
            dev.servo_cp(p, bogus_option=1)
        assert "bogus_option" in str(ei.value)
        for name in ("stiffness", "damping", "clamp", "velocity", "speed", "accel", "joint_stiffness"):
            assert name in str(ei.value)
        with pytest.raises(CommandError, match="q_hint"):
            dev.servo_cp(p, q_hint=(0.0, 0.3, 0.3))        # the device passes its own
        with pytest.raises(CommandError) as ei:
            dev.servo_jp(q, gain=3.0)
        assert "gain" in str(ei.value) and "kp" in str(ei.value) and "speed" in str(ei.value)
        with pytest.raises(CommandError, match="clamp"):
            dev.servo_cp(p, clamp="no")
        with pytest.raises(CommandError, match="clamp"):
            dev.servo_jp(q, clamp="yes")
        with pytest.raises(CommandError) as ei:
            dev.record("never.mcap", bogus=1)
        assert "bogus" in str(ei.value) and "compression" in str(ei.value)
        assert dev.controller.mode == "free"
        dev.servo_cp(p, speed=0.1, clamp=np.bool_(False))   # the accepted ones still work
        assert dev.run(0.01).fault is None and dev.controller.mode == "cp"


# every public call of a Device, with arguments that would be fine on an open one
#: what a closed device refuses: commands, running, callbacks and record()
_REFUSED = [
    ("start", ()), ("run", (0.001,)), ("clear_fault", ()), ("servo_cf", ((0.0, 0.0, 0.1),)),
    ("servo_cp", ((0.17, 0.0, 0.05),)), ("servo_jp", ((0.0, 0.35, 0.35),)), ("servo_jf", ((0.0, 0.0, 0.0),)),
    ("free", ()), ("hold", ()), ("on_tick", (lambda view: None,)), ("serve", ()),
]
#: the pure reads: frozen at close, still readable (lab scripts check ``d.fault`` after the with)
_READS = ("state", "measured_js", "measured_jv", "measured_jf", "measured_cp", "measured_cv",
          "measured_cf", "measured_pose", "stats")
_PROPERTIES = ("fault", "buttons", "time")


#: what a closed device still does besides the reads: the clean-ups and its identity
_STILL_FINE = {"close", "stop", "info", "remove_tap", "remove_input", "clock", "lockstep", "simulator",
               "limits"}


def _assert_closed_everywhere(dev, tmp_path, before):
    """``before``: the state just before close (its last tick)."""
    calls = _REFUSED + [("record", (str(tmp_path / "x.mcap"),))]
    if hasattr(dev, "add_tap"):
        calls.append(("add_tap", (lambda p: None,)))
    if hasattr(dev, "add_input"):
        calls.append(("add_input", (lambda: None,)))
    public = {n for n in dir(type(dev)) if not n.startswith("_")}
    assert public == ({n for n, _ in calls} | set(_READS) | set(_PROPERTIES)
                      | (_STILL_FINE & public))   # all covered
    for name, args in calls:
        with pytest.raises(HapticBridgeError, match=r"^the device is closed: ") as ei:
            getattr(dev, name)(*args)
        assert type(ei.value) is HapticBridgeError and name in str(ei.value)
    assert not (tmp_path / "x.mcap").exists()
    assert dev.limits.max_force > 0.0              # the device's identity stays readable
    # the reads give the state at close: the last tick, its pose, the force zeroed
    st = dev.state()
    assert st.tick == before.tick and st.t == before.t and st.fault == before.fault
    np.testing.assert_array_equal(st.position, before.position)
    np.testing.assert_array_equal(st.q, before.q)
    np.testing.assert_array_equal(st.force, 0.0)
    np.testing.assert_array_equal(st.torque, 0.0)
    np.testing.assert_array_equal(dev.measured_js(), before.q)
    np.testing.assert_array_equal(dev.measured_jv(), before.qd)
    np.testing.assert_array_equal(dev.measured_cp(), before.position)
    np.testing.assert_array_equal(dev.measured_cv(), before.velocity)
    np.testing.assert_array_equal(dev.measured_cf(), 0.0)
    np.testing.assert_array_equal(dev.measured_jf(), 0.0)
    pos, quat = dev.measured_pose()
    np.testing.assert_array_equal(pos, before.position)
    np.testing.assert_allclose(quat, before.orientation, atol=1e-12)
    assert dev.fault == before.fault and dev.buttons == before.buttons and dev.time == before.t
    s = dev.stats()
    assert s["ticks"] == before.tick and s["fault"] == before.fault
    assert dev.stats()["ticks"] == s["ticks"] and dev.state().t == st.t          # frozen
    dev.close()          # idempotent
    dev.stop()           # already stopped: nothing to do
    dev.on_tick(None)    # a clean-up (a teleop side detached after its device closed)
    assert dev.clock == "virtual" and dev.lockstep
    assert dev.info().url == LOCKSTEP
    assert "closed" in repr(dev) or "pid" in repr(dev)


def test_every_call_on_a_closed_device_raises_the_one_closed_error(tmp_path):
    dev = hb.open(LOCKSTEP)
    dev.servo_cf((0.0, 0.0, 0.5))
    before = dev.run(0.01)
    dev.close()
    _assert_closed_everywhere(dev, tmp_path, before)
    dev.remove_tap(lambda p: None)       # a clean-up: fine on a closed device
    dev.remove_input(lambda: None)


@pytest.mark.parametrize("process", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["thread", "process"])
def test_a_lab_script_reads_the_fault_and_stats_after_the_with_block(process):
    """``with hb.open(...) as d: ...`` then ``if d.fault:`` / ``d.stats()``: the fault
    latched before close, and the statistics at close, stay readable."""
    with hb.open(LOCKSTEP, process=process) as d:
        d.on_tick(lambda view: "123")
        d.run(0.005)
        ticks = d.stats()["ticks"]
    assert d.fault and "on_tick" in d.fault and "str" in d.fault
    assert d.state().fault == d.fault and d.state().tick == ticks
    s = d.stats()
    assert s["fault"] == d.fault and s["ticks"] == ticks and s.get("process", False) is process
    with pytest.raises(HapticBridgeError, match="^the device is closed: clear_fault"):
        d.clear_fault()          # a closed device's fault stays latched
    with hb.open(LOCKSTEP, process=process) as d:
        d.run(0.002)
    assert d.fault is None and d.state().fault is None and d.stats()["fault"] is None


@pytest.mark.parametrize("user, command", [
    ((1e308, 0.0, 0.0), (1e308, 0.0, 0.0)),
    ((0.0, 1.7e308, 0.0), (1.7e308, 0.0, 0.0)),
    ((1.7e308, 1e308, -1e308), (1.7e308, 0.0, -1.7e308)),
    ((-1.7e308, 0.0, 0.0), (1.7e308, 1.0, 0.0)),          # they cancel out: a small force
])
def test_a_huge_on_tick_force_on_a_huge_command_is_clamped_not_called_non_finite(user, command):
    """The on_tick force added to the command force: a sum of finite forces that
    overflows is clamped to max_force in the direction of the true sum."""
    with hb.open(LOCKSTEP) as dev:
        dev.servo_cf(command)
        dev.on_tick(lambda view: user)
        st = dev.run(0.01)
        assert st.fault is None and dev.fault is None
        quarter = np.array(command) / 4 + np.array(user) / 4      # the sum / 4: no overflow
        n = math.hypot(*quarter)
        want = quarter / n * MAX_F if n > MAX_F / 4 else quarter * 4
        np.testing.assert_allclose(st.force, want, rtol=1e-12, atol=1e-12)
        assert dev.transport.last_command_enabled


def test_a_flag_is_a_bool_not_a_number():
    with hb.open(LOCKSTEP) as dev:
        p, q = dev.state().position, dev.state().q
        for bad in (1, 0, 1.0, np.int64(1), np.array([True]), None):
            with pytest.raises(CommandError, match="servo_cp clamp: expected True or False"):
                dev.servo_cp(p, clamp=bad)
            with pytest.raises(CommandError, match="servo_jp clamp: expected True or False"):
                dev.servo_jp(q, clamp=bad)
        assert dev.controller.mode == "free"
        for ok in (True, False, np.bool_(True), np.bool_(False)):
            dev.servo_cp(p, clamp=ok)
            dev.servo_jp(q, clamp=ok)
        assert dev.run(0.005).fault is None


@pytest.mark.slow
def test_process_mode_same_options_vectors_and_closed_errors(tmp_path):
    dev = hb.open(LOCKSTEP, process=True)
    try:
        st = dev.state()
        assert st.measured and st.tick == 0 and np.linalg.norm(st.position) > 0.15   # item 13
        with pytest.raises(CommandError, match="bogus_option"):
            dev.servo_cp(st.position, bogus_option=1)
        with pytest.raises(CommandError, match="set"):
            dev.servo_cf({0.0, 0.1, 0.2})
        with pytest.raises(CommandError) as ei:     # at record(), as in thread mode
            dev.record(tmp_path / "never.mcap", bogus=1)
        assert "bogus" in str(ei.value) and "compression" in str(ei.value)
        with pytest.raises(CommandError, match="clamp"):
            dev.servo_cp(st.position, clamp=1)
        assert not (tmp_path / "never.mcap").exists()
        dev.on_tick(lambda view: "123")
        st = dev.run(0.005)
        assert st.fault and "it returned a str" in st.fault
        dev.on_tick(None)
        dev.clear_fault()
        dev.servo_cf((1e300, 0.0, 0.0))
        st = dev.run(0.005)
        assert st.fault is None and st.force[0] == pytest.approx(MAX_F)
        dev.on_tick(lambda view: (1e308, 0.0, 0.0))       # item 11: the sum overflows
        dev.servo_cf((1e308, 0.0, 0.0))
        st = dev.run(0.005)
        assert st.fault is None and st.force[0] == pytest.approx(MAX_F)
        dev.on_tick(None)
        before = dev.state()
    finally:
        dev.close()
    _assert_closed_everywhere(dev, tmp_path, before)


# -- 13: the state right after open ---------------------------------------------------------------
def _assert_a_reading(st, sim=None):
    assert st.measured and st.tick == 0 and st.fault is None
    assert np.all(np.isfinite(st.position)) and np.all(np.isfinite(st.q))
    np.testing.assert_allclose(st.position, kin.fk(st.q), atol=1e-12)
    assert 0.15 < np.linalg.norm(st.position) < 0.2                  # the arm at ~173 mm, not (0, 0, 0)
    np.testing.assert_array_equal(st.velocity, 0.0)
    if sim is not None:
        res = 2 * math.pi / sim.model.counts_per_rev
        np.testing.assert_allclose(st.q, sim.q, atol=res)            # what the encoders read
        np.testing.assert_allclose(st.position, sim.tip_position(), atol=1e-3)


def test_right_after_open_the_lockstep_state_is_the_first_reading_and_ticks_are_unchanged():
    with hb.open(LOCKSTEP) as dev:
        st = dev.state()
        _assert_a_reading(st, dev.transport.sim)
        assert st.t == 0.0              # the device time at open; the reading is the first period's
        np.testing.assert_allclose(dev.measured_cp(), st.position)
        assert dev.stats()["ticks"] == 0
        st1 = dev.run(0.001)            # the first tick processes that sample, one period later
        assert st1.tick == 1 and st1.t == pytest.approx(0.001)
        np.testing.assert_array_equal(st1.position, st.position)
        st10 = dev.run(0.009)
        assert st10.tick == 10 and st10.t == pytest.approx(0.010) and dev.stats()["ticks"] == 10


def test_a_lockstep_run_reads_the_device_once_a_tick_from_the_first_period():
    """The reading at open is the first tick's sample: tick n processes the transport's
    n-th read, as when the first read happened in the first tick (no period skipped)."""
    with hb.open(LOCKSTEP) as dev:
        got = []
        dev.add_tap(lambda p: got.append((p.t, tuple(p.raw), tuple(p.gimbal))))
        dev.run(0.05)
    tr = MockTransport(parse_url(LOCKSTEP))          # the same simulated device, read by hand
    tr.configure(1000.0)
    tr.open()
    s, want = RawSample(), []
    for _ in range(50):
        tr.read(s)
        want.append((s.t, tuple(s.joints)))
    tr.close()
    assert [(t, raw) for t, raw, _ in got] == want


def test_right_after_open_on_the_host_clock_too():
    with hb.open("mock://?seed=1") as dev:
        _assert_a_reading(dev.state(), dev.transport.sim)
        st = dev.run(0.02)
        assert st.fault is None and st.tick > 0


@pytest.mark.slow
def test_a_lockstep_replay_starts_at_its_first_recorded_tick_and_loses_none(tmp_path):
    path = tmp_path / "s.mcap"
    with hb.open("mock://?realtime=0&hand=circle&seed=2") as dev, dev.record(path):
        dev.run(0.05)
    rec = record.load(path)
    with hb.open(f"replay:{path}?realtime=0") as dev:
        st = dev.state()
        assert st.measured and st.tick == 0
        np.testing.assert_allclose(st.position, rec.position[0], atol=1e-9)
        assert st.t == pytest.approx(rec.t[0] - 0.001)    # one period before the first tick
        got = []
        dev.add_tap(lambda p: got.append(p.t))
        dev.run(len(rec) * 0.001)
        assert dev.state().fault is None
    np.testing.assert_array_equal(got, rec.t)                 # every recorded tick, once


_channels = itertools.count()


def test_right_after_open_on_a_device_clocked_link():
    with hb.emulate(f"can:virtual:hbhard{next(_channels)}?node=1") as emu:
        with hb.open(f"{emu.url}&watchdog_ms=200&link_timeout=0.5") as dev:
            st = dev.state()
            assert dev.clock == "device"
            _assert_a_reading(st)
            st = dev.run(0.05)
            assert st.fault is None and st.tick > 0


class _LateDevice(MockTransport):
    """A device-clocked link whose first frame comes only once the servo loop runs
    (e.g. firmware that streams after a command): there is no reading at open."""

    scheme = "late"
    clock = "device"

    def __init__(self, url, model=kin.OMNI):
        super().__init__(type(url)(text=url.text, scheme="mock", path="", params={}), model)
        self.clock = "device"
        self.wrote = False

    def read(self, sample, timeout=None):
        if not self.wrote:
            return False
        ok = super().read(sample, timeout)
        return ok

    def write(self, cmd):
        self.wrote = True
        super().write(cmd)


def test_without_a_reading_at_open_the_state_says_so_with_nan_not_zeros():
    register("late", f"{__name__}:_LateDevice")
    try:
        with hb.open("late:") as dev:
            st = dev.state()
            assert st.measured is False and st.fault is None and st.tick == 0
            for v in (st.q, st.qd, st.position, st.velocity):
                assert np.all(np.isnan(v))
            assert np.all(np.isnan(dev.measured_cp()))
            dev.servo_cp((0.17, 0.0, 0.05))          # a target before any reading: no NaN hint
            dev.free()
    finally:
        REGISTRY.pop("late", None)


# -- properties over arbitrary input (bounded, derandomized under CI) ---------------------------
from hypothesis import given, settings, strategies as hs  # noqa: E402

_finite = hs.floats(allow_nan=False, allow_infinity=False)
_scalar = hs.one_of(_finite, hs.floats(), hs.integers(-10**6, 10**6), hs.booleans(), hs.none(),
                    hs.text(max_size=3), hs.binary(max_size=3), hs.complex_numbers(max_magnitude=10))
_result = hs.one_of(
    hs.none(), _scalar,
    hs.lists(_scalar, max_size=5), hs.lists(_scalar, max_size=5).map(tuple),
    hs.tuples(_finite, _finite, _finite),
    hs.dictionaries(hs.integers(0, 3), _finite, max_size=3), hs.sets(_finite, max_size=4),
    hs.text(max_size=4), hs.binary(max_size=4),
    hs.tuples(_finite, _finite, _finite).map(np.array))


def _is_real(v) -> bool:
    return type(v) in (float, int, np.float64) and (type(v) is not float or math.isfinite(v))


@settings(max_examples=300, deadline=None)
@given(_result)
def test_guard_user_either_gives_three_finite_floats_or_latches_bad_user_force(out):
    s = Safety(user_budget_s=1.0)
    got = s.guard_user(lambda st: out, None)
    items = None
    if isinstance(out, (list, tuple, np.ndarray)) and len(out) == 3:
        items = list(out)
    if out is None:
        assert got is None and not s.faulted
    elif items is not None and all(_is_real(v) for v in items) and not any(
            isinstance(v, bool) for v in items):
        assert not s.faulted and got == tuple(float(v) for v in items)
        assert all(math.isfinite(v) for v in got)
    else:
        assert got is None and s.fault_code == FAULT_CODES["bad_user_force"]
        assert s.fault.startswith("on_tick ")


@settings(max_examples=300, deadline=None)
@given(hs.tuples(_finite, _finite, _finite))
def test_any_finite_force_is_clamped_to_max_force_with_its_direction(f):
    s = Safety()
    F, tq = list(f), [0.0, 0.0, 0.0]
    J = tuple(kin.jacobian((0.1, 0.4, 0.3)).ravel())
    assert s.limit_output(F, (0.0, 0.0, 0.0), J, tq) and not s.faulted
    assert all(map(math.isfinite, F + tq))
    assert math.hypot(*F) <= MAX_F * (1 + 1e-12)
    if F != list(f):                       # clamped: the same direction, the norm at the limit
        m = max(map(abs, f))
        u = np.array(f) / m
        np.testing.assert_allclose(np.array(F), MAX_F * u / np.linalg.norm(u), rtol=1e-9, atol=1e-300)
        assert math.hypot(*F) == pytest.approx(MAX_F, rel=1e-12)


@pytest.mark.skipif(__import__("sys").platform == "win32", reason="the stand-in builds with a POSIX cc")
def test_right_after_open_on_a_callback_clock(standin_libpath):
    """OpenHaptics: the first frame is read through the vendor's scheduler at open."""
    from hapticbridge.openhaptics.standin import StandIn
    si = StandIn(standin_libpath)
    si.reset()
    pose = (0.3, 0.45, 0.85)                                   # vendor j0..j2 (rad)
    si.set_path(0, centre=pose, amp=(0.0, 0.0, 0.0), freq_hz=(0.0, 0.0, 0.0))
    try:
        with hb.open(f"openhaptics:?lib={standin_libpath}") as dev:
            st = dev.state()
            assert dev.clock == "callback" and st.measured and st.tick == 0 and st.fault is None
            q = (-pose[0], pose[1], pose[2])                       # θ1 = −j0, θ2 = j1, θ3 = j2
            assert st.q == pytest.approx(q, abs=1e-9)
            assert st.position == pytest.approx(kin.fk_fast(*q), abs=1e-9)
    finally:
        si.reset()
