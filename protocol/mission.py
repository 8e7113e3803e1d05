"""Mission files: TOML → frozen dataclasses, validated, and back.

A mission is one TOML file (format in the team brief): `[mission]` (name, duration_s = planned
t_f, rate_hz, origin), `[gains]` (a, b, k_pf, eta), `[trigger]` (kind "event" with h(t) =
c1 + c2·exp(−c3·t), or "periodic"), `[pace]` (γ̇_d(t): initial rate, steps, optional
ramp_per_s2), `[topology]` (edges [i, j] = i receives from j) and `[[vehicles]]` (id,
control_points_enu_m of the Bezier p_d,i on [0, t_f] in the mission ENU frame, metres,
initial_offset_enu_m). An optional `[envelope]` states what the airframe can fly (speeds and
accelerations; defaults PX4's SIH quad with margin, see protocol.envelope).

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

import tomllib
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from protocol.envelope import DEFAULT_ENVELOPE, Envelope, envelope_from_table
from protocol.errors import ConfigError
from protocol.frames import Geodetic
from protocol.mission_format import format_mission as format_mission  # re-export
from protocol.validate import Problems, Vec3, bounded, check_keys, integer, number, vec3
from protocol.wire import mission_id


@dataclass(frozen=True)
class Gains:
    a: float
    b: float
    k_pf: float
    eta: float


@dataclass(frozen=True)
class Trigger:
    """`kind` "event": transmit when |γ̂ − γ| > c1 + c2·exp(−c3·t); "periodic": every tick."""

    kind: str
    c1: float = 0.03
    c2: float = 0.0
    c3: float = 0.0


@dataclass(frozen=True)
class PaceStep:
    t_s: float
    rate: float


@dataclass(frozen=True)
class PaceSpec:
    """γ̇_d(t) = initial, then `rate` from each step's t_s; ramp_per_s2 rate-limits the changes."""

    initial: float = 1.0
    steps: tuple[PaceStep, ...] = ()
    ramp_per_s2: float | None = None


@dataclass(frozen=True)
class VehicleSpec:
    id: int
    control_points_enu_m: tuple[Vec3, ...]
    initial_offset_enu_m: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Mission:
    name: str
    duration_s: float
    rate_hz: float
    origin: Geodetic
    gains: Gains
    trigger: Trigger
    pace: PaceSpec
    edges: tuple[tuple[int, int], ...]
    vehicles: tuple[VehicleSpec, ...]
    envelope: Envelope = DEFAULT_ENVELOPE  # what the airframe can fly (protocol.envelope)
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


_SCHEMA: dict[str, dict[str, bool]] = {  # table → {key: required}
    "mission": {"name": True, "duration_s": True, "rate_hz": False, "origin": True},
    "gains": {"a": True, "b": True, "k_pf": True, "eta": True},
    "trigger": {"kind": True, "c1": False, "c2": False, "c3": False},
    "pace": {"initial": False, "steps": False, "ramp_per_s2": False},
    "topology": {"edges": True},
    "envelope": {},  # optional; its keys are checked by protocol.envelope
}
_VEHICLE_KEYS = {"id": True, "control_points_enu_m": True, "initial_offset_enu_m": False}
# Bounds of every number, chosen for real missions and checked before anything is built from
# them (a vehicle id of 10**12 must not make anyone allocate range(1, 10**12)).
MAX_VEHICLES = 250  # MAVLink system ids are 1..255; a few stay for ground stations
MAX_DURATION_S = 3600.0  # t_f: an hour of coordinated flight
MIN_DURATION_S = 1.0
MAX_CONTROL_POINTS = 32  # Bezier degree ≤ 31
MAX_COORD_M = 20_000.0  # control points within ±20 km of the origin, east/north/up
MAX_OFFSET_M = 1_000.0  # staging offsets
ALT_RANGE_M = (-500.0, 9_000.0)  # origin altitude AMSL
GAIN_MAX = {"a": 100.0, "b": 100.0, "k_pf": 100.0, "eta": 1000.0}
PACE_RANGE = (0.05, 5.0)  # γ̇_d: desired pace, s of path per s
MAX_PACE_STEPS = 100
_ORIGIN_KEYS = ("lat_deg", "lon_deg", "alt_m")
MIN_RATE_HZ, MAX_RATE_HZ = 5.0, 500.0  # control rate bounds


def _table(p: Problems, doc: dict, name: str) -> dict:
    keys = _SCHEMA[name]
    raw = doc.get(name)
    if raw is None:
        if any(keys.values()):
            p.add(f"[{name}]", "missing table")
        return {}
    if not isinstance(raw, dict):
        p.add(name, f"expected a table [{name}], got {type(raw).__name__}")
        return {}
    check_keys(p, name, raw, keys)
    return raw


def parse_mission(data: bytes, source: str = "<mission>") -> Mission:
    """Validate TOML bytes; `source` names the file in error lines."""
    mission = mission_from_doc(load_toml(data, source), source)
    return replace(mission, mission_id=mission_id(mission.name, data))


