"""Recording chunks: what a killed process can lose is bounded by the chunk size."""
from __future__ import annotations

import numpy as np
import pytest

import hapticbridge as hb

pytestmark = pytest.mark.slow   # recordings: a writer process each


def _state_messages_per_chunk(path) -> list[int]:
    """The /omni/state message count of every chunk, from the file's chunk indexes."""
    from mcap.reader import make_reader
    from mcap.records import MessageIndex
    from mcap.stream_reader import StreamReader
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        cid = next(c.id for c in summary.channels.values() if c.topic == "/omni/state")
        counts = []
        for ci in summary.chunk_indexes:
            offset = ci.message_index_offsets.get(cid)
            if offset is None:
                counts.append(0)
                continue
            f.seek(offset)
            rec = next(StreamReader(f, skip_magic=True).records)
            assert isinstance(rec, MessageIndex) and rec.channel_id == cid
            counts.append(len(rec.records))
    return counts


def test_no_chunk_holds_more_than_1000_ticks_of_a_lockstep_recording(tmp_path):
    # lock-step runs far faster than real time: the 0.5 s wall-clock close alone would let
    # chunks grow to many seconds of device time; the README promises at most 1000 ticks
    path = tmp_path / "s.mcap"
    with hb.open("mock://?realtime=0&hand=none") as dev, dev.record(path):
        dev.run(8.0)
    counts = _state_messages_per_chunk(path)
    assert sum(counts) == 8000
    assert max(counts) <= 1000, f"ticks per chunk: {counts}"


def _chunks(data: bytes):
    """(offset, length) of every chunk's stored (maybe compressed) bytes in the file."""
    import io

    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    out = []
    for rec in StreamReader(io.BytesIO(data), emit_chunks=True).records:
        if isinstance(rec, Chunk):
            at = data.find(rec.data)
            assert at > 0 and data.find(rec.data, at + 1) < 0
            out.append((at, len(rec.data)))
    return out


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_a_flipped_byte_is_never_loaded_and_later_chunks_still_are(tmp_path, compression):
    """A bit flipped on disk inside a state message: its chunk fails its CRC, is skipped and
    reported (Recording.damaged, a warning, its ticks in gaps); the chunks after it still load."""
    from hapticbridge import record
    from hapticbridge.recording.layout import PROTO_SIZE
    from hapticbridge.recording.reader import RecordingDamagedWarning
    path = tmp_path / "s.mcap"
    with hb.open("mock://?realtime=0&hand=circle") as dev, dev.record(path, compression=compression):
        dev.run(3.5)
    good = record.load(path)
    assert len(good) == 3500 and good.damaged == []
    data = bytearray(path.read_bytes())
    if compression == "none":     # the bytes of tick 1500's state message, q[1] (mid-message)
        from mcap.reader import make_reader
        with open(path, "rb") as f:
            msg = [m.data for _, ch, m in make_reader(f).iter_messages(topics=["/omni/state"])][1500]
        assert len(msg) == PROTO_SIZE
        at = data.find(msg)
        assert at > 0 and data.find(msg, at + 1) < 0
        flip = at + PROTO_SIZE // 2
    else:                         # a byte in the middle of the second chunk's compressed data
        at, n = _chunks(bytes(data))[1]
        flip = at + n // 2
    data[flip] ^= 0x04
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(RecordingDamagedWarning, match="damaged"):
        r = record.load(bad)
    assert len(r.damaged) == 1 and "chunk" in r.damaged[0]
    assert not r.truncated                       # the file is whole: its end was read
    missing = sorted(set(good.tick.tolist()) - set(r.tick.tolist()))
    assert missing and missing == list(range(missing[0], missing[-1] + 1)) and len(missing) <= 1000
    if compression == "none":
        assert int(good.tick[1500]) in missing
    assert r.gaps == len(missing) and r.tick[-1] == good.tick[-1]       # later chunks loaded
    keep = np.isin(good.tick, r.tick)
    for name in ("q", "qd", "position", "force", "torque", "t", "raw", "orientation"):
        np.testing.assert_array_equal(getattr(r, name), getattr(good, name)[keep], name)
    # recover() leaves the damaged chunk out too, and copies what follows it
    info = record.recover(bad, tmp_path / "fixed.mcap")
    assert len(info["damaged"]) == 1 and not info["truncated"]
    fixed = record.load(tmp_path / "fixed.mcap")
    assert fixed.damaged == [] and np.array_equal(fixed.tick, r.tick)
    if compression == "none":   # and the CLI's export says so
        from cli_helpers import run_cli
        res = run_cli(["export", str(bad), "--csv", str(tmp_path / "bad.csv")])
        assert res.returncode == 0 and f"{len(r)} rows" in res.stdout
        assert f"1 damaged part(s) left out, {len(missing)} ticks missing" in res.stdout


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    from hapticbridge import record
    path = tmp_path_factory.mktemp("flip") / "s.mcap"
    with hb.open("mock://?realtime=0&hand=circle") as dev, dev.record(path, compression="none"):
        dev.run(1.5)
    return path.read_bytes(), record.load(path)


def test_a_bit_flipped_anywhere_is_never_loaded_silently(small_recording, tmp_path):
    """Any single flipped bit: the file loads exactly as before (the bit was outside what the
    reader uses), or the damage is reported (Recording.damaged + warning, or RecordingError);
    never a recording that differs without a word."""
    import random
    import warnings

    from hapticbridge import record
    data, good = small_recording
    rng = random.Random(14)
    path = tmp_path / "f.mcap"
    for _ in range(60):
        b = bytearray(data)
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(b))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                r = record.load(path)
            except record.RecordingError:
                continue
        if r.damaged:
            assert any(issubclass(w.category, record.RecordingDamagedWarning) for w in caught)
            continue
        assert not r.truncated and r.metadata == good.metadata, i
        for name in ("t", "tick", "q", "qd", "position", "force", "torque", "raw", "orientation",
                     "buttons", "status", "fault_code", "log_time"):
            np.testing.assert_array_equal(getattr(r, name), getattr(good, name), f"byte {i}: {name}")
