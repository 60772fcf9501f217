"""Device and ProcessDevice implement one declared interface (hapticbridge.interface),
member for member with the same parameters, so that neither can drift from it."""
from __future__ import annotations

import inspect
import subprocess
import sys

import pytest

import hapticbridge as hb
from hapticbridge.device import Device
from hapticbridge.interface import MEMBERS, DeviceInterface
from hapticbridge.net.remote import RemoteDevice
from hapticbridge.process_device import ProcessDevice

#: public members beyond the interface, declared: thread mode's taps (a tap cannot cross
#: to the servo process), a remote device's taps on the received stream, and nothing else
EXTRAS = {Device: {"add_tap", "remove_tap", "add_input", "remove_input"}, ProcessDevice: set(), RemoteDevice: {"add_tap", "remove_tap"}}
#: instance attributes of the interface (not on the class)
ATTRIBUTES = {"model"}


def _parameters(fn) -> list[tuple]:
    """(name, kind, default) of each parameter after self: what a caller can pass."""
    params = list(inspect.signature(fn).parameters.values())[1:]
    return [(p.name, p.kind, p.default) for p in params]


def drift(cls: type) -> list[str]:
    """Every way ``cls`` differs from DeviceInterface (empty: it implements it)."""
    problems = []
    for name in MEMBERS:
        if name in ATTRIBUTES:
            continue
        want, got = inspect.getattr_static(DeviceInterface, name), inspect.getattr_static(cls, name, None)
        if got is None:
            problems.append(f"{cls.__name__} lacks {name}")
        elif isinstance(want, property) != isinstance(got, property):
            problems.append(f"{cls.__name__}.{name}: property {isinstance(got, property)}, "
                            f"the interface {isinstance(want, property)}")
        elif not isinstance(want, property) and _parameters(want) != _parameters(got):
            problems.append(f"{cls.__name__}.{name}{inspect.signature(got)} != "
                            f"interface {inspect.signature(want)}")
    public = {n for n in dir(cls) if not n.startswith("_")}
    undeclared = public - set(MEMBERS) - EXTRAS.get(cls, set())
    problems += [f"{cls.__name__}.{n} is public but not in the interface" for n in sorted(undeclared)]
    return problems


@pytest.mark.parametrize("cls", [Device, ProcessDevice, RemoteDevice])
def test_each_implementation_matches_the_interface(cls):
    assert drift(cls) == []


def test_the_check_catches_a_drift():
    """A changed default, a renamed parameter, a missing member, an undeclared method."""
    class Drifted(Device):
        def servo_cp(self, position, stiffness=None, damping=None, clamp=True, **options):  # clamp default
            pass

        def servo_jf(self, tau):      # renamed parameter
            pass

        def extra_call(self):         # not declared
            pass
    problems = drift(Drifted)
    assert any("servo_cp" in p for p in problems) and any("servo_jf" in p for p in problems)
    assert any("extra_call" in p for p in problems)

    class Lacking:
        pass
    assert len(drift(Lacking)) == len(MEMBERS) - len(ATTRIBUTES)


@pytest.mark.slow
@pytest.mark.slow
def test_both_modes_are_device_interfaces_with_a_model():
    with hb.open("mock://?realtime=0") as dev:
        assert isinstance(dev, DeviceInterface) and isinstance(dev, hb.Device)
        assert dev.model is hb.OMNI
    with hb.open("mock://?realtime=0", process=True) as pdev:
        assert isinstance(pdev, DeviceInterface)
        assert pdev.model == hb.OMNI            # resolved (it was None unless passed)


def test_open_has_the_full_keyword_signature():
    names = ["url", "model", "calibration", "rate_hz", "estimator", "rt", "cpu", "process",
             "max_force", "start_timeout", "unknown"]
    from hapticbridge.device import open_device
    for fn in (hb.open, open_device):
        params = inspect.signature(fn).parameters
        assert list(params) == names
        assert all(params[n].kind is inspect.Parameter.KEYWORD_ONLY for n in names[1:-1])
        assert params["unknown"].kind is inspect.Parameter.VAR_KEYWORD   # typed NoReturn: takes nothing
    with pytest.raises(hb.CommandError, match="unknown option"):
        hb.open("mock://?realtime=0", bogus=1)
    with pytest.raises(hb.CommandError, match="start_timeout"):
        hb.open("mock://?realtime=0", start_timeout=5.0)       # process mode's only


@pytest.mark.slow
def test_device_and_the_views_are_exported_without_importing_the_device_at_import():
    assert hb.Device is Device and hb.DeviceInterface is DeviceInterface
    from hapticbridge.view import ServoView, TickView
    assert hb.ServoView is ServoView and hb.TickView is TickView
    code = "import sys, hapticbridge; print('hapticbridge.device' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr


@pytest.mark.slow
def test_the_command_limits_are_one_facade_call_in_thread_and_process_mode():
    """The teleop leader and follower read the device's limits through the facade (they
    reached into dev.controller and dev.safety, which a ProcessDevice does not have)."""
    with hb.open("mock://?realtime=0", max_force=2.0) as dev:
        here = dev.limits
    with hb.open("mock://?realtime=0", max_force=2.0, process=True) as dev:
        there = dev.limits
    assert here == there and isinstance(there, hb.Limits)
    assert here.max_force == 2.0 and here.max_stiffness > 0.0 and here.max_damping > 0.0
