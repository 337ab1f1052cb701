"""Bus introspection core (`dronestab bus list|echo|hz|schema`, `dronestab alive`): no Zenoh in here.

What ROS users reach for with `rostopic`: which keys are live with which type and publisher, each message decoded
and readable, rates with their jitter, how old the data is, and the message definitions with units and frames. This
module holds the parts that can be tested without a bus: key and type resolution, a windowed meter of rate, jitter
and data age (`TopicMeter`), message summarising (big byte and array fields become `<h264 12345 bytes>`,
`<list of 100 float>`) and text/JSON formatting, the schema table (units and frames read from the field docs, which
start with `[unit]` by convention, and from the frame-suffix naming of DESIGN.md), and the liveliness tracker behind
`alive`. `services.ops.buscli` wires them to the bus; it runs on the CLI's main thread, Zenoh callbacks only queue.

Data age is `t_recv − t_sample_ns` (bus clock, wall time): the latency a consumer sees, including the sensor's
own delay the link compensates; transport is `t_recv − t_pub_ns`, the bus alone.
"""

from __future__ import annotations

import collections
import dataclasses
import difflib
import itertools
import json
import math
import re
import statistics
import time
import types
import typing
from collections import deque
from collections.abc import Iterable, Mapping, Sequence

import msgspec

from schemas import geometry, topics
from schemas.base import Message

DEFAULT_LIST_WINDOW_S = 2.0  # [s] `bus list`: how long to listen before printing the table
DEFAULT_HZ_WINDOW_S = 5.0  # [s] `bus hz`: sliding window of the statistics
DEFAULT_MAX_ITEMS = 16  # lists longer than this are summarised, not printed
WALL_NS_MIN = 10**15  # [ns] an `*_ns` field above this is a bus-clock time (after 1970-01-12), shown as a time


class BusInfoError(ValueError):
    """Bad input to a bus tool (unknown key or type): the message says what is known."""


