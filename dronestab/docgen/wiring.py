"""Who publishes, subscribes, serves and requests what on the bus, read from the services' own source (no import,
no bus): the facts behind docs/architecture.svg and the "Bus interface" tables of docs/services/*.md.

Role: `scan()` parses each service's modules with `ast` and collects the calls `<bus>.publisher(TOPIC, ...)`,
`<bus>.subscribe(TOPIC, ...)` / `subscribe_latest` / `subscribe_fifo`, `<bus>.serve_ops(VERB, ...)` and
`request(VERB, ...)` (`<bus>`: a receiver whose name says bus; control's `<port>.submit(VERB, ...)` is a request).
A TOPIC or VERB is a string literal, a `topics.NAME` constant (resolved against schemas/topics.py), or a loop
variable over a literal tuple / a dict literal assigned to `self.<attr>` in the same module (how control, link and
the viewer declare theirs); anything else is "any" (`*`: `dronestab ctl` sends whatever verb it is given). What an
AST cannot see — the recorder's raw `dronestab/<id>/**` subscriber, the replayer's publishers of whatever a file
holds — is declared in `SERVICES` beside the modules, and tests/unit/test_docgen.py checks those declarations
against the code. Liveliness (`alive/<name>`, declared by every service's bus session) is not drawn per service.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

from schemas import topics

REPO_ROOT: Final = Path(__file__).resolve().parents[2]
ANY: Final = "*"  # a topic or verb the source does not name (chosen at run time)
PUBLISH_CALLS: Final = frozenset({"publisher"})
SUBSCRIBE_CALLS: Final = frozenset({"subscribe", "subscribe_latest", "subscribe_fifo"})
SERVE_CALLS: Final = frozenset({"serve_ops"})
REQUEST_CALLS: Final = frozenset({"request"})


@dataclass(frozen=True)
class Source:
    """Where one service's bus calls are: a module, optionally only inside one class."""

    path: str  # relative to the repository root
    cls: str | None = None


@dataclass(frozen=True)
class ServiceSpec:
    """One box of the architecture: its name, the command that runs it, its sources and what the AST cannot see."""

    name: str
    command: str
    sources: tuple[Source, ...]
    role: str
    extra_subscribes: tuple[str, ...] = ()  # declared: raw Zenoh subscribers (checked by tests/unit/test_docgen.py)
    extra_publishes: tuple[str, ...] = ()


SERVICES: Final[tuple[ServiceSpec, ...]] = (
    ServiceSpec("link", "dronestab link", (Source("services/link/service.py"),),
                "the only process that talks to the drone: AT out, navdata and H.264 in"),
    ServiceSpec("sim", "dronestab sim", (Source("services/sim/service.py"),),
                "the simulated AR.Drone 2 on the real wire protocol; ground truth"),
    ServiceSpec("tracker", "dronestab vision", (Source("services/vision/service.py", "VisionService"),),
                "vision, PTAM's tracking thread: pose per frame"),
    ServiceSpec("mapper", "(started by vision)", (Source("services/vision/service.py", "MapperService"),),
                "vision, PTAM's mapping thread: keyframes, bundle adjustment"),
    ServiceSpec("fusion", "dronestab fusion", (Source("services/fusion/service.py"),),
                "EKF with delay compensation and prediction"),
    ServiceSpec("control", "dronestab control",
                (Source("services/control/service.py"), Source("services/control/behaviours.py")),
                "PID hold, behaviours, safety"),
    ServiceSpec("supervisor", "dronestab up", (Source("services/supervisor/supervisor.py"),),
                "starts, watches and restarts every service"),
    ServiceSpec("viewer", "dronestab view", (Source("services/viewer/bridge.py", "Bridge"),),
                "the rerun bridge (file, gRPC, native or web viewer)"),
    ServiceSpec("recorder", "dronestab record / replay",
                (Source("services/recorder/record.py"), Source("services/recorder/replay.py")),
                "every message into MCAP, and back onto the bus", extra_subscribes=(ANY,), extra_publishes=(ANY,)),
    ServiceSpec("ops", "dronestab ctl / mission / teleop",
                (Source("services/ops/ctl.py"), Source("services/ops/mission.py"), Source("services/ops/teleop.py")),
                "the operator: requests, scripted missions, keyboard"),
)  # fmt: skip


@dataclass
class Wiring:
    """What one service does on the bus; topics are relative keys (`link/navdata`), verbs the `ops/<verb>` ones."""

    publishes: set[str] = field(default_factory=set)
    subscribes: set[str] = field(default_factory=set)
    serves: set[str] = field(default_factory=set)
    requests: set[str] = field(default_factory=set)


def _topic_constants() -> dict[str, str]:
    return {name: value for name, value in vars(topics).items() if name.isupper() and isinstance(value, str)}


