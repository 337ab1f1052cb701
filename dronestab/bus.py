"""The Zenoh bus: one helper builds the `zenoh.Config`, typed publish/subscribe under `dronestab/<drone_id>/`.

Defaults keep every session on loopback: multicast and gossip scouting off, explicit endpoints only (the router
`dronestab router` listens on tcp/127.0.0.1:7447 and every service connects to it), lease 1 s so a dead process's
liveliness token vanishes within about a second. `--mode`, `--connect`, `--listen` and `--zenoh-config FILE.json5`
override them.

A router gives up on a session whose queue has had no room for `ROUTER_BLOCK_WAIT_BEFORE_CLOSE_US` while a lossless
(CongestionControl.BLOCK) message for it waits, and closes it (zenoh's default waits 5 s). A subscriber that stops
reading (SIGSTOP, a hung process) fills that queue; the lossless message waiting there then holds up the small ones for
the same session (its navdata, say) and with them the router's forwarding from the sessions that send them, to every
subscriber: measured, navdata reached nobody for 1.6-1.8 s of a 3 s stop
(tests/integration/test_bus_stopped_subscriber.py). The lease ends such a session too, but only after `lease_ms`; a
healthy subscriber on loopback is never the megabytes behind (socket buffers, then the queue) it takes to get there.

Why services default to *client* mode and not peer mode: with zenoh 1.10, peers attached to a router exchange no
data once gossip scouting is off (measured here: a peer's put never reached another peer through the router, while
clients of the same router got it at once). Peer mode stays available (`--mode peer`) for direct peer links with
explicit `--listen`/`--connect` pairs.

Callbacks run on Zenoh's threads and never block: they decode and hand the message to a latest-value slot (video,
state), a bounded FIFO (commands, keyframes) or a non-blocking user callback. Undecodable payloads (wrong type,
wrong schema version, garbage) are counted per topic, logged once per kind, and dropped.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, Literal, TypeVar

import msgspec
import zenoh

from dronestab.tunables import check_tunables, tunable
from schemas import codec, topics
from schemas.base import Message, now_ns
from schemas.ops import OpsReply, OpsRequest

HOST = socket.gethostname()  # in the publisher graph's tokens (`bus list`)
log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
REQUEST_RETRY_S = 0.05  # [s] pause before asking again when no queryable answered
OPEN_TRY_MS = 500  # [ms] one attempt to reach the router when opening a client session
ROUTER_BLOCK_WAIT_BEFORE_CLOSE_US = 200_000  # [µs] router: longest wait for room for a lossless message to a session
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")


class BusError(RuntimeError):
    """The bus could not be configured or opened."""


@dataclass(frozen=True)
class BusOptions:
    """How a process joins the bus. Tunables with units; validated on construction."""

    mode: Literal["peer", "client", "router"] = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = ()
    config_file: Path | None = None  # a zenoh JSON5 config applied first; the fields above override it
    lease_ms: int = tunable(1000, "ms", 100, 60000)  # link lease; liveliness of a dead peer ends after about this long
    secure_dir: Path | None = None  # the secure profile: a `dronestab certs` folder (TLS + mTLS, dronestab/security.py)
    identity: str | None = None  # with secure_dir: whose certificate (`link`, `operator`, ...; a router is `router`)

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise BusError(f"bus mode must be peer, client or router, got {self.mode!r}")
        for ep in (*self.connect, *self.listen):
            if not _ENDPOINT.match(ep):
                raise BusError(f"bad Zenoh endpoint {ep!r}: expected e.g. tcp/127.0.0.1:7447")
        check_tunables(self, BusError, "bus")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise BusError(f"Zenoh config file {self.config_file} does not exist")
        if (self.secure_dir is None) != (self.identity is None):
            raise BusError("--secure DIR and --identity NAME go together")
        if self.secure_dir is not None:
            from dronestab import security

            try:
                security.secure_files(self.secure_dir, self.identity or "")
                for ep in (*self.connect, *self.listen):
                    security.to_tls(ep)
            except security.SecurityError as exc:
                raise BusError(str(exc)) from exc


def make_config(opts: BusOptions) -> zenoh.Config:
    """The one place a `zenoh.Config` is built (loopback, no scouting, explicit endpoints)."""
    conf = zenoh.Config.from_file(str(opts.config_file)) if opts.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(opts.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    conf.insert_json5("transport/link/tx/lease", str(opts.lease_ms))
    conf.insert_json5("transport/link/tx/keep_alive", "4")
    conf.insert_json5("scouting/delay", "0")  # [ms] nothing to scout: do not wait at open
    # Services may start before the router: keep retrying instead of failing to open.
    conf.insert_json5("connect/exit_on_failure", json.dumps({"router": False, "peer": False, "client": False}))
    conf.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": -1}))
    conf.insert_json5("timestamping/enabled", json.dumps({"router": False, "peer": False, "client": False}))
    if opts.mode == "router":  # a stopped subscriber of a lossless key must not stall the bus (module docstring)
        conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                          str(ROUTER_BLOCK_WAIT_BEFORE_CLOSE_US))  # fmt: skip
    if opts.secure_dir is not None and opts.identity is not None:
        _make_secure(conf, opts)
    return conf


def _make_secure(conf: zenoh.Config, opts: BusOptions) -> None:
    """The secure profile on top of the loopback defaults: TLS endpoints only, this identity's certificate both
    ways, and on a router the access-control policy of dronestab/security.py."""
    from dronestab import security

    files = security.secure_files(opts.secure_dir, opts.identity)  # type: ignore[arg-type]
    conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    conf.insert_json5("connect/endpoints", json.dumps([security.to_tls(ep) for ep in opts.connect]))
    conf.insert_json5("listen/endpoints", json.dumps([security.to_tls(ep) for ep in opts.listen]))
    for name, value in security.tls_settings(files).items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    if opts.mode == "router":
        conf.insert_json5("access_control", security.access_control_json())


@dataclass
class BusStats:
    """Per-topic counts of received and dropped messages, for status messages and `bus` tools."""

    received: collections.Counter[str] = field(default_factory=collections.Counter)
    bad: collections.Counter[str] = field(default_factory=collections.Counter)
    _logged: set[tuple[str, str]] = field(default_factory=set)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @staticmethod
    def kind_of(exc: Exception) -> str:
        """What went wrong, without the particulars: the cause's type and its message with numbers, quoted values
        and positions dropped (SchemaError's text is "Type: cause"), so one kind is logged once, not per sample."""
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        text = str(exc).split(": ", 1)[1] if isinstance(exc, codec.SchemaError) and ": " in str(exc) else str(exc)
        text = re.sub(r"`[^`]*`|'[^']*'|\d+", "#", text)
        return f"{type(cause).__name__}:{text[:60]}"

    def count_bad(self, topic: str, exc: Exception) -> None:
        kind = self.kind_of(exc)
        with self._lock:
            self.bad[topic] += 1
            first = (topic, kind) not in self._logged
            self._logged.add((topic, kind))
        if first:
            log.warning("dropping undecodable message on %s: %s (logged once per kind)", topic, exc)


class Latest(Generic[M]):
    """A ring of one: the newest message of a topic, with a sequence counter and a wait."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._msg: M | None = None
        self._count = 0

    def _put(self, msg: M) -> None:
        with self._cond:
            self._msg = msg
            self._count += 1
            self._cond.notify_all()

    @property
    def count(self) -> int:
        """How many messages arrived so far."""
        return self._count

    def get(self) -> M | None:
        """The newest message, or None if none arrived yet."""
        return self._msg

    def wait_newer(self, seen: int, timeout: float) -> tuple[M | None, int]:
        """Block until more than `seen` messages arrived (or timeout); return (newest, count)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._count <= seen:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            return self._msg, self._count


class Fifo(Generic[M]):
    """A bounded FIFO: nothing is lost until `maxlen`; beyond that the oldest is dropped and counted."""

    def __init__(self, maxlen: int) -> None:
        self._q: collections.deque[M] = collections.deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self.overflow = 0

    def _put(self, msg: M) -> None:
        with self._cond:
            if len(self._q) == self._q.maxlen:
                self.overflow += 1
            self._q.append(msg)
            self._cond.notify_all()

    def get(self, timeout: float | None = None) -> M | None:
        """Pop the oldest message, waiting up to timeout seconds (None: do not wait)."""
        with self._cond:
            if not self._q and timeout:
                self._cond.wait_for(lambda: bool(self._q), timeout)
            return self._q.popleft() if self._q else None

    def __len__(self) -> int:
        return len(self._q)


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key; stamps `t_pub_ns`."""

    def __init__(self, publisher: zenoh.Publisher, msg_type: type[M]) -> None:
        self._pub = publisher
        self._type = msg_type

    def put(self, msg: M) -> None:
        if not isinstance(msg, self._type):
            raise TypeError(f"expected {self._type.__name__}, got {type(msg).__name__}")
        stamped = msgspec.structs.replace(msg, t_pub_ns=now_ns())
        self._pub.put(codec.encode(stamped))


class Bus:
    """One service's session on the bus: typed pub/sub under `dronestab/<drone_id>/`, ops queries, liveliness."""

    def __init__(self, session: zenoh.Session, drone_id: str, service: str, *, owns_session: bool = True) -> None:
        self.session = session
        self.drone_id = topics.validate_drone_id(drone_id)
        self.service = service
        self._owns_session = owns_session  # False for a `sibling`: close() leaves the shared session open
        self.stats = BusStats()
        self._closables: list[object] = []
        self._closed = False
        self._token = session.liveliness().declare_token(topics.alive_key(drone_id, service))
        self.started_ns = now_ns()
        since = topics.alive_since_key(drone_id, service, self.started_ns, HOST, os.getpid())
        self._closables.append(session.liveliness().declare_token(since))
        self._ops_pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix=f"{service}-ops")

    @classmethod
    def open(cls, opts: BusOptions, drone_id: str, service: str, wait_s: float | None = None) -> Bus:
        """Open a session. A client needs its router: retry until `wait_s` runs out (None: wait for ever,
        as services do, saying so every few seconds), then raise BusError with what to start."""
        conf = make_config(opts)
        if opts.mode == "client":
            conf.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": OPEN_TRY_MS}))
        deadline = None if wait_s is None else time.monotonic() + wait_s
        next_note = time.monotonic() + 3.0
        while True:
            try:
                session = zenoh.open(conf)
                break
            except Exception as exc:  # zenoh raises its own ZError
                where = ", ".join(opts.connect) or "(no endpoint)"
                if opts.mode != "client" or (deadline is not None and time.monotonic() >= deadline):
                    raise BusError(
                        f"no Zenoh router reachable at {where} ({exc}); start `dronestab router` or `dronestab up`, "
                        "or pass --connect"
                    ) from exc
                if time.monotonic() >= next_note:
                    log.warning("%s: waiting for the bus router at %s", service, where)
                    next_note = time.monotonic() + 10.0
        return cls(session, drone_id, service)

    def sibling(self, drone_id: str) -> Bus:
        """The same service for another drone on this bus's session (one process serving several drones, e.g. the
        viewer of `--drone-id d2 --drone-id d3`): its own keys, liveliness token and ops pool; closing it leaves the
        session to its owner, who must outlive it."""
        return Bus(self.session, drone_id, self.service, owns_session=False)

    def key(self, topic: str) -> str:
        return topics.key(self.drone_id, topic)

    # --- publish -------------------------------------------------------------------------------------------
    def publisher(
        self, topic: str, msg_type: type[M] | None = None, *, express: bool = False, lossless: bool = False
    ) -> TypedPublisher[M]:
        """A typed publisher for a topic of the DESIGN table (type checked against the table). Streams drop a sample
        when the transmit queue is full (a newer one follows); `lossless` publishers (keyframe candidates, map
        snapshots: rare, large, each one needed) block until it has room instead."""
        expected = topics.TOPICS.get(topic)
        msg_type = msg_type or expected  # type: ignore[assignment]
        if msg_type is None:
            raise BusError(f"unknown topic {topic!r} and no message type given")
        if expected is not None and expected is not msg_type:
            raise BusError(f"topic {topic} carries {expected.__name__}, not {msg_type.__name__}")
        pub = self.session.declare_publisher(
            self.key(topic),
            congestion_control=zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.INTERACTIVE_HIGH if express else zenoh.Priority.DATA,
            express=express,
        )
        self._closables.append(pub)
        graph = topics.graph_key(self.drone_id, self.service, HOST, os.getpid(), msg_type.__name__, topic)
        self._closables.append(self.session.liveliness().declare_token(graph))
        return TypedPublisher(pub, msg_type)

    # --- subscribe -----------------------------------------------------------------------------------------
    def _subscribe(self, topic: str, msg_type: type[M], deliver: Callable[[M], None]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = codec.decode(sample.payload.to_bytes(), msg_type)
            except codec.SchemaError as exc:
                self.stats.count_bad(topic, exc)
                return
            self.stats.received[topic] += 1
            deliver(msg)

        sub = self.session.declare_subscriber(self.key(topic), on_sample)
        self._closables.append(sub)

    def subscribe_latest(self, topic: str, msg_type: type[M]) -> Latest[M]:
        """Latest-value subscription (ring of 1): for video, navdata, state."""
        slot: Latest[M] = Latest()
        self._subscribe(topic, msg_type, slot._put)
        return slot

    def subscribe_fifo(self, topic: str, msg_type: type[M], maxlen: int = 1000) -> Fifo[M]:
        """FIFO subscription: for commands and keyframes, where order and every message count."""
        q: Fifo[M] = Fifo(maxlen)
        self._subscribe(topic, msg_type, q._put)
        return q

    def subscribe(self, topic: str, msg_type: type[M], callback: Callable[[M], None]) -> None:
        """Raw callback subscription; the callback runs on a Zenoh thread and must not block."""
        self._subscribe(topic, msg_type, callback)

    # --- operator requests ---------------------------------------------------------------------------------
    def serve_ops(self, verb: str, handler: Callable[[OpsRequest], OpsReply]) -> None:
        """Serve `ops/<verb>`: the handler runs on a worker thread (it may wait for the drone), never on Zenoh's."""
        key = topics.ops_key(self.drone_id, verb)

        def work(query: zenoh.Query, payload: bytes | None) -> None:
            t0 = time.monotonic()
            try:
                req = codec.decode(payload, OpsRequest) if payload else OpsRequest(verb=verb)  # type: ignore[arg-type]
                if req.verb != verb:
                    reply = OpsReply(verb=req.verb, ok=False, message=f"request verb {req.verb} sent to ops/{verb}")
                else:
                    reply = handler(req)
            except codec.SchemaError as exc:
                self.stats.count_bad(f"ops/{verb}", exc)
                reply = OpsReply(verb=verb, ok=False, message=f"bad request: {exc}")  # type: ignore[arg-type]
            except Exception as exc:  # a handler bug must still answer the operator
                log.exception("ops/%s handler failed", verb)
                reply = OpsReply(verb=verb, ok=False, message=f"internal error: {exc}")  # type: ignore[arg-type]
            reply = msgspec.structs.replace(reply, elapsed_s=time.monotonic() - t0, t_pub_ns=now_ns())
            try:
                query.reply(key, codec.encode(reply))
            finally:
                query.drop()

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None
            self._ops_pool.submit(work, query, payload)

        q = self.session.declare_queryable(key, on_query)
        self._closables.append(q)

    def request(self, verb: str, req: OpsRequest | None = None, timeout_s: float | None = None) -> OpsReply:
        """Send an operator request and wait for the reply; a missing server becomes a clear failed reply."""
        if req is None:
            # The service's own wait must end (with a clear reply) before the query's timeout does.
            service_wait = max(timeout_s - 0.5, 0.1) if timeout_s is not None else OpsRequest().timeout_s
            req = OpsRequest(verb=verb, timeout_s=service_wait)  # type: ignore[arg-type]
        timeout = timeout_s if timeout_s is not None else req.timeout_s + 1.0
        req = msgspec.structs.replace(req, t_pub_ns=now_ns(), t_sample_ns=now_ns())
        deadline = time.monotonic() + timeout
        key = topics.ops_key(self.drone_id, verb)
        while True:
            left = deadline - time.monotonic()
            for reply in self.session.get(key, payload=codec.encode(req), timeout=max(left, 0.01)):
                if reply.ok is not None:
                    try:
                        return codec.decode(reply.ok.payload.to_bytes(), OpsReply)
                    except codec.SchemaError as exc:
                        return OpsReply(verb=req.verb, ok=False, message=f"undecodable reply: {exc}")
                if reply.err is not None:
                    return OpsReply(verb=req.verb, ok=False, message=f"error reply: {reply.err.payload.to_string()}")
            # No queryable matched (yet): a service that just came up may still be declaring it. Ask again.
            if deadline - time.monotonic() < REQUEST_RETRY_S:
                break
            time.sleep(REQUEST_RETRY_S)
        return OpsReply(
            verb=req.verb,
            ok=False,
            message=f"no service answered ops/{verb} for drone {self.drone_id!r} within {timeout:.1f} s",
        )

    # --- data queries (schemas/topics.py QUERIES: a state asked for once, e.g. link/gop) ---------------------------
    def serve_query(self, topic: str, msg_type: type[M], answer: Callable[[], list[M]]) -> None:
        """Serve `topic` (a key of topics.QUERIES): every query gets one reply per message of `answer()`, in its
        order. `answer` runs on a Zenoh thread, so it must be quick (a copy under a lock)."""
        self._check_query(topic, msg_type)
        key = self.key(topic)

        def on_query(query: zenoh.Query) -> None:
            try:
                for msg in answer():
                    stamped = msgspec.structs.replace(msg, t_pub_ns=now_ns())
                    query.reply(key, codec.encode(stamped))
            except Exception:  # a bug must not take Zenoh's thread down; the asker sees a short answer
                log.exception("answering %s failed", topic)
            finally:
                query.drop()

        self._closables.append(self.session.declare_queryable(key, on_query))

    def query(self, topic: str, msg_type: type[M], timeout_s: float) -> list[M]:
        """Ask `topic` (a key of topics.QUERIES) once: the replies' messages in arrival order (one answering
        session's replies arrive in its order), [] when nobody answered within `timeout_s`; undecodable replies are
        counted and dropped."""
        self._check_query(topic, msg_type)
        out: list[M] = []
        # No consolidation: the default keeps only the latest reply per key, and every reply carries the same key.
        replies = self.session.get(self.key(topic), timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                out.append(codec.decode(reply.ok.payload.to_bytes(), msg_type))
            except codec.SchemaError as exc:
                self.stats.count_bad(topic, exc)
        return out

    @staticmethod
    def _check_query(topic: str, msg_type: type[Message]) -> None:
        expected = topics.QUERIES.get(topic)
        if expected is None:
            raise BusError(f"unknown query {topic!r}; known: {', '.join(topics.QUERIES)}")
        if expected is not msg_type:
            raise BusError(f"query {topic} answers {expected.__name__}, not {msg_type.__name__}")

    # --- liveliness ----------------------------------------------------------------------------------------
    def _liveliness_keys(self, keyexpr: str, timeout_s: float, enough: Callable[[set[str]], bool]) -> set[str]:
        """Keys of the liveliness tokens matching `keyexpr`, asked again (50 ms apart, until `timeout_s`) while the
        answer is not `enough`: a liveliness query now and then comes back without a token that a liveliness
        subscriber already saw (zenoh 1.10, clients behind a router; seen in CI and in test_bus)."""
        keys: set[str] = set()
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return keys
            for reply in self.session.liveliness().get(keyexpr, timeout=left):
                if reply.ok is not None:
                    keys.add(str(reply.ok.key_expr))
            if enough(keys) or deadline - time.monotonic() <= 0.05:
                return keys
            time.sleep(0.05)

    def alive_services(self, timeout_s: float = 1.0, expect: set[str] | None = None) -> set[str]:
        """Which services of this drone hold a liveliness token right now (asks again, up to `timeout_s`, while no
        other service than this one answers, or with `expect` while one of those names is missing: a query now and
        then returns only part of the tokens)."""
        prefix = topics.alive_key(self.drone_id, "")

        def names(keys: set[str]) -> set[str]:
            return {k[len(prefix) :] for k in keys}

        def enough(keys: set[str]) -> bool:
            return expect <= names(keys) if expect else bool(names(keys) - {self.service})

        return names(self._liveliness_keys(topics.alive_key(self.drone_id, "*"), timeout_s, enough))

    def service_starts(self, timeout_s: float = 1.0, expect: set[str] | None = None) -> dict[str, topics.ServiceStart]:
        """When and where each alive service of this drone started (the newest start per name); asks again until
        every name of `expect` has one, or `timeout_s`."""

        def parse(keys: set[str]) -> dict[str, topics.ServiceStart]:
            out: dict[str, topics.ServiceStart] = {}
            for k in keys:
                st = topics.parse_alive_since_key(self.drone_id, k)
                if st is not None and (st.service not in out or st.started_ns > out[st.service].started_ns):
                    out[st.service] = st
            return out

        want = expect or set()
        keys = self._liveliness_keys(topics.key(self.drone_id, "alive/*/*/*/*"), timeout_s,
                                     lambda k: want <= set(parse(k)))  # fmt: skip
        return parse(keys)

    def publishers(self, timeout_s: float = 1.0) -> list[topics.PublisherToken]:
        """Every typed publisher of this drone on the bus now (the graph's liveliness tokens), sorted."""
        keys = self._liveliness_keys(topics.graph_query(self.drone_id), timeout_s, bool)
        found = {t for k in keys if (t := topics.parse_graph_key(self.drone_id, k)) is not None}
        return sorted(found, key=lambda t: (t.topic, t.service, t.host, t.pid))

    def wait_alive(self, service: str, timeout_s: float) -> bool:
        """Wait (on liveliness events, not sleeps) until `service` is alive; False on timeout."""
        ev = threading.Event()
        key = topics.alive_key(self.drone_id, service)

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                ev.set()

        sub = self.session.liveliness().declare_subscriber(key, on_token, history=True)
        try:
            return ev.wait(timeout_s)
        finally:
            sub.undeclare()

    def close(self) -> None:
        """Undeclare everything and close the session (if owned); a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        self._ops_pool.shutdown(wait=False, cancel_futures=True)
        for c in reversed(self._closables):
            with contextlib.suppress(Exception):  # already gone with the session
                c.undeclare()  # type: ignore[attr-defined]
        try:
            self._token.undeclare()
        finally:
            if self._owns_session:
                self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextmanager
def open_router(
    listen: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,), lease_ms: int = 1000, secure_dir: Path | None = None
) -> Iterator[zenoh.Session]:
    """A router-mode session (what `dronestab router` runs; tests run one in process on a free port). With
    `secure_dir`: TLS with mutual authentication as identity `router`, and the access-control policy."""
    identity = "router" if secure_dir is not None else None
    opts = BusOptions(mode="router", connect=(), listen=listen, lease_ms=lease_ms, secure_dir=secure_dir,
                      identity=identity)  # fmt: skip
    session = zenoh.open(make_config(opts))
    try:
        yield session
    finally:
        session.close()
