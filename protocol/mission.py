"""Mission files: TOML → frozen dataclasses, validated, and back.

A mission is one TOML file (format in the team brief): `[mission]` (name, duration_s = planned
t_f, rate_hz, origin), `[gains]` (a, b, k_pf, eta), `[trigger]` (kind "event" with h(t) =
c1 + c2·exp(−c3·t), or "periodic"), `[pace]` (γ̇_d(t): initial rate, steps, optional
ramp_per_s2), `[topology]` (edges [i, j] = i receives from j) and `[[vehicles]]` (id,
control_points_enu_m of the Bezier p_d,i on [0, t_f] in the mission ENU frame, metres,
initial_offset_enu_m). An optional `[envelope]` states what the airframe can fly (speeds and
accelerations; defaults PX4's SIH quad with margin, see protocol.envelope).

The schema is declared once, on the dataclasses below: each field's check, bounds and unit
(protocol.schema, protocol.checks). `mission_from_doc` reads it, then checks what only a whole
mission knows: steps in increasing time, ids 1..n without repeats, edges between known
vehicles, a directed spanning tree — each only on values that could be read.

Public API:
    load_mission(path) -> Mission            read + validate; raises ConfigError
    parse_mission(data: bytes, source) -> Mission
    mission_from_doc(doc: dict, source) -> Mission   validate a parsed document (mission_id 0)
    format_mission(mission, header="") -> str  TOML text that loads back to an equal Mission
    Mission.vehicle(id) -> VehicleSpec, Mission.in_neighbours(id) -> tuple[int, ...],
    Mission.out_neighbours(id), Mission.ids, Mission.mission_id (u64 for the wire)
(the Bezier p_d,i of a vehicle: agent.core.coordination.vehicle_trajectory(mission, id))

ConfigError carries one line per problem, each `<file>: <key>: <what is wrong / what to do>`.
`mission_id` is `protocol.wire.mission_id(name, file bytes)` (the one place it is computed); it
is not part of equality, so a formatted copy of a mission compares equal to the original.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from protocol.checks import GEODETIC, Integer, ListOf, Number, OneOf, Pair, Table, Text, Vector3
from protocol.envelope import DEFAULT_ENVELOPE, Envelope
from protocol.errors import ConfigError
from protocol.frames import Geodetic
from protocol.mission_format import format_mission as format_mission  # re-export
from protocol.schema import key, read_file
from protocol.schema import load_toml as load_toml  # re-export
from protocol.validate import Problems
from protocol.validate import Vec3 as Vec3  # re-export: the type of a point
from protocol.wire import mission_id

# Bounds of every number, chosen for real missions and checked before anything is built from
# them (a vehicle id of 10**12 must not make anyone allocate range(1, 10**12)). Each is used by
# the field it bounds, below.
MAX_VEHICLES = 250  # MAVLink system ids are 1..255; a few stay for ground stations
MAX_DURATION_S = 3600.0  # t_f: an hour of coordinated flight
MIN_DURATION_S = 1.0
MAX_CONTROL_POINTS = 32  # Bezier degree ≤ 31
MAX_COORD_M = 20_000.0  # control points within ±20 km of the origin, east/north/up
MAX_OFFSET_M = 1_000.0  # staging offsets
GAIN_MAX = {"a": 100.0, "b": 100.0, "k_pf": 100.0, "eta": 1000.0}
PACE_RANGE = (0.05, 5.0)  # γ̇_d: desired pace, s of path per s
MAX_PACE_STEPS = 100
MIN_RATE_HZ, MAX_RATE_HZ = 5.0, 500.0  # control rate bounds


def _gain(name: str) -> float:
    return key(Number(0.0, GAIN_MAX[name], open_lo=True))


def _pace() -> Number:
    return Number(*PACE_RANGE)


@dataclass(frozen=True)
class Gains:
    a: float = _gain("a")  # coordination
    b: float = _gain("b")  # pace tracking
    k_pf: float = _gain("k_pf")  # path-following feedback into γ
    eta: float = _gain("eta")


@dataclass(frozen=True)
class Trigger:
    """`kind` "event": transmit when |γ̂ − γ| > c1 + c2·exp(−c3·t); "periodic": every tick."""

    kind: str = key(OneOf(("event", "periodic"), 'expected "event" or "periodic", got {got}'))
    c1: float = key(Number(0.0, 10.0, "s", open_lo=True), 0.03)
    c2: float = key(Number(0.0, 10.0, "s"), 0.0)
    c3: float = key(Number(0.0, 100.0, "1/s"), 0.0)
    # Keepalives (`agent.core.keepalive`): the last event sample repeated first_s after an
    # event, the interval doubling up to max_interval_s (first_s = 0: none); after a vehicle
    # sees an in-neighbour's estimate jump by more than miss_factor·h (a lost event), every
    # lossy_first_s (doubling to lossy_max_interval_s) for lossy_hold_s.
    keepalive_first_s: float = key(Number(0.0, 60.0, "s"), 2.0)
    keepalive_max_interval_s: float = key(Number(0.0, 60.0, "s", open_lo=True), 8.0)
    keepalive_lossy_first_s: float = key(Number(0.0, 60.0, "s", open_lo=True), 0.5)
    keepalive_lossy_max_interval_s: float = key(Number(0.0, 60.0, "s", open_lo=True), 0.5)
    keepalive_lossy_hold_s: float = key(Number(0.0, 3600.0, "s"), 10.0)
    keepalive_miss_factor: float = key(Number(1.0, 100.0, ""), 2.0)


@dataclass(frozen=True)
class PaceStep:
    t_s: float = key(Number(0.0, MAX_DURATION_S, "s"))
    rate: float = key(_pace())


@dataclass(frozen=True)
class PaceSpec:
    """γ̇_d(t) = initial, then `rate` from each step's t_s; ramp_per_s2 rate-limits the changes."""

    initial: float = key(_pace(), 1.0)
    steps: tuple[PaceStep, ...] = key(
        ListOf(PaceStep, 0, MAX_PACE_STEPS, f"a list of at most {MAX_PACE_STEPS} {{ t_s, rate }}"),
        (),
    )
    ramp_per_s2: float | None = key(Number(0.0, 100.0, "1/s²", open_lo=True), None)


