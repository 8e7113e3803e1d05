"""The per-tick records whose frozen-dataclass __init__ is `agent.core.records.direct_init`'s
(one store of every field into the instance dict, instead of one object.__setattr__ call each)
still behave as the dataclass: every field, in order, with the same defaults, set by position
or by name; frozen; equal field by field; `dataclasses.replace` and pickling work. What it
cannot make is refused."""

import dataclasses
import inspect
import math
import pickle

import numpy as np
import pytest

from agent.core.coordination import CoordinatorState, Setpoint, Tick
from agent.core.records import direct_init
from agent.runtime.safety import Snapshot

RECORDS = (Tick, CoordinatorState, Setpoint, Snapshot)


@pytest.mark.parametrize("cls", RECORDS, ids=lambda c: c.__name__)
def test_the_direct_init_takes_every_field_with_its_default(cls):
    params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    fields = dataclasses.fields(cls)
    assert [p.name for p in params] == [f.name for f in fields]
    for p, f in zip(params, fields, strict=True):
        assert p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
        expected = inspect.Parameter.empty if f.default is dataclasses.MISSING else f.default
        assert p.default == expected or (math.isnan(p.default) and math.isnan(expected))


@pytest.mark.parametrize("cls", RECORDS, ids=lambda c: c.__name__)
def test_a_record_is_frozen_and_equal_by_its_fields(cls):
    fields = dataclasses.fields(cls)
    values = [float(k) for k in range(len(fields))]
    by_position = cls(*values)
    by_name = cls(**{f.name: v for f, v in zip(fields, values, strict=True)})
    assert by_position == by_name
    assert [getattr(by_position, f.name) for f in fields] == values
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(by_position, fields[0].name, -1.0)
    changed = dataclasses.replace(by_position, **{fields[-1].name: -1.0})
    assert getattr(changed, fields[-1].name) == -1.0 and changed != by_position
    assert pickle.loads(pickle.dumps(by_position)) == by_position


def test_the_defaults_are_those_of_the_fields():
    tick = Tick(*range(17))
    assert tick.keepalive is None and tick.misses_seen == 0
    state = CoordinatorState(0.0, 0.0, 1.0, 0.0, False, 0, None, ())
    assert state.keepalive_t_s == -math.inf and state.keepalive_seq == -1
    assert state.loss_seen_t_s == -math.inf and state.misses_seen == 0
    snap = Snapshot("COORDINATING", pos_enu_m=np.zeros(3))
    assert snap.height_m == -math.inf and snap.e_pf_m is None and snap.stalled_s is None


def test_what_a_direct_init_cannot_make_is_refused():
    @dataclasses.dataclass(frozen=True)
    class Listed:
        items: list = dataclasses.field(default_factory=list)

    @dataclasses.dataclass(frozen=True)
    class Checked:
        x: float

        def __post_init__(self) -> None:
            pass

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Named:
        x: float

    @dataclasses.dataclass(frozen=True, slots=True)
    class Slotted:
        x: float

    for cls, what in ((Listed, "plain fields"), (Checked, "__post_init__"), (Named, "plain"),
                      (Slotted, "slots")):  # fmt: skip
        with pytest.raises(TypeError, match=what):
            direct_init(cls)