def load_toml(data: bytes, source: str) -> dict[str, Any]:
    """TOML bytes → document; a syntax error is one ConfigError line naming the file."""
    try:
        return tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, ValueError) as exc:  # ValueError:
        # an integer too long for Python's int parser (more than 4300 digits)
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None


def mission_from_doc(doc: dict[str, Any], source: str) -> Mission:
    """Validate a parsed mission document. The result has mission_id 0: the id hashes the
    file's bytes, which only `parse_mission` has."""
    p = Problems(source)
    for k in doc:
        if k not in _SCHEMA and k != "vehicles":
            p.add(k, f"unknown table (allowed: {', '.join([*_SCHEMA, 'vehicles'])})")

    m = _table(p, doc, "mission")
    name = m.get("name", "")
    if "name" in m and (not isinstance(name, str) or not name.strip()):
        p.add("mission.name", f"expected a non-empty string, got {name!r}")
        name = ""
    duration = bounded(
        p, "mission.duration_s", m["duration_s"], MIN_DURATION_S, MAX_DURATION_S, "s"
    ) if "duration_s" in m else None
    rate = number(p, "mission.rate_hz", m.get("rate_hz", 50), positive=True)
    if rate is not None and not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        p.add(
            "mission.rate_hz",
            f"must be within [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz (PX4 offboard wants > 2 Hz; "
            f"the paper flies 50 Hz), got {rate!r}",
        )
        rate = None
    origin = None
    if "origin" in m:
        o = m["origin"]
        if not isinstance(o, dict):
            p.add("mission.origin", "expected { lat_deg = ..., lon_deg = ..., alt_m = ... }")
        else:
            for k in o:
                if k not in _ORIGIN_KEYS:
                    p.add(f"mission.origin.{k}", "unknown key (allowed: lat_deg, lon_deg, alt_m)")
            vals: list[float | None] = []
            limits = ((-90.0, 90.0, "deg"), (-180.0, 180.0, "deg"), (*ALT_RANGE_M, "m AMSL"))
            for k, (lo, hi, unit) in zip(_ORIGIN_KEYS, limits, strict=True):
                if k in o:
                    vals.append(bounded(p, f"mission.origin.{k}", o[k], lo, hi, unit))
                else:
                    p.add(f"mission.origin.{k}", "missing")
                    vals.append(None)
            if None not in vals:
                origin = Geodetic(*vals)

    envelope = envelope_from_table(p, doc.get("envelope"))

    g = _table(p, doc, "gains")
    gains_vals = {
        k: bounded(p, f"gains.{k}", g[k], 0.0, GAIN_MAX[k], open_lo=True)
        for k in _SCHEMA["gains"]
        if k in g
    }

    t = _table(p, doc, "trigger")
    kind = t.get("kind", "event")
    if "kind" in t and kind not in ("event", "periodic"):
        p.add("trigger.kind", f'expected "event" or "periodic", got {kind!r}')
    c1 = bounded(p, "trigger.c1", t.get("c1", 0.03), 0.0, 10.0, "s", open_lo=True)
    c2 = bounded(p, "trigger.c2", t.get("c2", 0.0), 0.0, 10.0, "s")
    c3 = bounded(p, "trigger.c3", t.get("c3", 0.0), 0.0, 100.0, "1/s")

    pc = _table(p, doc, "pace")
    initial = bounded(p, "pace.initial", pc.get("initial", 1.0), *PACE_RANGE)
    ramp = pc.get("ramp_per_s2")
    if ramp is not None:
        ramp = bounded(p, "pace.ramp_per_s2", ramp, 0.0, 100.0, "1/s²", open_lo=True)
    steps: list[PaceStep] = []
    raw_steps = pc.get("steps", [])
    if not isinstance(raw_steps, list) or len(raw_steps) > MAX_PACE_STEPS:
        p.add("pace.steps", f"expected a list of at most {MAX_PACE_STEPS} {{ t_s, rate }}")
        raw_steps = []
    for k, s in enumerate(raw_steps):
        key = f"pace.steps[{k}]"
        if not isinstance(s, dict) or set(s) != {"t_s", "rate"}:
            p.add(key, f"expected {{ t_s = ..., rate = ... }}, got {s!r}")
            continue
        ts = bounded(p, f"{key}.t_s", s["t_s"], 0.0, MAX_DURATION_S, "s")
        rt = bounded(p, f"{key}.rate", s["rate"], *PACE_RANGE)
        if ts is not None and rt is not None:
            if steps and ts <= steps[-1].t_s:
                p.add(f"{key}.t_s", f"steps must be in increasing time, {ts} <= {steps[-1].t_s}")
            steps.append(PaceStep(ts, rt))

    vehicles: list[VehicleSpec] = []
    raw_vehicles = doc.get("vehicles")
    if raw_vehicles is None:
        p.add("[[vehicles]]", "missing: a mission needs at least one vehicle")
        raw_vehicles = []
    elif not isinstance(raw_vehicles, list) or not all(isinstance(v, dict) for v in raw_vehicles):
        p.add("vehicles", "expected [[vehicles]] tables")
        raw_vehicles = []
    elif len(raw_vehicles) > MAX_VEHICLES:
        p.add("vehicles", f"at most {MAX_VEHICLES} vehicles, got {len(raw_vehicles)}")
        raw_vehicles = []
    ids_seen: list[int] = []
    ids_bad = False  # an id that is unreadable, out of bounds or repeated
    for k, v in enumerate(raw_vehicles):
        key = f"vehicles[{k}]"
        check_keys(p, key, v, _VEHICLE_KEYS)
        vid = integer(p, f"{key}.id", v["id"], 1, MAX_VEHICLES) if "id" in v else None
        if vid is not None and vid in ids_seen:
            p.add(f"{key}.id", f"duplicate vehicle id {vid}")
            vid = None
        ids_bad |= vid is None
        if vid is not None:
            ids_seen.append(vid)
        pts_raw = v.get("control_points_enu_m")
        pts = None
        if "control_points_enu_m" in v:
            ckey = f"{key}.control_points_enu_m"
            if not isinstance(pts_raw, list) or not 2 <= len(pts_raw) <= MAX_CONTROL_POINTS:
                p.add(ckey, f"expected a list of 2..{MAX_CONTROL_POINTS} [x, y, z] points, metres")
            else:
                n_bad = len(p.lines)
                got = [vec3(p, f"{ckey}[{q}]", c, MAX_COORD_M) for q, c in enumerate(pts_raw)]
                if len(p.lines) == n_bad:
                    pts = tuple(c for c in got if c is not None)
        off = vec3(
            p, f"{key}.initial_offset_enu_m", v.get("initial_offset_enu_m", [0, 0, 0]), MAX_OFFSET_M
        )
        if isinstance(vid, int) and pts is not None and off is not None:
            vehicles.append(VehicleSpec(vid, pts, off))
    # A gap is only worth a line when every id was readable and unique (ids ≤ MAX_VEHICLES, so
    # the range is small); edges are checked against the ids only once the ids are right.
    missing = sorted(set(range(1, max(ids_seen, default=0) + 1)) - set(ids_seen))
    if missing and not ids_bad:
        p.add("vehicles", f"ids must be 1..n; missing {missing}")
    ids_ok = not ids_bad and not missing

    edges: list[tuple[int, int]] = []
    topo = _table(p, doc, "topology")
    raw_edges = topo.get("edges", [])
    if not isinstance(raw_edges, list):
        p.add("topology.edges", "expected a list of [i, j] pairs (i receives from j)")
        raw_edges = []
    for k, e in enumerate(raw_edges):
        key = f"topology.edges[{k}]"
        if not (
            isinstance(e, list)
            and len(e) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) for x in e)
        ):
            p.add(key, f"expected [i, j] with integer vehicle ids, got {e!r}")
            continue
        i, j = e
        bad = [x for x in (i, j) if x not in ids_seen]
        if bad and ids_ok:
            p.add(key, f"names unknown vehicle(s) {bad}; known ids {sorted(ids_seen)}")
            continue
        if bad:
            continue
        if i == j:
            p.add(key, f"self-loop [{i}, {j}]: a vehicle does not receive from itself")
            continue
        if (i, j) in edges:
            p.add(key, f"duplicate edge [{i}, {j}]")
            continue
        edges.append((i, j))
    ids = tuple(sorted(ids_seen))
    if len(ids) > 1 and not p.lines and not spanning_tree_roots(ids, tuple(edges)):
        best = max(ids, key=lambda r: (len(reachable_from(r, tuple(edges))), -r))
        unreached = sorted(set(ids) - reachable_from(best, tuple(edges)))
        p.add(
            "topology.edges",
            f"no directed spanning tree: from vehicle {best} (the best root) vehicles "
            f"{unreached} cannot be reached; add edges [i, j] so every vehicle hears from it",
        )

    p.raise_if_any()
    assert duration is not None and rate is not None and origin is not None
    assert initial is not None and c1 is not None and c2 is not None and c3 is not None
    assert envelope is not None
    return Mission(
        name=name,
        duration_s=duration,
        rate_hz=rate,
        origin=origin,
        gains=Gains(**gains_vals),  # type: ignore[arg-type]
        trigger=Trigger(kind, c1, c2, c3),
        pace=PaceSpec(initial, tuple(steps), ramp),
        edges=tuple(edges),
        vehicles=tuple(sorted(vehicles, key=lambda v: v.id)),
        envelope=envelope,
    )


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file; every problem is one line of the ConfigError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read mission file: {exc.strerror}") from None
    return parse_mission(data, path.name)
