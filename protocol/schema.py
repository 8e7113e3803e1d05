"""One schema per file kind, declared once on the frozen dataclasses that hold the values, and
the one loader that reads any of them.

A field of such a dataclass says how its TOML key is read, with its bounds and unit::

    @dataclass(frozen=True)
    class Gains:
        a: float = key(Number(0.0, 100.0, open_lo=True))
        ...

and `read_table(p, "gains", raw, Gains)` checks a table against it: unknown keys (with a
did-you-mean), missing ones, and each value by its field's check, every problem one line
`<file>: <key>: <what to fix>` in the `Problems` of the file (protocol.validate). Fields whose
keys sit in another table of the file carry `table=` (the `[mission]` keys of `Mission`), so a
whole file kind is one dataclass; `read_file` checks the top level. What only a file kind knows
(vehicle ids 1..n, edges between known vehicles, pairs of settings that must agree) stays in its
module, after the tables are read, and runs only on values that were read.

Why dataclass metadata, not msgspec or pydantic: the values are already frozen dataclasses that
the rest of cpf imports; the base install (what a companion computer needs) stays numpy, MAVSDK
and Zenoh; and cpf's error contract — every problem of a file at once, one line each naming file
and key, with the bound, the unit and a did-you-mean for typos, never a traceback — would need a
translation layer over either library about as long as this loader.

The checks (Number, Integer, Vector3, ListOf, Table, ...) are in protocol.checks. Writing is the
inverse: `to_doc(obj)` is the document the schema reads back, `toml_text(doc)` its TOML (tomli_w:
no TOML is formatted by hand).
"""

from __future__ import annotations

import numbers
import tomllib
from collections.abc import Mapping
from dataclasses import MISSING, Field, dataclass, field, fields, is_dataclass
from typing import Any, Literal, Protocol

from protocol.errors import ConfigError
from protocol.validate import Problems, check_keys, printable, short


class Check(Protocol):
    def __call__(self, p: Problems, key: str, x: Any) -> Any: ...


class _Absent:
    def __repr__(self) -> str:
        return "ABSENT"


ABSENT: Any = _Absent()  # no default: the key is required


@dataclass(frozen=True)
class Key:
    """How one TOML key is read: its check, the value when it is absent (`default`, or `absent`:
    a TOML value read as if written), the table it sits in (None: its dataclass' own) and,
    when it differs from the field's name, its name in the file."""

    check: Check
    default: Any = ABSENT
    absent: Any = ABSENT
    table: str | None = None
    name: str | None = None

    @property
    def required(self) -> bool:
        return self.default is ABSENT and self.absent is ABSENT


def key(
    check: Check,
    default: Any = ABSENT,
    *,
    absent: Any = ABSENT,
    table: str | None = None,
    name: str | None = None,
) -> Any:
    """A dataclass field read from TOML by `check`. `default` is the field's default and the
    value of an absent key; `absent` (instead) is a TOML value an absent key is read as, for
    fields that have no default in code (`Mission.rate_hz`) or whose default needs the check
    (a path relative to the file)."""
    meta = {"cpf": Key(check, default, absent, table, name)}
    if default is ABSENT:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def schema(cls: type, table: str | None = None) -> dict[str, tuple[str, Key]]:
    """TOML key → (field name, Key) of the fields of `cls` that sit in `table`."""
    out: dict[str, tuple[str, Key]] = {}
    for f in fields(cls):
        k = _key_of(f)
        if k is not None and k.table == table:
            out[k.name or f.name] = (f.name, k)
    return out


def _key_of(f: Field) -> Key | None:
    k = f.metadata.get("cpf")
    return k if isinstance(k, Key) else None


def read_table(
    p: Problems,
    prefix: str,
    raw: Any,
    cls: type,
    *,
    table: str | None = None,
    keys: Mapping[str, tuple[str, Key]] | None = None,
    hint_optional: bool = False,
    keys_checked: bool = False,
) -> tuple[dict[str, Any], bool]:
    """(field name → value, all good) of the table `raw` read by the schema of `cls` (or by
    `keys`). Values that could not be read are left out; every problem is a line of `p`.
    `keys_checked`: the caller has reported unknown and missing keys already."""
    if not isinstance(raw, dict):
        p.add(prefix, f"expected a table, got {type(raw).__name__} {short(raw)}")
        return {}, False
    keys = schema(cls, table) if keys is None else keys
    if not keys_checked:
        required = {k: spec.required for k, (_, spec) in keys.items()}
        check_keys(p, prefix, raw, required, hint_optional=hint_optional)
    values: dict[str, Any] = {}
    ok = True
    for k, (name, spec) in keys.items():
        value = _value(p, f"{prefix}.{k}" if prefix else k, raw, k, spec)
        if value is _BAD:
            ok = False
        else:
            values[name] = value
    return values, ok


