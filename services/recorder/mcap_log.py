"""Writing the bus to MCAP: a channel per message kind, JSON Schema records, msgpack
messages (the bytes exactly as they travelled), zstd chunks flushed at least every
`flush_interval_s`, files split by size or duration.

Undecodable payloads are kept too, on channel `opal.invalid`, as msgpack
`{"key": .., "payload": ..}` so nothing seen on the bus is lost.
"""
from __future__ import annotations

import time
from pathlib import Path

import msgpack
from mcap.writer import CompressionType, Writer

from schemas.codec import DecodeError, decode_envelope
from schemas.jsonschema import schema_text
from schemas.messages import MESSAGE_TYPES

INVALID_TOPIC = "opal.invalid"
PROFILE = "opal"


class McapLog:
    def __init__(self, directory: Path, prefix: str = "opal", max_bytes: int = 512 * 1024 * 1024,
                 max_duration_s: float = 3600.0, flush_interval_s: float = 1.0, chunk_size: int = 256 * 1024,
                 metadata: dict[str, str] | None = None):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.max_bytes = max_bytes
        self.max_duration_s = max_duration_s
        self.flush_interval_s = flush_interval_s
        self.chunk_size = chunk_size
        self.metadata = metadata or {}
        self.files: list[Path] = []
        self.messages = 0
        self._writer: Writer | None = None

    @property
    def current(self) -> Path | None:
        return self.files[-1] if self._writer else None

    def _open(self) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        path = self.directory / f"{self.prefix}-{stamp}-{len(self.files):03d}.mcap"
        while path.exists():
            path = path.with_name(path.stem + "x.mcap")
        self._stream = open(path, "wb")
        self._writer = Writer(self._stream, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="opal")
        if self.metadata:
            self._writer.add_metadata("opal", self.metadata)
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self._opened = time.monotonic()
        self._flushed = time.monotonic()
        self.files.append(path)

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            if topic == INVALID_TOPIC:
                schema_id = 0
            else:
                schema_id = self._writer.register_schema(topic, "jsonschema", schema_text(MESSAGE_TYPES[topic]).encode())
            self._channels[topic] = self._writer.register_channel(topic, "msgpack", schema_id)
        return self._channels[topic]

    def write(self, key: str, payload: bytes, log_time_ns: int | None = None) -> str:
        """Record one bus sample; returns the channel it went to."""
        log_time_ns = time.time_ns() if log_time_ns is None else log_time_ns
        try:
            envelope = decode_envelope(payload)
            topic, data, publish_time = type(envelope.message).KIND, bytes(payload), envelope.sent_ns
        except DecodeError:
            topic, publish_time = INVALID_TOPIC, log_time_ns
            data = msgpack.packb({"key": key, "payload": bytes(payload)}, use_bin_type=True)
        if self._writer is None:
            self._open()
        self._writer.add_message(self._channel(topic), log_time=log_time_ns, data=data,
                                 publish_time=publish_time, sequence=self._sequence)
        self._sequence += 1
        self.messages += 1
        if self._stream.tell() >= self.max_bytes or time.monotonic() - self._opened >= self.max_duration_s:
            self._finish()
        return topic

    def tick(self) -> None:
        """Call often: closes the open chunk at least every flush interval so a crash loses < 1 s."""
        if self._writer is not None and time.monotonic() - self._flushed >= self.flush_interval_s:
            self._writer.flush()
            self._flushed = time.monotonic()

    def _finish(self) -> None:
        self._writer.finish()
        self._stream.close()
        self._writer = None

    def close(self) -> None:
        if self._writer is not None:
            self._finish()
