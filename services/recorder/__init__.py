"""Flight recorder: the bus to an MCAP file (`dronestab record`) and back onto a bus (`dronestab replay`).

`record.py` writes (a Zenoh callback that only enqueues, one writer thread, small chunks flushed at least every
0.5 s so a crash loses at most that much); `replay.py` reads, tolerating a file cut short by a crash, and
republishes with the original timing. This module holds the key conventions both sides share.

The file format (documented here once):
- one MCAP channel per key expression; `topic` = the full key (`dronestab/<drone_id>/<topic>`), channel metadata
  `drone_id` and `relative_topic`;
- `message_encoding` "msgpack": the payload bytes exactly as they arrived on the bus, never re-encoded;
- keys whose relative topic is in `schemas.topics.TOPICS` carry a schema: encoding "jsonschema", name = the
  message type's name, data = `schemas.export.schema_of(type)`; any other key gets a schema-less channel (id 0);
- `log_time` = receipt time on the recorder (`time.time_ns()`, bus clock), `publish_time` = the message's
  `t_pub_ns` if the payload decodes as a dronestab message, else the receipt time;
- chunks of about 64 KiB (zstd), one file-level Metadata record "dronestab.recording" (key expression, drone id,
  start time).
Operator requests (Zenoh queries) and liveliness tokens are not pub/sub samples and are not recorded.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from typing import Final

from schemas import topics

MESSAGE_ENCODING: Final = "msgpack"
SCHEMA_ENCODING: Final = "jsonschema"
METADATA_NAME: Final = "dronestab.recording"


def split_key(key: str) -> tuple[str, str] | None:
    """`dronestab/<id>/<topic>` -> (id, topic); None for a key outside the dronestab prefix."""
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != topics.PREFIX or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def topic_matches(relative_topic: str, patterns: Sequence[str]) -> bool:
    """Whether a relative topic (`link/video`) matches any fnmatch pattern (`link/*`); no patterns match all."""
    return not patterns or any(fnmatch.fnmatchcase(relative_topic, p) for p in patterns)


def swap_drone_id(key: str, new_drone_id: str | None) -> str:
    """The same key under another drone id (`dronestab/a/link/video` -> `dronestab/b/link/video`).

    None keeps the key. A key outside `dronestab/<id>/...` raises ValueError: it has no drone id to swap.
    """
    if new_drone_id is None:
        return key
    parts = split_key(key)
    if parts is None:
        raise ValueError(f"key {key!r} is not under {topics.PREFIX}/<drone_id>/: no drone id to swap")
    return topics.key(new_drone_id, parts[1])
