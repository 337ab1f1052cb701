"""The secure bus profile (`--secure DIR`): who may do what on the bus, as one table, and the Zenoh TLS settings.

By default every session stays on loopback and trusts every local process (dronestab/bus.py: tcp/127.0.0.1:7447,
no scouting). The secure profile is for a bus that leaves the machine: Zenoh over TLS with mutual authentication
(certificates made by `dronestab certs DIR`, dronestab/certs.py; the common name is the role) and the router's
access control, default deny, built here from the topic list (schemas/topics.py) and this table. Keys are relative
to `dronestab/*/` (every drone id).

| role (CN)  | may publish (put)                           | serves ops/<verb>        | may ask ops | alive/<name>   |
|------------|---------------------------------------------|--------------------------|-------------|----------------|
| link       | link/navdata, link/video, link/status       | takeoff land emergency   | –           | link           |
|            | (answers the query link/gop)                | trim calibrate_magneto   |             |                |
| vision     | vision/pose, vision/keyframe, vision/map    | keyframe                 | –           | vision, mapper |
|            | vision/stats (asks the query link/gop)      |                          |             |                |
| fusion     | fusion/state                                | –                        | –           | fusion         |
| control    | control/command, control/status             | hold goto init           | keyframe    | control        |
| sim        | sim/truth, vision/pose (`--oracle-vision`)  | push camera fault        | –           | sim            |
| supervisor | –                                           | –                        | land        | supervisor     |
| operator   | –                                           | –                        | every verb  | ctl-*, bus-*,  |
|            |                                             |                          |             | alive-*,       |
|            |                                             |                          |             | mission, teleop|
| viewer     | –                                           | –                        | –           | viewer         |
| recorder   | –                                           | –                        | –           | recorder       |
| router     | the hub itself: its certificate proves it to the clients                             |

Every authenticated role may subscribe to `dronestab/**` (read everything: viewers and the recorder are read-only
because they appear in no publish/ops column), watch and query liveliness, and receive replies to the queries it was
allowed to send. Everything else is denied: a put on `control/command` from anyone but `control` never leaves the
router, a query to `ops/*` from a viewer is dropped (its `request` times out with "no service answered"), a
queryable or liveliness token declared under another role's name is refused, and so is a publisher-graph token
(`graph/<service>/…/<topic>`, what `bus list` reads) for a topic the role may not publish. A process without a
certificate signed by the CA cannot finish the TLS handshake, and the router accepts no protocol but TLS.

Consequences, on purpose: `dronestab teleop`'s direct stick commands (a put on control/command) are refused on the
secure bus (its ops requests work); `dronestab replay` and the mock link's simulator topics (sim/truth, ops/push)
have no role. Reading is open to every authenticated role: this protects the drone from being flown by the wrong
process, not the telemetry from being read by a holder of a valid certificate.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from schemas import topics

ROUTER: Final = "router"
LINK: Final = "link"
VISION: Final = "vision"
FUSION: Final = "fusion"
CONTROL: Final = "control"
SIM: Final = "sim"
SUPERVISOR: Final = "supervisor"
OPERATOR: Final = "operator"
VIEWER: Final = "viewer"
RECORDER: Final = "recorder"

ROLES: Final[tuple[str, ...]] = (ROUTER, LINK, VISION, FUSION, CONTROL, SIM, SUPERVISOR, OPERATOR, VIEWER, RECORDER)
CA_CERT: Final = "ca.crt"
ALL_VERBS: Final = "*"


@dataclass(frozen=True)
class Grant:
    """What one role may do beyond reading: topics it publishes, ops verbs it serves and asks, alive names."""

    publish: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()  # ops verbs, or ("*",) for all of them
    alive: tuple[str, ...] = ()  # liveliness token names (key chunks; `$*` is a wildcard inside a chunk)
    answer: tuple[str, ...] = ()  # data queries it serves (keys of topics.QUERIES)
    query: tuple[str, ...] = ()  # data queries it may ask


# The table of the module docstring. Topics and verbs are checked against schemas/topics.py by `validate_grants`.
GRANTS: Final[dict[str, Grant]] = {
    LINK: Grant(
        publish=(topics.LINK_NAVDATA, topics.LINK_VIDEO, topics.LINK_STATUS),
        serve=("takeoff", "land", "emergency", "trim", "calibrate_magneto"),
        alive=("link",),
        answer=(topics.LINK_GOP,),
    ),
    VISION: Grant(
        publish=(topics.VISION_POSE, topics.VISION_KEYFRAME, topics.VISION_MAP, topics.VISION_STATS),
        serve=("keyframe",),
        alive=("vision", "mapper"),
        query=(topics.LINK_GOP,),
    ),
    FUSION: Grant(publish=(topics.FUSION_STATE,), alive=("fusion",)),
    CONTROL: Grant(
        publish=(topics.CONTROL_COMMAND, topics.CONTROL_STATUS),
        serve=("hold", "goto", "init"),
        ask=("keyframe",),
        alive=("control",),
    ),
    SIM: Grant(publish=(topics.SIM_TRUTH, topics.VISION_POSE), serve=("push", "camera", "fault"), alive=("sim",)),
    SUPERVISOR: Grant(ask=("land",), alive=("supervisor",)),
    OPERATOR: Grant(ask=(ALL_VERBS,), alive=("ctl-$*", "bus-$*", "alive-$*", "mission", "teleop")),
    VIEWER: Grant(alive=("viewer",)),
    RECORDER: Grant(alive=("recorder",)),
    ROUTER: Grant(),
}


# The identity a `dronestab` subcommand uses under `--secure DIR` when no `--identity` is given (`vision mapper` is
# `vision`); subcommands not listed (replay, bench, ...) need an explicit `--identity`.
DEFAULT_IDENTITY: Final[dict[str, str]] = {
    "link": LINK,
    "sim": SIM,
    "vision": VISION,
    "fusion": FUSION,
    "control": CONTROL,
    "view": VIEWER,
    "record": RECORDER,
    "ctl": OPERATOR,
    "mission": OPERATOR,
    "teleop": OPERATOR,
    "bus": OPERATOR,
    "alive": OPERATOR,
}


class SecurityError(ValueError):
    """The secure profile is misconfigured (missing certificate files, unknown identity, bad grant table)."""


def validate_grants(grants: dict[str, Grant]) -> None:
    """Every role known, every topic in schemas/topics.py, every verb an ops verb, each verb served by one role."""
    served: dict[str, str] = {}
    for role, g in grants.items():
        if role not in ROLES:
            raise SecurityError(f"grant for unknown role {role!r}")
        for t in g.publish:
            if t not in topics.TOPICS:
                raise SecurityError(f"role {role}: {t!r} is not a topic of schemas/topics.py")
        for q in (*g.answer, *g.query):
            if q not in topics.QUERIES:
                raise SecurityError(f"role {role}: {q!r} is not a query of schemas/topics.py")
        for v in (*g.serve, *(a for a in g.ask if a != ALL_VERBS)):
            if v not in topics.OPS_VERBS:
                raise SecurityError(f"role {role}: {v!r} is not an ops verb")
        for v in g.serve:
            if v in served:
                raise SecurityError(f"ops/{v} served by both {served[v]} and {role}")
            served[v] = role


def _keys(rel: tuple[str, ...]) -> list[str]:
    return [f"{topics.PREFIX}/*/{r}" for r in rel]


def _rule(rid: str, messages: list[str], keys: list[str], flows: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}


def access_control(grants: dict[str, Grant] | None = None) -> dict[str, Any]:
    """The router's `access_control` config: default deny, the shared read rule for every role, and per role the
    ingress rules of its grant. Ingress (a message arriving at the router from that role) is where writing is
    checked; egress (the router forwarding to a session) only needs the read rule."""
    grants = GRANTS if grants is None else grants
    validate_grants(grants)
    everything = [f"{topics.PREFIX}/**"]
    ops_all = [f"{topics.PREFIX}/*/ops/*"]
    alive_all = [f"{topics.PREFIX}/*/alive/**", f"{topics.PREFIX}/*/{topics.GRAPH}/**"]  # + start tokens, graph
    rules: list[dict[str, Any]] = [
        _rule("read", ["declare_subscriber"], everything, ["ingress", "egress"]),
        _rule("deliver", ["put", "delete"], everything, ["egress"]),
        # Queries reach the servers and replies the askers only after their ingress rule let them in.
        _rule("ops-route", ["declare_queryable", "query", "reply"], ops_all, ["egress"]),
        _rule("query-route", ["declare_queryable", "query", "reply"], _keys(tuple(topics.QUERIES)), ["egress"]),
        _rule("alive-watch", ["declare_liveliness_subscriber", "liveliness_query"], alive_all, ["ingress", "egress"]),
        _rule("alive-route", ["liveliness_token", "reply"], alive_all, ["egress"]),
    ]
    policies: list[dict[str, Any]] = [
        {"id": "authenticated", "rules": [r["id"] for r in rules], "subjects": ["authenticated"]}
    ]
    for role, g in grants.items():
        mine: list[str] = []
        if g.publish:
            rules.append(_rule(f"{role}-publish", ["put", "delete"], _keys(g.publish), ["ingress"]))
            mine.append(f"{role}-publish")
        if g.serve:
            keys = _keys(tuple(f"ops/{v}" for v in g.serve))
            rules.append(_rule(f"{role}-serve", ["declare_queryable", "reply"], keys, ["ingress"]))
            mine.append(f"{role}-serve")
        if g.ask:
            keys = ops_all if ALL_VERBS in g.ask else _keys(tuple(f"ops/{v}" for v in g.ask))
            rules.append(_rule(f"{role}-ask", ["query"], keys, ["ingress"]))
            mine.append(f"{role}-ask")
        if g.answer:
            rules.append(_rule(f"{role}-answer", ["declare_queryable", "reply"], _keys(g.answer), ["ingress"]))
            mine.append(f"{role}-answer")
        if g.query:
            rules.append(_rule(f"{role}-query", ["query"], _keys(g.query), ["ingress"]))
            mine.append(f"{role}-query")
        if g.alive:
            names = tuple(f"alive/{a}" for a in g.alive) + tuple(f"alive/{a}/*/*/*" for a in g.alive)  # + start
            rules.append(_rule(f"{role}-alive", ["liveliness_token"], _keys(names), ["ingress"]))
            mine.append(f"{role}-alive")
        if g.alive and g.publish:  # publisher-graph tokens: under its own names, for the topics it may publish only
            graph = tuple(f"{topics.GRAPH}/{a}/*/*/*/{t}" for a in g.alive for t in g.publish)
            rules.append(_rule(f"{role}-graph", ["liveliness_token"], _keys(graph), ["ingress"]))
            mine.append(f"{role}-graph")
        if mine:
            policies.append({"id": role, "rules": mine, "subjects": [role]})
    subjects = [{"id": "authenticated", "cert_common_names": list(ROLES)}]
    subjects += [{"id": role, "cert_common_names": [role]} for role in grants if any(p["id"] == role for p in policies)]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class SecureFiles:
    """The certificate files of one identity in a `dronestab certs` folder."""

    ca_cert: Path
    cert: Path
    key: Path


def secure_files(cert_dir: Path, identity: str) -> SecureFiles:
    """The CA certificate and the identity's certificate and key in `cert_dir`, each checked to exist."""
    cert_dir = Path(cert_dir)
    if not cert_dir.is_dir():
        raise SecurityError(f"--secure {cert_dir}: no such folder (make one with `dronestab certs {cert_dir}`)")
    if not identity or "/" in identity or identity.startswith("."):
        raise SecurityError(f"bad identity {identity!r}: expected a name such as link, control, operator")
    files = SecureFiles(cert_dir / CA_CERT, cert_dir / f"{identity}.crt", cert_dir / f"{identity}.key")
    for f in (files.ca_cert, files.cert, files.key):
        if not f.is_file():
            have = sorted(p.stem for p in cert_dir.glob("*.crt") if p.name != CA_CERT)
            raise SecurityError(
                f"--secure {cert_dir}: {f.name} missing (identities there: {', '.join(have) or 'none'})"
            )
    return files


def tls_settings(files: SecureFiles) -> dict[str, str | bool]:
    """`transport/link/tls/*` for mutual TLS: this identity's certificate when listening and when connecting, the
    CA to check the other side, the other side's name checked against its certificate."""
    return {
        "root_ca_certificate": str(files.ca_cert),
        "listen_certificate": str(files.cert),
        "listen_private_key": str(files.key),
        "connect_certificate": str(files.cert),
        "connect_private_key": str(files.key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def to_tls(endpoint: str) -> str:
    """`tcp/HOST:PORT` → `tls/HOST:PORT`; `tls/...` unchanged; anything else refused (the secure profile is TLS)."""
    proto, _, rest = endpoint.partition("/")
    if proto == "tls":
        return endpoint
    if proto == "tcp":
        return f"tls/{rest}"
    raise SecurityError(f"endpoint {endpoint!r}: the secure profile runs over TLS only (tcp/ or tls/ endpoints)")


def access_control_json(grants: dict[str, Grant] | None = None) -> str:
    """`access_control` as JSON, for `zenoh.Config.insert_json5`."""
    return json.dumps(access_control(grants))
