"""A device-clocked URL's ``rate=`` is the servo rate too: the servo loop ticks once a frame, so
its period (the estimator's and controller's dt, the miss count) must be the stream's."""
from __future__ import annotations

import pytest

import hapticbridge as hb

pytestmark = pytest.mark.slow   # the firmware emulator in a child process

LOADED = "watchdog_ms=100&link_timeout=0.25"     # the README's options for a busy machine


def test_a_firmware_streams_rate_is_the_servo_rate():
    with hb.emulate("pty") as emu:
        with hb.open(f"{emu.url}?rate=500&{LOADED}") as dev:
            assert dev.rate_hz == 500.0 and dev.period == 0.002
            assert dev.transport.config_ack.rate_hz == 500       # what the firmware agreed to
            st = dev.run(0.1)
            assert st.fault is None
        with pytest.raises(hb.URLError, match="differs from the servo rate 1000 Hz"):
            hb.open(f"{emu.url}?rate=500&{LOADED}", rate_hz=1000)   # two rates: which one?
        with hb.open(f"{emu.url}?{LOADED}") as dev:               # no rate=: 1 kHz as before
            assert dev.rate_hz == 1000.0 and dev.transport.config_ack.rate_hz == 1000
