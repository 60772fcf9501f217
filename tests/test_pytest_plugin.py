"""The pytest plugin, exercised the way a user's suite uses it (pytester runs real pytest)."""
from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.slow   # nested pytest runs (pytester, in subprocesses)

#: the nested runs' options: no cache, and no hypothesis plugin (nothing here uses it; its import
#: is 0.6 s of every nested run)
NESTED = ("-q", "-p", "no:cacheprovider", "-p", "no:hypothesispytest")

pytest_plugins = ["pytester"]

USER_SUITE = '''
import numpy as np
import pytest
from hapticbridge.testing import (assert_force_below, assert_force_follows, assert_no_missed_ticks,
                                  assert_outside, plane)

WALL_Z = 0.0

def wall(view):
    pen = WALL_Z - view.position[2]
    return (0.0, 0.0, 700.0 * pen) if pen > 0 else None

def test_wall_keeps_the_stylus_out(omni):
    omni.move_to((0.15, 0.0, 0.02), settle=0.3)
    omni.on_tick(wall)
    omni.follow([0.0, 0.5], [(0.15, 0.0, 0.02), (0.15, 0.0, -0.01)])
    with omni.trace() as tr:
        omni.run(1.0)
    # hand spring 200 N/m, 3 cm below the wall → ~6.7 mm into a 700 N/m wall at most
    assert_outside(tr, plane((0, 0, WALL_Z), (0, 0, 1)), tolerance=0.008)
    assert_force_below(tr, omni.model.max_force + 1e-9)
    assert_no_missed_ticks(tr)

def test_force_profile(omni):
    omni.run(0.05)
    omni.servo_cf([0.0, 0.0, 0.5])
    with omni.trace() as tr:
        omni.run(0.2)
    assert_force_follows(tr, lambda t: (0.0, 0.0, 0.5), tolerance=1e-9)

def test_buttons_and_twist(omni):
    omni.push_button(2)
    assert omni.run(0.01).buttons & 2
    omni.release_button(2)
    assert not omni.run(0.01).buttons & 2
    omni.move_to(omni.measured_cp())
    omni.twist(6.0, 0.4, 0.3)
    st = omni.run(0.1)
    assert abs(st.gimbal[0] - 6.0) < 0.01

def test_press_moves_down(omni):
    z0 = omni.run(0.05).position[2]
    omni.press(1.0, (0, 0, -1))
    assert omni.run(0.3).position[2] < z0 - 0.005

def test_realtime(omni_realtime):
    st = omni_realtime.run(0.2)
    assert st.t >= 0.19 and omni_realtime.stats()["ticks"] > 0

def test_leader_and_follower(omni_factory):
    leader, follower = omni_factory("leader"), omni_factory("follower")
    leader.circle(leader.run(0.01).position, 0.02)
    leader.run(0.3)
    follower.servo_cp(leader.measured_cp())
    follower.run(1.0)
    assert np.linalg.norm(follower.measured_cp() - leader.measured_cp()) < 0.002
    assert leader.seed != follower.seed

def test_emulator(omni_emulator):
    dev = omni_emulator.device
    st = dev.run(0.2)
    assert st.t >= 0.2 - 1e-3 and st.tick > 0 and st.fault is None   # how many ticks: the machine's load
    assert omni_emulator.url.startswith("serial:")
    lost = dev.transport.lost
    omni_emulator.emulator.inject("drop", n=5)
    dev.run(0.1)
    assert dev.transport.lost - lost >= 5          # the fault-injection handle reaches the firmware
    assert omni_emulator.emulator.status()["commands"] > 0
'''


def test_a_user_suite_using_every_fixture_passes(pytester):
    pytester.makepyfile(test_user=USER_SUITE)
    result = pytester.runpytest_subprocess(*NESTED)
    result.assert_outcomes(passed=7)


def test_a_wrong_user_test_fails_with_the_helpers_message(pytester):
    pytester.makepyfile(test_wrong='''
from hapticbridge.testing import assert_force_below, assert_outside, plane

def test_too_much_force(omni):
    omni.run(0.02)
    omni.servo_cf([0.0, 0.0, 2.5])
    with omni.trace() as tr:
        omni.run(0.1)
    assert_force_below(tr, 1.0)

def test_asks_for_more_than_the_device_gives(omni):
    omni.run(0.02)
    omni.servo_cf([0.0, 0.0, 10.0])       # clamped to 3.3 N on the way out
    with omni.trace() as tr:
        omni.run(0.05)
    assert_force_below(tr, 3.3)

def test_goes_through_the_floor(omni):
    omni.press(2.0, (0, 0, -1))
    with omni.trace() as tr:
        omni.run(0.5)
    assert_outside(tr, plane((0, 0, omni.measured_cp()[2] + 0.01), (0, 0, 1)))
''')
    result = pytester.runpytest_subprocess(*NESTED)
    result.assert_outcomes(failed=3)
    result.stdout.fnmatch_lines(["*the force requested reached 2.500 N > 1.000 N at t = *",
                                 "*the force requested reached 10.000 N > 3.300 N*",
                                 "*mm into plane through*"])


