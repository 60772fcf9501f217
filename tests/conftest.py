"""Fixtures shared across test modules."""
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
