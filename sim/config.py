"""Fleet files (TOML) for `cpf sim`, into frozen dataclasses; unknown keys are errors.

```toml
[sim]
physics_rate_hz = 250
seed = 7
origin = { lat_deg = 47.397742, lon_deg = 8.545594, alt_m = 488.0 }   # mission origin
bind = "127.0.0.1"
offboard_base_port = 14540      # vehicle k sends to offboard_base_port + k
gcs_port = 14550
wind = { steady_ned_m_s = [0.0, 0.0, 0.0], gust_sigma_m_s = 0.0, gust_tau_s = 2.0 }

[[vehicles]]                    # vehicle k: system id k+1 unless `sysid` is given
offset_enu_m = [0.0, 0.0, 0.0]  # spawn as an offset from the origin, or
# spawn = { lat_deg = ..., lon_deg = ..., alt_m = ... }
yaw_deg = 0.0

[[faults]]                      # kind: push, gust, link_outage, motor_failure, gps_noise
kind = "push"
vehicle = 2                     # system id
t_s = 10.0
force_ned_n = [8.0, 0.0, 0.0]
duration_s = 0.5
```
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import ConfigError
from protocol.frames import Geodetic, enu_to_geodetic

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
    offboard_base_port: int = 14540
    gcs_port: int = 14550
    wind: Wind = field(default_factory=Wind)
    faults: tuple[Fault, ...] = ()


def line_fleet(count: int, origin: Geodetic = DEFAULT_ORIGIN, spacing_m: float = 5.0):
    """`count` vehicles 5 m apart along east from the origin, each with its own home."""
    if count < 1 or count > 250:
        raise ConfigError(f"--vehicles {count}: give between 1 and 250 vehicles")
    return tuple(
        VehicleSpec(k + 1, enu_to_geodetic(np.array([spacing_m * k, 0.0, 0.0]), origin))
        for k in range(count)
    )


class _Reader:
    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, key: str, what: str) -> ConfigError:
        return ConfigError(f"{self.path}: {key}: {what}")

    def table(self, data: Any, key: str, allowed: set[str]) -> dict:
        if not isinstance(data, dict):
            raise self.fail(key, "must be a table")
        unknown = set(data) - allowed
        if unknown:
            raise self.fail(f"{key}.{sorted(unknown)[0]}", f"unknown key; use {sorted(allowed)}")
        return data

    def number(self, data: dict, key: str, name: str, default=None, lo=-math.inf, hi=math.inf):
        if name not in data:
            if default is None:
                raise self.fail(f"{key}.{name}", "missing")
            return default
        v = data[name]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(f"{key}.{name}", f"must be a finite number, got {v!r}")
        if not lo <= v <= hi:
            raise self.fail(f"{key}.{name}", f"must be within [{lo}, {hi}], got {v}")
        return v

    def integer(self, data: dict, key: str, name: str, default=None, lo=0, hi=65535) -> int:
        v = data.get(name, default)
        if v is None:
            raise self.fail(f"{key}.{name}", "missing")
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise self.fail(f"{key}.{name}", f"must be an integer within [{lo}, {hi}], got {v!r}")
        return v

    def vec3(self, data: dict, key: str, name: str, default=(0.0, 0.0, 0.0)):
        v = data.get(name, default)
        if (
            not isinstance(v, list | tuple)
            or len(v) != 3
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in v)
            or not all(math.isfinite(c) for c in v)
        ):
            raise self.fail(f"{key}.{name}", f"must be three finite numbers, got {v!r}")
        return (float(v[0]), float(v[1]), float(v[2]))

    def geodetic(self, data: Any, key: str) -> Geodetic:
        t = self.table(data, key, {"lat_deg", "lon_deg", "alt_m"})
        return Geodetic(
            float(self.number(t, key, "lat_deg", lo=-90, hi=90)),
            float(self.number(t, key, "lon_deg", lo=-180, hi=180)),
            float(self.number(t, key, "alt_m", lo=-500, hi=9000)),
        )


def load_fleet(path: str | Path) -> FleetConfig:
    """Read and check a fleet file; every problem is one ConfigError naming file and key."""
    path = str(path)
    r = _Reader(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such fleet file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    r.table(data, "(top level)", {"sim", "vehicles", "faults"})
    sim = r.table(data.get("sim", {}), "sim", {
        "physics_rate_hz", "seed", "origin", "bind", "offboard_base_port", "gcs_port", "wind",
    })  # fmt: skip
    origin = r.geodetic(sim["origin"], "sim.origin") if "origin" in sim else DEFAULT_ORIGIN
    wind_t = r.table(sim.get("wind", {}), "sim.wind", {"steady_ned_m_s", "gust_sigma_m_s",
                                                       "gust_tau_s"})  # fmt: skip
    wind = Wind(
        r.vec3(wind_t, "sim.wind", "steady_ned_m_s"),
        float(r.number(wind_t, "sim.wind", "gust_sigma_m_s", 0.0, 0.0, 20.0)),
        float(r.number(wind_t, "sim.wind", "gust_tau_s", 2.0, 0.05, 600.0)),
    )
    bind = sim.get("bind", "127.0.0.1")
    if not isinstance(bind, str) or not bind:
        raise r.fail("sim.bind", f"must be an address string, got {bind!r}")

    raw_vehicles = data.get("vehicles")
    if not isinstance(raw_vehicles, list) or not raw_vehicles:
        raise r.fail("vehicles", "give at least one [[vehicles]] table")
    vehicles = []
    for k, raw in enumerate(raw_vehicles):
        key = f"vehicles[{k}]"
        t = r.table(raw, key, {"sysid", "spawn", "offset_enu_m", "yaw_deg"})
        sysid = r.integer(t, key, "sysid", k + 1, 1, 254)
        if "spawn" in t and "offset_enu_m" in t:
            raise r.fail(key, "give either spawn or offset_enu_m, not both")
        if "spawn" in t:
            home = r.geodetic(t["spawn"], f"{key}.spawn")
        else:
            off = r.vec3(t, key, "offset_enu_m")
            home = enu_to_geodetic(np.array(off), origin)
        yaw = float(r.number(t, key, "yaw_deg", 0.0, -360.0, 360.0))
        vehicles.append(VehicleSpec(sysid, home, yaw))
    ids = [v.sysid for v in vehicles]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise r.fail("vehicles", f"system id {dup} appears twice; MAVSDK merges such vehicles")

    faults = []
    for k, raw in enumerate(data.get("faults", [])):
        key = f"faults[{k}]"
        t = r.table(raw, key, {"kind", "vehicle", "t_s", "duration_s", "force_ned_n",
                               "wind_ned_m_s", "motor", "sigma_m"})  # fmt: skip
        kind = t.get("kind")
        if kind not in FAULT_KINDS:
            raise r.fail(f"{key}.kind", f"must be one of {list(FAULT_KINDS)}, got {kind!r}")
        sysid = r.integer(t, key, "vehicle", None, 1, 254)
        if sysid not in ids:
            raise r.fail(f"{key}.vehicle", f"no vehicle with system id {sysid}")
        faults.append(Fault(
            kind, sysid, float(r.number(t, key, "t_s", lo=0.0)),
            float(r.number(t, key, "duration_s", 0.0 if kind == "motor_failure" else None,
                           0.0, 1e6)),
            r.vec3(t, key, "force_ned_n"), r.vec3(t, key, "wind_ned_m_s"),
            r.integer(t, key, "motor", 0, 0, 4), float(r.number(t, key, "sigma_m", 0.0, 0, 100)),
        ))  # fmt: skip
    return FleetConfig(
        vehicles=tuple(vehicles),
        origin=origin,
        physics_rate_hz=float(r.number(sim, "sim", "physics_rate_hz", 250.0, 50.0, 2000.0)),
        seed=r.integer(sim, "sim", "seed", 0, 0, 2**31 - 1),
        bind=bind,
        offboard_base_port=r.integer(sim, "sim", "offboard_base_port", 14540, 1, 65535),
        gcs_port=r.integer(sim, "sim", "gcs_port", 14550, 1, 65535),
        wind=wind,
        faults=tuple(faults),
    )
