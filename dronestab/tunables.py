"""Tunables: the one way a config dataclass declares a field's unit and valid range, and the one check of them.

Role: plain helpers, no I/O, no bus. Every service's config dataclass (services/*/config.py,
services/vision/mapper_config.py, services/sim/service.py `SimOptions`, dronestab/bus.py `BusOptions`) declares a
numeric tunable as `x_s: float = tunable(0.5, "s", 0.0, 10.0)` and a discrete one with `choice(...)`, and calls
`check_tunables(self, ItsError, "owner")` first in `__post_init__` (cross-field rules stay there, after it).
dronestab/config.py (the deployment TOML file) reads the same metadata to validate values, to print
`dronestab config show` and to write the commented example — so a range is written once, beside its field.

Units are the field's own (SI unless the name says otherwise); "-" means unitless. A bound of None is open.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import MISSING, Field, dataclass, field, fields
from typing import Any

UNITLESS = "-"


@dataclass(frozen=True, slots=True)
class Spec:
    """What the metadata of one field says: unit, closed range (None: open), or the allowed choices."""

    unit: str = UNITLESS
    low: float | None = None
    high: float | None = None
    choices: tuple[object, ...] | None = None
    source: str = ""
    doc: str = ""

    def range_text(self) -> str:
        """`[low, high] (unit)` or `one of a, b`, for messages and comments."""
        if self.choices is not None:
            return "one of " + ", ".join(_show(c) for c in self.choices)
        lo = "-inf" if self.low is None else f"{self.low}"
        hi = "inf" if self.high is None else f"{self.high}"
        return f"[{lo}, {hi}] ({unit_text(self.unit)})"


def unit_text(unit: str) -> str:
    """The unit for a message: 'unitless' for '-' or an empty unit."""
    return "unitless" if unit in (UNITLESS, "") else unit


def _show(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return str(value)


def tunable(
    default: Any = MISSING,
    unit: str = UNITLESS,
    low: float | None = None,
    high: float | None = None,
    *,
    source: str = "",
    doc: str = "",
) -> Any:
    """A numeric tunable: its default, unit and closed range [low, high] (None: open on that side)."""
    meta = {"unit": unit, "low": low, "high": high, "source": source, "doc": doc}
    if default is MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def choice(default: object, choices: tuple[object, ...], source: str = "", doc: str = "") -> Any:
    """A discrete tunable (bool or a string choice): its default and the allowed values."""
    return field(default=default, metadata={"choices": choices, "source": source, "doc": doc})


def spec_of(f: Field[Any]) -> Spec | None:
    """The tunable metadata of a dataclass field, or None if it was declared without it."""
    m = f.metadata
    if "choices" in m:
        return Spec(choices=tuple(m["choices"]), source=m.get("source", ""), doc=m.get("doc", ""))
    if "unit" in m:
        return Spec(m["unit"], m["low"], m["high"], None, m.get("source", ""), m.get("doc", ""))
    return None


def _kind(annotation: object) -> tuple[str, bool]:
    """('int' | 'float' | other, optional) from a field's (string) annotation."""
    members = str(annotation).replace(" ", "").split("|")
    parts = [p for p in members if p != "None"]
    return (parts[0] if len(parts) == 1 else "|".join(parts)), len(parts) < len(members)


def check_tunables(obj: object, error: type[Exception] = ValueError, owner: str | None = None) -> None:
    """Raise `error` naming owner.field, the value, the range and the unit for the first field whose value is of
    the wrong kind or outside its declared range. Fields declared without metadata are not checked here."""
    who = owner or type(obj).__name__
    for f in fields(obj):  # type: ignore[arg-type]
        spec = spec_of(f)
        if spec is None:
            continue
        value = getattr(obj, f.name)
        if spec.choices is not None:
            if value not in spec.choices or (f.default is not MISSING and type(value) is not type(f.default)):
                raise error(f"{who}.{f.name} = {value!r} must be {spec.range_text()}")
            continue
        kind, optional = _kind(f.type)
        if value is None and optional:
            continue
        unit = "" if spec.unit in (UNITLESS, "") else f" {spec.unit}"
        integer = kind == "int"
        number = numbers.Integral if integer else numbers.Real
        if isinstance(value, bool) or not isinstance(value, number):
            raise error(
                f"{who}.{f.name} = {value!r} must be {'an integer' if integer else 'a number'} ({unit_text(spec.unit)})"
            )
        lo, hi, x = spec.low, spec.high, float(value)
        if not (math.isfinite(x) and (lo is None or lo <= x) and (hi is None or x <= hi)):
            raise error(f"{who}.{f.name} = {value!r}{unit} is outside [{lo}, {hi}]{unit}")
