"""The agent file: what one `cpf agent` process needs to fly its vehicle.

TOML into frozen dataclasses; unknown keys, wrong types and impossible values are refused with
one `ConfigError` line naming the file and the key. Relative paths are relative to the agent
file. Example (`configs/sim/*.toml`, `configs/field/*.toml`)::

    [agent]
    vehicle_id = 1
    mission = "../missions/paper.toml"
    mavsdk_url = "udpin://127.0.0.1:14540"    # serial:///dev/ttyACM0:921600 on hardware
    key_file = "../keys/demo.key"             # optional: authenticate every message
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
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from agent.runtime.bus import ZENOH_MODES, TlsFiles, ZenohSettings, endpoints
from protocol.errors import ConfigError

_URL_SCHEMES = ("udpin://", "udpout://", "udp://", "tcpin://", "tcpout://", "tcp://", "serial://")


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
    arrival_hold_s: float = 2.0  # hold the final point this long after γ reaches t_f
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


def _err(path: str, key: str, what: str) -> ConfigError:
    return ConfigError(f"{path}: {key}: {what}")


def _take(table: dict[str, Any], path: str, section: str, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        known = ", ".join(sorted(allowed))
        raise _err(path, f"{section}.{unknown[0]}", f"unknown key (known: {known})")


def _int(path: str, key: str, value: Any, lo: int, hi: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise _err(path, key, f"must be an integer in {lo}..{hi}, got {value!r}")
    return value


def _str(path: str, key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise _err(path, key, f"must be a non-empty string, got {value!r}")
    return value


def _file(path: str, key: str, value: Any, base: Path, must_exist: bool = True) -> str:
    resolved = base / Path(_str(path, key, value)).expanduser()
    if must_exist and not resolved.is_file():
        raise _err(path, key, f"no such file {str(resolved)!r}")
    return str(resolved)


def _endpoint_list(path: str, key: str, value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise _err(path, key, f"must be a list of endpoint strings, got {value!r}")
    try:
        return endpoints(value)
    except ConfigError as exc:
        raise _err(path, key, str(exc)) from None


def mavsdk_url(path: str, key: str, value: Any) -> str:
    url = _str(path, key, value)
    if not url.startswith(_URL_SCHEMES):
        raise _err(
            path, key, f"{url!r} is not a MAVSDK URL (udpin://127.0.0.1:14540, serial://...)"
        )
    return url


def _zenoh(table: Any, path: str, base: Path) -> ZenohSettings:
    if not isinstance(table, dict):
        raise _err(path, "zenoh", "must be a table")
    _take(table, path, "zenoh", {"mode", "listen", "connect", "tls", "multicast_scouting"})
    mode = table.get("mode", "peer")
    if mode not in ZENOH_MODES[:2]:
        raise _err(path, "zenoh.mode", f"must be 'peer' or 'client', got {mode!r}")
    listen = _endpoint_list(path, "zenoh.listen", table.get("listen", []))
    connect = _endpoint_list(path, "zenoh.connect", table.get("connect", []))
    if mode == "client" and not connect:
        raise _err(path, "zenoh.connect", "a client needs at least one router endpoint")
    scouting = table.get("multicast_scouting", False)
    if not isinstance(scouting, bool):
        raise _err(path, "zenoh.multicast_scouting", f"must be true or false, got {scouting!r}")
    tls = None
    if "tls" in table:
        raw = table["tls"]
        if not isinstance(raw, dict):
            raise _err(path, "zenoh.tls", "must be a table")
        _take(raw, path, "zenoh.tls", {"root_ca", "certificate", "private_key"})
        if "root_ca" not in raw:
            raise _err(path, "zenoh.tls.root_ca", "missing (the CA certificate, PEM)")
        cert = raw.get("certificate")
        key = raw.get("private_key")
        if (cert is None) != (key is None):
            raise _err(path, "zenoh.tls", "give both certificate and private_key, or neither")
        tls = TlsFiles(
            _file(path, "zenoh.tls.root_ca", raw["root_ca"], base),
            None if cert is None else _file(path, "zenoh.tls.certificate", cert, base),
            None if key is None else _file(path, "zenoh.tls.private_key", key, base),
        )
    return ZenohSettings(mode, listen, connect, tls, scouting)


def _numbers(table: Any, path: str, section: str, cls: type, zero_ok: set[str] = frozenset()):
    if not isinstance(table, dict):
        raise _err(path, section, "must be a table")
    names = {f.name for f in fields(cls)}
    _take(table, path, section, names)
    values = {}
    for name, value in table.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _err(path, f"{section}.{name}", f"must be a number, got {value!r}")
        low_ok = value >= 0 if name in zero_ok or name == "yaw_deg" else value > 0
        if not math.isfinite(value) or not low_ok:
            raise _err(path, f"{section}.{name}", f"must be a positive finite number, got {value}")
        values[name] = float(value)
    return cls(**values)


def load_agent_config(path: str | Path) -> AgentConfig:
    """Read and validate an agent file."""
    p = Path(path)
    name = str(p)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read agent file ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{name}: not valid TOML ({exc})") from None
    base = p.resolve().parent
    _take(data, name, "", {"agent", "zenoh", "safety", "flight"})
    agent = data.get("agent")
    if not isinstance(agent, dict):
        raise _err(name, "agent", "missing table [agent]")
    allowed = {"vehicle_id", "mission", "mavsdk_url", "key_file", "log_dir", "mavsdk_system_id"}
    _take(agent, name, "agent", allowed)
    for required in ("vehicle_id", "mission", "mavsdk_url"):
        if required not in agent:
            raise _err(name, f"agent.{required}", "missing")
    key_file = agent.get("key_file")
    return AgentConfig(
        path=name,
        vehicle_id=_int(name, "agent.vehicle_id", agent["vehicle_id"], 1, 250),
        mission=_file(name, "agent.mission", agent["mission"], base),
        mavsdk_url=mavsdk_url(name, "agent.mavsdk_url", agent["mavsdk_url"]),
        log_dir=str(base / _str(name, "agent.log_dir", agent.get("log_dir", "runs"))),
        zenoh=_zenoh(data.get("zenoh", {}), name, base),
        key_file=None if key_file is None else _file(name, "agent.key_file", key_file, base),
        mavsdk_system_id=_int(
            name, "agent.mavsdk_system_id", agent.get("mavsdk_system_id", 0), 0, 255
        ),
        safety=_numbers(data.get("safety", {}), name, "safety", SafetyLimits),
        flight=_numbers(
            data.get("flight", {}),
            name,
            "flight",
            FlightTuning,
            {"run_up_accel_m_s2", "pf_integral_per_s"},
        ),
    )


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
    """`config` with the command-line values that were given."""
    src = "command line"
    updates: dict[str, Any] = {}
    if getattr(args, "vehicle_id", None) is not None:
        updates["vehicle_id"] = _int(src, "--vehicle-id", args.vehicle_id, 1, 250)
    if getattr(args, "mission", None):
        updates["mission"] = _file(src, "--mission", args.mission, Path.cwd())
    if getattr(args, "mavsdk_url", None):
        updates["mavsdk_url"] = mavsdk_url(src, "--mavsdk-url", args.mavsdk_url)
    if getattr(args, "key_file", None):
        updates["key_file"] = _file(src, "--key-file", args.key_file, Path.cwd())
    if getattr(args, "log_dir", None):
        updates["log_dir"] = str(Path(args.log_dir).resolve())
    zenoh_updates: dict[str, Any] = {}
    if getattr(args, "zenoh_mode", None):
        zenoh_updates["mode"] = args.zenoh_mode
    if getattr(args, "listen", None):
        zenoh_updates["listen"] = _endpoint_list(src, "--listen", args.listen)
    if getattr(args, "connect", None):
        zenoh_updates["connect"] = _endpoint_list(src, "--connect", args.connect)
    if zenoh_updates:
        updates["zenoh"] = replace(config.zenoh, **zenoh_updates)
    return replace(config, **updates)
