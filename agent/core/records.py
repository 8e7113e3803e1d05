"""`direct_init`: a frozen dataclass made at the control rate gets an `__init__` that stores its
fields straight into the instance dict, in one statement.

The `__init__` a frozen dataclass is generated with calls `object.__setattr__` once per field:
for the coordinator's `Tick` (19 fields), made every tick of every vehicle, that was about 2 µs
of a ~35 µs step. `direct_init` writes the same signature (every field, in order, positional or
by name, with its default) from the fields themselves, so the two cannot drift apart, and the
class stays what the dataclass made it otherwise: frozen, compared and hashed by its fields,
`dataclasses.replace` and pickling as before. Type checkers see the dataclass's own signature.
Only plain fields: one with a `default_factory`, keyword-only or left out of `__init__`, or a
class with `__post_init__` or slots, is refused (the generated `__init__` would have to do more).

Public API:
    direct_init(cls) -> cls      a decorator, above @dataclass(frozen=True)
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

_T = TypeVar("_T")


def direct_init(cls: type[_T]) -> type[_T]:
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"{cls.__name__}: direct_init cannot call __post_init__")
    if "__slots__" in vars(cls):
        raise TypeError(f"{cls.__name__}: direct_init stores into an instance dict, not slots")
    params, env = [], {}
    for f in fields:
        if not f.init or f.kw_only or f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: direct_init takes plain fields only")
        if f.default is dataclasses.MISSING:
            params.append(f.name)
        else:
            env[f"_default_{f.name}"] = f.default
            params.append(f"{f.name}=_default_{f.name}")
    names = [f.name for f in fields]
    if not names:
        raise TypeError(f"{cls.__name__}: direct_init wants fields to store")
    source = (
        f"def __init__(self, {', '.join(params)}):\n"
        f"    d = self.__dict__\n"
        f"    {''.join(f'd[{n!r}], ' for n in names)}= {''.join(f'{n}, ' for n in names)}\n"
    )
    exec(source, env)  # as dataclasses itself makes __init__: from text, once per class
    init = env["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    setattr(cls, "__init__", init)  # noqa: B010 - mypy keeps the dataclass's signature
    return cls