@dataclass(frozen=True)
class VehicleSpec:
    id: int = key(Integer(1, MAX_VEHICLES))
    control_points_enu_m: tuple[Vec3, ...] = key(  # the Bezier p_d,i on [0, t_f], mission ENU
        ListOf(Vector3(MAX_COORD_M), 2, MAX_CONTROL_POINTS,
               f"a list of 2..{MAX_CONTROL_POINTS} [x, y, z] points, metres")  # fmt: skip
    )
    initial_offset_enu_m: Vec3 = key(Vector3(MAX_OFFSET_M), (0.0, 0.0, 0.0))  # staging offset


ON_VEHICLE_LOST = ("continue", "land_all", "abort_all")
FALLBACKS = ("land_all", "abort_all")


@dataclass(frozen=True)
class Faults:
    """The fleet's fault policy, applied by every agent while COORDINATING
    (`agent.runtime.liveness`, `agent.runtime.policy`).

    A vehicle is lost when its agent's liveliness token goes (its process died), when its
    STATUS says it aborted, or when nothing authenticated came from it for `silent_after_s`
    (left out of the consensus until heard again; for the policy once silent for
    `bus_lost_s`, by when it is landing by its own bus-loss rule). Then `on_vehicle_lost`:
    "continue" coordinates with the rest while the remaining digraph has a directed spanning
    tree and otherwise does `fallback`; "land_all" holds and lands every vehicle; "abort_all"
    does too and also sends ABORT on the command key, so every agent and operator tool sees
    one. The bus is lost when nothing comes from any other vehicle for `silent_after_s` (or
    every other token goes at once): the agent goes on on its estimates for `bus_lost_s`,
    then holds and lands. `silent_after_s` must exceed the agents' status_period_s."""

    on_vehicle_lost: str = key(
        OneOf(ON_VEHICLE_LOST, 'expected "continue", "land_all" or "abort_all", got {got}'),
        "continue",
    )
    fallback: str = key(OneOf(FALLBACKS, 'expected "land_all" or "abort_all", got {got}'),
                        "land_all")  # fmt: skip
    silent_after_s: float = key(Number(0.2, 30.0, "s"), 1.5)
    bus_lost_s: float = key(Number(0.0, 120.0, "s"), 5.0)


