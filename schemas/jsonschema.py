"""JSON Schemas generated from the message dataclasses.

The checked-in `schemas/json/<Kind>.schema.json` files are the published
contract; `python -m schemas.jsonschema` regenerates them and a test fails when
they drift from the code. The recorder stores them as MCAP schema records.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any, Union

from schemas.codec import MAX_LIST_LEN, MAX_STR_LEN
from schemas.messages import MESSAGES

SCHEMA_DIR = Path(__file__).with_name("json")
_hints = functools.cache(typing.get_type_hints)


def _type_schema(tp: Any, defs: dict) -> dict:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        (inner,) = [t for t in typing.get_args(tp) if t is not type(None)]
        return {"anyOf": [_type_schema(inner, defs), {"type": "null"}]}
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    if tp is str:
        return {"type": "string", "maxLength": MAX_STR_LEN}
    if origin is list:
        return {"type": "array", "items": _type_schema(typing.get_args(tp)[0], defs), "maxItems": MAX_LIST_LEN}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(typing.get_args(tp)[1], defs)}
    if dataclasses.is_dataclass(tp):
        if tp.__name__ not in defs:
            defs[tp.__name__] = {}  # placeholder stops recursion
            defs[tp.__name__] = _object_schema(tp, defs)
        return {"$ref": f"#/$defs/{tp.__name__}"}
    raise TypeError(f"unsupported type {tp!r}")


def _object_schema(cls: type, defs: dict) -> dict:
    hints = _hints(cls)
    fields = dataclasses.fields(cls)
    required = [f.name for f in fields
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    return {"type": "object", "properties": {f.name: _type_schema(hints[f.name], defs) for f in fields},
            "required": required, "additionalProperties": False}


def message_schema(cls: type) -> dict:
    """Schema of a message as it travels: the envelope, with the message body in $defs."""
    defs: dict = {cls.KIND: {}}
    defs[cls.KIND] = _object_schema(cls, defs)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": cls.KIND,
            "description": f"opal {cls.KIND} v{cls.VERSION} (msgpack on the bus)",
            "type": "object", "additionalProperties": False, "required": ["type", "v", "ts", "body"],
            "properties": {"type": {"const": cls.KIND}, "v": {"const": cls.VERSION},
                           "ts": {"type": "integer", "description": "publish time, ns since the epoch"},
                           "src": {"type": "string", "maxLength": 256,
                                   "description": "the publishing <service>/<instance>, when known"},
                           "replay": {"type": "boolean",
                                      "description": "republished from a log into a live namespace: not answered"},
                           "body": {"$ref": f"#/$defs/{cls.KIND}"}},
            "$defs": dict(sorted(defs.items()))}


def schema_text(cls: type) -> str:
    return json.dumps(message_schema(cls), indent=2, sort_keys=True) + "\n"


def write_all(directory: Path = SCHEMA_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for cls in MESSAGES:
        path = directory / f"{cls.KIND}.schema.json"
        path.write_text(schema_text(cls))
        paths.append(path)
    return paths


if __name__ == "__main__":
    for written in write_all(Path(sys.argv[1]) if len(sys.argv) > 1 else SCHEMA_DIR):
        print(written)
