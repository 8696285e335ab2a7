"""Reading MCAP logs, opal's or any other tool's, including files whose writer was killed.

An unfinished file (no footer/summary) is read with the non-seeking reader in file order
and stops cleanly at the torn end, so every flushed chunk is recovered. The recorder's backup
writes across the recorder's restarts, overlapping it: its copies of messages the recorder also
wrote are left out (`deduplicated`).
"""
from __future__ import annotations

import hashlib
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from services.recorder.backup import BACKUP_PREFIX

OVERLAP_MARGIN_NS = 10 * 10**9  # the two recorders stamp a message's log time apart by far less


@dataclass
class Record:
    topic: str
    message_encoding: str
    schema_name: str | None
    schema_encoding: str | None
    log_time: int
    publish_time: int
    data: bytes
    path: Path


def log_files(paths: list[str | Path]) -> list[Path]:
    """Files named directly, and every *.mcap in directories named, in name order."""
    files: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            files.extend(sorted(path.glob("*.mcap")))
        elif path.exists():
            files.append(path)
        else:
            raise FileNotFoundError(f"no such log: {path}")
    return files


def _iter_file(path: Path) -> Iterator[Record]:
    def records(messages):
        for schema, channel, message in messages:
            yield Record(channel.topic, channel.message_encoding, schema.name if schema else None,
                         schema.encoding if schema else None, message.log_time, message.publish_time,
                         bytes(message.data), path)
    with open(path, "rb") as stream:
        try:
            reader = make_reader(stream)
            complete = reader.get_summary() is not None
        except (McapError, EOFError, ValueError, AssertionError, KeyError):
            complete = False
        if complete:
            yield from records(reader.iter_messages(log_time_order=True))
            return
    with open(path, "rb") as stream:
        try:
            yield from records(NonSeekingReader(stream).iter_messages(log_time_order=False))
        except (McapError, EOFError, ValueError, AssertionError, struct.error):
            return  # the torn end of a killed writer's file (even inside a record header): all before it was read


def is_backup(path: Path) -> bool:
    return path.name.startswith(f"{BACKUP_PREFIX}-")


def deduplicated(records: Iterable[Record], files: list[Path]) -> Iterator[Record]:
    """The records without the copies one recorder (the recorder, its backup) wrote of a message the
    other wrote too. A message is its bytes: the envelope holds its publisher and its send time in ns.
    Only the backup's time spans are compared, so memory stays bounded by the gaps it covered; a
    message one recorder wrote twice (a re-sent message) is kept as it was."""
    spans = []
    for path in filter(is_backup, files):
        times = [record.log_time for record in _iter_file(path)]
        if times:
            spans.append((min(times) - OVERLAP_MARGIN_NS, max(times) + OVERLAP_MARGIN_NS))
    if not spans:
        yield from records
        return
    first_by: dict[bytes, bool] = {}  # digest -> whether the backup wrote it first
    for record in records:
        if any(start <= record.log_time <= end for start, end in spans):
            backup = is_backup(record.path)
            if first_by.setdefault(hashlib.blake2b(record.data, digest_size=16).digest(), backup) != backup:
                continue
        yield record


def iter_records(paths: list[str | Path], topics: list[str] | None = None) -> Iterator[Record]:
    files = log_files(paths)
    for record in deduplicated((record for path in files for record in _iter_file(path)), files):
        if topics is None or record.topic in topics:
            yield record


MCAP_MAGIC = b"\x89MCAP0\r\n"


def not_logs(paths: list[str | Path]) -> str | None:
    """Why the paths are not MCAP logs (a file without MCAP's magic bytes, which even a torn log
    has; a directory without *.mcap), or None."""
    for path in map(Path, paths):
        if path.is_dir() and not any(path.glob("*.mcap")):
            return f"no MCAP files in {path}"
    for path in log_files(paths):
        with open(path, "rb") as stream:
            if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return f"{path} is not an MCAP file"
    return None


def log_info(paths: list[str | Path], since_ns: int = 0) -> dict:
    """Messages per channel and time range; since_ns: only messages logged from then on."""
    channels: Counter[str] = Counter()
    start = end = None
    for record in iter_records(paths):
        if record.log_time < since_ns:
            continue
        channels[record.topic] += 1
        start = record.log_time if start is None else min(start, record.log_time)
        end = record.log_time if end is None else max(end, record.log_time)
    return {"messages": sum(channels.values()), "channels": dict(sorted(channels.items())),
            "start_ns": start, "end_ns": end, "files": [str(p) for p in log_files(paths)]}