# --- keys and types ------------------------------------------------------------------------------------------------
def resolve_key(arg: str, drone_id: str) -> tuple[str, str]:
    """(drone_id, relative key) for a key given relative (`link/navdata`) or full (`dronestab/ID/link/navdata`).
    Wildcards (`link/*`, `**`) pass as they are; a plain key must be one of `schemas.topics.TOPICS`."""
    key = arg.strip().strip("/")
    prefix = topics.PREFIX + "/"
    if key.startswith(prefix):
        parts = key[len(prefix) :].split("/", 1)
        if len(parts) != 2 or not parts[1]:
            raise BusInfoError(f"key {arg!r}: expected {prefix}<drone_id>/<topic>")
        drone_id, key = parts
    topics.validate_drone_id(drone_id)
    if "*" in key:
        return drone_id, key
    if key not in topics.TOPICS:
        close = difflib.get_close_matches(key, topics.TOPICS, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise BusInfoError(f"unknown key {key!r}{hint}; known keys: {', '.join(topics.TOPICS)}")
    return drone_id, key


def relative_key(full_key: str, drone_id: str) -> str:
    """`link/navdata` from `dronestab/<drone_id>/link/navdata` (the full key if it is not under that prefix)."""
    prefix = f"{topics.PREFIX}/{drone_id}/"
    return full_key[len(prefix) :] if full_key.startswith(prefix) else full_key


def schema_types() -> dict[str, type[msgspec.Struct]]:
    """Every message type and the geometry blocks they use, by name."""
    found: dict[str, type[msgspec.Struct]] = {t.__name__: t for t in topics.ALL_MESSAGE_TYPES}
    for name in ("Vec3", "Quat", "Pose", "StateVector"):
        found[name] = getattr(geometry, name)
    return found


def resolve_type(arg: str) -> type[msgspec.Struct]:
    """A schema type by name (case-insensitive, `Navdata`) or by the key carrying it (`link/navdata`)."""
    if arg.strip("/") in topics.TOPICS:
        return topics.TOPICS[arg.strip("/")]
    known = schema_types()
    by_lower = {k.lower(): v for k, v in known.items()}
    if arg.lower() in by_lower:
        return by_lower[arg.lower()]
    close = difflib.get_close_matches(arg, known, n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    raise BusInfoError(f"unknown message type {arg!r}{hint}; known types: {', '.join(sorted(known))}")


# --- rates, jitter, age --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TopicStats:
    """Statistics of one key over a window. Periods are inter-arrival times at this receiver."""

    count: int  # messages in the window
    window_s: float  # [s] the window they were counted over
    rate_hz: float | None  # [Hz] 1 / mean inter-arrival (None with fewer than 2 messages)
    period_std_s: float | None  # [s] standard deviation of the inter-arrival times (jitter)
    period_min_s: float | None  # [s]
    period_max_s: float | None  # [s] the longest gap
    age_median_s: float | None  # [s] t_recv − t_sample_ns, median (None: the publisher sets no sample time)
    age_p95_s: float | None  # [s] 95th percentile of the age
    transport_median_s: float | None  # [s] t_recv − t_pub_ns, median
    bandwidth_bps: float  # [B/s] payload bytes per second over the window
    bad: int  # undecodable messages in the window


def percentile(values: Sequence[float], q: float) -> float:
    """The q-quantile (0-1) of values, linear between order statistics (numpy's default); values not empty."""
    if not values:
        raise ValueError("percentile of no values")
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {q}")
    s = sorted(values)
    pos = q * (len(s) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


@dataclasses.dataclass
class _Arrival:
    t_recv_s: float  # [s] receiver's monotonic clock
    age_s: float | None
    transport_s: float | None
    size_b: int
    bad: bool


class TopicMeter:
    """Arrivals of one key in a sliding window of `window_s` seconds (receiver's monotonic clock)."""

    def __init__(self, window_s: float) -> None:
        if not window_s > 0:
            raise ValueError(f"window must be > 0 s, got {window_s}")
        self.window_s = window_s
        self.total = 0  # messages since the meter started
        self.first_s: float | None = None  # [s] monotonic time of the first arrival
        self._arrivals: deque[_Arrival] = deque()

    def add(
        self, t_recv_s: float, *, age_s: float | None = None, transport_s: float | None = None, size_b: int = 0,
        bad: bool = False,
    ) -> None:  # fmt: skip
        """One message arrived at `t_recv_s` [s] (monotonic), `age_s` after its sample time (None: unknown)."""
        self.total += 1
        if self.first_s is None:
            self.first_s = t_recv_s
        self._arrivals.append(_Arrival(t_recv_s, age_s, transport_s, size_b, bad))

    def _trim(self, now_s: float) -> None:
        while self._arrivals and self._arrivals[0].t_recv_s < now_s - self.window_s:
            self._arrivals.popleft()

    def stats(self, now_s: float) -> TopicStats:
        """Statistics of the arrivals within the window ending at `now_s` [s] (monotonic)."""
        self._trim(now_s)
        arr = list(self._arrivals)
        # A meter younger than its window has only seen part of it: rate over what it has seen.
        span_s = min(self.window_s, now_s - self.first_s) if self.first_s is not None else self.window_s
        span_s = max(span_s, 1e-9)
        periods = [b.t_recv_s - a.t_recv_s for a, b in itertools.pairwise(arr)]
        ages = [a.age_s for a in arr if a.age_s is not None]
        transports = [a.transport_s for a in arr if a.transport_s is not None]
        mean_period = statistics.fmean(periods) if periods else None
        return TopicStats(
            count=len(arr),
            window_s=span_s,
            rate_hz=1.0 / mean_period if mean_period else None,
            period_std_s=statistics.pstdev(periods) if periods else None,
            period_min_s=min(periods) if periods else None,
            period_max_s=max(periods) if periods else None,
            age_median_s=statistics.median(ages) if ages else None,
            age_p95_s=percentile(ages, 0.95) if ages else None,
            transport_median_s=statistics.median(transports) if transports else None,
            bandwidth_bps=sum(a.size_b for a in arr) / span_s,
            bad=sum(a.bad for a in arr),
        )


def ages_s(t_recv_ns: int, msg: Message) -> tuple[float | None, float | None]:
    """(age, transport) [s] of a message received at `t_recv_ns` (bus clock); None where the stamp is unset."""
    age = (t_recv_ns - msg.t_sample_ns) * 1e-9 if msg.t_sample_ns > 0 else None
    transport = (t_recv_ns - msg.t_pub_ns) * 1e-9 if msg.t_pub_ns > 0 else None
    return age, transport


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e3:.1f}"


def format_hz(key: str, s: TopicStats) -> str:
    """One `bus hz` report, like rostopic hz: rate, jitter, age."""
    if s.count == 0:
        return f"{key}: no messages in the last {s.window_s:.1f} s"
    if s.rate_hz is None:
        return f"{key}: 1 message in the last {s.window_s:.1f} s (no rate yet)"
    lines = [
        f"{key}: average rate {s.rate_hz:.2f} Hz  ({s.count} messages in {s.window_s:.1f} s)",
        f"  inter-arrival: min {_ms(s.period_min_s)} ms  max {_ms(s.period_max_s)} ms  std {_ms(s.period_std_s)} ms",
    ]
    if s.age_median_s is not None:
        lines.append(
            f"  age (now - t_sample): median {_ms(s.age_median_s)} ms  p95 {_ms(s.age_p95_s)} ms"
            f"   transport (now - t_pub): median {_ms(s.transport_median_s)} ms"
        )
    else:
        lines.append("  age: the publisher sets no t_sample_ns")
    if s.bad:
        lines.append(f"  undecodable: {s.bad}")
    return "\n".join(lines)


# --- summarising and formatting messages ---------------------------------------------------------------------------
def summarise(value: object, max_items: int = DEFAULT_MAX_ITEMS, *, _codec: str | None = None) -> object:
    """A JSON-friendly view of a message: structs become dicts (array-like ones such as Vec3 lists), bytes a
    `<h264 N bytes>`/`<N bytes>` note, lists longer than `max_items` a `<list of N float>` note, non-finite
    floats None."""
    if isinstance(value, msgspec.Struct):
        names = value.__struct_fields__
        if getattr(value, "__struct_config__", None) is not None and value.__struct_config__.array_like:
            return [summarise(getattr(value, n), max_items) for n in names]
        codec = getattr(value, "codec", None)
        codec = codec if isinstance(codec, str) else None
        return {n: summarise(getattr(value, n), max_items, _codec=codec) for n in names}
    if isinstance(value, bytes | bytearray | memoryview):
        n = len(value)
        return f"<{_codec} {n} bytes>" if _codec else f"<{n} bytes>"
    if isinstance(value, list | tuple):
        if len(value) > max_items:
            kinds = sorted({type(v).__name__ for v in value})
            return f"<list of {len(value)} {'/'.join(kinds)}>"
        return [summarise(v, max_items) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _scalar(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, str):
        return v if v.startswith("<") and v.endswith(">") else json.dumps(v, ensure_ascii=False)
    if v is None:
        return "null"
    return str(v)


def _clock(t_ns: int) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t_ns / 1e9)) + f".{(t_ns // 1_000_000) % 1000:03d}"


def _text_lines(value: object, indent: str, t_recv_ns: int | None) -> list[str]:
    lines: list[str] = []
    assert isinstance(value, dict)
    for name, v in value.items():
        if isinstance(v, dict):
            lines.append(f"{indent}{name}:")
            lines += _text_lines(v, indent + "  ", t_recv_ns)
        elif isinstance(v, list) and any(isinstance(x, dict) for x in v):
            lines.append(f"{indent}{name}:")
            for x in v:
                lines += (
                    [f"{indent}  -", *_text_lines(x, indent + "    ", t_recv_ns)]
                    if isinstance(x, dict)
                    else [f"{indent}  - {_scalar(x)}"]
                )
        elif isinstance(v, list):
            lines.append(f"{indent}{name}: [{', '.join(_scalar(x) for x in v)}]")
        else:
            line = f"{indent}{name}: {_scalar(v)}"
            if name.endswith("_ns") and isinstance(v, int) and v > WALL_NS_MIN:
                line += f"   # {_clock(v)}"
                if t_recv_ns is not None:
                    dt_ms = (t_recv_ns - v) * 1e-6
                    line += f", {abs(dt_ms):.1f} ms {'before' if dt_ms >= 0 else 'after'} receipt"
            lines.append(line)
    return lines


def format_text(key: str, msg: Message, t_recv_ns: int | None = None, max_items: int = DEFAULT_MAX_ITEMS) -> str:
    """A message as readable text (`bus echo`): a `---` header with key and type, then `field: value` lines."""
    header = f"--- {key}  {type(msg).__name__}"
    if t_recv_ns is not None:
        header += f"  received {_clock(t_recv_ns)}"
    return "\n".join([header, *_text_lines(summarise(msg, max_items), "", t_recv_ns)])


def format_json(key: str, msg: Message, t_recv_ns: int, max_items: int = DEFAULT_MAX_ITEMS) -> str:
    """One JSON line (`bus echo --json`): {"key", "type", "t_recv_ns", "msg": {fields}}; big fields summarised."""
    record = {"key": key, "type": type(msg).__name__, "t_recv_ns": t_recv_ns, "msg": summarise(msg, max_items)}
    return json.dumps(record, ensure_ascii=False, allow_nan=False)


# --- schemas -------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FieldRow:
    """One field of a schema, flattened (`state.x` for nested structs)."""

    name: str
    type: str
    unit: str  # e.g. "m/s", "" when the doc gives none
    frame: str  # e.g. "body", "world", "map <- cam", "" when none
    range: str  # msgspec constraints, e.g. ">= 0", "[-1, 1]"
    default: str
    doc: str


_UNIT = re.compile(r"^\s*\[([^\]]+)\]\s*")
_FRAME = re.compile(r"\b(world|body|map|camera|cam|parent|image|drone)\b(?= frame| [xyz]\b)")  # "body frame", "body x"
_FRAME_SUFFIX = re.compile(r"_(world|body|map|cam)$")
_TRANSFORM = re.compile(r"^T_([a-z]+)_([a-z]+)$")


def _split_annotated(tp: object) -> tuple[object, list[msgspec.Meta]]:
    if typing.get_origin(tp) is typing.Annotated:
        base, *extras = typing.get_args(tp)
        return base, [m for m in extras if isinstance(m, msgspec.Meta)]
    return tp, []


def type_name(tp: object) -> str:
    """Readable name of a field type: `float | None`, `list[float]`, `'front' | 'bottom'`, `Vec3`."""
    tp, _ = _split_annotated(tp)
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " | ".join(type_name(a) for a in typing.get_args(tp))
    if origin is not None:
        args = ", ".join(type_name(a) for a in typing.get_args(tp))
        return f"{getattr(origin, '__name__', str(origin))}[{args}]"
    if tp is type(None):
        return "None"
    return getattr(tp, "__name__", str(tp))


def _range(metas: Iterable[msgspec.Meta]) -> str:
    lo = hi = None
    for m in metas:
        lo = m.ge if m.ge is not None else lo
        hi = m.le if m.le is not None else hi
    if lo is not None and hi is not None:
        return f"[{lo}, {hi}]"
    if lo is not None:
        return f">= {lo}"
    return f"<= {hi}" if hi is not None else ""


def _frame(name: str, doc: str) -> str:
    m = _TRANSFORM.match(name)
    if m:
        return f"{m.group(1)} <- {m.group(2)}"
    m = _FRAME.search(doc)
    if m:
        return m.group(1)
    m = _FRAME_SUFFIX.search(name)
    return m.group(1) if m else ""


def _struct_of(tp: object) -> type[msgspec.Struct] | None:
    """The Struct type inside a field type (`Vec3 | None` → Vec3), if exactly one."""
    tp, _ = _split_annotated(tp)
    cands = [tp] if typing.get_origin(tp) is None else list(typing.get_args(tp))
    structs = [c for c in cands if isinstance(c, type) and issubclass(c, msgspec.Struct)]
    return structs[0] if len(structs) == 1 else None


def schema_rows(
    msg_type: type[msgspec.Struct], prefix: str = "", inherited: tuple[str, str] = ("", "")
) -> list[FieldRow]:
    """Every field of a schema with type, unit, frame, range, default and doc; nested structs are flattened
    (`state.x`), array-like ones (Vec3, Quat) stay one row with their components in the type."""
    hints = typing.get_type_hints(msg_type, include_extras=True)
    rows: list[FieldRow] = []
    for f in msgspec.structs.fields(msg_type):
        tp = hints[f.name]
        _, metas = _split_annotated(tp)
        doc = " ".join(m.description for m in metas if m.description)
        um = _UNIT.match(doc)
        unit = um.group(1) if um else inherited[0]
        frame = _frame(f.name, doc) or inherited[1]
        if " <- " in inherited[1] and frame in ("parent", "child"):  # Pose inside T_map_cam: parent = map
            frame = inherited[1].split(" <- ")[0 if frame == "parent" else 1]
        if f.default is not msgspec.NODEFAULT:
            default = repr(f.default) if not isinstance(f.default, bytes) else "b''"
        elif f.default_factory is not msgspec.NODEFAULT:
            default = "(factory)"
        else:
            default = "(required)"
        tname = type_name(tp)
        inner = _struct_of(tp)
        if inner is not None and inner.__struct_config__.array_like:
            tname = tname.replace(inner.__name__, f"{inner.__name__}({', '.join(inner.__struct_fields__)})")
            default = ""
        elif inner is not None:
            default = ""
        rows.append(FieldRow(prefix + f.name, tname, unit, frame, _range(metas), default, _UNIT.sub("", doc)))
        if inner is not None and not inner.__struct_config__.array_like:
            rows += schema_rows(inner, prefix + f.name + ".", (unit, frame))
    return rows


def format_schema(msg_type: type[msgspec.Struct]) -> str:
    """`bus schema TYPE`: header (module doc, keys, version, encoding) and one line per field."""
    import sys

    module_doc = (sys.modules[msg_type.__module__].__doc__ or "").strip().split("\n\n")[0]
    keys = [k for k, t in topics.TOPICS.items() if t is msg_type]
    head = [f"{msg_type.__name__}  ({msg_type.__module__})"]
    if msg_type.__doc__:
        head.append(f"  {msg_type.__doc__.strip()}")
    if module_doc:
        head.append("  " + " ".join(module_doc.split()))
    if issubclass(msg_type, Message):
        head.append(f"  keys: {', '.join(keys) or '(ops queries / none)'}   schema_version "
                    f"{msg_type.SCHEMA_VERSION}   encoding: msgpack (msgspec)")  # fmt: skip
    rows = schema_rows(msg_type)
    cols = [("field", [r.name for r in rows]), ("type", [r.type for r in rows]),
            ("unit", [r.unit or "-" for r in rows]), ("frame", [r.frame or "-" for r in rows]),
            ("range", [r.range or "-" for r in rows])]  # fmt: skip
    widths = [min(max(len(h), *(len(v) for v in vals)) if vals else len(h), 40) for h, vals in cols]
    lines = [*head, "", "  ".join(h.ljust(w) for (h, _), w in zip(cols, widths, strict=True)) + "  doc"]
    for i, r in enumerate(rows):
        cells = [vals[i].ljust(w) for (_, vals), w in zip(cols, widths, strict=True)]
        lines.append("  ".join(cells) + "  " + r.doc)
    return "\n".join(lines)


# --- liveliness ----------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class ServiceLife:
    """What the watch saw of one service's token `alive/<service>`."""

    name: str
    up: bool
    since_ns: int | None  # [ns] bus clock when it last appeared or started; None: unknown (up before the watch, and
    # no start token: a session of an older version)
    first_seen_ns: int  # [ns] when the watch first saw it
    where: str = ""  # host[pid] from its start token
    appearances: int = 1
    disappearances: int = 0
    down_since_ns: int | None = None

    @property
    def restarts_seen(self) -> int:
        """Disappear-then-reappear cycles seen while watching (a supervised restart, or a lease lost and back)."""
        return self.appearances - 1


class AliveTracker:
    """Turns liveliness events into per-service state. `started_ns`: when the watch began (bus clock). Services
    `seed`ed from the first liveliness query were already up: their start time and host come from their start
    tokens (`alive/<service>/<started_ns>/<host>/<pid>`, dronestab/bus.py); the supervisor logs restarts but does
    not publish them, so restarts are the disappear/reappear cycles seen while watching."""

    def __init__(self, started_ns: int, own: str = "") -> None:
        self.started_ns = started_ns
        self.own = own
        self.services: dict[str, ServiceLife] = {}

    def seed(self, names: Iterable[str], t_ns: int, starts: Mapping[str, topics.ServiceStart] | None = None) -> None:
        """Services alive when the watch began (from a liveliness query), with their start tokens if any."""
        starts = starts or {}
        for name in names:
            if name != self.own and name not in self.services:
                st = starts.get(name)
                where = f"{st.host}[{st.pid}]" if st else ""
                self.services[name] = ServiceLife(name, True, st.started_ns if st else None, t_ns, where=where)

    def on_start(self, st: topics.ServiceStart) -> None:
        """A start token appeared (a service started or restarted while watching): its host and pid."""
        s = self.services.get(st.service)
        if s is not None and (s.since_ns is None or st.started_ns >= s.since_ns - 10**9):
            s.where = f"{st.host}[{st.pid}]"

    def on_token(self, name: str, up: bool, t_ns: int) -> str | None:
        """A token appeared (up) or vanished; returns a line describing the change (None if nothing changed)."""
        if name == self.own:
            return None
        s = self.services.get(name)
        if s is None:
            if not up:
                return None
            self.services[name] = ServiceLife(name, True, t_ns, t_ns)
            return f"{_clock(t_ns)} {name} up"
        if up == s.up:
            return None
        s.up = up
        if up:
            s.appearances += 1
            s.since_ns, s.down_since_ns = t_ns, None
            return f"{_clock(t_ns)} {name} up again (restart {s.restarts_seen} seen)"
        s.disappearances += 1
        s.down_since_ns = t_ns
        return f"{_clock(t_ns)} {name} DOWN (token gone)"

    def table(self, now_ns: int) -> str:
        """One line per service: up/down, since when, restarts seen while watching."""
        if not self.services:
            return "no dronestab service is alive on the bus"
        watched_s = (now_ns - self.started_ns) * 1e-9
        watched = f" (watched {watched_s:.1f} s)" if watched_s >= 0.5 else ""
        lines = [f"{'service':<14} {'state':<5} {'since':<36} {'host[pid]':<24} restarts seen{watched}"]
        for name in sorted(self.services):
            s = self.services[name]
            if not s.up:
                assert s.down_since_ns is not None
                since = f"down since {_clock(s.down_since_ns)}"
            elif s.since_ns is None:
                since = f"before {_clock(self.started_ns)} (start unknown)"
            else:
                since = f"{_clock(s.since_ns)} ({(now_ns - s.since_ns) * 1e-9:.1f} s ago)"
            lines.append(f"{name:<14} {'up' if s.up else 'DOWN':<5} {since:<36} {s.where or '?':<24} {s.restarts_seen}")
        return "\n".join(lines)


def publishers_for(key: str, tokens: Iterable[topics.PublisherToken], sources: Iterable[str] = ()) -> str:
    """Who publishes `key`, from the publisher graph (each typed publisher's liveliness token): `service@host`, a
    pid when one service runs twice on a host, and the messages' own `source` when they carry one; '?' when no
    publisher declared itself (a raw Zenoh put, `dronestab replay`)."""
    mine = [t for t in tokens if t.topic == key]
    per_name = collections.Counter((t.service, t.host) for t in mine)
    names = [f"{t.service}@{t.host}" + (f"[{t.pid}]" if per_name[(t.service, t.host)] > 1 else "") for t in mine]
    text = ", ".join(dict.fromkeys(names)) or "?"
    srcs = sorted(set(sources))
    return text + (f" (source: {', '.join(srcs)})" if srcs else "")


def type_for(key: str, tokens: Iterable[topics.PublisherToken]) -> str:
    """The message type on `key`: the DESIGN table's, with any publisher that declared another type named."""
    expected = topics.TOPICS.get(key)
    declared = sorted({t.type_name for t in tokens if t.topic == key})
    if expected is None:
        return "/".join(declared) + " (not in schemas.topics)" if declared else "? (not in schemas.topics)"
    odd = [d for d in declared if d != expected.__name__]
    return expected.__name__ + (f" (declared: {', '.join(odd)})" if odd else "")
