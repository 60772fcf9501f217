"""The shared-memory ring, the tick layout and the MCAP sink, without a device."""
from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from hapticbridge.recording.layout import FIELDS, PROTO_SIZE, SLOT_DTYPE, encode_states, state_schema
from hapticbridge.recording.reader import RecordingError, load
from hapticbridge.recording.ring import SharedRing
from hapticbridge.recording.writer import McapSink
from hapticbridge.types import RawSample


class TickSource:
    """Stand-in for the pipeline's per-tick attributes, filled with a known signal."""

    def __init__(self) -> None:
        self.t = 0.0
        self.tick = 0
        self.seq = -1
        self.raw = [0.0] * 3
        self.sample = RawSample()
        self.q, self.qd, self.p, self.v = [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3
        self.gimbal = [0.0] * 3
        self.quat = [0.0, 0.0, 0.0, 1.0]
        self.buttons = 0
        self.force, self.torque = [0.0] * 3, [0.0] * 3
        self.fault_code = self.mode_code = 0

    raw_gimbal = property(lambda self: self.sample.gimbal)   # as the TickView taps receive
    status = property(lambda self: self.sample.status)

    def advance(self) -> None:
        self.tick += 1
        k = self.tick
        self.t = k * 0.001
        self.seq = k + 100
        for i in range(3):
            self.raw[i] = float(k * (i + 1))
            self.sample.gimbal[i] = 2048.0 + i + k % 7
            self.q[i] = math.sin(0.001 * k + i)
            self.qd[i] = math.cos(0.001 * k + i)
            self.p[i] = 0.1 + 0.01 * i + 1e-6 * k
            self.v[i] = -1e-3 * i
            self.gimbal[i] = 0.5 * i
            self.force[i] = 0.25 * i - 1e-4 * k
            self.torque[i] = 1e-3 * k * (i - 1)
        self.quat[:] = [0.0, math.sin(1e-3 * k), 0.0, math.cos(1e-3 * k)]
        self.buttons = k % 4
        self.fault_code = 1 if k % 1000 == 0 else 0
        self.mode_code = 2
        self.sample.status = k % 3

    def expected(self) -> dict:
        return {"t": self.t, "tick": self.tick, "seq": self.seq, "raw": list(self.raw),
                "raw_gimbal": list(self.sample.gimbal), "q": list(self.q), "qd": list(self.qd),
                "position": list(self.p), "velocity": list(self.v), "gimbal": list(self.gimbal),
                "orientation": list(self.quat), "buttons": self.buttons, "force": list(self.force),
                "torque": list(self.torque), "fault_code": self.fault_code, "mode_code": self.mode_code,
                "status": self.sample.status, "host_t": 1000.0 + self.t}


@pytest.fixture
def ring():
    r = SharedRing(64)
    yield r
    r.close()


@pytest.mark.slow
def test_tap_packs_every_field_of_the_tick(ring):
    src, tap = TickSource(), ring.make_tap()
    want = []
    for _ in range(10):
        src.advance()
        tap(src)
        want.append(src.expected())
    recs, lost = ring.read_available()
    assert lost == 0 and len(recs) == 10
    assert recs["index"].tolist() == list(range(10))
    for rec, exp in zip(recs, want):
        for f in FIELDS:
            if f.name != "host_t":
                assert np.array(rec[f.name]).tolist() == exp[f.name], f.name
    assert np.all(np.diff(recs["host_t"]) > 0)   # the host clock at each tick


def test_wraps_around_in_order_and_counts_overflow_exactly(ring):
    src, tap = TickSource(), ring.make_tap()
    seen = []
    for _ in range(3):             # three rounds well within capacity, crossing the wrap point
        for _ in range(40):
            src.advance()
            tap(src)
        recs, lost = ring.read_available()
        assert lost == 0
        seen += recs["tick"].tolist()
    assert seen == list(range(1, 121))
    for _ in range(200):           # the reader falls behind: 200 ticks into 64 slots
        src.advance()
        tap(src)
    recs, lost = ring.read_available()
    assert len(recs) == ring.capacity - 1
    assert lost == 200 - (ring.capacity - 1)
    assert recs["tick"].tolist() == list(range(320 - 62, 321))


def test_read_in_bounded_batches(ring):
    src, tap = TickSource(), ring.make_tap()
    for _ in range(50):
        src.advance()
        tap(src)
    a, _ = ring.read_available(max_count=20)
    b, _ = ring.read_available(max_count=20)
    c, _ = ring.read_available()
    assert a["tick"].tolist() + b["tick"].tolist() + c["tick"].tolist() == list(range(1, 51))


def test_tap_keeps_no_memory_between_ticks(ring):
    src, tap = TickSource(), ring.make_tap()
    src.advance()
    for _ in range(100):
        tap(src)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(5000):
        tap(src)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
    assert grown < 2048, f"the tap retained {grown} bytes over 5000 ticks"


def test_header_reports_progress_error_and_stop(ring):
    assert ring.status == "starting" and not ring.stop_requested
    ring.set_progress(5, 2, 1, 999)
    assert (ring.saved, ring.dropped, ring.flushes, ring.file_bytes) == (5, 2, 1, 999)
    ring.set_error("disk full while writing x.mcap")
    assert ring.status == "error" and ring.error == "disk full while writing x.mcap"
    ring.request_stop()
    assert ring.stop_requested
    other = SharedRing.attach(ring.name, ring.capacity)
    assert other.error == ring.error and other.dropped == 2
    other.close()


def test_ring_rejects_a_tiny_capacity():
    with pytest.raises(ValueError, match="capacity"):
        SharedRing(3)


def _generic_decoder():
    """Decode /omni/state from the schema stored in the file, with protobuf itself."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    fds = descriptor_pb2.FileDescriptorSet.FromString(state_schema())
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("hapticbridge.OmniState"))


def _filled_slots(n: int) -> np.ndarray:
    src, out = TickSource(), np.zeros(n, SLOT_DTYPE)
    for i in range(n):
        src.advance()
        exp = src.expected()
        out[i]["index"] = i
        for f in FIELDS:
            out[i][f.name] = exp[f.name]
    return out


def test_fixed_layout_encoding_is_standard_protobuf():
    cls = _generic_decoder()
    slots = _filled_slots(5)
    enc = encode_states(slots)
    assert enc.dtype.itemsize == PROTO_SIZE
    for row, rec in zip(enc, slots):
        msg = cls.FromString(row.tobytes())
        assert msg.t == rec["t"] and msg.tick == rec["tick"] and msg.seq == rec["seq"]
        assert list(msg.q) == rec["q"].tolist() and list(msg.orientation) == rec["orientation"].tolist()
        assert msg.buttons == rec["buttons"] and msg.status == rec["status"]
        # and protobuf's own encoder reads back to the same values
        again = cls.FromString(msg.SerializeToString())
        assert list(again.force) == rec["force"].tolist()


def _write(path, slots, batches=4, **kw):
    sink = McapSink(str(path), metadata={"device": {"model": "omni"}}, epoch_ns=10**18, t0=0.0, **kw)
    for part in np.array_split(slots, batches):
        sink.write_batch(part)
        sink.flush()
    sink.close({"servo_timing": {"period_p99_us": 12.5}})
    return sink


def test_sink_writes_a_file_the_mcap_reader_and_protobuf_decode(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    slots = _filled_slots(400)
    _write(tmp_path / "a.mcap", slots, viz_every=10)
    with open(tmp_path / "a.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
        assert topics == {"/omni/state": 400, "/omni/pose": 40, "/tf": 40, "/omni/joints": 40}
        states = [(m.log_time, dm) for _, _, m, dm in reader.iter_decoded_messages(topics=["/omni/state"])]
    assert [dm.tick for _, dm in states] == slots["tick"].tolist()
    assert [lt for lt, _ in states] == (10**18 + np.rint(slots["t"] * 1e9).astype(np.int64)).tolist()
    with open(tmp_path / "a.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        poses = [dm for _, _, _, dm in reader.iter_decoded_messages(topics=["/omni/pose"])]
        joints = [dm for _, _, _, dm in reader.iter_decoded_messages(topics=["/omni/joints"])]
    assert poses[0].frame_id == "base"
    first = slots[slots["tick"] % 10 == 0][0]
    assert [poses[0].pose.position.x, poses[0].pose.position.y, poses[0].pose.position.z] == first["position"].tolist()
    assert [j.name for j in joints[0].joints] == ["waist", "shoulder", "elbow", "yaw", "pitch", "roll"]
    assert joints[0].joints[1].position == first["q"][1]


def test_load_returns_every_tick_and_the_metadata(tmp_path):
    slots = _filled_slots(300)
    _write(tmp_path / "a.mcap", slots)
    rec = load(tmp_path / "a.mcap")
    assert not rec.truncated and len(rec) == 300 and rec.gaps == 0
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(rec, f.name), slots[f.name])
    assert rec.metadata["device"] == {"model": "omni"}
    assert rec.metadata["servo_timing"]["period_p99_us"] == 12.5


def test_load_survives_a_torn_tail(tmp_path):
    slots = _filled_slots(400)
    _write(tmp_path / "a.mcap", slots, batches=4, compression="lz4")
    data = (tmp_path / "a.mcap").read_bytes()
    counts = set()
    for cut in range(len(data) // 5, len(data) - 1, max(1, len(data) // 37)):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        rec = load(tmp_path / "cut.mcap")
        assert rec.truncated or len(rec) == 400   # a cut in the summary loses no data
        assert rec.tick.tolist() == slots["tick"][:len(rec)].tolist()   # a clean prefix
        counts.add(len(rec))
    assert {0, 100, 200, 300} & counts and max(counts) >= 300


def test_load_rejects_what_is_not_a_recording(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not a readable MCAP"):
        load(tmp_path / "junk.mcap")
    with pytest.raises(RecordingError, match="cannot open"):
        load(tmp_path / "missing.mcap")
    from mcap.writer import Writer
    with open(tmp_path / "other.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        w.register_channel("/x", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.finish()
    with pytest.raises(RecordingError, match="no /omni/state"):
        load(tmp_path / "other.mcap")
