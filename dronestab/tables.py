"""A TOML table applied to a config dataclass: every key checked against the field's type and tunable metadata.

Role: the one validator behind `FusionConfig.from_mapping`/`from_toml` and the deployment file (dronestab/config.py).
`apply_table(base, table, section, where=...)` returns `base` with the table's values and the list of problems,
**all** of them, each naming the file, the section, the key, the value, and the expected type or the allowed range
with its unit:

    dronestab.toml: [fusion] tilt_gain = 99.0 is out of range [0.3, 3.0] (unitless)
    dronestab.toml: unknown key [control] rate_hzz (did you mean rate_hz?)
    dronestab.toml: wrong type for [link] send_rate_hz: expected float, got str "abc"

A field whose type is itself a dataclass is a sub-table (`[control.safety]`). Per-key checks come from the type
annotation and `dronestab.tunables` metadata; the class's own `__post_init__` then checks what is left (rules
between fields, addresses, drone settings) once, on the combined values. TOML integers are accepted for floats;
strings become `Path`s (relative ones against `base_dir`, the file's folder) and arrays become tuples.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from dronestab.tunables import Spec, spec_of

T = TypeVar("T")


class ConfigErrors(ValueError):
    """One or more problems in a configuration; `problems` lists them, the message joins them one per line."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("\n".join(problems))
        self.problems = problems


_HINTS: dict[type, dict[str, Any]] = {}


def type_hints(cls: type) -> dict[str, Any]:
    """The resolved annotations of a dataclass (its module's names in scope), cached per class."""
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def is_table_field(cls: type, name: str) -> bool:
    """True if the field's type is a dataclass (a sub-table), not a value."""
    hint = type_hints(cls)[name]
    return isinstance(hint, type) and dataclasses.is_dataclass(hint)


def show_value(value: object) -> str:
    """A value as it reads in TOML (for messages)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, Path):
        return f'"{value}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(show_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {show_value(v)}" for k, v in value.items()) + "}"
    return repr(value)


def type_name(hint: Any) -> str:
    """The expected type in words: float, int, bool, str, path, list of int, one of "demo", "full", ..."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        return " or ".join(type_name(a) for a in args if a is not type(None))
    if origin is typing.Literal:
        return "one of " + ", ".join(show_value(a) for a in args)
    if origin is tuple:
        inner = args[0] if args else Any
        return f"list of {type_name(inner)}"
    if origin is dict:
        return f"table of {type_name(args[1]) if len(args) == 2 else 'values'}"
    if hint is Path:
        return "path (str)"
    return getattr(hint, "__name__", str(hint))


def _kind_of(value: object) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, dict):
        return "table"
    if isinstance(value, list | tuple):
        return "array"
    return type(value).__name__


class _WrongType(Exception):
    pass


class _NotAllowed(Exception):
    pass


