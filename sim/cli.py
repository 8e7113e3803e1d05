"""`cpf sim`: run the bundled MAVLink quadrotor simulator (a PX4 SITL stand-in) for a fleet.

    cpf sim --vehicles 3
    cpf sim --fleet configs/fleets/three.toml --speed 2 --log truth.csv
    cpf sim --vehicles 1 --offboard-base-port 24540 --gcs-port 24550 --control-port 24600
    cpf sim --vehicles 2 --px4-ports     # also listen on 14580+k / 18570+k like PX4 SITL
    cpf sim --mission configs/missions/paper.toml              # the mission's homes
    cpf sim --mission configs/missions/paper.toml --instance 2 # only vehicle 3, as PX4 SITL -i 2
    cpf sim --vehicles 3 --airframe lowdrag   # airframe (sim.airframe; default px4-sih-quad)

With --mission every vehicle of the mission (system id = vehicle id, the k-th on offboard base
port + k) stands at the home `protocol.homes` gives it, under its staging point: the homes
`cpf fleet` expects. --instance K plays one PX4 SITL instance: vehicle K+1 alone, sending to
offboard base port + K (and binding local base ports + K), so K processes stand in for K
instances started one by one.

Output contract (stdout, flushed), one line per vehicle k once its sockets are bound, then one
ready line:

    vehicle 0 sysid=1 offboard=127.0.0.1:14540(from :51465) gcs=127.0.0.1:14550(from :42569) \
home=47.3977420,8.5455940,488.00
    sim ready vehicles=1 seed=0 physics_hz=250 speed=1

With `--ready-json` (for a supervisor such as `cpf fleet`) the ready line is one JSON object
instead, naming every socket by what it was bound to (the links bind ephemeral ports unless
told otherwise, so a client connects to what this line names instead of racing for a port):

    {"ready": "sim", "vehicles": {"1": {"mavlink": "udp://127.0.0.1:51465",
     "sends_to": "127.0.0.1:14540", "gcs": "udp://127.0.0.1:42569",
     "home": [47.397742, 8.545594, 488.0]}}, "control": "udp://127.0.0.1:40211",
     "seed": 0, "physics_hz": 250.0, "speed": 1.0}

`home` is the vehicle's spawn point = its HOME_POSITION = the origin of its local NED frame.
Each link sends to its default destination until a peer sends it a CRC-valid, known MAVLink
message; from then on it replies to whoever did so last (PX4's behaviour). Anything else is
counted as rx_garbage and never moves the link.
SIGINT/SIGTERM end it cleanly: exit code 0 and `sim stopped {json stats}` on stderr.

Control channel (`--control-port`): one JSON datagram per request, one JSON reply:
`{"cmd": "stats"}` → counters per vehicle (rx, tx, rx_garbage, rx_foreign, ack_<result>...);
`{"cmd": "fault", "kind": "push", "vehicle": 2, "force_ned_n": [8, 0, 0], "duration_s": 0.5}`
(kinds and fields as in fleet files, checked by the same parser, except t_s: push force_ned_n,
gust wind_ned_m_s, link_outage, motor_failure motor, gps_noise sigma_m) starts the fault now.
A bad request gets `{"ok": false, "error": "..."}` and is counted in control_errors.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from dataclasses import replace
from typing import TextIO

from protocol.errors import ConfigError
from protocol.frames import Geodetic
from sim.airframe import AIRFRAMES, DEFAULT_AIRFRAME, airframe
from sim.config import (
    DEFAULT_ORIGIN,
    FleetConfig,
    ip_address_or_none,
    line_fleet,
    load_fleet,
    mission_fleet,
)
from sim.fleet import Fleet

PX4_LOCAL_BASE_PORTS = (14580, 18570)  # where PX4 SITL instance k binds: +k


def configure(parser: argparse.ArgumentParser) -> None:
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--vehicles", type=int, metavar="N", help="N vehicles 5 m apart (east)")
    which.add_argument("--fleet", metavar="FILE", help="fleet file (TOML), see sim/config.py")
    which.add_argument("--mission", metavar="FILE",
                       help="one vehicle per mission vehicle, at the homes cpf fleet expects")
    parser.add_argument("--instance", type=int, metavar="K",
                        help="with --mission: only vehicle K+1, as PX4 SITL instance K (ports +K)")
    parser.add_argument("--speed", type=float, default=1.0, help="simulation time per wall time")
    parser.add_argument("--seed", type=int, help="seed for wind gusts and GPS noise")
    parser.add_argument("--physics-rate", type=float, metavar="HZ", help="default 250")
    parser.add_argument("--bind", metavar="ADDR",
                        help="address the links bind (and send to, unless --send-to)")
    parser.add_argument("--send-to", metavar="ADDR",
                        help="where the links send until a client speaks MAVLink to them, e.g. "
                             "the companion computer's address (default: the bind address)")
    parser.add_argument("--offboard-base-port", type=int, metavar="PORT",
                        help="vehicle k sends to PORT+k (default 14540)")  # fmt: skip
    parser.add_argument("--gcs-port", type=int, metavar="PORT", help="default 14550")
    parser.add_argument("--offboard-local-base-port", type=int, metavar="PORT",
                        help="bind vehicle k's offboard link on PORT+k (default: ephemeral)")
    parser.add_argument("--gcs-local-base-port", type=int, metavar="PORT",
                        help="bind vehicle k's ground-station link on PORT+k")
    parser.add_argument("--px4-ports", action="store_true",
                        help="bind like PX4 SITL: offboard link 14580+k, ground-station link "
                             "18570+k, so a tool that sends to PX4's known ports connects")
    parser.add_argument("--origin", metavar="LAT,LON,ALT", help="origin for --vehicles")
    parser.add_argument("--airframe", metavar="NAME",
                        help=f"airframe of every vehicle that names none: {', '.join(AIRFRAMES)}"
                             f" (default {DEFAULT_AIRFRAME}, PX4's SIH quad)")  # fmt: skip
    parser.add_argument("--control-port", type=int, metavar="PORT",
                        help="UDP port for JSON fault/stats requests")  # fmt: skip
    parser.add_argument("--ready-json", action="store_true",
                        help="print the ready line as one JSON object naming every bound "
                             "socket")  # fmt: skip
    parser.add_argument("--log", metavar="CSV", help="write ground truth to this CSV file")
    parser.add_argument("--log-rate", type=float, default=50.0, metavar="HZ")


def _origin(text: str | None) -> Geodetic:
    if text is None:
        return DEFAULT_ORIGIN
    what = "give LAT,LON,ALT: latitude -90..90 and longitude -180..180 in degrees, altitude " \
        "-500..9000 m"  # fmt: skip
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"--origin {text!r}: {what}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -500 <= alt <= 9000):  # also NaN
        raise ConfigError(f"--origin {text!r}: {what}")
    return Geodetic(lat, lon, alt)


def _check(ok: bool, option: str, value, what: str) -> None:
    if not ok:
        raise ConfigError(f"{option} {value}: {what}")


def build_config(args: argparse.Namespace) -> FleetConfig:
    """The fleet to run, from --fleet or --vehicles plus overrides; every option is checked
    here, before any socket is opened, so a bad one is one ConfigError line naming it."""
    _check(0.05 <= args.speed <= 50, "--speed", args.speed, "give a factor from 0.05 to 50")
    _check(0 < args.log_rate <= 1000, "--log-rate", args.log_rate, "give 0 < HZ <= 1000")
    if args.control_port is not None:
        _check(1 <= args.control_port <= 65535, "--control-port", args.control_port,
               "give a UDP port from 1 to 65535")  # fmt: skip
    if args.seed is not None:
        _check(0 <= args.seed < 2**31, "--seed", args.seed, "give 0 to 2147483647")
    if args.physics_rate is not None:
        _check(50 <= args.physics_rate <= 2000, "--physics-rate", args.physics_rate,
               "give 50 to 2000 Hz")  # fmt: skip
    if args.px4_ports:
        for option in ("offboard_local_base_port", "gcs_local_base_port"):
            _check(getattr(args, option) is None, "--px4-ports", "", f"not with "
                   f"--{option.replace('_', '-')}; it sets both local base ports")  # fmt: skip
        args.offboard_local_base_port, args.gcs_local_base_port = PX4_LOCAL_BASE_PORTS
    for option, port in (("--offboard-base-port", args.offboard_base_port),
                         ("--gcs-port", args.gcs_port),
                         ("--offboard-local-base-port", args.offboard_local_base_port),
                         ("--gcs-local-base-port", args.gcs_local_base_port)):  # fmt: skip
        if port is not None:
            _check(1 <= port <= 65535, option, port, "give a UDP port from 1 to 65535")
    if args.bind is not None:
        _check(bool(args.bind), "--bind", repr(args.bind), "give an IPv4 address")
    if args.send_to is not None:
        _check(ip_address_or_none(args.send_to) is not None, "--send-to", repr(args.send_to),
               "give an IP address")  # fmt: skip
    instance = getattr(args, "instance", None)
    mission_path = getattr(args, "mission", None)
    if instance is not None:
        _check(mission_path is not None, "--instance", instance, "give --mission too; instance "
               "K is the mission's vehicle K+1")  # fmt: skip
    if args.fleet:
        _check(args.origin is None, "--origin", args.origin, "not with --fleet; the fleet "
               "file's [sim] origin applies")  # fmt: skip
        cfg = load_fleet(args.fleet)
    elif mission_path is not None:
        from protocol.mission import load_mission

        _check(args.origin is None, "--origin", args.origin, "not with --mission; the "
               "mission's origin and homes apply")  # fmt: skip
        mission = load_mission(mission_path)
        ids = None
        if instance is not None:
            _check(instance + 1 in mission.ids, "--instance", instance, f"mission "
                   f"{mission.name!r} has no vehicle {instance + 1} (it has "
                   f"{', '.join(map(str, mission.ids))})")  # fmt: skip
            ids = {instance + 1}
        cfg = FleetConfig(vehicles=mission_fleet(mission, ids), origin=mission.origin)
    else:
        origin = _origin(args.origin)
        count = 1 if args.vehicles is None else args.vehicles
        cfg = FleetConfig(vehicles=line_fleet(count, origin), origin=origin)
    overrides = {}
    for name, arg in (("seed", "seed"), ("physics_rate_hz", "physics_rate"), ("bind", "bind"),
                      ("send_to", "send_to"),
                      ("offboard_base_port", "offboard_base_port"), ("gcs_port", "gcs_port"),
                      ("offboard_local_base_port", "offboard_local_base_port"),
                      ("gcs_local_base_port", "gcs_local_base_port")):
        value = getattr(args, arg)
        if value is not None:
            overrides[name] = value
    if getattr(args, "airframe", None) is not None:
        overrides["airframe"] = airframe(args.airframe).name  # ConfigError names the choices
    cfg = replace(cfg, **overrides)
    if instance is not None:  # PX4 SITL instance K talks to base + K and binds local base + K
        cfg = replace(cfg, **{name: getattr(cfg, name) + instance for name in (
            "offboard_base_port", "offboard_local_base_port", "gcs_local_base_port")
            if getattr(cfg, name) is not None})  # fmt: skip
    for option, first in (("--offboard-base-port", cfg.offboard_base_port),
                          ("--offboard-local-base-port", cfg.offboard_local_base_port),
                          ("--gcs-local-base-port", cfg.gcs_local_base_port)):  # fmt: skip
        if first is not None:
            last = first + len(cfg.vehicles) - 1
            _check(last <= 65535, option, first,
                   f"vehicle {len(cfg.vehicles) - 1} would use port {last} > 65535")  # fmt: skip
    return cfg


def ready_doc(fleet: Fleet, cfg: FleetConfig, speed: float) -> dict:
    """The `--ready-json` line: every socket as it was bound, by vehicle system id."""

    def bound(sock) -> str:
        host, port = sock.getsockname()[:2]
        return f"udp://{host}:{port}"

    vehicles = {}
    for ep in fleet.endpoints:
        links = {link.name: link for link in ep.links}
        h = ep.home
        vehicles[str(ep.vehicle.sysid)] = {
            "mavlink": bound(links["offboard"].sock),
            "sends_to": "{}:{}".format(*links["offboard"].remote),
            "gcs": bound(links["gcs"].sock),
            "home": [h.lat_deg, h.lon_deg, h.alt_m],
        }
    control = fleet.control_sock
    return {
        "ready": "sim",
        "vehicles": vehicles,
        "control": None if control is None else bound(control),
        "seed": cfg.seed,
        "physics_hz": cfg.physics_rate_hz,
        "speed": speed,
    }


async def _main(args: argparse.Namespace, cfg: FleetConfig, log: TextIO | None) -> dict:
    fleet = Fleet(cfg, speed=args.speed, log=log, log_rate_hz=args.log_rate)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    if args.control_port is not None:
        fleet.open_control(args.control_port)
    for k, ep in enumerate(fleet.endpoints):
        h = ep.home
        ports = " ".join(f"{link.name}={link.remote[0]}:{link.remote[1]}"
                         f"(from :{link.sock.getsockname()[1]})" for link in ep.links)
        print(f"vehicle {k} sysid={ep.vehicle.sysid} {ports} home={h.lat_deg:.7f},"
              f"{h.lon_deg:.7f},{h.alt_m:.2f}", flush=True)  # fmt: skip
    if getattr(args, "ready_json", False):
        print(json.dumps(ready_doc(fleet, cfg, args.speed)), flush=True)
    else:
        print(f"sim ready vehicles={len(fleet.endpoints)} seed={cfg.seed} "
              f"physics_hz={cfg.physics_rate_hz:g} speed={args.speed:g}", flush=True)  # fmt: skip
    await fleet.run(stop)
    return fleet.stats()


def run(args: argparse.Namespace) -> int:
    cfg = build_config(args)
    try:
        log = open(args.log, "w", newline="") if args.log else None  # noqa: SIM115
    except OSError as exc:
        raise ConfigError(f"--log {args.log}: cannot write ({exc.strerror})") from None
    try:
        stats = asyncio.run(_main(args, cfg, log))
    except OSError as exc:
        raise ConfigError(f"cannot open the simulator's sockets: {exc}") from None
    finally:
        if log is not None:
            log.close()
    print(f"sim stopped {json.dumps(stats, sort_keys=True)}", file=sys.stderr, flush=True)
    return 0
