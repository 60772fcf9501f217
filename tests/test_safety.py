"""Safety: validation, clamps, guards and the fault latch (no device needed)."""
import json
import math

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge.errors import CommandError
from hapticbridge.model import OMNI, TOUCH
from hapticbridge.safety import (FAULT_CODES, FAULT_NAMES, BoxWorkspace, FaultKind, Safety,
                                 SphereWorkspace, validate_scalar, validate_vector)


# -- validation ---------------------------------------------------------------
@pytest.mark.parametrize("good", [(1, 2, 3), [1.0, -2.5, 0.0], np.array([0.1, 0.2, 0.3]),
                                  (np.float32(1), np.int64(2), 3)])
def test_validate_vector_accepts_sequences_and_arrays(good):
    out = validate_vector(good, "servo_cf force")
    assert isinstance(out, tuple) and len(out) == 3
    assert all(type(v) is float for v in out)
    assert out == tuple(float(v) for v in good)


@pytest.mark.parametrize("bad, fragment", [
    ((1.0, float("nan"), 0.0), "element 1 must be finite"),
    ((float("inf"), 0.0, 0.0), "element 0 must be finite"),
    ((0.0, 0.0, -math.inf), "element 2 must be finite"),
    ((1.0, 2.0), "expected 3 numbers, got 2"),
    ((1.0, 2.0, 3.0, 4.0), "expected 3 numbers, got 4"),
    (np.zeros((3, 1)), "expected shape (3,)"),
    (np.zeros((1, 3)), "expected shape (3,)"),
    ("abc", "expected 3 numbers"),
    (None, "expected 3 numbers"),
    (5.0, "expected 3 numbers"),
    ((1.0, "x", 3.0), "element 1 is not a number"),
    ((1.0, None, 3.0), "element 1 is not a number"),
    ((1.0, True, 3.0), "element 1 is not a number"),
    ((1.0, [2.0], 3.0), "element 1 is not a number"),
])
def test_validate_vector_rejects_bad_input_naming_the_command(bad, fragment):
    with pytest.raises(CommandError) as info:
        validate_vector(bad, "servo_cf force")
    msg = str(info.value)
    assert msg.startswith("servo_cf force:")
    assert fragment in msg


def test_validate_vector_other_lengths_and_method_form():
    assert validate_vector([1, 2], "pair", n=2) == (1.0, 2.0)
    assert Safety().validate_vector((0, 0, 1), "x") == (0.0, 0.0, 1.0)
    with pytest.raises(hb.CommandError):
        Safety().validate_vector((0, 0), "x")


def test_validate_scalar_range_and_types():
    assert validate_scalar(3, "k", minimum=0, maximum=5) == 3.0
    for bad in (float("nan"), float("inf"), "3", None, True):
        with pytest.raises(CommandError, match="^k:"):
            validate_scalar(bad, "k")
    with pytest.raises(CommandError, match="≥ 0"):
        validate_scalar(-1, "k", minimum=0)
    with pytest.raises(CommandError, match="≤ 5"):
        validate_scalar(6, "k", maximum=5)


def test_constructor_rejects_bad_limits():
    with pytest.raises(CommandError):
        Safety(max_force=float("nan"))
    with pytest.raises(CommandError):
        Safety(max_force=-1.0)
    with pytest.raises(CommandError):
        Safety(torque_limits=(0.1, -0.1, 0.1))
    with pytest.raises(CommandError):
        Safety(torque_limits=(0.1, 0.1))
    with pytest.raises(CommandError):
        Safety(workspace="everywhere")
    with pytest.raises(CommandError):
        Safety(workspace_action="shout")


def test_defaults_come_from_the_model():
    s = Safety(TOUCH)
    assert s.max_force == TOUCH.max_force
    assert s.torque_limits == TOUCH.torque_limits
    assert s.max_velocity == TOUCH.max_velocity
    assert Safety(max_force=1.5).max_force == 1.5


# -- clamps -------------------------------------------------------------------
def test_force_under_the_limit_passes_unchanged():
    s = Safety(max_force=3.0)
    assert s.clamp_force(1.0, -2.0, 0.5) == (1.0, -2.0, 0.5)
    assert s.force_clamps == 0


