"""pytest plugin: device fixtures for testing applications without the hardware.

Registered through the ``pytest11`` entry point as ``hapticbridge``, so
installing hapticbridge makes the fixtures available; ``-p no:hapticbridge``
turns them off.

Fixtures: ``omni`` (a lock-step simulated OMNI, deterministic, closed per
test with zero force checked at teardown), ``omni_realtime`` (the simulated
OMNI on the wall clock, its servo thread running from the start of the
test), ``omni_emulator`` (the firmware emulator served on
a pseudo-terminal, with its fault-injection handle), ``omni_factory``
(several devices, e.g. a leader and a follower).

Options: ``--omni-seed N`` (the simulation seed; same seed, same run) and
``--omni-url URL`` (run the ``omni`` tests against that device instead; tests
marked ``omni_lockstep`` or scripting the hand are skipped with the reason).
"""
from __future__ import annotations

from typing import Any, Callable, Iterator, List

import pytest

from .testing import SimulatedOmniHarness, assert_zero_output

EMULATOR_WATCHDOG_MS = 1000
EMULATOR_LINK_TIMEOUT = 1.0
LOCKSTEP_REASON = "needs the lock-step simulated OMNI; --omni-url={url} is a real device"


def pytest_addoption(parser) -> None:
    group = parser.getgroup("hapticbridge", "hapticbridge device fixtures")
    group.addoption("--omni-seed", type=int, default=0,
                    help="seed of the simulated OMNI used by the omni fixtures (default 0)")
    group.addoption("--omni-url", default=None,
                    help="run the `omni` fixture against this device URL instead of the simulation; "
                         "tests marked omni_lockstep are skipped")


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "omni_lockstep: the test needs the lock-step simulated OMNI "
                                       "(skipped when --omni-url names another device)")


def _real_url(request):
    return request.config.getoption("--omni-url")


def _teardown(harness: SimulatedOmniHarness) -> None:
    harness.close()
    assert_zero_output(harness.device)


@pytest.fixture
def omni(request) -> Iterator[SimulatedOmniHarness]:
    """A lock-step simulated OMNI (virtual time, deterministic for ``--omni-seed``).

    ``omni.run(0.5)`` advances 0.5 s of device time without sleeping; the
    stylus is scripted with ``move_to``, ``follow``, ``circle``, ``press``,
    ``push_button``/``release_button``/``click``, ``twist``, ``release``.
    Zero force is checked after the test, also when it failed."""
    url = _real_url(request)
    if url and request.node.get_closest_marker("omni_lockstep"):
        pytest.skip(LOCKSTEP_REASON.format(url=url))
    harness = SimulatedOmniHarness(seed=request.config.getoption("--omni-seed"), url=url)
    if url:  # scripting a real device skips the test, saying why
        harness.on_not_simulated = lambda msg: pytest.skip(f"{msg} ({LOCKSTEP_REASON.format(url=url)})")
    try:
        yield harness
    finally:
        _teardown(harness)


@pytest.fixture
def omni_realtime(request) -> Iterator[SimulatedOmniHarness]:
    """The simulated OMNI on the wall clock: a real 1 kHz servo thread, already running
    when the test begins (``run(s)`` waits s of device time; ``stop()`` pauses it)."""
    seed = request.config.getoption("--omni-seed")
    harness = SimulatedOmniHarness(seed=seed, url=f"mock://?seed={seed}&hand=none")
    try:
        harness.device.start()
        yield harness
    finally:
        _teardown(harness)


@pytest.fixture
def omni_factory(request: pytest.FixtureRequest) -> Iterator[Callable[..., SimulatedOmniHarness]]:
    """Make several devices: ``leader = omni_factory("leader")``; each gets its own seed
    (derived from ``--omni-seed`` and its name) and is closed, zero force checked, at teardown."""
    base = request.config.getoption("--omni-seed")
    made: list[SimulatedOmniHarness] = []

    def make(name: str = "", *, realtime: bool = False, **options: Any) -> SimulatedOmniHarness:
        seed = base * 1000 + len(made)
        url = f"mock://?seed={seed}&hand=none" + ("" if realtime else "&realtime=0")
        h = SimulatedOmniHarness(seed=seed, url=url, **options)
        h.name = name or f"omni{len(made)}"
        made.append(h)
        return h

    try:
        yield make
    finally:
        errors: List[str] = []
        for h in made:
            try:
                _teardown(h)
            except AssertionError as exc:
                errors.append(f"{h.name}: {exc}")
        if errors:
            raise AssertionError("; ".join(errors))


@pytest.fixture
def omni_emulator(request):
    """The firmware emulator on a real pseudo-terminal, and a device connected to it.

    Yields an object with ``.device`` (the opened Device over ``serial:``),
    ``.emulator`` (the running emulator: ``inject("drop"|"corrupt"|"delay"|"stall"|
    "reboot"|"unplug", ...)``, ``status()``) and ``.url``."""
    import hapticbridge as hb
    from .sim.emulator import emulate

    class _Pair:
        pass

    seed = request.config.getoption("--omni-seed")
    # the firmware runs in its own process; watchdog and link timeout are relaxed from the
    # hardware defaults (10 ms, 20 ms) so that a loaded CI machine does not trip them (at 100 ms
    # and 0.25 s, a clean-clone CI run beside a CPU burner tripped the firmware's watchdog once:
    # the host stalled that long among two test workers, a nested pytest and the burner)
    with emulate("pty", seed=seed, watchdog_ms=EMULATOR_WATCHDOG_MS) as em:
        pair = _Pair()
        pair.emulator = em
        pair.url = f"{em.url}?watchdog_ms={EMULATOR_WATCHDOG_MS}&link_timeout={EMULATOR_LINK_TIMEOUT}"
        pair.device = hb.open(pair.url)
        try:
            yield pair
        finally:
            pair.device.close()
            torque = em.status()["applied_torque"]
            if any(t != 0.0 for t in torque):
                raise AssertionError(f"the emulated motors were left at {torque} N·m, not zero")
