"""Reading MCAP logs, opal's or any other tool's, including files whose writer was killed.

An unfinished file (no footer/summary) is read with the non-seeking reader in file order
and stops cleanly at the torn end, so every flushed chunk is recovered.
"""
from __future__ import annotations

import struct
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader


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


def iter_records(paths: list[str | Path], topics: list[str] | None = None) -> Iterator[Record]:
    for path in log_files(paths):
        for record in _iter_file(path):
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
