"""The agent file: what one `cpf agent` process needs to fly its vehicle.

TOML into frozen dataclasses, checked with `protocol.validate` like every other cpf file: unknown
keys (with a did-you-mean), wrong types and impossible values are all reported at once, one
`ConfigError` line each, `<file>: <key>: <what to fix>`. Every number has an upper bound too, so
a protection cannot be switched off by a large value (`max_e_pf_m` <= 100 m, `watchdog_s` <=
1 s like PX4's COM_OF_LOSS_T, ...; see `SAFETY_BOUNDS`, `FLIGHT_BOUNDS`), and pairs that must
agree are checked against each other (`takeoff_altitude_m` >= `min_altitude_m`, the e_PF
integral's band and clamp below `max_e_pf_m`). `flight.yaw_deg` is any finite angle, normalised
to [-180, 180). Relative paths are relative to the agent file. Example (`configs/sim/*.toml`,
`configs/field/*.toml`)::

    [agent]
    vehicle_id = 1
    mission = "../missions/paper.toml"
    mavsdk_url = "udpin://127.0.0.1:14540"    # serial:///dev/ttyACM0:921600 on hardware
    key_file = "/etc/cpf/mission.key"         # authenticates every message (chmod 600); an
                                              # agent without one needs `cpf agent --insecure`
    log_dir = "../../runs/sim"

    [zenoh]
    mode = "peer"                             # or "client"
    listen = ["tcp/127.0.0.1:7448"]
    connect = ["tcp/127.0.0.1:7447"]
    # tls = { root_ca = "ca.pem", certificate = "me.pem", private_key = "me.key" }

    [safety]
    max_e_pf_m = 15.0                         # path-following error that aborts the mission
    geofence_radius_m = 500.0                 # horizontal, about the mission origin
    min_altitude_m = 2.0                      # above home, while coordinating
    link_loss_timeout_s = 1.5                 # no vehicle telemetry for this long: link lost

    [flight]                                  # optional, see FlightTuning
    run_up_accel_m_s2 = 3.0                   # flying start; 0 = start from the hover
"""

from __future__ import annotations

import argparse
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from agent.runtime.bus import ZENOH_MODES, TlsFiles, ZenohSettings, endpoints
from protocol.errors import ConfigError
from protocol.validate import Problems, check_keys, check_tables, integer, number

_URL_SCHEMES = ("udpin://", "udpout://", "udp://", "tcpin://", "tcpout://", "tcp://", "serial://")

# (lowest, highest, lowest allowed itself): the range of every number of [safety] and [flight].
SAFETY_BOUNDS: dict[str, tuple[float, float, bool]] = {
    "max_e_pf_m": (0.0, 100.0, False),
    "geofence_radius_m": (0.0, 10_000.0, False),
    "min_altitude_m": (0.0, 500.0, False),
    "link_loss_timeout_s": (0.0, 3.0, False),
    "watchdog_s": (0.0, 1.0, False),  # PX4's COM_OF_LOSS_T default is 1 s
    "health_timeout_s": (0.0, 600.0, False),
    "staging_timeout_s": (0.0, 600.0, False),
    "staging_tolerance_m": (0.0, 10.0, False),
    "takeoff_altitude_m": (0.0, 500.0, False),
    "land_timeout_s": (0.0, 600.0, False),
}
FLIGHT_BOUNDS: dict[str, tuple[float, float, bool]] = {
    "staging_speed_m_s": (0.0, 15.0, False),
    "run_up_accel_m_s2": (0.0, 10.0, True),
    "arrival_hold_s": (0.0, 60.0, True),
    "land_handover_m": (0.0, 50.0, False),
    "descent_speed_m_s": (0.0, 10.0, False),
    "abort_hold_s": (0.0, 30.0, True),
    "status_period_s": (0.0, 10.0, False),
    "waiting_report_s": (0.0, 600.0, False),
    "max_late_start_s": (0.0, 10.0, False),
    "auto_start_delay_s": (0.0, 60.0, False),
    "pf_integral_per_s": (0.0, 5.0, True),
    "pf_integral_max_m": (0.0, 10.0, True),
    "pf_integral_band_m": (0.0, 20.0, True),
}


