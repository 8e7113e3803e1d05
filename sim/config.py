"""Fleet files (TOML) for `cpf sim`, into frozen dataclasses; unknown keys are errors, and a
file reports all its problems at once, one line each (protocol.validate, as mission files).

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

from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import ConfigError
from protocol.frames import Geodetic, enu_to_geodetic
from protocol.homes import home_of
from protocol.mission import load_mission, load_toml
from protocol.validate import Problems, Vec3, check_keys, integer, vec3, within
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


@dataclass(frozen=True)
class Wind:
    steady_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_sigma_m_s: float = 0.0
    gust_tau_s: float = 2.0


@dataclass(frozen=True)
class VehicleSpec:
    sysid: int
    home: Geodetic
    yaw_deg: float = 0.0
    airframe: str | None = None  # None: the fleet's airframe


@dataclass(frozen=True)
class Fault:
    kind: str
    sysid: int
    t_s: float
    duration_s: float = 0.0
    force_ned_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    motor: int = 0  # 1..4, or 0 for all four
    sigma_m: float = 0.0


@dataclass(frozen=True)
class FleetConfig:
    vehicles: tuple[VehicleSpec, ...]
    origin: Geodetic = DEFAULT_ORIGIN
    physics_rate_hz: float = 250.0
    seed: int = 0
    bind: str = "127.0.0.1"
    send_to: str | None = None  # where links send until a client speaks (None: the bind address)
    offboard_base_port: int = 14540
    gcs_port: int = 14550
    offboard_local_base_port: int | None = None  # None: an ephemeral port per link
    gcs_local_base_port: int | None = None
    wind: Wind = field(default_factory=Wind)
    faults: tuple[Fault, ...] = ()
    airframe: str = DEFAULT_AIRFRAME  # for every vehicle that names none

    def airframe_of(self, spec: VehicleSpec) -> str:
        return spec.airframe or self.airframe


def check_airframe(p: Problems, key: str, name: Any) -> str | None:
    if not isinstance(name, str) or name not in AIRFRAMES:
        p.add(key, f"unknown airframe {name!r}: give one of {', '.join(sorted(AIRFRAMES))}")
        return None
    return name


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


def _mission(p: Problems, raw: Any, source: str):
    value = raw if isinstance(raw, str) and raw else None
    if value is None:
        p.add("sim.mission", f"expected the path of a mission file, got {raw!r}")
        return None
    try:
        return load_mission(Path(source).parent / value)
    except ConfigError as exc:
        p.add("sim.mission", str(exc).splitlines()[0])
        return None


def _vec3_within(p: Problems, key: str, x: Any, limit: float, unit: str) -> Vec3 | None:
    v = vec3(p, key, x)
    if v is not None and max(abs(c) for c in v) > limit:
        p.add(key, f"each component must be within ±{limit:g} {unit}, got {list(v)}")
        return None
    return v


def _geodetic(p: Problems, key: str, raw: Any) -> Geodetic | None:
    if not isinstance(raw, dict):
        p.add(key, f"expected {{ lat_deg = ..., lon_deg = ..., alt_m = ... }}, got {raw!r}")
        return None
    check_keys(p, key, raw, {"lat_deg": True, "lon_deg": True, "alt_m": True})
    lat, lon, alt = (
        within(p, f"{key}.{name}", raw[name], lo, hi) if name in raw else None
        for name, lo, hi in (("lat_deg", -90, 90), ("lon_deg", -180, 180), ("alt_m", -500, 9000))
    )
    return None if None in (lat, lon, alt) else Geodetic(lat, lon, alt)


def _table(p: Problems, key: str, raw: Any, keys: dict[str, bool]) -> dict:
    if not isinstance(raw, dict):
        p.add(key, f"expected a table, got {type(raw).__name__} {raw!r}")
        return {}
    check_keys(p, key, raw, keys)
    return raw


# What each fault kind takes besides kind, vehicle and (in a fleet file) t_s: name → required.
_FAULT_FIELDS: dict[str, dict[str, bool]] = {
    "push": {"duration_s": True, "force_ned_n": True},
    "gust": {"duration_s": True, "wind_ned_m_s": True},
    "link_outage": {"duration_s": True},
    "motor_failure": {"motor": False},  # permanent: the vehicle is lost
    "gps_noise": {"duration_s": True, "sigma_m": True},
}


def parse_fault(
    p: Problems, key: str, raw: Any, sysids: Collection[int], now_s: float | None = None
) -> Fault | None:
    """One fault: a fleet file's [[faults]] table (`now_s` None: `t_s` is required), or a
    control-channel request (`now_s` given: it starts then, `t_s` is not accepted).
    Every problem is added to `p`; None if there was any."""
    if not isinstance(raw, dict):
        p.add(key, f"expected a table {{ kind = ..., vehicle = ..., ... }}, got {raw!r}")
        return None
    kind = raw.get("kind")
    if kind not in FAULT_KINDS:
        p.add(f"{key}.kind", f"expected one of {', '.join(FAULT_KINDS)}, got {kind!r}")
        return None
    before = len(p.lines)
    fields = _FAULT_FIELDS[kind]
    check_keys(p, key, raw, {"kind": True, "vehicle": True} | (
        {"t_s": True} if now_s is None else {}) | fields)  # fmt: skip
    sysid = integer(p, f"{key}.vehicle", raw["vehicle"], 1, 254) if "vehicle" in raw else None
    if sysid is not None and sysid not in sysids:
        p.add(f"{key}.vehicle", f"no vehicle with system id {sysid} (have {sorted(sysids)})")
    t_s = now_s
    if now_s is None and "t_s" in raw:
        t_s = within(p, f"{key}.t_s", raw["t_s"], 0.0, 1e7)
    duration = 0.0
    if "duration_s" in fields and "duration_s" in raw:
        duration = within(p, f"{key}.duration_s", raw["duration_s"], 0.0, 1e6)
        if duration == 0.0:
            p.add(f"{key}.duration_s", "must be positive, got 0.0")
    force = wind = (0.0, 0.0, 0.0)
    if "force_ned_n" in fields and "force_ned_n" in raw:
        force = _vec3_within(p, f"{key}.force_ned_n", raw["force_ned_n"], 200.0, "N")
    if "wind_ned_m_s" in fields and "wind_ned_m_s" in raw:
        wind = _vec3_within(p, f"{key}.wind_ned_m_s", raw["wind_ned_m_s"], 50.0, "m/s")
    motor = 0
    if "motor" in fields and "motor" in raw:
        motor = integer(p, f"{key}.motor", raw["motor"], 0, 4)  # 0: all four
    sigma = 0.0
    if "sigma_m" in fields and "sigma_m" in raw:
        sigma = within(p, f"{key}.sigma_m", raw["sigma_m"], 0.0, 50.0)
    if len(p.lines) > before:
        return None
    return Fault(kind, sysid, t_s, duration, force, wind, motor, sigma)


_SIM_KEYS = {k: False for k in ("physics_rate_hz", "seed", "origin", "bind", "send_to",
                                "offboard_base_port", "gcs_port", "offboard_local_base_port",
                                "gcs_local_base_port", "wind", "mission",
                                "airframe")}  # fmt: skip
_WIND_KEYS = {"steady_ned_m_s": False, "gust_sigma_m_s": False, "gust_tau_s": False}
_VEHICLE_KEYS = {"sysid": False, "spawn": False, "offset_enu_m": False, "yaw_deg": False,
                 "airframe": False}  # fmt: skip


def fleet_from_doc(doc: dict[str, Any], source: str) -> FleetConfig:
    """Validate a parsed fleet document: one ConfigError with a line per problem."""
    p = Problems(source)
    for k in doc:
        if k not in ("sim", "vehicles", "faults"):
            p.add(k, "unknown table (allowed: sim, vehicles, faults)")
    sim = _table(p, "sim", doc.get("sim", {}), _SIM_KEYS)
    mission = _mission(p, sim["mission"], source) if "mission" in sim else None
    origin = DEFAULT_ORIGIN if mission is None else mission.origin
    origin = _geodetic(p, "sim.origin", sim["origin"]) if "origin" in sim else origin
    w = _table(p, "sim.wind", sim.get("wind", {}), _WIND_KEYS)
    wind = (
        _vec3_within(p, "sim.wind.steady_ned_m_s", w.get("steady_ned_m_s", [0, 0, 0]), 30.0,
                     "m/s"),
        within(p, "sim.wind.gust_sigma_m_s", w.get("gust_sigma_m_s", 0.0), 0.0, 20.0),
        within(p, "sim.wind.gust_tau_s", w.get("gust_tau_s", 2.0), 0.05, 600.0),
    )  # fmt: skip
    bind = sim.get("bind", "127.0.0.1")
    if not isinstance(bind, str) or not bind:
        p.add("sim.bind", f"expected an address string, got {bind!r}")
    send_to = sim.get("send_to")
    if send_to is not None and ip_address_or_none(send_to) is None:
        p.add("sim.send_to", f"expected an IP address, got {send_to!r}")
    fleet_airframe = check_airframe(p, "sim.airframe", sim.get("airframe", DEFAULT_AIRFRAME))
    rate = within(p, "sim.physics_rate_hz", sim.get("physics_rate_hz", 250.0), 50.0, 2000.0)
    seed = integer(p, "sim.seed", sim.get("seed", 0), 0, 2**31 - 1)
    base = integer(p, "sim.offboard_base_port", sim.get("offboard_base_port", 14540), 1, 65535)
    gcs = integer(p, "sim.gcs_port", sim.get("gcs_port", 14550), 1, 65535)
    local = {
        name: integer(p, f"sim.{name}", sim[name], 1, 65535) if name in sim else None
        for name in ("offboard_local_base_port", "gcs_local_base_port")
    }

    raw_vehicles = doc.get("vehicles")
    if raw_vehicles is None and mission is not None:
        raw_vehicles = [{} for _ in mission.ids]
    if not isinstance(raw_vehicles, list) or not 1 <= len(raw_vehicles) <= 254:
        p.add("vehicles", "give 1..254 [[vehicles]] tables (MAVLink system ids 1..254)")
        raw_vehicles = []
    vehicles: list[VehicleSpec] = []
    ids: list[int] = []  # every valid system id, even of a vehicle with other problems
    for k, raw in enumerate(raw_vehicles):
        key = f"vehicles[{k}]"
        t = _table(p, key, raw, _VEHICLE_KEYS)
        default_id = mission.ids[k] if mission is not None and k < len(mission.ids) else k + 1
        sysid = integer(p, f"{key}.sysid", t.get("sysid", default_id), 1, 254)
        home = None
        if "spawn" in t and "offset_enu_m" in t:
            p.add(key, "give either spawn or offset_enu_m, not both")
        elif mission is not None and "spawn" not in t and "offset_enu_m" not in t:
            if sysid is not None and sysid not in mission.ids:
                p.add(f"{key}.sysid", f"mission {mission.name!r} has no vehicle {sysid}; give "
                      "spawn or offset_enu_m, or a vehicle id of the mission")  # fmt: skip
            elif sysid is not None:
                home = home_of(mission, sysid)
        elif "spawn" in t:
            home = _geodetic(p, f"{key}.spawn", t["spawn"])
        else:
            off = _vec3_within(p, f"{key}.offset_enu_m", t.get("offset_enu_m", [0, 0, 0]),
                               1e5, "m")  # fmt: skip
            if off is not None and origin is not None:
                home = enu_to_geodetic(np.array(off), origin)
        yaw = within(p, f"{key}.yaw_deg", t.get("yaw_deg", 0.0), -360.0, 360.0)
        af = check_airframe(p, f"{key}.airframe", t["airframe"]) if "airframe" in t else None
        if sysid is not None:
            ids.append(sysid)
        if sysid is not None and home is not None and yaw is not None:
            vehicles.append(VehicleSpec(sysid, home, yaw, af))
    for dup in sorted({i for i in ids if ids.count(i) > 1}):
        p.add("vehicles", f"system id {dup} appears twice; MAVSDK merges such vehicles")
    for name, first in (("offboard_base_port", base), *local.items()):
        if first is not None and first + len(raw_vehicles) - 1 > 65535:
            p.add(f"sim.{name}", f"{first} + {len(raw_vehicles)} vehicles passes 65535")

    raw_faults = doc.get("faults", [])
    if not isinstance(raw_faults, list) or len(raw_faults) > 1000:
        p.add("faults", "expected at most 1000 [[faults]] tables")
        raw_faults = []
    faults = [parse_fault(p, f"faults[{k}]", raw, set(ids)) for k, raw in enumerate(raw_faults)]
    p.raise_if_any()
    return FleetConfig(
        vehicles=tuple(vehicles),
        origin=origin,
        physics_rate_hz=rate,
        seed=seed,
        bind=bind,
        send_to=send_to,
        offboard_base_port=base,
        gcs_port=gcs,
        **local,
        wind=Wind(*wind),
        faults=tuple(faults),
        airframe=fleet_airframe or DEFAULT_AIRFRAME,
    )


def load_fleet(path: str | Path) -> FleetConfig:
    """Read and check a fleet file; every problem is one line `<file>: <key>: <what to fix>`."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read fleet file: {exc.strerror}") from None
    return fleet_from_doc(load_toml(data, path), path)
