"""The agent file: what one `cpf agent` process needs to fly its vehicle.

TOML into frozen dataclasses whose fields are the file's schema (protocol.schema, like every
other cpf file): unknown keys (with a did-you-mean), wrong types and impossible values are all
reported at once, one `ConfigError` line each, `<file>: <key>: <what to fix>`. Every number has
an upper bound too, declared with its field, so a protection cannot be switched off by a large
value (`max_e_pf_m` <= 100 m, `watchdog_s` <= 1 s like PX4's COM_OF_LOSS_T, ...; listed in
`SAFETY_BOUNDS`, `FLIGHT_BOUNDS`), and pairs that must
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
    offboard_loss = "land"                    # the autopilot lands if this agent dies:
                                              # COM_OBL_RC_ACT set to 4 (or "descend", "verify")

    [flight]                                  # optional, see FlightTuning
    run_up_accel_m_s2 = 3.0                   # flying start; 0 = start from the hover
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from agent.runtime.bus import ZENOH_MODES, TlsFiles, ZenohSettings, endpoints
from protocol.checks import Angle, Custom, Flag, Integer, Number, OneOf, Table, keys_for
from protocol.errors import ConfigError
from protocol.schema import Key, key, load_toml, read_file, read_table, to_doc, toml_text
from protocol.validate import Problems, check_keys

_URL_SCHEMES = ("udpin://", "udpout://", "udp://", "tcpin://", "tcpout://", "tcp://", "serial://")


def _within(default: float, lo: float, hi: float, lo_ok: bool = False) -> Any:
    """A number of [safety] or [flight]: more than `lo` (at least, with `lo_ok`), at most `hi`."""
    return key(Number(lo, hi, open_lo=not lo_ok, wording="range"), default)


@dataclass(frozen=True)
class SafetyLimits:
    max_e_pf_m: float = _within(15.0, 0.0, 100.0)
    geofence_radius_m: float = _within(500.0, 0.0, 10_000.0)
    min_altitude_m: float = _within(2.0, 0.0, 500.0)
    link_loss_timeout_s: float = _within(1.5, 0.1, 3.0, lo_ok=True)  # ≥ 2 samples at 20 Hz
    # control loop silent this long: hold (PX4's COM_OF_LOSS_T default is 1 s)
    watchdog_s: float = _within(1.0, 0.0, 1.0)
    health_timeout_s: float = _within(60.0, 0.0, 600.0)  # CONNECT + HEALTH
    staging_timeout_s: float = _within(90.0, 0.0, 600.0)  # TAKEOFF + STAGING
    staging_tolerance_m: float = _within(1.0, 0.0, 10.0)
    takeoff_altitude_m: float = _within(5.0, 0.0, 500.0)  # above home, before staging
    land_timeout_s: float = _within(60.0, 0.0, 600.0)
    # What pre-flight makes of the autopilot's offboard-loss action (PX4 COM_OBL_RC_ACT), so a
    # vehicle whose agent dies lands by itself: "land" sets 4 (Land), "descend" sets 0
    # (Position: without RC PX4 descends where it is), "verify" sets nothing and refuses to
    # arm on an action that would not land it (agent.runtime.preflight.failsafe_check).
    offboard_loss: str = key(OneOf(("land", "descend", "verify"),
                                   "must be 'land', 'descend' or 'verify', got {got}"), "land")


@dataclass(frozen=True)
class FlightTuning:
    """How the lifecycle flies, apart from the safety limits ([flight] in the agent file)."""

    staging_speed_m_s: float = _within(3.0, 0.0, 15.0)  # carrot speed to the staging point
    # flying start: 0 hovers at p_d(0) + offset until t = 0
    run_up_accel_m_s2: float = _within(3.0, 0.0, 10.0, lo_ok=True)
    # ARRIVED lasts this long (at least the braking) after t_f
    arrival_hold_s: float = _within(2.0, 0.0, 60.0, lo_ok=True)
    # Descend in offboard to this height above home, then LAND. Below MPC_LAND_ALT3 (1 m)
    # PX4's LAND crawls at MPC_LAND_CRWL (0.3 m/s) and above MPC_LAND_ALT2 (5 m) it descends
    # no faster than offboard may (MPC_Z_VEL_MAX_DN), so a low hand-over lands soonest.
    land_handover_m: float = _within(0.7, 0.0, 50.0)
    # at most; the legs (staging, descent) never ask more than the autopilot's own
    # MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN, read from it
    descent_speed_m_s: float = _within(3.0, 0.0, 10.0)
    # the legs' speed profile: 0 = a carrot at full speed from the start (PX4 accelerates as
    # its MPC_ACC_* allow and brakes on its position loop), else from rest to rest,
    # accelerating and braking at this. Measured on the paper demo: a 3 m/s² profile made
    # the 30 m staging climb 0.8 s longer and the descent no shorter.
    leg_accel_m_s2: float = _within(0.0, 0.0, 5.0, lo_ok=True)
    abort_hold_s: float = _within(1.0, 0.0, 30.0, lo_ok=True)  # hold before landing on abort
    # STATUS/READY on the status key (not coordination traffic)
    status_period_s: float = _within(1.0, 0.0, 10.0)
    waiting_report_s: float = _within(5.0, 0.0, 600.0)  # how often READY says why it waits
    max_late_start_s: float = _within(1.0, 0.0, 10.0)  # a START epoch older is refused
    auto_start_delay_s: float = _within(4.0, 0.0, 60.0)  # --auto-start: epoch this far ahead
    yaw_deg: float = key(Angle(), 0.0)
    # Integral action on e_PF on top of the autopilot's position loop: PX4's velocity-loop
    # integrator removes the along-track lag that drag causes at speed only slowly (seconds),
    # and every metre of lag slows γ through ᾱ. 0 disables it.
    pf_integral_per_s: float = _within(0.3, 0.0, 5.0, lo_ok=True)
    pf_integral_max_m: float = _within(2.0, 0.0, 10.0, lo_ok=True)  # clamp of the correction
    # integrate only while e_PF is below this (no windup on the mission's initial offsets,
    # which the coordination law itself absorbs)
    pf_integral_band_m: float = _within(3.0, 0.0, 20.0, lo_ok=True)


@dataclass(frozen=True)
class BusFaults:
    """Loss and delay injected at this agent's receiving side ([bus_faults]; for tests under
    loss: `cpf fleet --sim --loss P --delay-s D --seed S` writes seed S + vehicle id): each
    state or status sample is lost with probability `loss` (seeded draws), every sample
    delivered `delay_s` late; commands are delayed, never lost (`membus.LossyBus`)."""

    loss: float = _within(0.0, 0.0, 1.0, lo_ok=True)
    delay_s: float = _within(0.0, 0.0, 10.0, lo_ok=True)
    seed: int = key(Integer(0, 2**32 - 1), 0)

    @property
    def active(self) -> bool:
        return bool(self.loss or self.delay_s)


def _bounds(cls: type) -> dict[str, tuple[float, float, bool]]:
    """field → (lowest, highest, lowest allowed itself) of the numbers of `cls`."""
    out = {}
    for f in fields(cls):
        check = f.metadata["cpf"].check
        if isinstance(check, Number):
            out[f.name] = (check.lo, check.hi, not check.open_lo)
    return out


# The range of every number of [safety] and [flight] (declared with the fields above).
SAFETY_BOUNDS = _bounds(SafetyLimits)
FLIGHT_BOUNDS = _bounds(FlightTuning)


def _string(p: Problems, key: str, x: Any) -> str | None:
    if not isinstance(x, str) or not x:
        p.add(key, f"expected a non-empty string, got {x!r}")
        return None
    return x


def _file(p: Problems, key: str, x: Any, base: Path | None = None) -> str | None:
    """The absolute path of an existing file, relative to `base` (default: the file's folder)."""
    value = _string(p, key, x)
    if value is None:
        return None
    resolved = Path((base or p.base or Path.cwd()) / Path(value).expanduser()).resolve()
    if not resolved.is_file():
        p.add(key, f"no such file {str(resolved)!r}")
        return None
    return str(resolved)


def _folder(p: Problems, key: str, x: Any) -> str | None:
    value = _string(p, key, x)
    return None if value is None else str((p.base or Path.cwd()) / value)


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


_TLS = keys_for(
    root_ca=Custom(_file),
    certificate=Key(Custom(_file), None),
    private_key=Key(Custom(_file), None),
)
def _tls(p: Problems, key: str, raw: Any) -> TlsFiles | None:
    """`tls = { root_ca, certificate, private_key }`: a certificate comes with its key."""
    if not isinstance(raw, dict):
        p.add(key, f"must be a table, got {raw!r}")
        return None
    check_keys(p, key, raw, {k: spec.required for k, (_, spec) in _TLS.items()})
    pair = ("certificate" in raw) == ("private_key" in raw)
    if not pair:
        p.add(key, "give both certificate and private_key, or neither")
    values, ok = read_table(p, key, raw, TlsFiles, keys=_TLS, keys_checked=True)
    return TlsFiles(**values) if ok and pair else None


_ZENOH = keys_for(
    mode=Key(OneOf(ZENOH_MODES[:2], "must be 'peer' or 'client', got {got}"), "peer"),
    listen=Key(Custom(_endpoint_list), ()),
    connect=Key(Custom(_endpoint_list), ()),
    tls=Key(Custom(_tls), None),
    multicast_scouting=Key(Flag(), False),
)


def _zenoh(p: Problems, key: str, raw: Any) -> ZenohSettings | None:
    values, ok = read_table(p, key, raw, ZenohSettings, keys=_ZENOH)
    if values.get("mode") == "client" and values.get("connect") == ():
        p.add(f"{key}.connect", "a client needs at least one router endpoint")
        ok = False
    return ZenohSettings(**values) if ok else None


_VEHICLE_ID = Integer(1, 250)


@dataclass(frozen=True)
class AgentConfig:
    """An agent file; its fields are the file's schema (`table="agent"`: keys of [agent])."""

    path: str  # the agent file, for messages
    vehicle_id: int = key(_VEHICLE_ID, table="agent")
    mission: str = key(Custom(_file), table="agent")  # path of the mission file
    mavsdk_url: str = key(Custom(_url), table="agent")
    log_dir: str = key(Custom(_folder), absent="runs", table="agent")
    zenoh: ZenohSettings = key(Custom(_zenoh), ZenohSettings())
    key_file: str | None = key(Custom(_file), None, table="agent")
    mavsdk_system_id: int = key(Integer(0, 255), 0, table="agent")  # 0: 200 + vehicle_id
    safety: SafetyLimits = key(Table(SafetyLimits), SafetyLimits())
    flight: FlightTuning = key(Table(FlightTuning), FlightTuning())
    bus_faults: BusFaults = key(Table(BusFaults), BusFaults())

    @property
    def own_system_id(self) -> int:
        return self.mavsdk_system_id or 200 + self.vehicle_id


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
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read agent file ({exc.strerror})") from None
    p = Problems(name, base=path.resolve().parent)
    values, ok = read_file(p, load_toml(data, name), AgentConfig, noun="key")
    _cross_checks(p, values.get("safety"), values.get("flight"))
    p.raise_if_any()
    assert ok, "a value that could not be read left no line"
    return AgentConfig(path=name, **values)


def format_agent_config(config: AgentConfig, header: str = "") -> str:
    """TOML of an agent file that loads back to `config` (its `path` aside): the keys of its
    schema, those at their defaults left out, so a file written for a run says only what is
    particular to it; `header` as `#` lines first."""
    doc = to_doc(config, defaults=False)
    zenoh = config.zenoh
    table = {k: getattr(zenoh, name) for k, (name, spec) in _ZENOH.items()
             if getattr(zenoh, name) != spec.default}  # fmt: skip
    if zenoh.tls is not None:
        table["tls"] = to_doc(zenoh.tls)
    doc["zenoh"] = {k: list(v) if isinstance(v, tuple) else v for k, v in table.items()}
    if not doc["zenoh"]:
        del doc["zenoh"]
    return toml_text(doc, header)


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
        updates["vehicle_id"] = _VEHICLE_ID(p, "--vehicle-id", args.vehicle_id)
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