@dataclass(frozen=True)
class SafetyLimits:
    max_e_pf_m: float = 15.0
    geofence_radius_m: float = 500.0
    min_altitude_m: float = 2.0
    link_loss_timeout_s: float = 1.5
    watchdog_s: float = 1.0  # control loop silent this long: hold (PX4's COM_OF_LOSS_T)
    health_timeout_s: float = 60.0  # CONNECT + HEALTH
    staging_timeout_s: float = 90.0  # TAKEOFF + STAGING
    staging_tolerance_m: float = 1.0
    takeoff_altitude_m: float = 5.0  # above home, before flying to the staging point
    land_timeout_s: float = 60.0


@dataclass(frozen=True)
class FlightTuning:
    """How the lifecycle flies, apart from the safety limits ([flight] in the agent file)."""

    staging_speed_m_s: float = 3.0  # carrot speed to the staging point
    run_up_accel_m_s2: float = 3.0  # flying start: 0 hovers at p_d(0) + offset until t = 0
    arrival_hold_s: float = 2.0  # ARRIVED lasts this long (at least the braking) after t_f
    land_handover_m: float = 3.0  # descend in offboard to this height above home, then LAND
    descent_speed_m_s: float = 3.0
    abort_hold_s: float = 1.0  # hold this long before landing after an abort
    status_period_s: float = 1.0  # STATUS/READY on the status key (not coordination traffic)
    waiting_report_s: float = 5.0  # how often READY says why it is still waiting
    max_late_start_s: float = 1.0  # a START epoch older than this is refused
    auto_start_delay_s: float = 4.0  # --auto-start: epoch this far ahead
    yaw_deg: float = 0.0
    # Integral action on e_PF on top of the autopilot's position loop: PX4's velocity-loop
    # integrator removes the along-track lag that drag causes at speed only slowly (seconds),
    # and every metre of lag slows γ through ᾱ. 0 disables it.
    pf_integral_per_s: float = 0.3
    pf_integral_max_m: float = 2.0  # clamp of the correction
    pf_integral_band_m: float = 3.0  # integrate only while e_PF is below this (no windup on
    # the mission's initial offsets, which the coordination law itself absorbs)


@dataclass(frozen=True)
class AgentConfig:
    path: str  # the agent file, for messages
    vehicle_id: int
    mission: str  # path of the mission file
    mavsdk_url: str
    log_dir: str
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    key_file: str | None = None
    mavsdk_system_id: int = 0  # 0: 200 + vehicle_id
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    flight: FlightTuning = field(default_factory=FlightTuning)

    @property
    def own_system_id(self) -> int:
        return self.mavsdk_system_id or 200 + self.vehicle_id


def normalise_deg(angle_deg: float) -> float:
    """`angle_deg` in [-180, 180)."""
    return (angle_deg + 180.0) % 360.0 - 180.0


def _bounded(p: Problems, key: str, x: Any, lo: float, hi: float, lo_ok: bool) -> float | None:
    v = number(p, key, x)
    if v is None:
        return None
    if not (v >= lo if lo_ok else v > lo) or v > hi:
        low = f"at least {lo:g}" if lo_ok else f"more than {lo:g}"
        p.add(key, f"must be {low} and at most {hi:g}, got {v!r}")
        return None
    return v


def _string(p: Problems, key: str, x: Any) -> str | None:
    if not isinstance(x, str) or not x:
        p.add(key, f"expected a non-empty string, got {x!r}")
        return None
    return x


def _file(p: Problems, key: str, x: Any, base: Path, must_exist: bool = True) -> str | None:
    value = _string(p, key, x)
    if value is None:
        return None
    resolved = Path(base / Path(value).expanduser()).resolve()
    if must_exist and not resolved.is_file():
        p.add(key, f"no such file {str(resolved)!r}")
        return None
    return str(resolved)


def _endpoint_list(p: Problems, key: str, x: Any) -> tuple[str, ...] | None:
    if not isinstance(x, list) or not all(isinstance(v, str) for v in x):
        p.add(key, f"expected a list of endpoint strings, got {x!r}")
        return None
    try:
        return endpoints(x)
    except ConfigError as exc:
        p.add(key, str(exc))
        return None


def _url(p: Problems, key: str, x: Any) -> str | None:
    url = _string(p, key, x)
    if url is not None and not url.startswith(_URL_SCHEMES):
        p.add(key, f"{url!r} is not a MAVSDK URL (udpin://127.0.0.1:14540, serial://...)")
        return None
    return url


