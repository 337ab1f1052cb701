"""MessagePack codec for bus messages: strict, typed decoding with a single error type.

`encode(msg)` stamps nothing: callers set `t_pub_ns` (the bus helpers do). `decode(data, Type)` returns a `Type` or
raises `SchemaError` for anything else: bad bytes, wrong type, unknown fields, out-of-range values, wrong schema
version. Decoders are cached per type.
"""

from __future__ import annotations

import functools
from typing import TypeVar

import msgspec

from schemas.base import Message

M = TypeVar("M", bound=Message)

_encoder = msgspec.msgpack.Encoder()


class SchemaError(ValueError):
    """A payload is not a valid message of the expected type and schema version."""


def encode(msg: Message) -> bytes:
    """Encode a message as MessagePack bytes."""
    return _encoder.encode(msg)


@functools.cache
def _decoder(msg_type: type[M]) -> msgspec.msgpack.Decoder[M]:
    return msgspec.msgpack.Decoder(msg_type)


def decode(data: bytes | bytearray | memoryview, msg_type: type[M]) -> M:
    """Decode `data` strictly as `msg_type`; raise SchemaError on any mismatch."""
    try:
        result: M = _decoder(msg_type).decode(data)
        return result
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError, TypeError) as exc:
        raise SchemaError(f"{msg_type.__name__}: {exc}") from exc


def to_builtins(msg: Message) -> object:
    """A JSON-friendly view of a message (bytes become base64 strings), for `bus echo` and logs."""
    return msgspec.to_builtins(msg)
