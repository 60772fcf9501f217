"""The servo-thread view: on_tick's ServoView reads the tick and commands effective this tick
(or, with next_tick=True, from the next one), with the Device methods' checks; taps get a
read-only TickView, never the Pipeline; the facade's device time, simulator and exit registry."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import cleanup, device, process_device, types
from hapticbridge.pipeline import Pipeline
from hapticbridge.recording.layout import FIELDS

LOCKSTEP = "mock://?realtime=0&hand=none&tremor=0"


def _tick_forces(dev, fn, ticks=6):
    """Run ``ticks`` ticks with on_tick ``fn``; the force sent at each (tap)."""
    sent = []
    dev.add_tap(lambda v: sent.append((v.tick, tuple(v.force))))
    dev.on_tick(fn)
    dev.run(ticks * 0.001)
    return dict(sent)


def test_a_command_from_on_tick_is_effective_this_tick():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.01)
        first = dev.state().tick

        def fn(view):
            if view.tick == first + 2:
                view.servo_cf((0.0, 0.0, 1.0))
        sent = _tick_forces(dev, fn)
        assert sent[first + 2] == (0.0, 0.0, 0.0)          # before the command: free
        assert sent[first + 3] == (0.0, 0.0, 1.0)          # the commanding tick's own output
        assert dev.state().mode == "cf"


def test_next_tick_leaves_this_ticks_output_as_it_was():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.01)
        first = dev.state().tick

        def fn(view):
            if view.tick == first + 2:
                view.servo_cf((0.0, 0.0, 1.0), next_tick=True)
        sent = _tick_forces(dev, fn)
        assert sent[first + 3] == (0.0, 0.0, 0.0)
        assert sent[first + 4] == (0.0, 0.0, 1.0)


@pytest.mark.parametrize("call, args", [("servo_cf", ((math.nan, 0, 0),)), ("servo_jf", ("abc",)),
                                        ("servo_cp", ((0.5, 0.5, 0.5),)), ("servo_jp", ({1, 2, 3},))])
def test_view_commands_refuse_what_the_device_refuses(call, args):
    """The same error type and message as the Device method; nothing changes."""
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.01)
        with pytest.raises(hb.HapticBridgeError) as on_device:
            getattr(dev, call)(*args)
        got = []

        def fn(view):
            if not got:
                try:
                    getattr(view, call)(*args)
                    got.append(None)
                except hb.HapticBridgeError as exc:
                    got.append(exc)
        dev.on_tick(fn)
        dev.run(0.003)
        assert type(got[0]) is type(on_device.value) and str(got[0]) == str(on_device.value)
        assert dev.state().mode == "free" and dev.fault is None


def test_view_commands_refuse_while_faulted_and_unknown_options():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.01)
        got = []

        def fn(view):       # on_tick runs only unfaulted: a fault latched during it (another thread)
            dev.safety.latch(1, "a test fault")
            for call in (lambda: view.servo_cf((0, 0, 1)), lambda: view.servo_cp(view.position)):
                try:
                    call()
                except hb.FaultError as exc:
                    got.append(str(exc))
        dev.on_tick(fn)
        dev.run(0.001)
        assert len(got) == 2 and all("latched fault" in g for g in got)
        dev.on_tick(None)
        dev.clear_fault()
        errors = []

        def bad(view):
            try:
                view.servo_cp(view.position, bogus=1)
            except hb.CommandError as exc:
                errors.append(str(exc))
        dev.on_tick(bad)
        dev.run(0.001)
        assert errors and "unknown option(s) bogus" in errors[0]


def _cf_at_tick_20(view):
    if view.tick == 20:
        view.servo_cf((0.0, 0.0, 0.7))


@pytest.mark.slow
@pytest.mark.slow
def test_view_commands_in_process_mode_run_in_the_servo_process():
    with hb.open(LOCKSTEP, process=True) as dev:
        dev.on_tick(_cf_at_tick_20)
        dev.run(0.03)
        st = dev.state()
        assert st.mode == "cf" and st.fault is None
        np.testing.assert_allclose(st.force, (0.0, 0.0, 0.7))


def test_servo_cp_from_the_view_returns_the_target_and_holds_it():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.05)
        target = dev.measured_cp() + [0.01, 0.0, 0.0]
        used = []

        def fn(view):
            if not used:
                used.append(view.servo_cp(target))
        dev.on_tick(fn)
        dev.run(1.0)
        np.testing.assert_allclose(used[0], target)
        assert abs(dev.measured_cp() - target).max() < 0.001


def test_taps_get_a_read_only_view_of_the_tick_not_the_pipeline():
    with hb.open(LOCKSTEP) as dev:
        seen = []

        def tap(view):
            seen.append(view)
            assert not isinstance(view, Pipeline)
            for name in ("servo_cf", "servo_cp", "servo_jp", "servo_jf", "hold", "free",
                         "controller", "safety", "transport", "cmd"):
                assert not hasattr(view, name), name
        dev.add_tap(tap)
        dev.servo_cf((0.0, 0.0, 0.5))
        dev.run(0.02)
        assert dev.stats()["errors"] == 0
        v, st = seen[-1], dev.state()
        assert v.t == st.t and v.tick == st.tick and v.buttons == st.buttons and v.fault == st.fault
        assert v.mode == st.mode and v.fault_code == 0
        for name in ("q", "qd", "position", "velocity", "gimbal", "force", "torque", "raw", "orientation"):
            np.testing.assert_array_equal(np.asarray(getattr(v, name)), getattr(st, name), err_msg=name)


def test_on_tick_view_reads_what_the_state_says():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.01)
        rows = []
        dev.on_tick(lambda v: rows.append((v.t, v.tick, tuple(v.position), tuple(v.orientation), v.mode,
                                           v.fault)))
        dev.run(0.001)
        st = dev.state()
        t, tick, pos, quat, mode, fault = rows[-1]
        assert t == st.t and tick == st.tick - 1 and mode == st.mode and fault is None
        np.testing.assert_array_equal(pos, st.position)
        np.testing.assert_allclose(quat, st.orientation, atol=1e-15)


@pytest.mark.slow
@pytest.mark.slow
def test_device_time_and_simulator_through_the_facade():
    with hb.open(LOCKSTEP) as dev:
        dev.run(0.05)
        assert dev.time == dev.state().t
        np.testing.assert_allclose(dev.simulator.tip_position(), dev.measured_cp(), atol=2e-3)
    assert dev.time == dev.state().t          # a closed device keeps its reads
    with hb.open(LOCKSTEP, process=True) as pdev:
        pdev.run(0.05)
        assert pdev.time == pdev.state().t and pdev.simulator is None


def test_one_read_only_array_helper():
    assert device._ro is types._ro and process_device._ro is types._ro


@pytest.mark.slow
@pytest.mark.slow
def test_the_process_block_is_the_recorded_layout():
    """One list: the shared state block holds recording/layout.FIELDS (minus what the reads
    never return) in that order; process and thread mode read the same state."""
    names = [f.name for f in process_device._SHARED]
    assert names == [f.name for f in FIELDS if f.name not in process_device._NOT_SHARED]
    assert process_device._LAYOUT.size == 8 * (1 + sum(f.n for f in process_device._SHARED))
    url = "mock://?realtime=0&seed=4&hand=circle"
    with hb.open(url) as a, hb.open(url, process=True) as b:
        for d in (a, b):
            d.servo_cf((0.1, 0.0, 0.3))
            d.run(0.05)
        sa, sb = a.state(), b.state()
        for name in ("t", "tick", "buttons", "mode", "fault"):
            assert getattr(sa, name) == getattr(sb, name), name
        for name in ("q", "qd", "position", "velocity", "gimbal", "force", "torque", "raw", "orientation"):
            np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name), err_msg=name)


@pytest.mark.slow
@pytest.mark.slow
def test_one_exit_registry_closes_recordings_then_devices_then_transports():
    with hb.open(LOCKSTEP) as dev:
        assert any(d is dev for d in cleanup._live["device"])
    assert not any(d is dev for d in cleanup._live["device"])
    code = """if True:
        from hapticbridge import cleanup
        class Thing:
            def __init__(self, name): self.name = name
            def close(self): print(self.name, flush=True)
        things = [Thing(s) for s in ("transport", "device", "recording")]
        for t in things:
            cleanup.track(t, t.name, Thing.close)
        gone = Thing("closed"); cleanup.track(gone, "device", Thing.close); cleanup.untrack(gone)
        import hapticbridge as hb
        dev = hb.open("mock://?realtime=0")      # left open: closed at exit, force zeroed
        dev.servo_cf((0, 0, 1)); dev.run(0.01)
        import atexit
        atexit.register(lambda: print("device closed:", dev._closed, flush=True))
    """
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    # atexit is LIFO: the check registered last runs first (open), then the registry's stages
    assert out.stdout.split("\n")[:4] == ["device closed: False", "recording", "device", "transport"]
