"""The checks a field of a schema (protocol.schema) is read by, each a small frozen object
called as `check(p, key, raw)`: it returns the value (converted: floats, tuples, an instance) or
None after adding one line `<file>: <key>: <what to fix>` to `p`, naming the bound and unit.

    Number(lo, hi, unit, open_lo=, wording=, note=)   a finite number in its bounds
    Integer(lo, hi), Text(), Flag(), OneOf(choices), Angle()   (normalised to [-180, 180))
    Vector3(limit, unit)   [x, y, z];   Pair()   [i, j] of whole numbers
    ListOf(item, lo, hi, what)   a list, each item a check or a dataclass (an array of tables)
    Table(cls, keys=)   a table, as an instance of `cls` read by its schema (or by `keys`)
    Custom(fn)   anything else: fn(p, key, raw) -> value | None
    GEODETIC   the keys of a { lat_deg, lon_deg, alt_m } table (protocol.frames.Geodetic)
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from protocol.schema import Check, Key, load_table
from protocol.validate import Problems, integer, number, short, vec3


@dataclass(frozen=True)
class Number:
    """A finite number in [lo, hi] (or (lo, hi] with `open_lo`), as a float. `wording` of the
    line when it is out of bounds: "within" `must be within [lo, hi] unit (note), got x`;
    "range" `must be more than lo and at most hi, got x`; "sides" `must be positive, got x` or
    `must be at most hi, got x` (whichever side it broke)."""

    lo: float = -math.inf
    hi: float = math.inf
    unit: str = ""
    open_lo: bool = False
    wording: Literal["within", "range", "sides"] = "within"
    note: str = ""

    def __call__(self, p: Problems, key: str, x: Any) -> float | None:
        v = number(p, key, x)
        if v is None:
            return None
        if (v > self.lo if self.open_lo else v >= self.lo) and v <= self.hi:
            return v
        p.add(key, f"{self.bounds(v)}, got {v!r}")
        return None

    def bounds(self, v: float) -> str:
        lo, hi, unit = f"{self.lo:g}", f"{self.hi:g}", f" {self.unit}" if self.unit else ""
        if self.wording == "range":
            low = f"more than {lo}" if self.open_lo else f"at least {lo}"
            return f"must be {low} and at most {hi}{unit}"
        if self.wording == "sides":
            if v > self.hi:
                return f"must be at most {hi}{unit}"
            if self.lo == 0:
                return "must be positive" if self.open_lo else "must not be negative"
            return f"must be {'more than' if self.open_lo else 'at least'} {lo}{unit}"
        note = f" ({self.note})" if self.note else ""
        return f"must be within {'(' if self.open_lo else '['}{lo}, {hi}]{unit}{note}"


@dataclass(frozen=True)
class Angle:
    """Any finite angle in degrees, normalised to [-180, 180)."""

    def __call__(self, p: Problems, key: str, x: Any) -> float | None:
        v = number(p, key, x)
        return None if v is None else normalise_deg(v)


def normalise_deg(angle_deg: float) -> float:
    """`angle_deg` in [-180, 180)."""
    return (angle_deg + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class Integer:
    """A whole number (not a float, not a bool) in [lo, hi]."""

    lo: int
    hi: int

    def __call__(self, p: Problems, key: str, x: Any) -> int | None:
        return integer(p, key, x, self.lo, self.hi)


@dataclass(frozen=True)
class Text:
    """A non-empty string (and not only blanks)."""

    def __call__(self, p: Problems, key: str, x: Any) -> str | None:
        if not isinstance(x, str) or not x.strip():
            p.add(key, f"expected a non-empty string, got {short(x)}")
            return None
        return x


@dataclass(frozen=True)
class Flag:
    def __call__(self, p: Problems, key: str, x: Any) -> bool | None:
        if not isinstance(x, bool):
            p.add(key, f"must be true or false, got {short(x)}")
            return None
        return x


@dataclass(frozen=True)
class OneOf:
    """One of `choices`; `say` words the line, with {got} and {choices} filled in."""

    choices: tuple[str, ...]
    say: str = "expected one of {choices}, got {got}"

    def __call__(self, p: Problems, key: str, x: Any) -> str | None:
        if not isinstance(x, str) or x not in self.choices:
            p.add(key, self.say.format(got=short(x), choices=", ".join(self.choices)))
            return None
        return x


@dataclass(frozen=True)
class Vector3:
    """[x, y, z], each finite and within ±limit (in `unit`), as a tuple of floats."""

    limit: float = math.inf
    unit: str = "m"

    def __call__(self, p: Problems, key: str, x: Any) -> tuple[float, float, float] | None:
        return vec3(p, key, x, self.limit, self.unit)


@dataclass(frozen=True)
class Pair:
    """[i, j] of whole numbers, as a tuple."""

    say: str = "expected [i, j] with whole numbers"

    def __call__(self, p: Problems, key: str, x: Any) -> tuple[int, int] | None:
        if not (isinstance(x, list) and len(x) == 2
                and all(isinstance(c, int) and not isinstance(c, bool) for c in x)):  # fmt: skip
            p.add(key, f"{self.say}, got {short(x)}")
            return None
        return (x[0], x[1])


@dataclass(frozen=True)
class ListOf:
    """A list of lo..hi items, each read by `item` (a check, or a dataclass: a table each), as
    a tuple; `what` names the expected list in the line when it is not one."""

    item: Check | type
    lo: int = 0
    hi: int = 10_000
    what: str = ""

    @property
    def many(self) -> bool:
        """An array of tables (`[[name]]` in the file)."""
        return isinstance(self.item, type)

    def __call__(self, p: Problems, key: str, x: Any) -> tuple[Any, ...] | None:
        if not isinstance(x, list) or not self.lo <= len(x) <= self.hi:
            got = f"{len(x)} items" if isinstance(x, list) else f"{type(x).__name__} {short(x)}"
            p.add(key, f"expected {self.what or f'a list of {self.lo}..{self.hi}'}, got {got}")
            return None
        items = [self._one(p, f"{key}[{k}]", v) for k, v in enumerate(x)]
        return None if any(v is None for v in items) else tuple(items)

    def _one(self, p: Problems, key: str, x: Any) -> Any:
        if isinstance(self.item, type):
            return load_table(p, key, x, self.item)
        return self.item(p, key, x)


@dataclass(frozen=True)
class Table:
    """A table read by the schema of `cls` (or by `keys`, for a dataclass cpf does not own),
    as an instance of `cls`."""

    cls: type
    keys: Mapping[str, tuple[str, Key]] | None = None
    hint_optional: bool = False

    def __call__(self, p: Problems, key: str, x: Any) -> Any:
        return load_table(p, key, x, self.cls, keys=self.keys, hint_optional=self.hint_optional)


@dataclass(frozen=True)
class Custom:
    """A check written as a function `fn(p, key, raw) -> value | None` (a file that must exist,
    a URL, endpoints): for what no generic check says."""

    fn: Callable[[Problems, str, Any], Any]

    def __call__(self, p: Problems, key: str, x: Any) -> Any:
        return self.fn(p, key, x)


def keys_for(**checks: Check | Key) -> types.MappingProxyType[str, tuple[str, Key]]:
    """A schema for a dataclass cpf does not declare itself (protocol.frames.Geodetic):
    field name → check (or Key, for a default)."""
    return types.MappingProxyType({
        name: (name, c if isinstance(c, Key) else Key(c)) for name, c in checks.items()
    })  # fmt: skip


ALT_RANGE_M = (-500.0, 9_000.0)  # a geodetic altitude, m AMSL: the Dead Sea to the Himalaya
GEODETIC = keys_for(
    lat_deg=Number(-90.0, 90.0, "deg"),
    lon_deg=Number(-180.0, 180.0, "deg"),
    alt_m=Number(*ALT_RANGE_M, "m AMSL"),
)
