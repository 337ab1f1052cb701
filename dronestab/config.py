"""The deployment file: one TOML file with every tunable of every service, validated on load, every error at once.

Role: the layout of the file and its three layers (defaults < file < `--set section.key=value`), on top of each
service's own config dataclass — nothing is declared twice: units, ranges and defaults stay beside their fields
(dronestab/tunables.py), the per-key checks are dronestab/tables.py's. Used by `dronestab config show|check|init`
and by every service command's `--config FILE.toml` (and `dronestab up --config FILE`, which hands it to each
service it starts).

    [bus]             dronestab/bus.py BusOptions (mode, connect, listen, lease_ms, ...)
    [link]            services/link/config.py LinkConfig
    [fusion]          services/fusion/config.py FusionConfig
    [control]         services/control/config.py ControlConfig; [control.xy], [control.safety], ... its parts
    [vision.tracker]  services/vision/config.py TrackerConfig
    [vision.init]     services/vision/mapper_config.py InitConfig (the two-keyframe map initialisation)
    [vision.bundle]   services/vision/mapper_config.py BundleConfig (the mapper's bundle adjustment)
    [vision.mapper]   services/vision/mapper_config.py MapperConfig
    [vision.camera]   services/vision/camera_config.py CameraConfig (a `vision calibrate` file, or inline values)
    [sim]             services/sim/options.py SimOptions (scene, seed, losses); [sim.physics.*] the simulated drone

Relative paths in the file are relative to the file's folder; in `--set`, to the working directory.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dronestab.bus import BusOptions
from dronestab.tables import ConfigErrors, apply_table, is_table_field, type_hints, type_name
from dronestab.tunables import Spec, spec_of
from services.control.config import ControlConfig
from services.fusion.config import FusionConfig
from services.link.config import LinkConfig
from services.sim.options import SimOptions
from services.vision.camera_config import CameraConfig
from services.vision.config import TrackerConfig
from services.vision.mapper_config import InitConfig, MapperConfig

DEFAULT_SOURCE = "default"
SET_SOURCE = "command line"


@dataclass(frozen=True)
class Deployment:
    """Every service's configuration (one dataclass per section)."""

    bus: BusOptions = field(default_factory=BusOptions)
    link: LinkConfig = field(default_factory=LinkConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    vision_init: InitConfig = field(default_factory=InitConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    sim: SimOptions = field(default_factory=SimOptions)

    def section(self, name: str) -> Any:
        """The dataclass behind section `name` (e.g. "vision.bundle")."""
        if name == "vision.bundle":
            return self.mapper.bundle
        return getattr(self, SECTIONS[name])

    def with_section(self, name: str, value: Any) -> Deployment:
        """A copy with section `name` replaced."""
        if name == "vision.bundle":
            return dataclasses.replace(self, mapper=dataclasses.replace(self.mapper, bundle=value))
        return dataclasses.replace(self, **{SECTIONS[name]: value})


# section name → Deployment field ("vision.bundle" lives in MapperConfig.bundle)
SECTIONS: dict[str, str] = {
    "bus": "bus",
    "link": "link",
    "fusion": "fusion",
    "control": "control",
    "vision.tracker": "tracker",
    "vision.init": "vision_init",
    "vision.bundle": "mapper",
    "vision.mapper": "mapper",
    "vision.camera": "camera",
    "sim": "sim",
}
_SKIP = {("vision.mapper", "bundle")}  # shown and set as [vision.bundle]


@dataclass(frozen=True)
class Tunable:
    """One leaf of the effective configuration, for `config show`."""

    key: str  # dotted: "control.safety.max_state_age_s"
    value: Any
    type: str
    spec: Spec | None
    source: str


@dataclass(frozen=True)
class Loaded:
    """The effective configuration and where each value came from (dotted key → default / file / command line)."""

    deployment: Deployment
    sources: dict[str, str]

    def tunables(self) -> list[Tunable]:
        return [
            Tunable(key, value, type_name(hint), spec, self.sources.get(key, DEFAULT_SOURCE))
            for key, value, hint, spec in leaves(self.deployment)
        ]


def leaves(d: Deployment) -> Iterator[tuple[str, Any, Any, Spec | None]]:
    """(dotted key, value, type, tunable spec) of every value of every section, in file order."""
    for name in SECTIONS:
        yield from _leaves(d.section(name), name)


def _leaves(obj: Any, prefix: str) -> Iterator[tuple[str, Any, Any, Spec | None]]:
    cls = type(obj)
    subtables = []
    for f in dataclasses.fields(cls):
        if (prefix, f.name) in _SKIP:
            continue
        if is_table_field(cls, f.name):
            subtables.append(f.name)
            continue
        yield f"{prefix}.{f.name}", getattr(obj, f.name), type_hints(cls)[f.name], spec_of(f)
    for name in subtables:
        yield from _leaves(getattr(obj, name), f"{prefix}.{name}")


def _suggest_section(name: str) -> str:
    close = difflib.get_close_matches(name, [*SECTIONS, "vision"], n=1, cutoff=0.6)
    return f" (did you mean [{close[0]}]?)" if close else ""


def apply_layer(
    d: Deployment,
    data: dict[str, Any],
    *,
    where: str,
    base_dir: Path | None,
    problems: list[str],
    sources: dict[str, str],
    origin: str,
) -> Deployment:
    """`d` with one layer (a parsed file or the `--set` values); problems appended, sources updated."""
    prefix = f"{where}: " if where else ""
    tables: list[tuple[str, Any]] = []
    for top, value in data.items():
        if top == "vision" and isinstance(value, dict):
            for sub, table in value.items():
                tables.append((f"vision.{sub}", table))
        else:
            tables.append((top, value))
    for name, table in tables:
        if name not in SECTIONS:
            what = f"[{name}]" if isinstance(table, dict) else f"key {name}"
            problems.append(f"{prefix}unknown section {what}{_suggest_section(name)}")
            continue
        if not isinstance(table, dict):
            problems.append(f"{prefix}[{name}] must be a table, got {table!r}")
            continue
        if name == "vision.mapper" and "bundle" in table:
            problems.append(f"{prefix}[vision.mapper.bundle]: write the bundle adjustment as [vision.bundle]")
            table = {k: v for k, v in table.items() if k != "bundle"}
        applied: list[str] = []
        new = apply_table(
            d.section(name), table, name, where=where, base_dir=base_dir, problems=problems, applied=applied
        )
        d = d.with_section(name, new)
        for key in applied:
            sources[key] = origin
    return d


def parse_sets(sets: Sequence[str], problems: list[str]) -> dict[str, Any]:
    """`section.key=value` strings as one nested table; the value is read as TOML (`3`, `0.5`, `true`, `"a"`,
    `[1, 2]`), or taken as a plain string if it is not TOML (`--set link.drone_address=127.0.0.1`)."""
    data: dict[str, Any] = {}
    for item in sets:
        dotted, eq, text = item.partition("=")
        parts = dotted.strip().split(".")
        if not eq or len(parts) < 2 or not all(parts):
            problems.append(f"--set {item!r}: expected section.key=value, e.g. fusion.tilt_gain=1.1")
            continue
        try:
            value: Any = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        node = data
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                problems.append(f"--set {item!r}: {part} is a value, not a section")
                break
            node = child
        else:
            node[parts[-1]] = value
    return data


def read_toml(path: Path, problems: list[str]) -> dict[str, Any] | None:
    """The parsed file, or None with the reason appended to `problems`."""
    try:
        return tomllib.loads(Path(path).read_text())
    except OSError as exc:
        problems.append(f"{path}: cannot read: {exc.strerror or exc}")
    except UnicodeDecodeError as exc:
        problems.append(f"{path}: not UTF-8 text: {exc}")
    except tomllib.TOMLDecodeError as exc:
        problems.append(f"{path}: not valid TOML: {exc}")
    return None


def load(path: Path | None = None, sets: Sequence[str] = ()) -> Loaded:
    """Defaults, then the file (if any), then `--set` values. Raises ConfigErrors listing every problem."""
    problems: list[str] = []
    sources = {key: DEFAULT_SOURCE for key, *_ in leaves(Deployment())}
    d = Deployment()
    if path is not None:
        data = read_toml(path, problems)
        if data is not None:
            d = apply_layer(
                d, data, where=str(path), base_dir=Path(path).parent, problems=problems, sources=sources,
                origin=str(path),
            )  # fmt: skip
    if sets:
        data = parse_sets(sets, problems)
        d = apply_layer(d, data, where="--set", base_dir=None, problems=problems, sources=sources, origin=SET_SOURCE)
    if problems:
        raise ConfigErrors(problems)
    return Loaded(d, sources)


def check(path: Path) -> list[str]:
    """Every problem of a deployment file (empty: it loads), including an unusable camera calibration."""
    try:
        d = load(path).deployment
    except ConfigErrors as exc:
        return exc.problems
    try:
        d.camera.build()
    except (OSError, ValueError) as exc:
        return [f'{path}: [vision.camera] file = "{d.camera.file}": {exc}']
    return []


# --- writing ---------------------------------------------------------------------------------------------------------


def toml_value(value: Any) -> str:
    """A Python value as TOML."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str | Path):
        return json.dumps(str(value))
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"no TOML form for {value!r}")


def _comment(type_text: str, spec: Spec | None) -> str:
    parts = []
    if spec is not None and spec.doc:
        parts.append(spec.doc)
    parts.append(spec.range_text() if spec is not None else type_text)
    return "# " + "; ".join(parts)


def render(d: Deployment | None = None) -> str:
    """The whole configuration as a commented TOML file (units and ranges above each key)."""
    d = d or Deployment()
    out = [
        "# dronestab deployment file: every tunable of every service with its default (`dronestab config init`).",
        "# Check it with `dronestab config check FILE`; use it with `dronestab up --config FILE` (every service)",
        "# or `dronestab <service> --config FILE`; `dronestab config show --file FILE` prints the effective values.",
        "# Units and ranges are in the comment above each key; relative paths are relative to this file's folder.",
    ]
    current = None
    for key, value, hint, spec in leaves(d):
        section, name = key.rsplit(".", 1)
        if section != current:
            out += ["", f"[{section}]"]
            current = section
        note = _comment(type_name(hint), spec)
        out.append(
            f"# {name} =  {note}; unset by default" if value is None else f"{name} = {toml_value(value)}  {note}"
        )
    return "\n".join(out) + "\n"


def show_text(loaded: Loaded) -> str:
    """`dronestab config show`: one line per tunable — key = value, unit, range, source — grouped by section."""
    rows = loaded.tunables()
    width = min(60, max(len(t.key.rsplit(".", 1)[1]) + 3 + len(_shown(t.value)) for t in rows))
    out: list[str] = []
    current = None
    for t in rows:
        section, name = t.key.rsplit(".", 1)
        if section != current:
            out += ([""] if out else []) + [f"[{section}]"]
            current = section
        left = f"{name} = {_shown(t.value)}"
        allowed = t.spec.range_text() if t.spec is not None else t.type
        out.append(f"{left:<{width}}  {allowed}  <- {t.source}")
    return "\n".join(out) + "\n"


def _shown(value: Any) -> str:
    return "(unset)" if value is None else toml_value(value)


def show_json(loaded: Loaded) -> str:
    """`dronestab config show --json`: a list of {key, value, unit, low, high, choices, type, source}."""
    rows = []
    for t in loaded.tunables():
        value = t.value
        if isinstance(value, Path):
            value = str(value)
        elif isinstance(value, tuple):
            value = list(value)
        rows.append(
            {
                "key": t.key,
                "value": value,
                "type": t.type,
                "unit": t.spec.unit if t.spec is not None and t.spec.choices is None else None,
                "low": t.spec.low if t.spec is not None else None,
                "high": t.spec.high if t.spec is not None else None,
                "choices": list(t.spec.choices) if t.spec is not None and t.spec.choices is not None else None,
                "source": t.source,
            }
        )
    return json.dumps(rows, indent=1, default=str) + "\n"
