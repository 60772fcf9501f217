"""The ``omni_realtime`` fixture is what the README's table says: a real 1 kHz servo thread,
already running when the test begins (unlike ``omni``, whose time moves only in ``run``)."""
from __future__ import annotations

import time


def test_the_realtime_fixture_ticks_before_the_test_calls_run_or_start(omni_realtime):
    t0 = omni_realtime.state().tick
    deadline = time.monotonic() + 10.0          # a generous bound: any machine load passes it
    while omni_realtime.state().tick == t0:
        assert time.monotonic() < deadline, "omni_realtime: no servo tick in 10 s without run()/start()"
        time.sleep(0.005)
    assert omni_realtime.clock == "host" and not omni_realtime.lockstep
    st = omni_realtime.run(0.05)                # run() still waits device time on the running loop
    assert st.fault is None
