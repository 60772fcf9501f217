"""Recording end to end on the simulated OMNI: every tick, crash safety, full disk."""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import record
from hapticbridge.record import RecordingError


@pytest.mark.slow
def test_lockstep_recording_holds_every_tick_equal_to_state(tmp_path):
    path = tmp_path / "s.mcap"
    states = []
    with hb.open("mock://?realtime=0&hand=circle") as dev:
        dev.run(0.01)
        dev.servo_cf([0.0, 0.0, 0.3])
        with dev.record(path) as rec:
            for _ in range(30_000):                      # 30 s of device time, tick by tick
                dev.run(0.001)
                states.append(dev.state())
        assert rec.summary["saved"] == 30_000 and rec.summary["dropped"] == 0
    r = record.load(path)
    assert not r.truncated and len(r) == 30_000
    assert r.tick.tolist() == [s.tick for s in states]
    assert np.all(np.diff(r.tick) == 1) and np.all(np.diff(r.sequence) == 1) and r.gaps == 0
    for name, attr in (("q", "q"), ("qd", "qd"), ("position", "position"), ("velocity", "velocity"),
                       ("gimbal", "gimbal"), ("orientation", "orientation"), ("force", "force"),
                       ("torque", "torque"), ("raw", "raw")):
        np.testing.assert_array_equal(getattr(r, name), np.array([getattr(s, attr) for s in states]), name)
    np.testing.assert_array_equal(r.t, [s.t for s in states])
    np.testing.assert_array_equal(r.buttons, [s.buttons for s in states])
    assert np.all(r.fault_code == 0)
    assert np.all(np.diff(r.log_time) > 0) and np.all(np.diff(r.host_t) > 0)
    meta = r.metadata
    assert meta["device"]["url"] == "mock://?realtime=0&hand=circle"
    assert meta["device"]["servo_rate_hz"] == 1000.0 and meta["device"]["joint_units"] == "counts"
    assert meta["model"]["name"] == "OMNI" and meta["model"]["l1"] == hb.OMNI.l1
    assert meta["calibration"]["calibration"]["joint_units"] == "counts"
    assert meta["servo_timing"]["ticks"] >= 30_000
    assert meta["recording"]["ticks_saved"] == 30_000 and meta["recording"]["ticks_dropped"] == 0


