"""Rewrite a truncated recording (killed writer: no summary, torn last chunk)
as a complete, indexed MCAP file, keeping every complete record (a chunk that
fails its CRC is left out and counted, and the copy goes on after it)."""
from __future__ import annotations

import os
from typing import Any, Dict, List, Optional, Union

from .reader import RecordingError, iter_records

__all__ = ["recover"]


def recover(src: Union[str, os.PathLike], dst: Optional[Union[str, os.PathLike]] = None) -> dict:
    """Copy every schema, channel, message and metadata record of ``src``
    that is complete into ``dst`` (default: ``src`` with ``-recovered.mcap``),
    then write the summary and indexes. Returns counts, whether ``src``
    was truncated and ``damaged`` (descriptions of the chunks left out because
    they failed their CRC). Message times and sequence numbers are kept."""
    from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
    from mcap.writer import Writer

    src = os.fspath(src)
    dst = os.fspath(dst) if dst is not None else os.path.splitext(src)[0] + "-recovered.mcap"
    if os.path.abspath(src) == os.path.abspath(dst):
        raise RecordingError("recover: write to a different file than the one being read")
    schema_ids: Dict[int, int] = {}
    channel_ids: Dict[int, int] = {}
    buffered: List[Any] = []
    counts = {"messages": 0, "channels": 0, "metadata": 0}
    truncated = True
    damaged: list = []
    try:
        fin = open(src, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot open recording {src}: {exc.strerror or exc}") from exc
    with fin, open(dst, "wb") as fout:
        w = Writer(fout)
        w.start(profile=_profile(fin), library="hapticbridge recover")   # "ros2" stays ros2
        try:
            for rec in iter_records(fin, damaged):
                if isinstance(rec, Message):
                    cid = channel_ids.get(rec.channel_id)
                    if cid is not None:
                        w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                        counts["messages"] += 1
                elif isinstance(rec, Schema):
                    if rec.id not in schema_ids:
                        schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channel_ids:
                        channel_ids[rec.id] = w.register_channel(
                            rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0), rec.metadata)
                        counts["channels"] += 1
                elif isinstance(rec, Metadata):
                    buffered.append(rec)
                elif isinstance(rec, (DataEnd, Footer)):
                    truncated = False
                    break
        except Exception as exc:  # noqa: BLE001 - the torn tail ends the copy
            if not schema_ids and not buffered:
                fout.close()
                os.unlink(dst)
                raise RecordingError(f"{src} is not a readable MCAP file: {type(exc).__name__}: {exc}") from exc
        for md in buffered:
            w.add_metadata(md.name, md.metadata)
            counts["metadata"] += 1
        w.finish()
    return dict(counts, source=src, output=dst, truncated=truncated, damaged=damaged)


def _profile(f: Any) -> str:
    """The MCAP profile of the file ``f`` (its Header record; "" when unreadable); rewinds."""
    from mcap.records import Header
    from mcap.stream_reader import StreamReader
    try:
        first = next(iter(StreamReader(f).records), None)
    except Exception:  # noqa: BLE001 - not MCAP: the copy below says so
        first = None
    f.seek(0)
    return first.profile if isinstance(first, Header) else ""
