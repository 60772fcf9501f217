"""Fixtures shared across test modules."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def standin_libpath(tmp_path_factory):
    """The stand-in libHD, compiled once per test session with the system C compiler."""
    from hapticbridge.openhaptics.standin import build_standin
    return build_standin(tmp_path_factory.mktemp("libhd"))