def coerce(value: object, hint: Any, base_dir: Path | None = None) -> Any:
    """`value` (from TOML or Python) as `hint`; _WrongType / _NotAllowed (a Literal's other value) if it is not."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (types.UnionType, typing.Union):
        options = [a for a in args if a is not type(None)]
        if value is None and len(options) < len(args):
            return None
        for opt in options:
            try:
                return coerce(value, opt, base_dir)
            except (_WrongType, _NotAllowed):
                continue
        raise _WrongType
    if origin is typing.Literal:
        if not any(type(value) is type(a) and value == a for a in args):
            raise _NotAllowed if isinstance(value, str) else _WrongType
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise _WrongType
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], base_dir) for v in value)
        if args and len(args) != len(value):
            raise _WrongType
        return tuple(coerce(v, a, base_dir) for v, a in zip(value, args or [Any] * len(value), strict=True))
    if origin is dict:
        if not isinstance(value, dict):
            raise _WrongType
        kt, vt = args if len(args) == 2 else (Any, Any)
        return {coerce(k, kt, base_dir): coerce(v, vt, base_dir) for k, v in value.items()}
    if hint is bool:
        if not isinstance(value, bool):
            raise _WrongType
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _WrongType
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _WrongType
        return value
    if hint is str:
        if not isinstance(value, str):
            raise _WrongType
        return value
    if hint is Path:
        if not isinstance(value, str | Path):
            raise _WrongType
        path = Path(value).expanduser()
        return path if path.is_absolute() or base_dir is None else base_dir / path
    if isinstance(hint, type) and not isinstance(value, hint):
        raise _WrongType
    return value


def range_problem(value: object, spec: Spec) -> str | None:
    """Why a well-typed value is outside its tunable range, or None."""
    if spec.choices is not None:
        return None if value in spec.choices else f"is not {spec.range_text()}"
    if value is None or isinstance(value, bool) or not isinstance(value, int | float):
        return None
    lo, hi = spec.low, spec.high
    if math.isfinite(value) and (lo is None or lo <= value) and (hi is None or value <= hi):
        return None
    return f"is out of range {spec.range_text()}"


def _suggest(key: str, cls: type) -> str:
    names = [f.name for f in dataclasses.fields(cls)]
    close = difflib.get_close_matches(key, names, n=1, cutoff=0.6)
    if close:
        return f" (did you mean {close[0]}?)"
    for f in dataclasses.fields(cls):
        if is_table_field(cls, f.name) and key in {g.name for g in dataclasses.fields(type_hints(cls)[f.name])}:
            return f" (it belongs in the {f.name} table)"
    return ""


def apply_table(
    base: T,
    table: Mapping[str, Any],
    section: str,
    *,
    where: str = "",
    base_dir: Path | None = None,
    problems: list[str] | None = None,
    applied: list[str] | None = None,
) -> T:
    """`base` with `table`'s values (nested tables for dataclass fields). Problems are appended to `problems` (or
    raised together as ConfigErrors if it is None); the dotted names of the keys taken go to `applied`."""
    own: list[str] = [] if problems is None else problems
    result = _apply(base, table, section, f"{where}: " if where else "", base_dir, own, applied)
    if problems is None and own:
        raise ConfigErrors(own)
    return result


def _apply(
    base: T,
    table: Mapping[str, Any],
    section: str,
    prefix: str,
    base_dir: Path | None,
    problems: list[str],
    applied: list[str] | None,
) -> T:
    cls = type(base)
    known = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    hints = type_hints(cls)
    values: dict[str, Any] = {}
    taken: list[str] = []
    for key, raw in table.items():
        f = known.get(key)
        if f is None:
            what = "section" if isinstance(raw, dict) else "key"
            shown = f"[{section}.{key}]" if what == "section" else f"[{section}] {key}"
            problems.append(f"{prefix}unknown {what} {shown}{_suggest(key, cls)}")
            continue
        if is_table_field(cls, key):
            if not isinstance(raw, Mapping):
                problems.append(
                    f"{prefix}wrong type for [{section}] {key}: expected a table [{section}.{key}], "
                    f"got {_kind_of(raw)} {show_value(raw)}"
                )
                continue
            values[key] = _apply(getattr(base, key), raw, f"{section}.{key}", prefix, base_dir, problems, applied)
            continue
        try:
            value = coerce(raw, hints[key], base_dir)
        except _NotAllowed:
            problems.append(f"{prefix}[{section}] {key} = {show_value(raw)} is not {type_name(hints[key])}")
            continue
        except _WrongType:
            problems.append(
                f"{prefix}wrong type for [{section}] {key}: expected {type_name(hints[key])}, "
                f"got {_kind_of(raw)} {show_value(raw)}"
            )
            continue
        spec = spec_of(f)
        why = range_problem(value, spec) if spec is not None else None
        if why is not None:
            problems.append(f"{prefix}[{section}] {key} = {show_value(raw)} {why}")
            continue
        values[key] = value
        taken.append(key)
    if not values:
        return base
    try:
        result = dataclasses.replace(base, **values)  # type: ignore[type-var]
    except (ValueError, TypeError, RuntimeError) as exc:  # the class's own rules (BusError is a RuntimeError)
        problems.append(f"{prefix}[{section}] {exc}")
        return base
    if applied is not None:
        applied.extend(f"{section}.{k}" for k in taken)
    return result
