"""Fixtures shared across test modules, and the check of the ``slow`` marker."""
from __future__ import annotations

import os

import pytest
from hypothesis import settings

# CI (``CI`` set, as .ci/run does) replays a fixed set of examples, so a run on main
# never fails on an example nobody has seen; locally every run explores new ones
# (and the local example database keeps the failures it finds).
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "default"))


@pytest.fixture(scope="session")
def standin_libpath(tmp_path_factory):
    """The stand-in libHD, compiled once per test session with the system C compiler."""
    from hapticbridge.openhaptics.standin import build_standin
    return build_standin(tmp_path_factory.mktemp("libhd"))


# -- the slow marker: a test that starts a process (a CLI run, a servo or writer process, a
# compiler, a nested pytest) carries @pytest.mark.slow, so `-m "not slow"` is a quick run.
# Every process goes through subprocess's fork_exec or posix_spawn, multiprocessing's
# fork_exec, or os.fork: counted here. A test that started one, itself or through its
# function-scoped fixtures, without the marker is named at the end of the run (a note, not a
# failure: mark it). A module or session fixture's process (an emulator shared by a module,
# the stand-in libHD's compiler) is the module's, not its first user's.
_count = {"started": 0, "shared": 0}
_UNMARKED = "started a process without the slow marker"
_unmarked: set[str] = set()
_before = pytest.StashKey[int]()


def _counting(fn):
    def wrapper(*args, **kwargs):
        _count["started"] += 1
        return fn(*args, **kwargs)
    wrapper.__wrapped__ = fn   # type: ignore[attr-defined]
    return wrapper


def pytest_configure(config) -> None:
    import _posixsubprocess
    import subprocess
    for owner, name in ((subprocess, "_fork_exec"), (_posixsubprocess, "fork_exec"), (os, "fork"),
                        (os, "posix_spawn"), (os, "posix_spawnp")):
        fn = getattr(owner, name, None)
        if fn is not None and not hasattr(fn, "__wrapped__"):
            setattr(owner, name, _counting(fn))
    config.pluginmanager.register(_SlowCheck(), "hapticbridge-slow-check")


class _SlowCheck:
    """The hooks, as a plugin: a conftest's own hooks do not see session fixtures."""

    @staticmethod
    def own() -> int:
        """Processes started so far, less those of shared (module, session…) fixtures."""
        return _count["started"] - _count["shared"]

    @pytest.hookimpl(hookwrapper=True)
    def pytest_fixture_setup(self, fixturedef, request):
        before = _count["started"]
        yield
        if fixturedef.scope != "function":
            _count["shared"] += _count["started"] - before

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_setup(self, item):
        item.stash[_before] = self.own()
        yield

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_makereport(self, item, call):
        outcome = yield
        if (call.when == "teardown" and self.own() != item.stash.get(_before, self.own())
                and item.get_closest_marker("slow") is None):
            outcome.get_result().user_properties.append((_UNMARKED, True))   # (pytest-xdist: to the controller)

    def pytest_runtest_logreport(self, report) -> None:
        if report.when == "teardown" and any(p[0] == _UNMARKED for p in report.user_properties):
            _unmarked.add(report.nodeid)

    def pytest_terminal_summary(self, terminalreporter) -> None:
        if _unmarked:
            terminalreporter.write_sep("-", "tests that start a process without @pytest.mark.slow")
            for nodeid in sorted(_unmarked):
                terminalreporter.write_line(nodeid)
