"""`OptionWriter`: packs one navdata option of the simulator's 200 Hz stream from a few changing fields, fast.

The simulator fills a handful of fields of an otherwise all-zero SDK 2.0.1 option every packet. The generic
`_StructOption.pack` (services/link/navdata.py) converts each float32 by hand (exact NaN bit patterns) and the
option would first be decoded from zeros and copied with `dataclasses.replace`: ~0.3 ms of Python per full-mode
packet. A writer keeps the option's zero payload as one flat list in wire order and packs it with a struct whose
float32 fields are `f` codes: for every finite float this is the very conversion the generic path makes
(`struct.pack("<f", x)`), so the bytes are identical. Values the fast path cannot be trusted with (a NaN, whose
bits the generic path preserves by hand, or anything `struct` rejects) go through the generic dataclass path, so
results and errors are exactly the generic ones.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Iterable
from typing import Any

from services.link import navdata as nd


def _zero_option(tag: int) -> bytes:
    size = nd.SDK201_OPTION_SIZES[tag]
    return tag.to_bytes(2, "little") + size.to_bytes(2, "little") + bytes(size - nd.OPTION_HEADER_SIZE)


class OptionWriter:
    """`OptionWriter(nd.Altitude, ("altitude_vision", ...)).pack(v1, ...)` == the zero option with those fields
    set, `.pack()`ed (same bytes, same NavdataError). Fields are given positionally in the order named here; a
    field of count n takes an n-sequence."""

    def __init__(self, cls: type[nd._StructOption], fields: Iterable[str]) -> None:
        self._cls = cls
        self._template: Any = cls.unpack(_zero_option(cls.TAG))  # a dataclass instance (for `replace`)
        self._fields = tuple(fields)
        fmt = "<HH"
        flat: list[Any] = [cls.TAG, cls.SIZE]
        where: dict[str, tuple[int, int, str]] = {}
        for name, count, kind in cls._FIELDS:
            where[name] = (len(flat), count, kind)
            fmt += f"{count}{kind}"
            value = getattr(self._template, name)
            flat.extend([value] if kind == "s" or count == 1 else value)
        unknown = [name for name in self._fields if name not in where]
        if unknown:
            raise ValueError(f"{cls.__name__} has no field(s) {unknown}")
        self._struct = struct.Struct(fmt)
        if self._struct.size != cls.SIZE:
            raise ValueError(f"{cls.__name__}: fast layout is {self._struct.size} B, not {cls.SIZE} B")
        self._flat = flat
        self._slots = tuple(where[name] for name in self._fields)

    def pack(self, *values: Any) -> bytes:
        if len(values) != len(self._slots):
            raise TypeError(f"{self._cls.__name__} writer takes {len(self._slots)} values, got {len(values)}")
        flat = self._flat.copy()
        try:
            for (start, count, kind), value in zip(self._slots, values, strict=True):
                if kind == "s" or count == 1:
                    if kind == "f" and math.isnan(value):
                        return self._generic(values)
                    flat[start] = value
                else:
                    items = tuple(value)
                    if len(items) != count or (kind == "f" and any(math.isnan(x) for x in items)):
                        return self._generic(values)
                    flat[start : start + count] = items
            return self._struct.pack(*flat)
        except (struct.error, OverflowError, TypeError, ValueError):
            return self._generic(values)

    def _generic(self, values: tuple[Any, ...]) -> bytes:
        option: nd._StructOption = dataclasses.replace(self._template, **dict(zip(self._fields, values, strict=True)))
        return option.pack()