class _Resolver:
    """Turns a call's first argument into the strings it can be, from one module's AST."""

    def __init__(self, tree: ast.Module) -> None:
        self.constants = _topic_constants()
        self.self_attrs: dict[str, list[str]] = {}  # self.<attr> = {literal dict/tuple} → its keys / items
        for node in ast.walk(tree):
            target, value = None, None
            if isinstance(node, ast.Assign) and len(node.targets) == 1:
                target, value = node.targets[0], node.value
            elif isinstance(node, ast.AnnAssign) and node.value is not None:
                target, value = node.target, node.value
            if isinstance(target, ast.Attribute) and isinstance(target.value, ast.Name) and target.value.id == "self":
                items = self._literal_items(value)
                if items is not None:
                    self.self_attrs[target.attr] = items
        self.loops: dict[str, list[str]] = {}  # loop variable → the values it takes, where the iterable is literal
        for node in ast.walk(tree):
            if isinstance(node, ast.For):
                name = self._first_name(node.target)
                values = self._iter_values(node.iter)
                if name is not None and values is not None:
                    self.loops.setdefault(name, []).extend(values)

    @staticmethod
    def _first_name(target: ast.expr) -> str | None:
        if isinstance(target, ast.Name):
            return target.id
        if isinstance(target, ast.Tuple) and target.elts and isinstance(target.elts[0], ast.Name):
            return target.elts[0].id
        return None

    def _value(self, node: ast.expr) -> str | None:
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return node.value
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "topics":
            return self.constants.get(node.attr)
        return None

    def _literal_items(self, node: ast.expr | None) -> list[str] | None:
        if isinstance(node, ast.Dict):
            keys = [self._value(k) for k in node.keys if k is not None]
        elif isinstance(node, ast.Tuple | ast.List | ast.Set):
            keys = [self._value(e.elts[0] if isinstance(e, ast.Tuple) and e.elts else e) for e in node.elts]
        else:
            return None
        return [k for k in keys if k is not None] if keys and all(k is not None for k in keys) else None

    def _iter_values(self, node: ast.expr) -> list[str] | None:
        items = self._literal_items(node)
        if items is not None:
            return items
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "self":
            return self.self_attrs.get(node.attr)
        return None

    def values(self, node: ast.expr) -> list[str]:
        value = self._value(node)
        if value is not None:
            return [value]
        if isinstance(node, ast.Name) and node.id in self.loops:
            return self.loops[node.id]
        return [ANY]


def _call_name(call: ast.Call) -> str | None:
    """`name` of `<bus>.name(...)` (a receiver called bus, self.bus, self._bus, ...) or of a plain `name(...)`."""
    if isinstance(call.func, ast.Attribute):
        receiver = call.func.value
        text = receiver.id if isinstance(receiver, ast.Name) else getattr(receiver, "attr", "")
        if "port" in text and call.func.attr == "submit":  # control's OpsPort: `self.port.submit("land", ...)`
            return "request"
        return call.func.attr if "bus" in text else None
    if isinstance(call.func, ast.Name):
        return call.func.id
    return None


def _nodes(tree: ast.Module, cls: str | None) -> Iterator[ast.AST]:
    if cls is None:
        yield from ast.walk(tree)
        return
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == cls:
            yield from ast.walk(node)
            return
    raise ValueError(f"class {cls} not found")


def scan_source(text: str, cls: str | None = None) -> Wiring:
    """The bus calls of one module (or one class of it)."""
    tree = ast.parse(text)
    resolve = _Resolver(tree)
    out = Wiring()
    for node in _nodes(tree, cls):
        if not isinstance(node, ast.Call) or not node.args:
            continue
        name = _call_name(node)
        attr = isinstance(node.func, ast.Attribute)
        if name in PUBLISH_CALLS and attr:
            out.publishes.update(resolve.values(node.args[0]))
        elif name in SUBSCRIBE_CALLS and attr:
            out.subscribes.update(resolve.values(node.args[0]))
        elif name in SERVE_CALLS and attr:
            out.serves.update(resolve.values(node.args[0]))
        elif name in REQUEST_CALLS:
            values = resolve.values(node.args[0])
            if isinstance(node.func, ast.Name) and values == [ANY]:
                continue  # a local helper forwarding its own argument: its callers name the verbs
            out.requests.update(values)
    return out


def scan(services: Iterable[ServiceSpec] = SERVICES, root: Path = REPO_ROOT) -> dict[str, Wiring]:
    """Every service's wiring: its sources scanned plus its declared extras."""
    out: dict[str, Wiring] = {}
    for spec in services:
        w = Wiring()
        for src in spec.sources:
            part = scan_source((root / src.path).read_text(), src.cls)
            w.publishes |= part.publishes
            w.subscribes |= part.subscribes
            w.serves |= part.serves
            w.requests |= part.requests
        w.subscribes.update(spec.extra_subscribes)
        w.publishes.update(spec.extra_publishes)
        unknown = (w.publishes | w.subscribes) - set(topics.TOPICS) - {ANY}
        bad_verbs = (w.serves | w.requests) - set(topics.OPS_VERBS) - {ANY}
        if unknown or bad_verbs:
            raise ValueError(f"{spec.name}: not in schemas/topics.py: {sorted(unknown | bad_verbs)}")
        out[spec.name] = w
    return out
