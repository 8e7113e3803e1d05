"""The primitives under every file cpf reads (protocol.schema and protocol.checks build on them).

A `Problems` collects one line per problem, `<file>: <key>: <what to fix>`, so a user sees every
mistake of a file at once; `raise_if_any()` turns them into one ConfigError. The checkers add a
line and return None for a bad value, so callers go on and find the next problem.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from protocol.errors import ConfigError

Vec3 = tuple[float, float, float]


def printable(text: str) -> str:
    """`text` with control characters escaped, so one problem stays one terminal line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class Problems:
    """The problems of one file, `source` its name in the lines; `base` the folder its relative
    paths are relative to (None: the file names no paths)."""

    def __init__(self, source: str, base: Path | None = None) -> None:
        self.source = source
        self.base = base
        self.lines: list[str] = []

    def add(self, key: str, what: str) -> None:
        self.lines.append(f"{self.source}: {printable(key)}: {printable(what)}")

    def raise_if_any(self) -> None:
        if self.lines:
            raise ConfigError("\n".join(self.lines))


def short(x: Any, limit: int = 60) -> str:
    """repr of a value for an error line, cut so a huge value cannot flood the terminal."""
    if isinstance(x, int) and abs(x) >= 10**40:  # no str(): Python refuses > 4300 digits
        digits = math.floor(math.log10(abs(x))) + 1
        digits -= 10 ** (digits - 1) > abs(x)  # log10 rounds up just below a power of ten
        return f"an integer of {digits} digits"
    text = repr(x)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def number(
    p: Problems, key: str, x: Any, *, positive: bool = False, nonneg: bool = False
) -> float | None:
    if not is_number(x):
        p.add(key, f"expected a number, got {type(x).__name__} {short(x)}")
        return None
    try:
        x = float(x)
    except OverflowError:
        p.add(key, f"number too large, got {short(x)}")
        return None
    if not math.isfinite(x):
        p.add(key, f"expected a finite number, got {x!r}")
        return None
    if positive and not x > 0:
        p.add(key, f"must be positive, got {x!r}")
        return None
    if nonneg and x < 0:
        p.add(key, f"must not be negative, got {x!r}")
        return None
    return x


def vec3(p: Problems, key: str, x: Any, limit_m: float = math.inf, unit: str = "m") -> Vec3 | None:
    """[x, y, z] (metres, or `unit`), each finite and within ±limit_m."""
    units = "metres" if unit == "m" else unit
    if not isinstance(x, list) or len(x) != 3 or not all(is_number(c) for c in x):
        p.add(key, f"expected [x, y, z] in {units}, got {short(x)}")
        return None
    try:
        v = (float(x[0]), float(x[1]), float(x[2]))
    except OverflowError:
        p.add(key, f"expected [x, y, z] in {units}, got numbers too large: {short(x)}")
        return None
    if not all(math.isfinite(c) for c in v):
        p.add(key, f"expected finite numbers, got {short(x)}")
        return None
    if any(abs(c) > limit_m for c in v):
        p.add(key, f"each component must be within ±{limit_m:g} {unit}, got {short(x)}")
        return None
    return v


def check_keys(
    p: Problems, prefix: str, raw: dict, keys: dict[str, bool], *, hint_optional: bool = False
) -> None:
    """Unknown and missing keys; a typo of a missing key is one line, not two. With
    `hint_optional`, a typo of an optional key not given gets the same did-you-mean."""
    _check_keys(p, lambda k: f"{prefix}.{k}", raw, keys, hint_optional)


def _check_keys(
    p: Problems,
    name: Callable[[str], str],
    raw: dict,
    keys: dict[str, bool],
    hint_optional: bool = False,
) -> None:
    missing = [k for k, required in keys.items() if required and k not in raw]
    unused = [k for k in keys if k not in raw] if hint_optional else []
    for k in raw:
        if k not in keys:
            near = difflib.get_close_matches(k, missing, n=1) or difflib.get_close_matches(
                k, unused, n=1
            )
            hint = f"; did you mean {near[0]!r}?" if near else ""
            if near and near[0] in missing:
                missing.remove(near[0])
            p.add(name(k), f"unknown key{hint} (allowed: {', '.join(keys)})")
    for k in missing:
        p.add(name(k), "missing")


def within(p: Problems, key: str, x: Any, lo: float, hi: float) -> float | None:
    """A finite number in [lo, hi]."""
    v = number(p, key, x)
    if v is not None and not lo <= v <= hi:
        p.add(key, f"must be within [{lo:g}, {hi:g}], got {v!r}")
        return None
    return v


def integer(p: Problems, key: str, x: Any, lo: int, hi: int) -> int | None:
    """A whole number (not a float, not a bool) in [lo, hi]."""
    if not isinstance(x, int) or isinstance(x, bool):
        p.add(key, f"expected a whole number, got {type(x).__name__} {short(x)}")
        return None
    if not lo <= x <= hi:
        p.add(key, f"must be within [{lo}, {hi}], got {short(x)}")
        return None
    return x