@pytest.mark.slow
def test_foxglove_topics_and_the_standard_reader(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    path = tmp_path / "s.mcap"
    with hb.open("mock://?realtime=0") as dev, dev.record(path, viz_every=5):
        dev.run(1.0)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        counts = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        tf = [dm for _, _, _, dm in reader.iter_decoded_messages(topics=["/tf"])]
    assert counts == {"/omni/state": 1000, "/omni/pose": 200, "/tf": 200, "/omni/joints": 200}
    assert schemas == {"/omni/state": "hapticbridge.OmniState", "/omni/pose": "foxglove.PoseInFrame",
                       "/tf": "foxglove.FrameTransform", "/omni/joints": "foxglove.JointStates"}
    assert (tf[0].parent_frame_id, tf[0].child_frame_id) == ("base", "stylus")
    r = record.load(path)
    last = r.position[r.tick % 5 == 0][-1]
    assert [tf[-1].translation.x, tf[-1].translation.y, tf[-1].translation.z] == last.tolist()


def _shared_memory_of(pid: int) -> set[str]:
    """The /dev/shm files process ``pid`` maps (its recording ring)."""
    try:
        with open(f"/proc/{pid}/maps") as f:
            files = [ln.split(None, 5)[-1].strip() for ln in f]
    except OSError:
        return set()
    return {name for name in files if name.startswith("/dev/shm/psm_")}


@pytest.mark.slow
def test_sigkill_leaves_a_readable_file_missing_at_most_the_last_second(tmp_path):
    path = tmp_path / "k.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "hapticbridge", "record", "mock://", "-o", str(path),
                             "--duration", "60"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            start_new_session=True, text=True)
    try:
        reported, lines = 0, 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            if "ticks=" in line:
                lines += 1
                reported = int(line.split("ticks=")[1].split()[0])
                if lines >= 3 and reported > 1500:
                    break
        assert reported > 1500, "the recording did not make progress"
    finally:
        rings = _shared_memory_of(proc.pid)      # its ring, not another test's (pytest-xdist)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)      # the CLI process and its writer process
        proc.wait()
        proc.stderr.close()
        # SIGKILL to every process involved leaves nobody to free the ring: the test does
        for ring in rings:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(ring)
    r = record.load(path)
    assert r.truncated
    assert r.gaps == 0 and r.tick[0] == r.tick.min()
    assert len(r) >= reported - 1000, f"lost {reported - len(r)} ticks of {reported} (more than 1 s)"
    # and the mcap library's own reader gets the same complete chunks
    from mcap.reader import NonSeekingReader
    got = 0
    with open(path, "rb") as f:
        try:
            for _, ch, _ in NonSeekingReader(f).iter_messages(topics=["/omni/state"], log_time_order=False):
                got += 1
        except Exception:  # noqa: BLE001 - the torn last chunk
            pass
    assert got == len(r)
    # recover() turns it into a complete file that the seeking reader indexes
    from mcap.reader import make_reader
    info = record.recover(path, tmp_path / "k-fixed.mcap")
    assert info["truncated"] and info["channels"] == 4
    with open(tmp_path / "k-fixed.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    state_id = next(c.id for c in summary.channels.values() if c.topic == "/omni/state")
    assert summary.statistics.channel_message_counts[state_id] == len(r)
    fixed = record.load(tmp_path / "k-fixed.mcap")
    assert not fixed.truncated and np.array_equal(fixed.position, r.position)
    assert fixed.metadata["device"] == r.metadata["device"]


@pytest.mark.slow
def test_a_failing_disk_stops_the_recording_not_the_servo_loop(tmp_path):
    with hb.open("mock://?realtime=0") as dev:
        rec = dev.record(tmp_path / "f.mcap", max_file_bytes=60_000)
        rec.start()
        tap = rec._tap
        assert tap in dev.pipeline.taps
        dev.servo_cf([0.0, 0.0, 0.5])
        while not rec.poll().get("error"):
            dev.run(0.5)
            assert dev.pipeline.t < 300, "the size limit was never hit"
        assert "file size limit" in rec.error
        before = dev.state()
        after = dev.run(1.0)                      # the loop goes on, the force stays what was asked
        assert after.tick == before.tick + 1000 and after.fault is None
        np.testing.assert_allclose(after.force, [0.0, 0.0, 0.5])
        assert tap not in dev.pipeline.taps       # detached from the servo loop on the error
        with pytest.raises(RecordingError, match="file size limit"):
            rec.stop()


@pytest.mark.slow
def test_no_space_left_is_a_clear_error_at_start():
    with hb.open("mock://?realtime=0") as dev:
        with pytest.raises(RecordingError, match="disk full"):
            with dev.record("/dev/full"):
                dev.run(1.0)
        assert dev.run(0.1).fault is None


@pytest.mark.slow
def test_a_device_file_is_not_locked_against_another_recording():
    """/dev/null is no file a second recording could tear: two recordings to it at once both
    run (a regular file is still locked: test_cli_recording)."""
    with hb.open("mock://?realtime=0") as a, hb.open("mock://?realtime=0") as b:
        with a.record("/dev/null") as first, b.record("/dev/null") as second:
            a.run(0.2)
            b.run(0.2)
        assert first.summary["ticks"] > 0 and second.summary["ticks"] > 0


def test_bad_paths_and_options_are_refused(tmp_path):
    with hb.open("mock://?realtime=0") as dev:
        with pytest.raises(RecordingError, match="directory"):
            dev.record(tmp_path)
        with pytest.raises(RecordingError, match="cannot write|No such file"):
            dev.record(tmp_path / "no" / "such" / "dir.mcap").start()
        with pytest.raises(ValueError, match="flush_interval"):
            dev.record(tmp_path / "a.mcap", flush_interval=5)
        with pytest.raises(ValueError, match="compression"):
            dev.record(tmp_path / "a.mcap", compression="gzip")
        with pytest.raises(ValueError, match="viz_every"):
            dev.record(tmp_path / "a.mcap", viz_every=-1)


@pytest.mark.slow
def test_ring_overflow_is_counted_warned_and_written_down(tmp_path):
    path = tmp_path / "o.mcap"
    with hb.open("mock://?realtime=0") as dev:
        rec = dev.record(path, capacity=64)       # 64 ms of slack; lock-step runs far faster than 1 kHz
        rec.start()
        dev.run(3.0)
        with pytest.warns(RuntimeWarning, match="lost to ring overflow"):
            summary = rec.stop()
    assert summary["dropped"] > 0
    assert summary["saved"] + summary["dropped"] == summary["ticks"] == 3000
    r = record.load(path)
    assert len(r) == summary["saved"]
    assert r.gaps + (r.tick[0] - 1) + (3000 - r.tick[-1]) == summary["dropped"]   # every lost tick accounted for
    assert r.metadata["recording"]["ticks_dropped"] == summary["dropped"]
    assert np.all(np.diff(r.tick) >= 1)


@pytest.mark.slow
def test_the_writer_finishes_the_file_when_its_owner_dies(tmp_path):
    path = tmp_path / "orphan.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "hapticbridge", "record", "mock://", "-o", str(path)],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, start_new_session=True, text=True)
    try:
        for line in proc.stderr:
            if "ticks=" in line and int(line.split("ticks=")[1].split()[0]) > 500:
                break
        os.kill(proc.pid, signal.SIGKILL)            # the owner only: its writer process lives on
        proc.wait()
        deadline = time.monotonic() + 30
        rec = record.load(path)
        while rec.truncated and time.monotonic() < deadline:
            time.sleep(0.2)
            rec = record.load(path)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.stderr.close()
    assert not rec.truncated and rec.gaps == 0 and len(rec) > 500
    assert rec.metadata["recording"]["ended"] == "owner process died"
    assert rec.metadata["recording"]["ticks_saved"] == len(rec)


@pytest.mark.slow
def test_recording_does_not_change_what_the_loop_computes(tmp_path):
    def session(record_to=None):
        with hb.open("mock://?realtime=0&hand=circle&seed=2") as dev:
            rec = dev.record(record_to).start() if record_to else None
            dev.servo_cf([0.1, -0.2, 0.4])
            dev.run(1.0)
            st = dev.state()
            if rec:
                rec.stop()
            return st
    plain, recorded = session(), session(tmp_path / "same.mcap")
    for name in ("q", "qd", "position", "velocity", "force", "torque", "raw"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(recorded, name), name)
    assert plain.tick == recorded.tick == record.load(tmp_path / "same.mcap").tick[-1]