def mavsdk_url(path: str, key: str, value: Any) -> str:
    """`value` if it is a MAVSDK connection URL, else a ConfigError naming `path` and `key`."""
    p = Problems(path)
    url = _url(p, key, value)
    p.raise_if_any()
    assert url is not None
    return url


def _table(p: Problems, key: str, x: Any) -> dict | None:
    if not isinstance(x, dict):
        p.add(key, f"must be a table, got {x!r}")
        return None
    return x


def _zenoh(p: Problems, raw: Any, base: Path) -> ZenohSettings | None:
    table = _table(p, "zenoh", raw)
    if table is None:
        return None
    check_keys(
        p,
        "zenoh",
        table,
        dict.fromkeys(("mode", "listen", "connect", "tls", "multicast_scouting"), False),
    )
    n = len(p.lines)
    mode = table.get("mode", "peer")
    if mode not in ZENOH_MODES[:2]:
        p.add("zenoh.mode", f"must be 'peer' or 'client', got {mode!r}")
    listen = _endpoint_list(p, "zenoh.listen", table.get("listen", []))
    connect = _endpoint_list(p, "zenoh.connect", table.get("connect", []))
    if mode == "client" and connect == ():
        p.add("zenoh.connect", "a client needs at least one router endpoint")
    scouting = table.get("multicast_scouting", False)
    if not isinstance(scouting, bool):
        p.add("zenoh.multicast_scouting", f"must be true or false, got {scouting!r}")
    tls = None
    if "tls" in table and (raw_tls := _table(p, "zenoh.tls", table["tls"])) is not None:
        check_keys(
            p,
            "zenoh.tls",
            raw_tls,
            {"root_ca": True, "certificate": False, "private_key": False},
        )
        cert, key = raw_tls.get("certificate"), raw_tls.get("private_key")
        if (cert is None) != (key is None):
            p.add("zenoh.tls", "give both certificate and private_key, or neither")
        root_ca = None
        if "root_ca" in raw_tls:
            root_ca = _file(p, "zenoh.tls.root_ca", raw_tls["root_ca"], base)
        cert_file = None if cert is None else _file(p, "zenoh.tls.certificate", cert, base)
        key_file = None if key is None else _file(p, "zenoh.tls.private_key", key, base)
        if root_ca is not None:
            tls = TlsFiles(root_ca, cert_file, key_file)
    if len(p.lines) > n:
        return None
    assert listen is not None and connect is not None
    return ZenohSettings(mode, listen, connect, tls, scouting)


def _numbers(
    p: Problems,
    section: str,
    raw: Any,
    cls: type,
    bounds: dict[str, tuple[float, float, bool]],
    angles: tuple[str, ...] = (),
) -> Any:
    table = _table(p, section, raw)
    if table is None:
        return None
    names = [f.name for f in fields(cls)]
    check_keys(p, section, table, dict.fromkeys(names, False))
    values: dict[str, float] = {}
    ok = True
    for name, x in table.items():
        if name not in names:
            continue
        key = f"{section}.{name}"
        if name in angles:
            v = number(p, key, x)
            v = None if v is None else normalise_deg(v)
        else:
            v = _bounded(p, key, x, *bounds[name])
        if v is None:
            ok = False
        else:
            values[name] = v
    return cls(**values) if ok else None


def _cross_checks(p: Problems, safety: SafetyLimits | None, flight: FlightTuning | None) -> None:
    """Pairs of settings that must agree with each other."""
    if safety is not None and safety.takeoff_altitude_m < safety.min_altitude_m:
        p.add(
            "safety.takeoff_altitude_m",
            f"{safety.takeoff_altitude_m:g} m is below safety.min_altitude_m = "
            f"{safety.min_altitude_m:g} m; take off at least that high",
        )
    if safety is None or flight is None:
        return
    for name in ("pf_integral_band_m", "pf_integral_max_m"):
        value = getattr(flight, name)
        if value >= safety.max_e_pf_m:
            p.add(
                f"flight.{name}",
                f"{value:g} m must be below safety.max_e_pf_m = {safety.max_e_pf_m:g} m",
            )


