"""Garbage on every bus key: random bytes, wrong schema versions, the wrong message type, truncated messages.

Role: the bus half of the garbage fault of `dronestab eval faults` (and its test). `BusGarbage(bus, seed)` declares
a raw Zenoh publisher on every key of `schemas.topics.TOPICS` and, `run(duration_s, rate_hz)`, sends each key
`rate_hz` bad payloads a second, cycling through four kinds, and as many bad `ops/<verb>` queries (the replies are
ignored). Every payload is non-empty (an empty query payload means a default request to `Bus.serve_ops`) and none
decodes as the key's type: a subscriber must count it (`BusStats.bad`), log it once per kind and drop it.

Threads: `run` blocks the caller for `duration_s` (call it from a thread of its own to keep flying meanwhile).
"""

from __future__ import annotations

import random
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgspec

from schemas import codec, topics
from schemas.base import Message
from schemas.ops import OpsRequest

KINDS = ("random-bytes", "wrong-version", "wrong-type", "truncated")
RANDOM_BYTES = (1, 512)  # [bytes] length range of a random payload
QUERY_TIMEOUT_S = 0.5  # [s] of a garbage ops query (nobody waits for its reply)


def wrong_version(msg_type: type[Message]) -> bytes:
    """A default message of `msg_type` encoded with schema_version one above the supported one."""
    fields = msgspec.to_builtins(msg_type())
    assert isinstance(fields, dict)
    fields["schema_version"] = msg_type.SCHEMA_VERSION + 1
    return msgspec.msgpack.encode(fields)


def _other_type(msg_type: type[Message]) -> type[Message]:
    for other in topics.ALL_MESSAGE_TYPES:
        if other is not msg_type and set(other.__struct_fields__) - set(msg_type.__struct_fields__):
            return other
    raise AssertionError("every message type has the same fields")


@dataclass
class GarbageStats:
    """What was sent, per key and per kind."""

    per_key: Counter[str] = field(default_factory=Counter)
    per_kind: Counter[str] = field(default_factory=Counter)

    @property
    def total(self) -> int:
        return sum(self.per_kind.values())


class BusGarbage:
    """Sends bad payloads on every topic key and every ops key of one drone."""

    def __init__(self, bus: Any, seed: int = 0, *, ops: bool = True) -> None:
        self.bus = bus
        self.rng = random.Random(f"{seed}:bus-garbage")
        self.stats = GarbageStats()
        self._pubs = {t: bus.session.declare_publisher(bus.key(t)) for t in topics.TOPICS}
        self._ops = topics.OPS_VERBS if ops else ()
        self._good = {t: codec.encode(msg_type()) for t, msg_type in topics.TOPICS.items()}

    def payload(self, msg_type: type[Message], good: bytes, kind: str) -> bytes:
        """One bad payload of `kind` for a key carrying `msg_type` (`good`: a valid encoding to truncate)."""
        if kind == "random-bytes":
            return self.rng.randbytes(self.rng.randint(*RANDOM_BYTES))
        if kind == "wrong-version":
            return wrong_version(msg_type)
        if kind == "wrong-type":
            return codec.encode(_other_type(msg_type)())
        return good[: self.rng.randrange(1, len(good))] if len(good) > 1 else b"\xc1"  # 0xc1: never valid msgpack

    def send_round(self, i: int) -> None:
        """One bad payload on every key, of kind number `i` (mod the kinds)."""
        kind = KINDS[i % len(KINDS)]
        for topic, pub in self._pubs.items():
            msg_type = topics.TOPICS[topic]
            pub.put(self.payload(msg_type, self._good[topic], kind))
            self.stats.per_key[topic] += 1
            self.stats.per_kind[kind] += 1
        for verb in self._ops:
            data = self.payload(OpsRequest, codec.encode(OpsRequest(verb=verb)), kind)
            self.bus.session.get(
                topics.ops_key(self.bus.drone_id, verb), handler=lambda _reply: None, payload=data,
                timeout=QUERY_TIMEOUT_S,
            )  # fmt: skip
            self.stats.per_key[f"ops/{verb}"] += 1
            self.stats.per_kind[kind] += 1

    def run(self, duration_s: float, rate_hz: float = 20.0) -> GarbageStats:
        """Send `rate_hz` rounds a second for `duration_s`."""
        period = 1.0 / rate_hz
        deadline = time.monotonic() + duration_s
        next_t = time.monotonic()
        i = 0
        while (now := time.monotonic()) < deadline:
            self.send_round(i)
            i += 1
            next_t += period
            time.sleep(max(0.0, min(next_t - now, deadline - now)))
        return self.stats

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
