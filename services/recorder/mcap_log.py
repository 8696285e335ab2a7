"""Writing the bus to MCAP: a channel per message kind, JSON Schema records, msgpack
messages (the bytes exactly as they travelled), zstd chunks flushed at least every
`flush_interval_s`, files split by size or duration.

Undecodable payloads are kept too, on channel `opal.invalid`, as msgpack
`{"key": .., "payload": ..}` so nothing seen on the bus is lost.
"""
from __future__ import annotations

import errno
import os
import time
from pathlib import Path

import msgpack
from mcap.writer import CompressionType, Writer

from schemas.codec import Checked, DecodeError, check_envelope
from schemas.jsonschema import schema_text
from schemas.messages import MESSAGE_TYPES

INVALID_TOPIC = "opal.invalid"
RETRY_S = 1.0  # after a failed write, how long recording pauses before a new file is tried
PROFILE = "opal"
MAX_MIN_FREE_SHARE = 8  # the free-space minimum is at most this fraction of the disk's size


CHUNK_SIZE = 256 * 1024  # bytes of messages compressed together


class McapLog:
    def __init__(self, directory: Path, prefix: str = "opal", max_bytes: int = 512 * 1024 * 1024,
                 max_duration_s: float = 3600.0, flush_interval_s: float = 1.0, chunk_size: int = CHUNK_SIZE,
                 metadata: dict[str, str] | None = None, min_free_bytes: int = 0):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.max_bytes = max_bytes
        self.max_duration_s = max_duration_s
        self.flush_interval_s = flush_interval_s
        self.chunk_size = chunk_size
        self.metadata = metadata or {}
        self.min_free_bytes = min_free_bytes
        self._unchecked = 0  # bytes given to the writer since free space was last checked
        self._check_every = min_free_bytes // 4
        self.files: list[Path] = []
        self.messages = 0
        self.dropped = 0  # while a failed write (a full disk) pauses recording
        self._writer: Writer | None = None
        self._paused_until = 0.0

    @property
    def current(self) -> Path | None:
        return self.files[-1] if self._writer else None

    def _check_free_space(self) -> None:
        """Raise ENOSPC while the disk has less than `min_free_bytes` free: recording stops while the
        file can still be finished (its summary written), instead of tearing it on a full disk. The
        minimum is at most an eighth of the disk: one larger than a small disk (the default 64 MB on
        a 5 MB tmpfs) would never let the recorder write at all."""
        self._unchecked = 0
        if self.min_free_bytes <= 0:
            return
        stats = os.statvfs(self.directory)
        free = stats.f_bavail * stats.f_frsize
        minimum = min(self.min_free_bytes, stats.f_blocks * stats.f_frsize // MAX_MIN_FREE_SHARE)
        self._check_every = minimum // 4  # bytes written before the next check: long before the margin is used
        if free < minimum:
            capped = "" if minimum == self.min_free_bytes else f", capped at 1/{MAX_MIN_FREE_SHARE} of the disk"
            raise OSError(errno.ENOSPC, f"{free / 2**20:.1f} MB free in {self.directory}, below the "
                                        f"{minimum / 2**20:.3g} MB minimum (--min-free-mb{capped})")

    def _open(self) -> None:
        self._check_free_space()
        stamp = time.strftime("%Y%m%dT%H%M%S")
        path = self.directory / f"{self.prefix}-{stamp}-{len(self.files):03d}.mcap"
        while path.exists():
            path = path.with_name(path.stem + "x.mcap")
        self._stream = open(path, "wb")
        self.files.append(path)
        self._writer = Writer(self._stream, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="opal")
        if self.metadata:
            self._writer.add_metadata("opal", self.metadata)
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self._opened = time.monotonic()
        self._flushed = time.monotonic()

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            if topic == INVALID_TOPIC:
                schema_id = 0
            else:
                schema_id = self._writer.register_schema(topic, "jsonschema", schema_text(MESSAGE_TYPES[topic]).encode())
            self._channels[topic] = self._writer.register_channel(topic, "msgpack", schema_id)
        return self._channels[topic]

    def write(self, key: str, payload: bytes, log_time_ns: int | None = None,
              checked: Checked | DecodeError | None = None) -> str | None:
        """Record one bus sample; returns the channel it went to (None: dropped while paused). A
        failed write (OSError: a full or read-only disk) raises once, abandons the file (its flushed
        chunks stay readable), and pauses recording for `RETRY_S`; then a new file is tried.
        `checked`: what `check_envelope` found of the payload, when the caller checked it already."""
        log_time_ns = time.time_ns() if log_time_ns is None else log_time_ns
        if checked is None:
            try:
                checked = check_envelope(payload)
            except DecodeError as exc:
                checked = exc
        if isinstance(checked, DecodeError):
            topic, publish_time = INVALID_TOPIC, log_time_ns
            data = msgpack.packb({"key": key, "payload": bytes(payload)}, use_bin_type=True)
        else:
            topic, data, publish_time = checked.kind, bytes(payload), checked.sent_ns
        if self._writer is None:
            if time.monotonic() < self._paused_until:
                self.dropped += 1
                return None
            self._guard(self._open)
        self._guard(lambda: self._writer.add_message(self._channel(topic), log_time=log_time_ns, data=data,
                                                     publish_time=publish_time, sequence=self._sequence))
        self._sequence += 1
        self.messages += 1
        self._unchecked += len(data)
        if self._stream.tell() >= self.max_bytes or time.monotonic() - self._opened >= self.max_duration_s:
            self._guard(self._finish)
        elif self.min_free_bytes and self._unchecked >= self._check_every:
            self._stop_if_low_on_space()
        return topic

    def tick(self) -> None:
        """Call often: closes the open chunk at least every flush interval so a crash loses < 1 s."""
        if self._writer is not None and time.monotonic() - self._flushed >= self.flush_interval_s:
            self._guard(self._writer.flush)
            self._flushed = time.monotonic()
            self._stop_if_low_on_space()

    def _stop_if_low_on_space(self) -> None:
        try:
            self._check_free_space()
        except OSError:
            self.close()  # finished, while there is still room for its summary
            self._paused_until = time.monotonic() + RETRY_S
            raise

    def _guard(self, write) -> None:
        try:
            write()
        except OSError:
            self._abandon()
            raise

    def _abandon(self) -> None:
        """Give up the file being written: a later write opens a new one, after the pause."""
        stream, path = getattr(self, "_stream", None), self.files[-1] if self.files else None
        self._writer, self._paused_until = None, time.monotonic() + RETRY_S
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass
        if path is not None and path.exists() and path.stat().st_size == 0:
            path.unlink()  # nothing of it was written
            self.files.pop()

    def _finish(self) -> None:
        self._writer.finish()
        self._stream.close()
        self._writer = None

    def close(self) -> None:
        if self._writer is not None:
            try:
                self._guard(self._finish)
            except OSError:
                pass  # abandoned: its flushed chunks stay readable