def load_agent_config(path: str | Path) -> AgentConfig:
    """Read and validate an agent file; every problem of it in one ConfigError."""
    path = Path(path)
    name = str(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read agent file ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{name}: not valid TOML ({exc})") from None
    base = path.resolve().parent
    p = Problems(name)
    check_tables(p, data, {"agent": True, "zenoh": False, "safety": False, "flight": False})
    agent = _table(p, "agent", data["agent"]) if "agent" in data else None
    cfg: dict[str, Any] = {}
    if agent is not None:
        check_keys(
            p,
            "agent",
            agent,
            {
                "vehicle_id": True,
                "mission": True,
                "mavsdk_url": True,
                "key_file": False,
                "log_dir": False,
                "mavsdk_system_id": False,
            },
        )
        if "vehicle_id" in agent:
            cfg["vehicle_id"] = integer(p, "agent.vehicle_id", agent["vehicle_id"], 1, 250)
        if "mission" in agent:
            cfg["mission"] = _file(p, "agent.mission", agent["mission"], base)
        if "mavsdk_url" in agent:
            cfg["mavsdk_url"] = _url(p, "agent.mavsdk_url", agent["mavsdk_url"])
        log_dir = _string(p, "agent.log_dir", agent.get("log_dir", "runs"))
        cfg["log_dir"] = None if log_dir is None else str(base / log_dir)
        if "key_file" in agent:
            cfg["key_file"] = _file(p, "agent.key_file", agent["key_file"], base)
        cfg["mavsdk_system_id"] = integer(
            p, "agent.mavsdk_system_id", agent.get("mavsdk_system_id", 0), 0, 255
        )
    cfg["zenoh"] = _zenoh(p, data.get("zenoh", {}), base)
    cfg["safety"] = _numbers(p, "safety", data.get("safety", {}), SafetyLimits, SAFETY_BOUNDS)
    cfg["flight"] = _numbers(
        p, "flight", data.get("flight", {}), FlightTuning, FLIGHT_BOUNDS, angles=("yaw_deg",)
    )
    _cross_checks(p, cfg["safety"], cfg["flight"])
    p.raise_if_any()
    return AgentConfig(path=name, **cfg)


def add_override_options(parser: argparse.ArgumentParser) -> None:
    """Command-line overrides for the fields that change most between runs."""
    group = parser.add_argument_group("overrides of the agent file")
    group.add_argument("--vehicle-id", type=int, help="vehicle id in the mission")
    group.add_argument("--mission", help="mission file")
    group.add_argument("--mavsdk-url", help="e.g. udpin://127.0.0.1:14541")
    group.add_argument("--zenoh-mode", choices=ZENOH_MODES[:2], help="Zenoh session mode")
    group.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh listen")
    group.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh connect")
    group.add_argument("--key-file", help="pre-shared mission key (hex)")
    group.add_argument("--log-dir", help="where flight and event logs go")


def apply_overrides(config: AgentConfig, args: argparse.Namespace) -> AgentConfig:
    """`config` with the command-line values that were given; every bad one reported."""
    p = Problems("command line")
    cwd = Path.cwd()
    updates: dict[str, Any] = {}
    if getattr(args, "vehicle_id", None) is not None:
        updates["vehicle_id"] = integer(p, "--vehicle-id", args.vehicle_id, 1, 250)
    if getattr(args, "mission", None):
        updates["mission"] = _file(p, "--mission", args.mission, cwd)
    if getattr(args, "mavsdk_url", None):
        updates["mavsdk_url"] = _url(p, "--mavsdk-url", args.mavsdk_url)
    if getattr(args, "key_file", None):
        updates["key_file"] = _file(p, "--key-file", args.key_file, cwd)
    if getattr(args, "log_dir", None):
        updates["log_dir"] = str(Path(args.log_dir).resolve())
    zenoh_updates: dict[str, Any] = {}
    if getattr(args, "zenoh_mode", None):
        zenoh_updates["mode"] = args.zenoh_mode
    if getattr(args, "listen", None):
        zenoh_updates["listen"] = _endpoint_list(p, "--listen", args.listen)
    if getattr(args, "connect", None):
        zenoh_updates["connect"] = _endpoint_list(p, "--connect", args.connect)
    p.raise_if_any()
    if zenoh_updates:
        zenoh = replace(config.zenoh, **zenoh_updates)
        if zenoh.mode == "client" and not zenoh.connect:
            p.add(
                "--zenoh-mode",
                "a client needs at least one router endpoint: give --connect ENDPOINT "
                f"(or zenoh.connect in {config.path})",
            )
        updates["zenoh"] = zenoh
    p.raise_if_any()
    return replace(config, **updates)
