"""msgpack codec with validation on decode; never eval or pickle.

Wire format: a msgpack map ``{"type": KIND, "v": VERSION, "ts": ns, "src": publisher, "body": {...}}``
("src", "<service>/<instance>", is optional; so is "replay": true, set by `opal replay play --into-live` on
messages it republishes into a live namespace, which services then do not answer).
Decoding checks the envelope, the message type and version, every field's type
(recursively, from the dataclass type hints), required fields, unknown fields
and size limits, and raises `DecodeError` naming the offending field.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
import types
import typing
from typing import Any, Union

import msgpack

from schemas.messages import MESSAGE_TYPES

MAX_MESSAGE_BYTES = 8 * 1024 * 1024
MAX_STR_LEN = 64 * 1024
MAX_LIST_LEN = 100_000
INT64 = 2**63


class DecodeError(ValueError):
    """A message that cannot be accepted; `field` names where it went wrong."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


@dataclasses.dataclass
class Envelope:
    message: Any
    sent_ns: int
    source: str = ""  # "<service>/<instance>" that published it, when known
    replayed: bool = False  # republished from a log into a live namespace: recorded, never answered


def encode(message: Any, sent_ns: int | None = None, source: str = "") -> bytes:
    cls = type(message)
    if MESSAGE_TYPES.get(getattr(cls, "KIND", None)) is not cls:
        raise TypeError(f"{cls.__name__} is not a bus message")
    envelope = {"type": cls.KIND, "v": cls.VERSION, "ts": time.time_ns() if sent_ns is None else sent_ns,
                "body": dataclasses.asdict(message)}
    if source:
        envelope["src"] = source
    return msgpack.packb(envelope, use_bin_type=True)


def mark_replayed(data: bytes) -> bytes:
    """The encoded message with the envelope's replay flag set (the body and its bytes untouched)."""
    raw = msgpack.unpackb(bytes(data), raw=False)
    if not isinstance(raw, dict):
        raise DecodeError("$", f"expected a map envelope, got {type(raw).__name__}")
    raw["replay"] = True
    return msgpack.packb(raw, use_bin_type=True)


def decode(data: bytes) -> Any:
    return decode_envelope(data).message


def decode_envelope(data: bytes) -> Envelope:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("$", f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError("$", f"message of {len(data)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        # msgpack's own limits only bound memory; the field limits are checked below, where the field has a name
        raw = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, max_str_len=MAX_MESSAGE_BYTES,
                              max_bin_len=MAX_MESSAGE_BYTES, max_array_len=MAX_MESSAGE_BYTES,
                              max_map_len=MAX_MESSAGE_BYTES)
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise DecodeError("$", f"not valid msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(raw, dict):
        raise DecodeError("$", f"expected a map envelope, got {type(raw).__name__}")
    missing = {"type", "v", "ts", "body"} - raw.keys()
    if missing:
        raise DecodeError("$", f"envelope lacks {sorted(missing)}")
    kind = raw["type"]
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError("type", f"unknown message type {kind!r}")
    if raw["v"] != cls.VERSION or isinstance(raw["v"], bool):
        raise DecodeError("v", f"{kind} version {raw['v']!r} is not supported (expected {cls.VERSION})")
    if not isinstance(raw["ts"], int) or isinstance(raw["ts"], bool):
        raise DecodeError("ts", "expected an integer timestamp in ns")
    source = raw.get("src", "")
    if not isinstance(source, str) or len(source) > 256:
        raise DecodeError("src", "expected the publisher as a short string")
    replayed = raw.get("replay", False)
    if not isinstance(replayed, bool):
        raise DecodeError("replay", "expected a bool")
    unknown = raw.keys() - {"type", "v", "ts", "src", "body", "replay"}
    if unknown:
        raise DecodeError(sorted(unknown)[0], "unknown envelope field")
    return Envelope(_from_wire(cls, raw["body"], kind), raw["ts"], source, replayed)


def to_plain(message: Any) -> dict:
    """A JSON-compatible dict of a message (for export and display)."""
    return dataclasses.asdict(message)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _from_wire(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None:
            if type(None) in options:
                return None
            raise DecodeError(path, "must not be null")
        (inner,) = [t for t in options if t is not type(None)]
        return _from_wire(inner, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise DecodeError(path, f"expected bool, got {type(value).__name__}")
        return value
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool) or not -INT64 <= value < INT64:
            raise DecodeError(path, f"expected a 64-bit int, got {value!r:.40}")
        return value
    if tp is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool) or math.isnan(value):
            raise DecodeError(path, f"expected a number, got {value!r:.40}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise DecodeError(path, f"expected str, got {type(value).__name__}")
        if len(value) > MAX_STR_LEN:
            raise DecodeError(path, f"string of {len(value)} characters exceeds the {MAX_STR_LEN} limit")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise DecodeError(path, f"expected a list, got {type(value).__name__}")
        if len(value) > MAX_LIST_LEN:
            raise DecodeError(path, f"list of {len(value)} items exceeds the {MAX_LIST_LEN} limit")
        (item,) = typing.get_args(tp)
        return [_from_wire(item, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise DecodeError(path, f"expected a map, got {type(value).__name__}")
        if len(value) > MAX_LIST_LEN:
            raise DecodeError(path, f"map of {len(value)} entries exceeds the {MAX_LIST_LEN} limit")
        key_tp, value_tp = typing.get_args(tp)
        return {_from_wire(key_tp, k, f"{path}.<key>"): _from_wire(value_tp, v, f"{path}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise DecodeError(path, f"expected a {tp.__name__} map, got {type(value).__name__}")
        fields = {f.name: f for f in dataclasses.fields(tp)}
        unknown = value.keys() - fields.keys()
        if unknown:
            raise DecodeError(f"{path}.{sorted(unknown)[0]}", f"unknown field of {tp.__name__}")
        hints = _hints(tp)
        kwargs = {}
        for name, f in fields.items():
            if name not in value:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise DecodeError(f"{path}.{name}", "required field is missing")
                continue
            kwargs[name] = _from_wire(hints[name], value[name], f"{path}.{name}")
        message = tp(**kwargs)
        problem = message.problem() if hasattr(message, "problem") else None  # a message's own invariants
        if problem:
            raise DecodeError(path, problem)
        return message
    raise TypeError(f"unsupported type {tp!r} at {path}")  # a bug in schemas/, not bad input