@pytest.mark.parametrize("f", [(10.0, 0.0, 0.0), (3.0, -4.0, 12.0), (-0.1, 50.0, -7.0)])
def test_over_limit_force_is_clamped_to_the_limit_keeping_direction(f):
    s = Safety(max_force=2.0)
    out = s.clamp_force(*f)
    assert math.isclose(math.hypot(*out), 2.0, rel_tol=1e-12)
    unit_in = np.array(f) / np.linalg.norm(f)
    assert np.allclose(np.array(out) / 2.0, unit_in, atol=1e-12)
    assert s.force_clamps == 1
    assert not s.faulted


def test_default_force_limit_is_the_models_max_force():
    out = Safety(OMNI).clamp_force(0.0, 0.0, -100.0)
    assert out == pytest.approx((0.0, 0.0, -OMNI.max_force))


def test_torques_are_clamped_per_joint():
    s = Safety(torque_limits=(0.1, 0.2, 0.3))
    assert s.clamp_torque(0.05, -0.15, 0.25) == (0.05, -0.15, 0.25)
    assert s.torque_clamps == 0
    assert s.clamp_torque(1.0, -1.0, 0.29) == (0.1, -0.2, 0.29)
    assert s.clamp_torque(-5.0, 0.0, 5.0) == (-0.1, 0.0, 0.3)
    assert s.torque_clamps == 2


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_output_latches_and_gives_zero(bad):
    s = Safety()
    assert s.clamp_force(0.1, bad, 0.0) == (0.0, 0.0, 0.0)
    assert s.faulted and s.fault_code == FAULT_CODES["bad_output"]
    assert "non-finite force" in s.fault
    s.clear()
    assert s.clamp_torque(0.0, 0.0, bad) == (0.0, 0.0, 0.0)
    assert s.faulted and "non-finite torque" in s.fault


def test_clamps_output_zero_while_faulted_and_resume_after_clear():
    s = Safety()
    s.latch(FAULT_CODES["internal"], "test fault")
    assert s.clamp_force(1.0, 0.0, 0.0) == (0.0, 0.0, 0.0)
    assert s.clamp_torque(0.1, 0.1, 0.1) == (0.0, 0.0, 0.0)
    assert s.clear() == "test fault"
    assert s.clamp_force(1.0, 0.0, 0.0) == (1.0, 0.0, 0.0)
    assert s.clamp_torque(0.1, 0.1, 0.1) == (0.1, 0.1, 0.1)


# -- latch ---------------------------------------------------------------------
def test_first_fault_wins_until_cleared():
    s = Safety()
    assert not s.faulted and s.fault is None and s.fault_code == 0 and s.fault_name == "none"
    s.check_state((0.1, 0, 0), (0, 0, 0))
    s.check_state((0.1, 0, 0), (0, 0, 0))
    assert s.latch(FAULT_CODES["velocity"], "first") is True
    assert s.latch(FAULT_CODES["workspace"], "second") is False
    assert s.faulted and s.fault == "first" and s.fault_code == FAULT_CODES["velocity"]
    assert s.fault_name == "velocity"
    assert s.fault_tick == 2 and s.fault_time is not None
    assert s.stats()["faults_latched"] == 1
    s.clear()
    assert not s.faulted and s.fault is None and s.fault_code == 0 and s.fault_tick is None
    assert s.latch(FAULT_CODES["workspace"], "third")
    assert s.fault == "third"


#: the fault codes of the state and of recordings (the file format): they never change
RECORDED_FAULT_CODES = {"none": 0, "user_callback": 1, "user_overrun": 2, "bad_user_force": 3,
                        "transport": 4, "link_lost": 5, "velocity": 6, "workspace": 7,
                        "internal": 8, "device": 9, "bad_output": 10}


def test_fault_kinds_are_an_int_enum_of_the_recorded_codes():
    assert {k.label: k.value for k in FaultKind} == RECORDED_FAULT_CODES
    assert dict(FAULT_CODES) == RECORDED_FAULT_CODES
    assert dict(FAULT_NAMES) == {c: n for n, c in RECORDED_FAULT_CODES.items()}
    assert all(type(c) is int for c in FAULT_CODES.values())
    with pytest.raises(TypeError):
        FAULT_CODES["velocity"] = 99          # derived from the enum: read-only
    assert FAULT_CODES["velocity"] == 6


