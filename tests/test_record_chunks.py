"""Recording chunks: what a killed process can lose is bounded by the chunk size."""
from __future__ import annotations

import hapticbridge as hb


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
