"""JSON Schema export of every message type (`dronestab schemas export DIR`), for clients in other languages."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec

from schemas.topics import ALL_MESSAGE_TYPES, TOPICS


def schema_of(msg_type: type[msgspec.Struct]) -> dict[str, object]:
    """JSON Schema (draft 2020-12) of one message type, with the topic(s) and version in its header."""
    schema: dict[str, object] = msgspec.json.schema(msg_type)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = msg_type.__name__
    schema["x-dronestab-schema-version"] = getattr(msg_type, "SCHEMA_VERSION", 1)
    schema["x-dronestab-topics"] = [t for t, ty in TOPICS.items() if ty is msg_type]
    schema["x-dronestab-encoding"] = "msgpack"
    return schema


def export_all(directory: Path) -> list[Path]:
    """Write `<Type>.schema.json` for every message type into directory; return the written paths."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for msg_type in ALL_MESSAGE_TYPES:
        path = directory / f"{msg_type.__name__}.schema.json"
        path.write_text(json.dumps(schema_of(msg_type), indent=2, sort_keys=True) + "\n")
        written.append(path)
    return written
