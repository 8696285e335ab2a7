"""msgpack codec with validation on decode; never eval or pickle.

Wire format: a msgpack map ``{"type": KIND, "v": VERSION, "ts": ns, "src": publisher, "body": {...}}``
("src", "<service>/<instance>", is optional; so is "replay": true, set by `opal replay play --into-live` on
messages it republishes into a live namespace, which services then do not answer).
Decoding checks the envelope, the message type and version, every field's type (recursively, from the
dataclass type hints), required fields, unknown fields, size limits and each message class' own
`problem()`, and raises `DecodeError` naming the offending field (`UserTurn.state.asked[2].label`).

How (issue 17): msgspec's compiled msgpack decoder does the checking. From each message dataclass the
codec derives a "wire" `msgspec.Struct` (the same fields and defaults, `forbid_unknown_fields`, the limits
below as `msgspec.Meta` constraints, the class' own `__post_init__` then its `problem()` run as the
Struct's `__post_init__`), decodes the envelope into a union of them tagged by "type", and converts the body to the dataclasses with `msgspec.convert`.
Why this one, measured with bench/codec.py's UserTurn (1,000 candidates; the recursive pure-Python
validator this replaced took 1,000 µs to decode it):
  - msgspec decoding straight into the dataclasses, 29 µs, silently drops unknown fields (msgspec has
    `forbid_unknown_fields` for Structs only), and would need the limits annotated in messages.py;
  - the messages as `msgspec.Struct`s, 31 µs, would break about 50 `dataclasses.replace`/`asdict` calls
    on messages, 19 of them in the stage services;
  - `msgspec.convert` after a plain unpack, 38 µs, drops unknown fields too;
  - wire Structs, then `msgspec.convert` to the dataclasses (this codec), 44 µs: every check, and no
    change outside schemas/: the messages stay dataclasses, the limits live here, and
    schemas/jsonschema.py writes the JSON Schemas from the same wire Structs.
Floats: NaN is refused, infinities are not. msgspec can bound floats by finite limits only, so the first
decode bounds them, and a message it refuses is decoded again with unbounded floats: that gives the real
error, or the message, allowed if what the bounds refused was an infinity and refused if a NaN.
Encoding is one reusable `msgspec.msgpack.Encoder` writing the dataclasses: the same bytes as
`msgpack.packb` of their `dataclasses.asdict`.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import re
import sys
import time
import types
import typing
from typing import Annotated, Any, Literal, Optional, Union

import msgspec

from schemas.messages import MESSAGE_TYPES, MESSAGES

MAX_MESSAGE_BYTES = 8 * 1024 * 1024
MAX_STR_LEN = 64 * 1024
MAX_LIST_LEN = 100_000
MAX_SOURCE_LEN = 256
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


def _plain_scalar(value: Any) -> Any:
    """msgpack packed subclasses of int, float and str (numpy's float64 and str_ among them); msgspec asks."""
    for base in (int, float, str):
        if isinstance(value, base):
            return base(value)
    raise TypeError(f"cannot encode {type(value).__name__} {value!r:.40}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_plain_scalar)


def encode(message: Any, sent_ns: int | None = None, source: str = "") -> bytes:
    cls = type(message)
    if MESSAGE_TYPES.get(getattr(cls, "KIND", None)) is not cls:
        raise TypeError(f"{cls.__name__} is not a bus message")
    envelope = {"type": cls.KIND, "v": cls.VERSION, "ts": time.time_ns() if sent_ns is None else sent_ns,
                "body": message}
    if source:
        envelope["src"] = source
    return _ENCODER.encode(envelope)


_MALFORMED = (msgspec.DecodeError, UnicodeDecodeError, RecursionError)  # not msgpack, a str not UTF-8, nested too deep


def _not_msgpack(exc: Exception) -> DecodeError:
    return DecodeError("$", f"not valid msgpack ({type(exc).__name__}: {exc})")


_ENVELOPE_FIELDS = msgspec.msgpack.Decoder(dict[str, msgspec.Raw])


def mark_replayed(data: bytes) -> bytes:
    """The encoded message with the envelope's replay flag set (every other field's bytes untouched)."""
    try:
        fields = _ENVELOPE_FIELDS.decode(data)
    except msgspec.ValidationError as exc:
        raise DecodeError("$", f"expected a map envelope ({exc})") from None
    except _MALFORMED as exc:
        raise _not_msgpack(exc) from None
    fields["replay"] = True
    return _ENCODER.encode(fields)


# -- the wire types ------------------------------------------------------------------------------

def _wire_type(tp: Any, finite: bool) -> Any:
    """A field's type as the decoder checks it: 64-bit ints, the length limits, dataclasses as wire Structs."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        (inner,) = [t for t in typing.get_args(tp) if t is not type(None)]
        return Optional[_wire_type(inner, finite)]
    if tp is bool:
        return bool
    if tp is int:
        return Annotated[int, msgspec.Meta(ge=-INT64, le=INT64 - 1)]
    if tp is float:
        return Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)] if finite else float
    if tp is str:
        return Annotated[str, msgspec.Meta(max_length=MAX_STR_LEN)]
    if origin is list:
        (item,) = typing.get_args(tp)
        return Annotated[list[_wire_type(item, finite)], msgspec.Meta(max_length=MAX_LIST_LEN)]
    if origin is dict:
        key, value = typing.get_args(tp)
        return Annotated[dict[_wire_type(key, finite), _wire_type(value, finite)],
                         msgspec.Meta(max_length=MAX_LIST_LEN)]
    if dataclasses.is_dataclass(tp):
        return wire_struct(tp, finite)
    raise TypeError(f"unsupported type {tp!r}")  # a bug in schemas/, not bad input


def _check_problem(self) -> None:
    if self.normalise is not None:  # the dataclass' own __post_init__ (old logs' defaults) comes first
        self.normalise()
    problem = self.problem()
    if problem:
        raise ValueError(problem)  # msgspec reports it as a ValidationError at this object's path


@functools.cache
def wire_struct(cls: type, finite: bool = True) -> type[msgspec.Struct]:
    """The Struct a message dataclass is decoded into (finite: floats bounded, see the module docstring)."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        tp = _wire_type(hints[f.name], finite)
        if f.default is not dataclasses.MISSING:
            fields.append((f.name, tp, f.default))
        elif f.default_factory is not dataclasses.MISSING:
            fields.append((f.name, tp, msgspec.field(default_factory=f.default_factory)))
        else:
            fields.append((f.name, tp))
    namespace = {"problem": cls.problem, "normalise": getattr(cls, "__post_init__", None),
                 "__post_init__": _check_problem} if hasattr(cls, "problem") else None
    return msgspec.defstruct(cls.__name__, fields, namespace=namespace, module=__name__, forbid_unknown_fields=True)


@functools.cache
def wire_envelope(cls: type, finite: bool = True) -> type[msgspec.Struct]:
    """The envelope of a message kind, tagged by "type"."""
    return msgspec.defstruct(
        f"{cls.KIND}Envelope",
        [("v", Literal[cls.VERSION]), ("ts", int), ("body", wire_struct(cls, finite)),
         ("src", Annotated[str, msgspec.Meta(max_length=MAX_SOURCE_LEN)], ""), ("replay", bool, False)],
        module=__name__, tag_field="type", tag=cls.KIND, forbid_unknown_fields=True)


def _envelope_decoder(finite: bool) -> msgspec.msgpack.Decoder:
    return msgspec.msgpack.Decoder(Union[tuple(wire_envelope(cls, finite) for cls in MESSAGES)])


_BOUNDED = _envelope_decoder(finite=True)  # what every encoded message passes
_UNBOUNDED = _envelope_decoder(finite=False)  # only for what _BOUNDED refuses
_MESSAGE_OF = {wire_envelope(cls, finite): cls for cls in MESSAGES for finite in (True, False)}


# -- decoding ------------------------------------------------------------------------------------

def decode(data: bytes) -> Any:
    return decode_envelope(data).message


@dataclasses.dataclass
class Checked:
    """A message checked as `decode_envelope` checks it, but not built (the recorder needs no more)."""
    kind: str
    sent_ns: int
    source: str = ""
    replayed: bool = False


def decode_envelope(data: bytes) -> Envelope:
    wire = _checked_wire(data)
    return Envelope(msgspec.convert(wire.body, _MESSAGE_OF[type(wire)], from_attributes=True), wire.ts, wire.src,
                    wire.replay)


def check_envelope(data: bytes) -> Checked:
    """Every check of `decode_envelope` (DecodeError on the first problem), without building the message."""
    wire = _checked_wire(data)
    return Checked(_MESSAGE_OF[type(wire)].KIND, wire.ts, wire.src, wire.replay)


def _checked_wire(data: bytes) -> msgspec.Struct:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("$", f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError("$", f"message of {len(data)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        wire = _BOUNDED.decode(data)
    except msgspec.ValidationError:  # a subclass of msgspec.DecodeError
        wire = _decode_unbounded(data)
    except _MALFORMED as exc:
        raise _not_msgpack(exc) from None
    return wire


def _decode_unbounded(data: bytes) -> msgspec.Struct:
    """What the bounded decoder refused: the real error, or a body with infinities (allowed) or a NaN."""
    try:
        plain = msgspec.msgpack.decode(data)  # first, as before: malformed msgpack is refused at "$" whatever else
    except _MALFORMED as exc:
        raise _not_msgpack(exc) from None
    try:
        wire = _UNBOUNDED.decode(data)
    except msgspec.ValidationError as exc:
        raise _located(str(exc), data, plain) from None
    where = _nan_at(plain["body"], _MESSAGE_OF[type(wire)].KIND)
    if where:
        raise DecodeError(where, "expected a number, got nan")
    return wire


def _nan_at(value: Any, path: str) -> str | None:
    if isinstance(value, float):
        return path if math.isnan(value) else None
    if isinstance(value, dict):
        items = ((f"{path}.{k}", v) for k, v in value.items())
    elif isinstance(value, list):
        items = ((f"{path}[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    for at, item in items:
        found = _nan_at(item, at)
        if found:
            return found
    return None


_ERROR = re.compile(r"(?P<problem>.*?)(?: - at `(?P<key>key` in `)?(?P<path>\$[^`]*)`)?", re.DOTALL)
_STEP = re.compile(r"\.(\w+)|\[(\d+)\]|\[\.\.\.\]")
_NAMED_FIELD = re.compile(r"Object (missing required|contains unknown) field `([^`]*)`")
# the kind msgspec read: the first "type", which every later "type" must repeat
_KIND_OF = {msgspec.defstruct(f"{cls.KIND}Kind", [], tag_field="type", tag=cls.KIND): cls for cls in MESSAGES}
_KIND = msgspec.msgpack.Decoder(Union[tuple(_KIND_OF)])


def _located(error: str, data: bytes, raw: Any) -> DecodeError:
    """msgspec's error as a DecodeError whose field is the old codec's path: the body's fields after the
    kind ("UserTurn.state.asked[2].label"), a map's value by its key, the envelope's by their name."""
    parsed = _ERROR.fullmatch(error)
    problem, steps = parsed["problem"], _STEP.findall(parsed["path"] or "$")
    named = _NAMED_FIELD.fullmatch(problem)
    if not steps or steps[0][0] != "body":  # the envelope
        if steps:
            return DecodeError(steps[0][0], problem)
        if named and named[1] == "contains unknown":
            return DecodeError(named[2], "unknown envelope field")
        return DecodeError("$", problem)
    try:
        cls = _KIND_OF[type(_KIND.decode(data))]
    except msgspec.ValidationError as exc:  # a later "type" names another kind
        return _located(str(exc), data, raw)
    path = _keyed(cls.KIND, steps[1:], raw["body"], wire_struct(cls, finite=False))
    if parsed["key"]:
        path += ".<key>"
    elif named:
        path += f".{named[2]}"
    return DecodeError(path, problem)


def _keyed(path: str, steps: list[tuple[str, str]], value: Any, tp: Any) -> str:
    """The path of msgspec's steps, naming by its key each map entry msgspec writes as [...]."""
    for name, index in steps:
        tp = _unwrapped(tp)
        if name:
            path, value, tp = f"{path}.{name}", _at(value, name), _field_types(tp)[name]
        elif index:
            path, value, tp = f"{path}[{index}]", _at(value, int(index)), typing.get_args(tp)[0]
        else:  # the first entry whose value does not convert is the one msgspec refused
            tp = typing.get_args(tp)[1]
            key = next((k for k, v in value.items() if not _converts(v, tp)), None) if isinstance(value, dict) else None
            path, value = f"{path}.{'[...]' if key is None else key}", _at(value, key)
    return path


def _at(value: Any, step: Any) -> Any:
    """value[step] in the plain data, None where it is not there: msgspec stops at the first copy of a
    repeated key, the plain data keeps the last, so the two may differ in a message that repeats one."""
    try:
        return value[step]
    except (LookupError, TypeError):
        return None


def _unwrapped(tp: Any) -> Any:
    """tp without its constraints and without Optional (the offending value is not None)."""
    while True:
        if typing.get_origin(tp) is Annotated:
            tp = typing.get_args(tp)[0]
        elif typing.get_origin(tp) is Union:
            (tp,) = [t for t in typing.get_args(tp) if t is not type(None)]
        else:
            return tp


def _field_types(struct: type[msgspec.Struct]) -> dict[str, Any]:
    return {f.name: f.type for f in msgspec.structs.fields(struct)}


def _converts(value: Any, tp: Any) -> bool:
    try:
        msgspec.convert(value, tp)
    except msgspec.ValidationError:
        return False
    return True


def to_plain(message: Any) -> dict:
    """A JSON-compatible dict of a message (for export and display)."""
    return dataclasses.asdict(message)
