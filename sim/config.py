"""Fleet files (TOML) for `cpf sim`, into frozen dataclasses whose fields declare the file's
schema (protocol.schema, as mission and agent files): unknown keys are errors, and a file reports
all its problems at once, one line each. `[sim]` keys are FleetConfig's fields (`table="sim"`),
`[[vehicles]]` tables are read as VehicleEntry (a spawn, an offset or the mission's home, resolved
into VehicleSpec), `[[faults]]` as Fault (the keys each kind takes: `_FAULT_FIELDS`).

```toml
[sim]
physics_rate_hz = 250
seed = 7
origin = { lat_deg = 47.397742, lon_deg = 8.545594, alt_m = 488.0 }   # mission origin
# mission = "../missions/paper.toml"  # origin, and homes by protocol.homes (see below)
bind = "127.0.0.1"
# send_to = "192.168.1.20"      # the companion computer, if it is not on the bind address
offboard_base_port = 14540      # vehicle k sends to offboard_base_port + k
gcs_port = 14550
# offboard_local_base_port = 14580  # bind vehicle k's links on fixed ports, as PX4 SITL
# gcs_local_base_port = 18570       # does (default: ephemeral ports)
wind = { steady_ned_m_s = [0.0, 0.0, 0.0], gust_sigma_m_s = 0.0, gust_tau_s = 2.0 }
airframe = "px4-sih-quad"       # every vehicle's airframe (sim.airframe): px4-sih-quad
                                # (PX4's SIH quad, the default), lowdrag, large-quad

[[vehicles]]                    # vehicle k: system id k+1 unless `sysid` is given
offset_enu_m = [0.0, 0.0, 0.0]  # spawn as an offset from the origin, or
# spawn = { lat_deg = ..., lon_deg = ..., alt_m = ... }
# With [sim] mission: the origin is the mission's, vehicle k's system id is the mission's k-th
# vehicle id, a vehicle without spawn/offset_enu_m stands at the home protocol.homes gives it
# (under its staging point), and without [[vehicles]] there is one per mission vehicle.
yaw_deg = 0.0
# airframe = "large-quad"       # this vehicle's own airframe

[[faults]]                      # kind: push, gust, link_outage, motor_failure, gps_noise
kind = "push"
vehicle = 2                     # system id
t_s = 10.0
force_ned_n = [8.0, 0.0, 0.0]
duration_s = 0.5
```
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.checks import GEODETIC, Custom, Integer, Number, OneOf, Table, Vector3
from protocol.errors import ConfigError
from protocol.frames import Geodetic, enu_to_geodetic
from protocol.homes import home_of
from protocol.mission import Mission, load_mission, load_toml
from protocol.schema import ABSENT, Key, key, plain, read_table, schema, to_doc, toml_text
from protocol.validate import Problems, Vec3
from sim.airframe import AIRFRAMES, DEFAULT_AIRFRAME


def ip_address_or_none(text: Any) -> str | None:
    """`text` if it is an IPv4 or IPv6 address literal, else None."""
    import ipaddress

    try:
        return str(ipaddress.ip_address(text)) if isinstance(text, str) else None
    except ValueError:
        return None


DEFAULT_ORIGIN = Geodetic(47.397742, 8.545594, 488.0)  # PX4 SITL's default home
FAULT_KINDS = ("push", "gust", "link_outage", "motor_failure", "gps_noise")
_ZERO = (0.0, 0.0, 0.0)
_AIRFRAME = OneOf(tuple(sorted(AIRFRAMES)), "unknown airframe {got}: give one of {choices}")
_PORT = Integer(1, 65535)
_SYSID = Integer(1, 254)  # MAVLink system ids (255 is a ground station's)


@dataclass(frozen=True)
class Wind:
    steady_ned_m_s: tuple[float, float, float] = key(Vector3(30.0, "m/s"), _ZERO)
    gust_sigma_m_s: float = key(Number(0.0, 20.0, "m/s"), 0.0)
    gust_tau_s: float = key(Number(0.05, 600.0, "s"), 2.0)


@dataclass(frozen=True)
class VehicleSpec:
    sysid: int
    home: Geodetic
    yaw_deg: float = 0.0
    airframe: str | None = None  # None: the fleet's airframe


@dataclass(frozen=True)
class VehicleEntry:
    """A `[[vehicles]]` table: where the vehicle stands (a spawn, an offset from the origin, or
    with `[sim] mission` and neither, the home protocol.homes gives it)."""

    sysid: int | None = key(_SYSID, None)  # None: the mission's k-th id, or k + 1
    spawn: Geodetic | None = key(Table(Geodetic, GEODETIC), None)
    offset_enu_m: Vec3 | None = key(Vector3(1e5), None)
    yaw_deg: float = key(Number(-360.0, 360.0, "deg"), 0.0)
    airframe: str | None = key(_AIRFRAME, None)


@dataclass(frozen=True)
class Fault:
    kind: str = key(OneOf(FAULT_KINDS))
    sysid: int = key(_SYSID, name="vehicle")
    t_s: float = key(Number(0.0, 1e7, "s"))
    duration_s: float = key(Number(0.0, 1e6, "s", open_lo=True), 0.0)
    force_ned_n: tuple[float, float, float] = key(Vector3(200.0, "N"), _ZERO)
    wind_ned_m_s: tuple[float, float, float] = key(Vector3(50.0, "m/s"), _ZERO)
    motor: int = key(Integer(0, 4), 0)  # 1..4, or 0 for all four
    sigma_m: float = key(Number(0.0, 50.0, "m"), 0.0)


def _address(p: Problems, key: str, x: Any) -> str | None:
    if not isinstance(x, str) or not x:
        p.add(key, f"expected an address string, got {x!r}")
        return None
    return x


def _ip(p: Problems, key: str, x: Any) -> str | None:
    if ip_address_or_none(x) is None:
        p.add(key, f"expected an IP address, got {x!r}")
        return None
    return x


@dataclass(frozen=True)
class FleetConfig:
    vehicles: tuple[VehicleSpec, ...]
    origin: Geodetic = key(Table(Geodetic, GEODETIC), DEFAULT_ORIGIN, table="sim")
    physics_rate_hz: float = key(Number(50.0, 2000.0, "Hz"), 250.0, table="sim")
    seed: int = key(Integer(0, 2**31 - 1), 0, table="sim")
    bind: str = key(Custom(_address), "127.0.0.1", table="sim")
    # where links send until a client speaks (None: the bind address)
    send_to: str | None = key(Custom(_ip), None, table="sim")
    offboard_base_port: int = key(_PORT, 14540, table="sim")
    gcs_port: int = key(_PORT, 14550, table="sim")
    # None: an ephemeral port per link
    offboard_local_base_port: int | None = key(_PORT, None, table="sim")
    gcs_local_base_port: int | None = key(_PORT, None, table="sim")
    wind: Wind = key(Table(Wind), Wind(), table="sim")
    faults: tuple[Fault, ...] = ()
    airframe: str = key(_AIRFRAME, DEFAULT_AIRFRAME, table="sim")  # for every vehicle naming none

    def airframe_of(self, spec: VehicleSpec) -> str:
        return spec.airframe or self.airframe


def line_fleet(count: int, origin: Geodetic = DEFAULT_ORIGIN, spacing_m: float = 5.0):
    """`count` vehicles 5 m apart along east from the origin, each with its own home."""
    if count < 1 or count > 250:
        raise ConfigError(f"--vehicles {count}: give between 1 and 250 vehicles")
    return tuple(
        VehicleSpec(k + 1, enu_to_geodetic(np.array([spacing_m * k, 0.0, 0.0]), origin))
        for k in range(count)
    )


def mission_fleet(mission, ids: Collection[int] | None = None) -> tuple[VehicleSpec, ...]:
    """One vehicle per mission vehicle (or per id in `ids`), system id = vehicle id, each at
    the home `protocol.homes` gives it."""
    return tuple(VehicleSpec(vid, home_of(mission, vid)) for vid in mission.ids
                 if ids is None or vid in ids)  # fmt: skip


def _mission(p: Problems, key: str, raw: Any) -> Mission | None:
    if not isinstance(raw, str) or not raw:
        p.add(key, f"expected the path of a mission file, got {raw!r}")
        return None
    try:
        return load_mission((p.base or Path.cwd()) / raw)
    except ConfigError as exc:
        p.add(key, str(exc).splitlines()[0])
        return None


# What each fault kind takes besides kind, vehicle and (in a fleet file) t_s: name → required.
_FAULT_FIELDS: dict[str, dict[str, bool]] = {
    "push": {"duration_s": True, "force_ned_n": True},
    "gust": {"duration_s": True, "wind_ned_m_s": True},
    "link_outage": {"duration_s": True},
    "motor_failure": {"motor": False},  # permanent: the vehicle is lost
    "gps_noise": {"duration_s": True, "sigma_m": True},
}
_FAULT = schema(Fault)


def _fault_keys(kind: str, timed: bool) -> dict[str, tuple[str, Key]]:
    """The keys a fault of `kind` takes, each required or not as that kind wants it."""
    wanted = {"kind": True, "vehicle": True} | ({"t_s": True} if timed else {})
    out = {}
    for k, required in (wanted | _FAULT_FIELDS[kind]).items():
        name, spec = _FAULT[k]
        out[k] = (name, dataclasses.replace(spec, default=ABSENT) if required else spec)
    return out


def parse_fault(
    p: Problems, key: str, raw: Any, sysids: Collection[int], now_s: float | None = None
) -> Fault | None:
    """One fault: a fleet file's [[faults]] table (`now_s` None: `t_s` is required), or a
    control-channel request (`now_s` given: it starts then, `t_s` is not accepted).
    Every problem is added to `p`; None if there was any."""
    if not isinstance(raw, dict):
        p.add(key, f"expected a table {{ kind = ..., vehicle = ..., ... }}, got {raw!r}")
        return None
    kind = _FAULT["kind"][1].check(p, f"{key}.kind", raw.get("kind"))
    if kind is None:
        return None
    values, ok = read_table(p, key, raw, Fault, keys=_fault_keys(kind, now_s is None))
    sysid = values.get("sysid")
    if sysid is not None and sysid not in sysids:
        p.add(f"{key}.vehicle", f"no vehicle with system id {sysid} (have {sorted(sysids)})")
        ok = False
    if now_s is not None:
        values["t_s"] = now_s
    return Fault(**values) if ok else None


def _vehicle(
    p: Problems, key: str, entry: dict[str, Any], sysid: int, mission: Mission | None,
    origin: Geodetic | None,
) -> Geodetic | None:
    """Where the vehicle of a `[[vehicles]]` table stands (its values as read)."""
    spawn, offset = entry.get("spawn"), entry.get("offset_enu_m")
    if spawn is not None and offset is not None:
        p.add(key, "give either spawn or offset_enu_m, not both")
        return None
    if spawn is not None:
        return spawn
    if offset is None and mission is not None:
        if sysid in mission.ids:
            return home_of(mission, sysid)
        p.add(f"{key}.sysid", f"mission {mission.name!r} has no vehicle {sysid}; give "
              "spawn or offset_enu_m, or a vehicle id of the mission")  # fmt: skip
        return None
    if origin is None:
        return None
    return enu_to_geodetic(np.array(offset or _ZERO), origin)


_SIM = schema(FleetConfig, "sim") | {"mission": ("mission", Key(Custom(_mission), None))}



def fleet_from_doc(doc: dict[str, Any], source: str, base: Path | None = None) -> FleetConfig:
    """Validate a parsed fleet document (paths relative to `base`): one ConfigError with a
    line per problem."""
    p = Problems(source, base=base if base is not None else Path(source).parent)
    for k in doc:
        if k not in ("sim", "vehicles", "faults"):
            p.add(k, "unknown table (allowed: sim, vehicles, faults)")
    raw_sim = doc.get("sim", {})
    sim, _ = read_table(p, "sim", raw_sim, FleetConfig, keys=_SIM)
    mission = sim.pop("mission", None)
    if mission is not None and "origin" not in raw_sim:
        sim["origin"] = mission.origin

    raw_vehicles = doc.get("vehicles")
    if raw_vehicles is None and mission is not None:
        raw_vehicles = [{} for _ in mission.ids]
    if not isinstance(raw_vehicles, list) or not 1 <= len(raw_vehicles) <= 254:
        p.add("vehicles", "give 1..254 [[vehicles]] tables (MAVLink system ids 1..254)")
        raw_vehicles = []
    vehicles: list[VehicleSpec] = []
    ids: list[int] = []  # every valid system id, even of a vehicle with other problems
    for n, raw in enumerate(raw_vehicles):
        where = f"vehicles[{n}]"
        entry, good = read_table(p, where, raw, VehicleEntry)
        if isinstance(raw, dict) and "sysid" in raw and "sysid" not in entry:
            continue  # a system id that could not be read: said already
        sysid = entry.get("sysid")
        if sysid is None:
            sysid = mission.ids[n] if mission is not None and n < len(mission.ids) else n + 1
        ids.append(sysid)
        home = _vehicle(p, where, entry, sysid, mission, sim.get("origin"))
        if good and home is not None:
            vehicles.append(VehicleSpec(sysid, home, entry["yaw_deg"], entry["airframe"]))
    for dup in sorted({i for i in ids if ids.count(i) > 1}):
        p.add("vehicles", f"system id {dup} appears twice; MAVSDK merges such vehicles")
    for name in ("offboard_base_port", "offboard_local_base_port", "gcs_local_base_port"):
        first = sim.get(name)
        if first is not None and first + len(raw_vehicles) - 1 > 65535:
            p.add(f"sim.{name}", f"{first} + {len(raw_vehicles)} vehicles passes 65535")

    raw_faults = doc.get("faults", [])
    if not isinstance(raw_faults, list) or len(raw_faults) > 1000:
        p.add("faults", "expected at most 1000 [[faults]] tables")
        raw_faults = []
    faults = [parse_fault(p, f"faults[{k}]", raw, set(ids)) for k, raw in enumerate(raw_faults)]
    p.raise_if_any()
    return FleetConfig(vehicles=tuple(vehicles), faults=tuple(f for f in faults if f), **sim)


def format_fleet(cfg: FleetConfig, header: str = "") -> str:
    """TOML of a fleet file that loads back to `cfg`: each vehicle at its home (`spawn`),
    each fault with the keys its kind takes; keys at their defaults left out."""
    doc = to_doc(cfg, defaults=False)
    doc["vehicles"] = [
        {"sysid": v.sysid, "spawn": to_doc(v.home)}
        | ({"yaw_deg": v.yaw_deg} if v.yaw_deg else {})
        | ({"airframe": v.airframe} if v.airframe is not None else {})
        for v in cfg.vehicles
    ]
    if cfg.faults:
        doc["faults"] = [_fault_doc(f) for f in cfg.faults]
    return toml_text(doc, header)


def _fault_doc(fault: Fault) -> dict[str, Any]:
    """A `[[faults]]` table: the keys its kind takes."""
    keys = _fault_keys(fault.kind, timed=True).items()
    return {k: plain(getattr(fault, name)) for k, (name, _) in keys}


def load_fleet(path: str | Path) -> FleetConfig:
    """Read and check a fleet file; every problem is one line `<file>: <key>: <what to fix>`."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read fleet file: {exc.strerror}") from None
    return fleet_from_doc(load_toml(data, path), path)
