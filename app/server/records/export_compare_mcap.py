"""Several trials as one MCAP, on one clock, each under its own prefix, so Foxglove shows them
together: ``/trial_<id>/camera/image``, ``/trial_<id>/camera/detections``,
``/trial_<id>/arm/scene``, ``/trial_<id>/signals`` (a Plot panel:
``/trial_3/signals.error_norm`` beside ``/trial_5/signals.error_norm``).

Each trial is written by the one-trial export (app/server/records/export_mcap.py's
``write_trial_mcap``: the same channels, schemas and messages, nothing re-implemented) with its
start moved so that its messages fall on the comparison's clock (the caller gives each trial's
``started_at`` as the clock's start plus the trial's shift, negated), then its records are
copied here with the prefix added to every topic, the messages merged in time order. MCAP
metadata ``compare`` (the alignment, the ids) and ``trial_<id>`` (each record), attachments
``trial_<id>.json``.
"""

from __future__ import annotations

import heapq
import json
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

from app.server.records.export_mcap import TOPICS, TrialExport, write_trial_mcap

__all__ = ["write_compare_mcap", "prefixed_topics"]


def prefixed_topics(trial_id: int) -> list[str]:
    """The topics one trial has in a comparison's MCAP."""
    return [f"/trial_{trial_id}{topic}" for topic in TOPICS]


def _messages(reader, channel_ids: dict[int, int]) -> Iterator[tuple[int, int, int, Any]]:
    for seq, (_schema, channel, message) in enumerate(reader.iter_messages(log_time_order=True)):
        yield message.log_time, seq, channel_ids[channel.id], message


def write_compare_mcap(dest: Path | BinaryIO, exports: Sequence[TrialExport],
                       meta: Mapping[str, Any] | None = None) -> dict[str, int]:
    """Write ``exports`` (one per trial, ``started_at`` already on the comparison's clock) to
    ``dest`` (a new path or a writable binary file). Returns the messages per topic."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    counts: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="softarm-compare-") as tmp:
        paths = []
        for data in exports:
            path = Path(tmp) / f"trial_{data.trial['id']}.mcap"
            write_trial_mcap(path, data)
            paths.append((data, path))
        out = open(dest, "xb") if isinstance(dest, (str, Path)) else dest  # noqa: SIM115
        files = [open(path, "rb") for _d, path in paths]  # noqa: SIM115
        try:
            writer = Writer(out, compression=CompressionType.ZSTD)
            writer.start(profile="", library="softarm compare")
            if meta is not None:
                writer.add_metadata("compare", {k: v if isinstance(v, str) else json.dumps(v)
                                                for k, v in meta.items()})
            streams = []
            schema_ids: dict[tuple[str, str, bytes], int] = {}
            for (data, _path), f in zip(paths, files, strict=True):
                tid = data.trial["id"]
                reader = make_reader(f)
                summary = reader.get_summary()
                channel_ids: dict[int, int] = {}
                for ch in summary.channels.values():
                    sid = 0
                    schema = summary.schemas.get(ch.schema_id)
                    if schema is not None:
                        key = (schema.name, schema.encoding, schema.data)
                        if key not in schema_ids:
                            schema_ids[key] = writer.register_schema(*key)
                        sid = schema_ids[key]
                    topic = f"/trial_{tid}{ch.topic}"
                    channel_ids[ch.id] = writer.register_channel(topic, ch.message_encoding,
                                                                 sid, dict(ch.metadata))
                    counts.setdefault(topic, 0)
                topics = {new: f"/trial_{tid}{summary.channels[old].topic}"
                          for old, new in channel_ids.items()}
                for m in reader.iter_metadata():
                    writer.add_metadata(f"trial_{tid}" if m.name == "trial" else
                                        f"trial_{tid}_{m.name}", dict(m.metadata))
                for a in reader.iter_attachments():
                    writer.add_attachment(create_time=a.create_time, log_time=a.log_time,
                                          name=f"trial_{tid}.json" if a.name == "trial.json"
                                          else f"trial_{tid}_{a.name}",
                                          media_type=a.media_type, data=a.data)
                streams.append((_messages(reader, channel_ids), topics))
            topic_of = {cid: topic for _s, topics in streams for cid, topic in topics.items()}
            merged = heapq.merge(*(s for s, _t in streams), key=lambda m: (m[0], m[2], m[1]))
            for log_time, _seq, cid, message in merged:
                writer.add_message(cid, log_time=log_time, data=message.data,
                                   publish_time=message.publish_time, sequence=message.sequence)
                counts[topic_of[cid]] += 1
            writer.finish()
        finally:
            for f in files:
                f.close()
            if out is not dest:
                out.close()
    return counts