DEFAULT_FAULTS = Faults()

_RATE_NOTE = "PX4 offboard wants > 2 Hz; the paper flies 50 Hz"


@dataclass(frozen=True)
class Mission:
    """A mission file: its fields are the file's schema (`table=`: keys of that table)."""

    name: str = key(Text(), table="mission")
    duration_s: float = key(Number(MIN_DURATION_S, MAX_DURATION_S, "s"), table="mission")
    rate_hz: float = key(
        Number(MIN_RATE_HZ, MAX_RATE_HZ, "Hz", note=_RATE_NOTE), absent=50.0, table="mission"
    )
    origin: Geodetic = key(Table(Geodetic, GEODETIC), table="mission")  # mission ENU about it
    gains: Gains = key(Table(Gains))
    trigger: Trigger = key(Table(Trigger))
    pace: PaceSpec = key(Table(PaceSpec), absent={})
    edges: tuple[tuple[int, int], ...] = key(  # (i, j): i receives from j
        ListOf(Pair("expected [i, j] with integer vehicle ids"),
               what="a list of [i, j] pairs (i receives from j)"),  # fmt: skip
        table="topology",
    )
    vehicles: tuple[VehicleSpec, ...] = key(
        ListOf(VehicleSpec, 1, MAX_VEHICLES, f"1..{MAX_VEHICLES} [[vehicles]] tables")
    )
    envelope: Envelope = key(  # what the airframe can fly (protocol.envelope)
        Table(Envelope, hint_optional=True), DEFAULT_ENVELOPE
    )
    faults: Faults = key(Table(Faults, hint_optional=True), DEFAULT_FAULTS)  # fault policy
    mission_id: int = field(default=0, compare=False)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(v.id for v in self.vehicles)

    def vehicle(self, vehicle_id: int) -> VehicleSpec:
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        raise KeyError(f"mission {self.name!r} has no vehicle {vehicle_id}")

    def in_neighbours(self, vehicle_id: int) -> tuple[int, ...]:
        """N_i: the vehicles `vehicle_id` receives from, ascending."""
        self.vehicle(vehicle_id)
        return tuple(sorted(j for i, j in self.edges if i == vehicle_id))

    def out_neighbours(self, vehicle_id: int) -> tuple[int, ...]:
        """The vehicles that receive from `vehicle_id`, ascending."""
        self.vehicle(vehicle_id)
        return tuple(sorted(i for i, j in self.edges if j == vehicle_id))


