"""JSON Schemas generated from the message types.

The checked-in `schemas/json/<Kind>.schema.json` files are the published
contract; `python -m schemas.jsonschema` regenerates them and a test fails when
they drift from the code. The recorder stores them as MCAP schema records.
A body's schema (and those of the classes it nests) is msgspec's of the Struct
schemas/codec.py decodes it into, so the schemas state what the decoder checks:
required fields, no others, the length limits and 64-bit integers. Only NaN is
left out: JSON has no way to write it.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import msgspec

from schemas.codec import MAX_SOURCE_LEN, wire_struct
from schemas.messages import MESSAGES

SCHEMA_DIR = Path(__file__).with_name("json")


def message_schema(cls: type) -> dict:
    """Schema of a message as it travels: the envelope, with the message body in $defs."""
    (body,), defs = msgspec.json.schema_components([wire_struct(cls, finite=False)])
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": cls.KIND,
            "description": f"opal {cls.KIND} v{cls.VERSION} (msgpack on the bus)",
            "type": "object", "additionalProperties": False, "required": ["type", "v", "ts", "body"],
            "properties": {"type": {"const": cls.KIND}, "v": {"const": cls.VERSION},
                           "ts": {"type": "integer", "description": "publish time, ns since the epoch"},
                           "src": {"type": "string", "maxLength": MAX_SOURCE_LEN,
                                   "description": "the publishing <service>/<instance>, when known"},
                           "replay": {"type": "boolean",
                                      "description": "republished from a log into a live namespace: not answered"},
                           "body": body},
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