def test_teardown_after_a_failing_test_leaves_zero_force(pytester):
    pytester.makepyfile(test_fail='''
import hapticbridge.testing as t
KEEP = []

def test_fails_with_force_on(omni):
    omni.run(0.02)
    omni.servo_cf([0.0, 0.0, 2.0])
    omni.run(0.05)
    KEEP.append(omni)
    assert any(abs(v) > 0 for v in omni.transport.last_command_values)
    raise RuntimeError("the application under test crashed")

def test_after():
    dev = KEEP[0].device
    assert dev.transport.last_command_enabled is False
    assert all(v == 0.0 for v in dev.transport.last_command_values)
    assert dev.transport.sim.applied_torque == (0.0, 0.0, 0.0)
''')
    result = pytester.runpytest_subprocess(*NESTED)
    result.assert_outcomes(failed=1, passed=1)
    result.stdout.fnmatch_lines(["*the application under test crashed*"])


SEEDED = '''
import json, os
def test_trace(omni):
    omni.circle(omni.run(0.01).position, 0.02, freq=1.0)
    st = omni.run(0.5)
    with open(os.environ["OUT"], "w") as f:
        json.dump({"p": st.position.tolist(), "q": st.q.tolist(), "g": st.gimbal.tolist()}, f)
'''


def test_the_seed_option_makes_two_runs_identical(pytester, monkeypatch):
    pytester.makepyfile(test_seeded=SEEDED)
    outs = []
    for i, seed in enumerate((5, 5, 6)):
        out = pytester.path / f"out{i}.json"
        monkeypatch.setenv("OUT", str(out))
        pytester.runpytest_subprocess(*NESTED, f"--omni-seed={seed}").assert_outcomes(passed=1)
        outs.append(json.loads(out.read_text()))
    assert outs[0] == outs[1]
    assert outs[0] != outs[2]


def test_omni_url_runs_against_another_device_and_skips_lockstep_only_tests(pytester):
    pytester.makepyfile(test_url='''
import pytest

def test_works_on_any_device(omni):
    assert omni.run(0.05).t > 0

@pytest.mark.omni_lockstep
def test_lockstep_only(omni):
    omni.run(0.01)

def test_scripting(omni):
    omni.press(1.0)
''')
    result = pytester.runpytest_subprocess(*NESTED, "-rs", "--omni-url=mock://?seed=1")
    # mock:// on the wall clock is simulated, so scripting still works there
    result.assert_outcomes(passed=2, skipped=1)
    result.stdout.fnmatch_lines(["*needs the lock-step simulated OMNI; --omni-url=mock://?seed=1*"])


def test_the_plugin_can_be_turned_off(pytester):
    pytester.makepyfile(test_off='''
def test_uses_omni(omni):
    pass
''')
    result = pytester.runpytest_subprocess(*NESTED, "-p", "no:hapticbridge")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(["*fixture 'omni' not found*"])


def test_the_readme_example_passes(pytester):
    from pathlib import Path
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = readme.split("<!-- example: user test -->", 1)[1].split("<!-- end example -->", 1)[0]
    code = block.split("```python", 1)[1].split("```", 1)[0]
    pytester.makepyfile(test_my_floor=code)
    pytester.runpytest_subprocess(*NESTED).assert_outcomes(passed=1)
    # and it can fail: without the application's floor the pen goes through
    pytester.makepyfile(test_my_floor=code.replace("omni.on_tick(floor)", "pass"))
    result = pytester.runpytest_subprocess(*NESTED)
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*mm into plane through (0.0, 0.0, 0.05) with normal (0.0, 0.0, 1.0)*"])


def test_teardown_fails_when_the_device_leaves_force_on(pytester):
    pytester.makepyfile(test_leak='''
def test_forgets_to_zero(omni):
    omni.run(0.02)
    omni.servo_cf([0.0, 0.0, 1.0])
    omni.run(0.02)
    omni.device.pipeline.zero_output = lambda: None     # a broken close path
    omni.device.stop = lambda: None
''')
    result = pytester.runpytest_subprocess(*NESTED)
    result.assert_outcomes(passed=1, errors=1)
    result.stdout.fnmatch_lines(["*the motors were left at*"])