def test_a_latched_fault_kind_shows_as_its_plain_code_and_name():
    s = Safety()
    assert s.latch(FaultKind.LINK_LOST, "gone")
    assert type(s.fault_code) is int and s.fault_code == 5 and s.fault_name == "link_lost"
    st = json.loads(json.dumps(s.stats()))
    assert st["fault_code"] == 5 and st["fault"] == "gone"
    s.clear()
    s.latch(0, "no kind given")               # 0 is no fault: it latches as internal
    assert s.fault_code == FaultKind.INTERNAL == 8 and s.fault_name == "internal"


# -- guards --------------------------------------------------------------------
def test_velocity_guard_latches_above_the_limit_only():
    s = Safety(max_velocity=1.0)
    assert s.check_state((0.1, 0.0, 0.0), (0.6, 0.0, 0.79))
    assert not s.faulted
    assert not s.check_state((0.1, 0.0, 0.0), (0.6, 0.0, 0.81))
    assert s.faulted and s.fault_code == FAULT_CODES["velocity"]
    assert "1.008 m/s exceeds 1.000 m/s" in s.fault
    assert s.velocity_trips == 1
    # latched: further checks report not-fine without re-latching
    assert not s.check_state((0.1, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert s.stats()["faults_latched"] == 1


def test_velocity_guard_catches_nan_velocity():
    s = Safety()
    assert not s.check_state((0.1, 0.0, 0.0), (float("nan"), 0.0, 0.0))
    assert s.fault_code == FAULT_CODES["velocity"]


def test_velocity_guard_can_be_switched_off():
    s = Safety(max_velocity=0)
    assert s.check_state((0.1, 0.0, 0.0), (50.0, 0.0, 0.0))


def test_limits_can_be_changed_at_run_time():
    s = Safety()
    s.max_velocity = 0.5
    assert not s.check_state((0.1, 0.0, 0.0), (0.0, 0.6, 0.0))
    s.max_force = 1.0
    s.clear()
    assert s.clamp_force(0.0, 3.0, 0.0) == (0.0, 1.0, 0.0)
    with pytest.raises(CommandError):
        s.max_force = float("nan")
    with pytest.raises(CommandError):
        s.max_velocity = -1.0


def test_sphere_workspace_latches_on_exit():
    ws = SphereWorkspace((0.1, 0.0, 0.0), 0.05)
    s = Safety(workspace=ws)
    assert s.check_state((0.14, 0.0, 0.0), (0, 0, 0))
    assert not s.check_state((0.16, 0.0, 0.0), (0, 0, 0))
    assert s.fault_code == FAULT_CODES["workspace"]
    assert "0.0100 m outside the sphere" in s.fault


def test_nominal_workspace_is_the_models_sphere_at_home():
    s = Safety(OMNI, workspace="nominal")
    home = OMNI.vendor_origin
    assert s.check_state(home, (0, 0, 0))
    assert s.check_state((home[0], home[1], home[2] + 0.099), (0, 0, 0))
    assert not s.check_state((home[0], home[1], home[2] + 0.101), (0, 0, 0))


def test_box_workspace_and_count_mode():
    ws = BoxWorkspace((0.0, -0.1, -0.1), (0.2, 0.1, 0.1))
    s = Safety(workspace=ws, workspace_action="count")
    path = [(0.1, 0, 0), (0.1, 0.2, 0), (0.1, 0.25, 0), (0.1, 0, 0), (-0.01, 0, 0), (0.1, 0, 0)]
    for p in path:
        assert s.check_state(p, (0, 0, 0))
    assert s.workspace_exits == 2 and not s.faulted
    latching = Safety(workspace=ws)
    assert not latching.check_state((0.1, 0.0, 0.11), (0, 0, 0))
    assert "outside the box" in latching.fault
    with pytest.raises(CommandError):
        BoxWorkspace((0, 0, 0), (0.1, 0.0, 0.1))
    with pytest.raises(CommandError):
        SphereWorkspace((0, 0, 0), 0.0)


# -- the user callback guard ----------------------------------------------------
def test_guard_user_passes_forces_and_none():
    s = Safety(user_budget_s=1.0)     # a budget no descheduled call overruns (the budget's tests are below)
    assert s.guard_user(lambda st: (0.1, 0.2, 0.3), None) == (0.1, 0.2, 0.3)
    assert s.guard_user(lambda st: np.array([1, 2, 3]), None) == (1.0, 2.0, 3.0)
    assert s.guard_user(lambda st: None, None) is None
    assert not s.faulted


def test_guard_user_exception_latches_with_type_and_message():
    s = Safety()

    def boom(state):
        raise ZeroDivisionError("tick went wrong")

    assert s.guard_user(boom, object()) is None
    assert s.faulted and s.fault_code == FAULT_CODES["user_callback"]
    assert s.fault == "on_tick raised ZeroDivisionError: tick went wrong"
    # latched: the callback is not called again
    calls = []
    assert s.guard_user(lambda st: calls.append(1), None) is None
    assert calls == []


@pytest.mark.parametrize("out", [(1.0, 2.0), "abc", (1.0, float("nan"), 0.0), 3.0, (1, 2, "x")])
def test_guard_user_bad_force_latches(out):
    s = Safety(user_budget_s=1.0)     # an overrun under load would drop the tick before the check
    assert s.guard_user(lambda st: out, None) is None
    assert s.fault_code == FAULT_CODES["bad_user_force"]


def test_overruns_drop_the_tick_and_latch_after_a_run_of_them():
    s = Safety(user_budget_s=0.0005, overrun_limit=3)
    assert s.check_overrun(400_000)
    assert not s.check_overrun(600_000)
    assert not s.check_overrun(600_000)
    assert s.check_overrun(100_000)           # a good tick resets the run
    assert not s.faulted
    assert not s.check_overrun(700_000)
    assert not s.check_overrun(700_000)
    assert not s.check_overrun(700_000)
    assert s.faulted and s.fault_code == FAULT_CODES["user_overrun"]
    assert "budget of 500 µs 3 ticks in a row" in s.fault
    assert s.user_overruns == 5


def test_slow_callback_through_guard_user_is_dropped():
    import time
    s = Safety(user_budget_s=0.0, overrun_limit=2)

    def slow(state):
        time.sleep(0.001)
        return (1.0, 0.0, 0.0)

    assert s.guard_user(slow, None) is None      # over a zero budget: force dropped
    assert not s.faulted
    assert s.guard_user(slow, None) is None
    assert s.fault_code == FAULT_CODES["user_overrun"]



def test_workspace_can_be_set_at_run_time():
    s = Safety()
    far = (1.0, 1.0, 1.0)
    assert s.check_state(far, (0, 0, 0))                 # no guard by default
    s.workspace = "nominal"
    assert isinstance(s.workspace, SphereWorkspace)
    assert not s.check_state(far, (0, 0, 0))
    assert s.fault_code == FAULT_CODES["workspace"]
    with pytest.raises(CommandError):
        s.workspace = 0.1
    with pytest.raises(CommandError):
        s.workspace = "everywhere"
    with pytest.raises(CommandError):
        s.workspace_action = "warn"
    s.clear()
    s.workspace = None
    assert s.check_state(far, (0, 0, 0))


def _reference_output(s: Safety, F, extra, J):
    fx, fy, fz = s.clamp_force(*F)
    Jm = np.array(J).reshape(3, 3)
    tau = Jm.T @ np.array([fx, fy, fz]) + np.array(extra)
    return (fx, fy, fz), s.clamp_torque(*tau)


@pytest.mark.parametrize("F, extra", [((1.0, -2.0, 0.5), (0.0, 0.01, -0.02)),     # inside every limit
                                      ((30.0, 0.0, -40.0), (0.0, 0.0, 0.0)),     # force clamped
                                      ((0.5, 0.5, 0.5), (5.0, -5.0, 0.1)),       # torque clamped
                                      ((80.0, 80.0, 80.0), (9.0, 9.0, -9.0))])   # both
def test_limit_output_is_the_force_clamp_then_jt_f_then_the_torque_clamp(F, extra):
    J = (0.01, 0.13, -0.02, 0.15, 0.0, 0.11, -0.03, 0.12, 0.09)
    ref, fresh = Safety(OMNI), Safety(OMNI)
    want_f, want_t = _reference_output(ref, F, extra, J)
    force, torque = list(F), [7.0, 7.0, 7.0]
    assert fresh.limit_output(force, extra, J, torque) is True
    assert force == pytest.approx(want_f, abs=1e-15) and torque == pytest.approx(want_t, abs=1e-15)
    assert (fresh.force_clamps, fresh.torque_clamps) == (ref.force_clamps, ref.torque_clamps)
    assert np.linalg.norm(force) <= OMNI.max_force + 1e-12
    assert all(abs(t) <= lim + 1e-15 for t, lim in zip(torque, OMNI.torque_limits))


@pytest.mark.parametrize("F, extra", [((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0)),
                                      ((0.0, 0.0, 0.0), (0.0, math.inf, 0.0))])
def test_limit_output_latches_on_non_finite_values_and_zeroes_both(F, extra):
    s = Safety(OMNI)
    force, torque = list(F), [1.0, 1.0, 1.0]
    assert s.limit_output(force, extra, (0.1,) * 9, torque) is False
    assert s.faulted and s.fault_code == FAULT_CODES["bad_output"]
    assert force == [0.0, 0.0, 0.0] and torque == [0.0, 0.0, 0.0]
    force = [1.0, 0.0, 0.0]                  # latched: zero until cleared
    assert s.limit_output(force, (0.0, 0.0, 0.0), (0.1,) * 9, torque) is False and force == [0.0] * 3


# -- the pipeline's latch: after any fault every tick writes a disabled, zero command ------------
def _disabled_and_zero(cmd):
    return cmd.enable is False and list(cmd.values) == [0.0, 0.0, 0.0]


@pytest.mark.slow    # the stand-in library is built with the C compiler
@pytest.mark.skipif(__import__("sys").platform == "win32", reason="the stand-in builds with a POSIX cc")
def test_a_callback_clock_fed_stale_samples_latches_link_lost_and_disables(standin_libpath):
    """The vendor scheduler calls the tick whether or not the device updated: 20 ticks in a row
    without a fresh sample latch ``link_lost``; fewer do not, and one fresh sample restarts the count."""
    from hapticbridge.openhaptics.standin import StandIn
    from hapticbridge.types import MotorCommand, RawSample
    si = StandIn(standin_libpath)
    si.reset()
    pose = (0.0, 0.5, 0.8)                       # vendor j0..j2 (rad)
    si.set_path(0, centre=pose, amp=(0.0, 0.0, 0.0), freq_hz=(0.0, 0.0, 0.0))
    try:
        with hb.open(f"openhaptics:?lib={standin_libpath}") as dev:
            assert dev.clock == "callback" and si.active_callbacks() == 0   # we are the scheduler here
            p, s, cmd = dev.pipeline, RawSample(), MotorCommand()
            s.joints[:] = pose
            s.seq, s.fresh = 1, True

            def tick(fresh):
                s.t += 0.001
                s.fresh = fresh
                if fresh:
                    s.seq += 1
                p.process(s, cmd)

            dev.servo_cf((0.5, 0.0, 0.0))
            tick(True)
            assert cmd.enable is True and any(v != 0.0 for v in cmd.values)
            for _ in range(19):                  # 19 stale ticks: still serving
                tick(False)
                assert dev.safety.fault is None and cmd.enable is True
            tick(True)                           # a fresh sample restarts the count
            for n in range(1, 21):
                tick(False)
                if n < 20:
                    assert dev.safety.fault is None and cmd.enable is True, n
            assert dev.safety.fault_code == FAULT_CODES["link_lost"]
            assert "no fresh sample for 20 ticks" in dev.state().fault
            assert _disabled_and_zero(cmd)
            for _ in range(5):                   # latched: fresh samples change nothing
                tick(True)
                assert _disabled_and_zero(cmd) and dev.safety.fault_code == FAULT_CODES["link_lost"]
    finally:
        si.reset()


def _nan_force(view):
    return (math.nan, 0.0, 0.0) if view.tick >= 300 else (0.2, 0.0, 0.0)


def _raises(view):
    if view.tick >= 300:
        raise RuntimeError("user bug")
    return (0.2, 0.0, 0.0)


@pytest.mark.parametrize("trigger, code", [("nan_force", "bad_user_force"), ("raises", "user_callback"),
                                           ("velocity", "velocity"), ("workspace", "workspace")])
def test_every_tick_after_a_latch_writes_enable_false_and_zero(trigger, code):
    """Not only on close: from the latching tick on, each command the transport gets is
    disabled with zero torque, while the controller and on_tick still ask for a force."""
    with hb.open("mock://?realtime=0&hand=none") as dev:
        seen = []
        p = dev.pipeline       # its command written (a tap gets the read-only view)
        dev.add_tap(lambda v: seen.append((v.tick, p.safety.faulted, p.cmd.enable,
                                           tuple(p.cmd.values))))
        dev.run(0.01)
        dev.hold()                               # the controller pushes against gravity
        dev.run(0.2)
        assert dev.safety.fault is None
        if trigger in ("nan_force", "raises"):
            dev.on_tick(_nan_force if trigger == "nan_force" else _raises)
        else:
            if trigger == "velocity":
                dev.safety.max_velocity = 0.1
            else:
                dev.safety.workspace = SphereWorkspace(dev.state().position, 0.003)
            dev.servo_cf((0.0, 0.0, 2.0))        # lifts the arm off the held pose
        dev.run(0.5)
        assert dev.safety.fault_code == FAULT_CODES[code], dev.safety.fault
        before = [r for r in seen if not r[1]]
        after = [r for r in seen if r[1]]
        assert len(before) > 10 and len(after) > 100
        assert any(r[2] and any(v != 0.0 for v in r[3]) for r in before)     # it was pushing
        bad = [r for r in after if r[2] or any(v != 0.0 for v in r[3])]
        assert bad == [], bad[:3]


# -- pinned by a mutation audit (each of these one-line changes passed every test before) ----------
def test_a_good_tick_restarts_the_overrun_run_and_clear_does_too():
    s = Safety(user_budget_s=0.0005, overrun_limit=3)
    assert not s.check_overrun(600_000) and not s.check_overrun(600_000)
    assert s.check_overrun(100_000)           # a good tick: the run starts again
    assert not s.check_overrun(600_000) and not s.check_overrun(600_000) and not s.faulted
    assert not s.check_overrun(600_000) and s.fault_code == FAULT_CODES["user_overrun"]
    s.clear()                                  # a cleared fault starts a new run too
    assert not s.check_overrun(600_000) and not s.check_overrun(600_000) and not s.faulted
    assert not s.check_overrun(600_000) and s.faulted


@pytest.mark.parametrize("joint", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_limit_output_clamps_a_joint_that_alone_is_over_its_limit(joint, sign):
    s = Safety(OMNI)
    extra = [0.0, 0.0, 0.0]
    extra[joint] = sign * 2.0 * OMNI.torque_limits[joint]
    force, torque = [0.1, 0.0, 0.0], [0.0, 0.0, 0.0]
    J = (0.01, 0.13, -0.02, 0.15, 0.0, 0.11, -0.03, 0.12, 0.09)
    assert s.limit_output(force, extra, J, torque) is True
    assert torque[joint] == sign * OMNI.torque_limits[joint] and s.torque_clamps == 1
    for i in range(3):
        if i != joint:
            assert torque[i] == pytest.approx(J[i] * 0.1, abs=1e-15)     # (Jᵀ·F)_i, F along x


def test_every_excursion_is_counted_also_after_a_clear_or_a_new_workspace():
    """The workspace guard counts excursions: leaving again after a clear, or being outside a
    newly set workspace, is a new one (and latches again)."""
    s = Safety(workspace=SphereWorkspace((0.0, 0.0, 0.0), 0.05))
    out = (0.1, 0.0, 0.0)
    assert not s.check_state(out, (0, 0, 0)) and s.workspace_exits == 1
    s.clear()
    assert not s.check_state(out, (0, 0, 0))                  # still outside: latched again
    assert s.faulted and s.workspace_exits == 2
    counting = Safety(workspace=SphereWorkspace((0.0, 0.0, 0.0), 0.05), workspace_action="count")
    assert counting.check_state(out, (0, 0, 0)) and counting.check_state(out, (0, 0, 0))
    assert counting.workspace_exits == 1                       # one excursion, two ticks
    counting.workspace = BoxWorkspace((0.2, 0.2, 0.2), (0.3, 0.3, 0.3))
    assert counting.check_state(out, (0, 0, 0)) and counting.workspace_exits == 2