def reachable_from(root: int, edges: tuple[tuple[int, int], ...]) -> set[int]:
    """Vehicles reached from `root` along j → i for every edge (i, j), root included."""
    out: dict[int, list[int]] = {}
    for i, j in edges:
        out.setdefault(j, []).append(i)
    seen, todo = {root}, deque([root])
    while todo:
        for nxt in out.get(todo.popleft(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def spanning_tree_roots(ids: tuple[int, ...], edges: tuple[tuple[int, int], ...]) -> list[int]:
    """Roots of a directed spanning tree (empty if the digraph has none)."""
    return [r for r in ids if reachable_from(r, edges) >= set(ids)]


# ---------------------------------------------------------------------------------- loading


def parse_mission(data: bytes, source: str = "<mission>") -> Mission:
    """Validate TOML bytes; `source` names the file in error lines."""
    mission = mission_from_doc(load_toml(data, source), source)
    return replace(mission, mission_id=mission_id(mission.name, data))


def mission_from_doc(doc: dict[str, Any], source: str) -> Mission:
    """Validate a parsed mission document. The result has mission_id 0: the id hashes the
    file's bytes, which only `parse_mission` has."""
    p = Problems(source)
    values, ok = read_file(p, doc, Mission)
    if "pace" in values:
        _steps_in_order(p, values["pace"].steps)
    if "trigger" in values:
        _keepalive_intervals(p, values["trigger"])
    if "vehicles" in values:
        ids = _vehicle_ids(p, values["vehicles"])
        values["vehicles"] = tuple(sorted(values["vehicles"], key=lambda v: v.id))
        if ids is not None and "edges" in values and _edges_known(p, ids, values["edges"]):
            _spanning_tree(p, ids, values["edges"])
    p.raise_if_any()
    assert ok, "a value that could not be read left no line"
    return Mission(**values)


def _steps_in_order(p: Problems, steps: tuple[PaceStep, ...]) -> None:
    for k, (before, step) in enumerate(itertools.pairwise(steps), start=1):
        if step.t_s <= before.t_s:
            p.add(f"pace.steps[{k}].t_s",
                  f"steps must be in increasing time, {step.t_s} <= {before.t_s}")  # fmt: skip


def _keepalive_intervals(p: Problems, trigger: Trigger) -> None:
    for first, most in (("first_s", "max_interval_s"), ("lossy_first_s", "lossy_max_interval_s")):
        lo, hi = getattr(trigger, f"keepalive_{first}"), getattr(trigger, f"keepalive_{most}")
        if hi < lo:
            p.add(f"trigger.keepalive_{most}",
                  f"must be at least keepalive_{first} = {lo:g}, got {hi:g}")  # fmt: skip


def _vehicle_ids(p: Problems, vehicles: tuple[VehicleSpec, ...]) -> tuple[int, ...] | None:
    """The ids, ascending, if they are 1..n without repeats; else None after a line each."""
    seen: set[int] = set()
    for k, v in enumerate(vehicles):
        if v.id in seen:
            p.add(f"vehicles[{k}].id", f"duplicate vehicle id {v.id}")
        seen.add(v.id)
    if len(seen) < len(vehicles):
        return None
    missing = sorted(set(range(1, max(seen) + 1)) - seen)  # ids ≤ MAX_VEHICLES: a small range
    if missing:
        p.add("vehicles", f"ids must be 1..n; missing {missing}")
        return None
    return tuple(sorted(seen))


def _edges_known(p: Problems, ids: tuple[int, ...], edges: tuple[tuple[int, int], ...]) -> bool:
    """Every edge between two known vehicles, no self-loop, no repeat; else a line each."""
    ok = True
    for k, (i, j) in enumerate(edges):
        where, bad = f"topology.edges[{k}]", [x for x in (i, j) if x not in ids]
        if bad:
            p.add(where, f"names unknown vehicle(s) {bad}; known ids {list(ids)}")
        elif i == j:
            p.add(where, f"self-loop [{i}, {j}]: a vehicle does not receive from itself")
        elif (i, j) in edges[:k]:
            p.add(where, f"duplicate edge [{i}, {j}]")
        else:
            continue
        ok = False
    return ok


def _spanning_tree(p: Problems, ids: tuple[int, ...], edges: tuple[tuple[int, int], ...]) -> None:
    if len(ids) > 1 and not spanning_tree_roots(ids, edges):
        best = max(ids, key=lambda r: (len(reachable_from(r, edges)), -r))
        unreached = sorted(set(ids) - reachable_from(best, edges))
        p.add(
            "topology.edges",
            f"no directed spanning tree: from vehicle {best} (the best root) vehicles "
            f"{unreached} cannot be reached; add edges [i, j] so every vehicle hears from it",
        )


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file; every problem is one line of the ConfigError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read mission file: {exc.strerror}") from None
    return parse_mission(data, path.name)
