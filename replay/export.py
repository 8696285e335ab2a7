"""`opal replay export`: opal's msgpack logs as an MCAP file Foxglove can display.

One channel per message kind (topic = the kind, message encoding `json`) with a
`jsonschema` schema record: `schemas.jsonschema.message_schema`, which describes the
envelope. Each message is that envelope as JSON, `{"type", "v", "ts", "body"}`, with the
decoded message as `body`, so it validates against its channel's schema. Log and publish
times are kept. `opal.invalid` and foreign records are counted and left out; the logs'
metadata records are copied.
"""
from __future__ import annotations

import json
import os
import sys
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from replay.play import INVALID, OPAL, ReplayError, classify, log_metadata_records, merged_records, record_count_hint
from replay.reader import Record, log_files
from schemas.codec import to_plain
from schemas.jsonschema import message_schema
from services.progress import progress_bar


@dataclass
class ExportStats:
    written: Counter = field(default_factory=Counter)  # per kind
    skipped: Counter = field(default_factory=Counter)  # "invalid", "undecodable", "foreign", "non-finite"


def envelope_json(kind: str, version: int, sent_ns: int, message, extra: dict | None = None) -> bytes:
    """The decoded envelope as JSON; ValueError for a non-finite number (JSON has none)."""
    return json.dumps({"type": kind, "v": version, "ts": sent_ns, "body": to_plain(message), **(extra or {})},
                      allow_nan=False, separators=(",", ":")).encode()


def export(records: Iterable[Record], out: Path, metadata: list[tuple[str, dict[str, str]]] = (),
           stats: ExportStats | None = None) -> ExportStats:
    """Write the opal messages among `records` (in the order given) to `out`, atomically."""
    stats = stats or ExportStats()
    out = Path(out)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as stream:
            writer = Writer(stream, compression=CompressionType.ZSTD)
            writer.start(profile="", library="opal replay export")
            for name, values in metadata:
                writer.add_metadata(name, values)
            channels: dict[str, int] = {}
            properties: dict[str, set[str]] = {}
            sequence = 0
            for record in records:
                item = classify(record)
                if item.kind != OPAL:
                    stats.skipped[item.kind] += 1
                    continue
                cls = type(item.message)
                if cls.KIND not in channels:
                    schema = message_schema(cls)
                    schema_id = writer.register_schema(cls.KIND, "jsonschema", json.dumps(schema).encode())
                    channels[cls.KIND] = writer.register_channel(cls.KIND, "json", schema_id)
                    properties[cls.KIND] = set(schema.get("properties", {}))
                # the envelope's optional fields (e.g. its publisher) only where the schema has them
                extra = {name: value for name, value in (("src", getattr(item.envelope, "source", "")),)
                         if value and name in properties[cls.KIND]}
                try:
                    data = envelope_json(cls.KIND, cls.VERSION, item.envelope.sent_ns, item.message, extra)
                except ValueError:
                    stats.skipped["non-finite"] += 1
                    continue
                writer.add_message(channels[cls.KIND], log_time=record.log_time, publish_time=record.publish_time,
                                   data=data, sequence=sequence)
                sequence += 1
                stats.written[cls.KIND] += 1
            writer.finish()
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return stats


def export_logs(paths: list, out: Path, progress: bool = False) -> ExportStats:
    out = Path(out)
    files = log_files(paths)
    if any(out.resolve() == f.resolve() for f in files):
        raise ReplayError(f"--out {out} is one of the logs being exported")
    records = merged_records(files)
    if progress:
        records = progress_bar(records, total=record_count_hint(files), desc="export", unit="msg", file=sys.stderr)
    return export(records, out, log_metadata_records(files))


def format_summary(stats: ExportStats, out: Path) -> str:
    lines = [f"wrote {sum(stats.written.values())} messages to {out}"]
    lines += [f"  {kind:16s} {count}" for kind, count in sorted(stats.written.items())]
    labels = {INVALID: "opal.invalid records", "undecodable": "undecodable records on opal channels",
              "foreign": "foreign records", "non-finite": "messages with non-finite numbers"}
    lines += [f"skipped {count} {labels.get(reason, reason)}" for reason, count in sorted(stats.skipped.items())]
    return "\n".join(lines)