_BAD: Any = object()


def _value(p: Problems, where: str, raw: dict, k: str, spec: Key) -> Any:
    """The value of key `k` of `raw`: read by its check, or its default; _BAD if it could not
    be read or is missing (a default of None is a value)."""
    if k in raw or spec.absent is not ABSENT:
        value = spec.check(p, where, raw[k] if k in raw else spec.absent)
        return _BAD if value is None else value
    return _BAD if spec.default is ABSENT else spec.default


def load_table(p: Problems, prefix: str, raw: Any, cls: type, **kw: Any) -> Any:
    """An instance of `cls` from the table `raw`, or None (the problems are in `p`)."""
    values, ok = read_table(p, prefix, raw, cls, **kw)
    return cls(**values) if ok else None


def read_file(
    p: Problems, doc: dict[str, Any], cls: type, *, noun: Literal["table", "key"] = "table"
) -> tuple[dict[str, Any], bool]:
    """(field name → value, all good) of a whole file whose schema is `cls`: its own fields
    are top-level keys (tables, arrays of tables), fields with `table=T` keys of table [T].
    An unknown top-level key is an "unknown table" (or "unknown key", `noun`)."""
    own = schema(cls)
    tagged = (tag.table for f in fields(cls) if (tag := _key_of(f)) is not None)
    tables = [t for t in dict.fromkeys(tagged) if t is not None]
    allowed = [*tables, *own]
    for k in doc:
        if k not in allowed:
            p.add(k, f"unknown {noun} (allowed: {', '.join(allowed)})")
    values: dict[str, Any] = {}
    ok = True
    for t in tables:
        keys = schema(cls, t)
        raw = doc.get(t)
        if raw is None and any(spec.required for _, spec in keys.values()):
            p.add(f"[{t}]", "missing table")
            ok = False
            continue
        got, good = read_table(p, t, {} if raw is None else raw, cls, table=t)
        values.update(got)
        ok &= good
    for k, (name, spec) in own.items():
        if k not in doc and spec.required:
            many = getattr(spec.check, "many", False)  # an array of tables
            p.add(f"[[{k}]]" if many else f"[{k}]", "missing table")
            ok = False
            continue
        value = _value(p, k, doc, k, spec)
        if value is _BAD:
            ok = False
        else:
            values[name] = value
    return values, ok


def load_toml(data: bytes, source: str) -> dict[str, Any]:
    """TOML bytes → document; a syntax error is one ConfigError line naming the file."""
    try:
        return tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, ValueError) as exc:  # ValueError:
        # an integer too long for Python's int parser (more than 4300 digits)
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None


def to_doc(obj: Any, *, defaults: bool = True) -> dict[str, Any]:
    """The TOML document of a dataclass: the inverse of `read_file`/`load_table` for the fields
    with a schema (a dataclass without one, such as Geodetic, gives all its fields). A value of
    None is left out (TOML has no null: an absent key reads as None again); so is a value equal
    to its field's default unless `defaults` (a table left empty goes too)."""
    own = [(f, _key_of(f)) for f in fields(obj)]
    untyped = not any(k for _, k in own)
    doc: dict[str, Any] = {}
    for f, k in own:
        value = getattr(obj, f.name)
        if (k is None and not untyped) or value is None:
            continue
        if not defaults and f.default is not MISSING and value == f.default:
            continue
        table, name = (None, None) if k is None else (k.table, k.name)
        target = doc if table is None else doc.setdefault(table, {})
        target[name or f.name] = plain(value, defaults)
    return doc


def plain(value: Any, defaults: bool = True) -> Any:
    """A value as TOML has it: dataclasses as tables, tuples as arrays, numpy numbers as
    Python's (np.float64 is a float, np.int64 is not an int)."""
    if is_dataclass(value) and not isinstance(value, type):
        return to_doc(value, defaults=defaults)
    if isinstance(value, tuple | list):
        return [plain(v, defaults) for v in value]
    if isinstance(value, bool | str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    return value


def toml_text(doc: Mapping[str, Any], header: str = "") -> str:
    """TOML of `doc` (tomli_w), after `header` as `#` comment lines."""
    import tomli_w  # only what writes files needs it

    lines = [f"# {printable(line)}".rstrip() for line in header.splitlines()]
    return "".join(f"{line}\n" for line in lines) + ("\n" if lines else "") + tomli_w.dumps(doc)
