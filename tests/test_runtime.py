"""Runtime settings (runtime.py): the PM QoS request, the reference-counted process-wide
settings, scheduling reports; and that servo.py still exports every name it had."""
from __future__ import annotations

import gc
import os
import sys

import pytest

from hapticbridge import runtime, servo
from hapticbridge.runtime import (CpuLatencyRequest, apply_scheduling, current_sched_name, fast_switching,
                                  sched_name)

# -- PM QoS latency request (never the real device in tests: a file stands in) ----------

def test_cpu_latency_request_writes_the_value_and_closes(tmp_path, monkeypatch):
    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    monkeypatch.setattr(CpuLatencyRequest, "PATH", str(target))
    req = CpuLatencyRequest(0)
    with req:
        assert req.active and req.error is None
    assert not req.active
    assert int.from_bytes(target.read_bytes(), sys.byteorder, signed=True) == 0
    req.close()                                # idempotent



def test_the_servo_module_re_exports_the_runtime_settings():
    for name in ("CpuLatencyRequest", "fast_switching", "request_short_slice", "SHORT_SLICE_NS",
                 "_set_timer_slack", "_sched_name", "_SETTINGS", "_ProcessSettings"):
        assert getattr(servo, name) is getattr(runtime, name)


def test_fast_switching_shares_the_switch_interval_and_leaves_the_gc_alone():
    old = sys.getswitchinterval()
    gc_on = gc.isenabled()
    with fast_switching(1e-4):
        assert sys.getswitchinterval() <= 1e-4 and gc.isenabled() == gc_on
        with fast_switching(1e-4):
            pass
        assert sys.getswitchinterval() <= 1e-4          # the outer one still holds it
    assert sys.getswitchinterval() == old


def test_process_settings_freeze_the_gc_until_the_last_user_leaves():
    settings = runtime._ProcessSettings()
    old = sys.getswitchinterval()
    gc_on = gc.isenabled()
    settings.enter(1e-4)
    settings.enter(None)
    try:
        assert not gc.isenabled() and settings.users == 2
        settings.exit()
        assert not gc.isenabled() and sys.getswitchinterval() <= 1e-4
    finally:
        settings.exit()
    assert gc.isenabled() == gc_on and sys.getswitchinterval() == old and settings.users == 0


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity here")
def test_apply_scheduling_reports_a_refusal_and_keeps_the_thread_as_it_was():
    before = os.sched_getaffinity(0)
    info = apply_scheduling(cpu=4095)
    assert "CPU 4095" in info["rt_error"] and os.sched_getaffinity(0) == before
    assert info["cpu"] == sorted(before) and info["sched"] == current_sched_name()
    assert info["pm_qos"] is False


def test_apply_scheduling_with_nothing_asked_reports_no_error():
    info = apply_scheduling()
    assert info["rt_error"] is None and set(info) == {"sched", "cpu", "rt_error", "pm_qos"}


def test_sched_names():
    if hasattr(os, "SCHED_FIFO"):
        assert sched_name(os.SCHED_FIFO) == "SCHED_FIFO"
    assert sched_name(12345) == "12345"
