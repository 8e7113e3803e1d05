"""The options of `cpf fleet` (`agent.fleet`) and the checks made on them before anything is
written or started: each bad value is one line saying what to give instead."""

from __future__ import annotations

import argparse
from pathlib import Path

from agent import logs
from agent.figureworker import cores
from agent.options import add_renamed
from protocol.errors import ConfigError
from protocol.homes import HOME_TOLERANCE_M

PX4_BASE_PORT = 14540  # PX4 SITL instance k sends to the offboard API on 14540 + k
START_IN_MAX_S = 60.0
START_PER_CORE = 2  # agents starting at once per core (`start_at_once`, agent.fleet's docstring)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission file (TOML)")
    world = parser.add_mutually_exclusive_group()
    world.add_argument("--sim", action="store_true", help="start and fly the bundled simulator")
    world.add_argument(
        "--sitl",
        action="store_true",
        help="fly autopilots already running: PX4 SITL instance k on UDP --base-port + k",
    )
    world.add_argument(
        "--in-process",
        action="store_true",
        help="fly the real agents, the bundled simulator's vehicles and an in-memory bus in "
        "this one process on virtual time, as fast as the CPU allows (same run directory "
        "and report as --sim)",
    )
    world.add_argument(
        "--print-homes",
        action="store_true",
        help="print the home each vehicle must have (PX4_HOME_* per SITL instance) and exit",
    )
    parser.add_argument(
        "--base-port",
        type=int,
        default=PX4_BASE_PORT,
        metavar="PORT",
        help=f"--sitl: instance k sends MAVLink to UDP PORT + k (PX4: {PX4_BASE_PORT})",
    )
    parser.add_argument(
        "--gcs-base-port",
        type=int,
        default=18570,
        metavar="PORT",
        help="--sitl: instance k's ground-station MAVLink port is UDP PORT + k, where cpf fleet "
        "lands a vehicle whose agent died (PX4: 18570; 0: no ground-station link)",
    )
    parser.add_argument(
        "--mavlink-host",
        default="127.0.0.1",
        metavar="ADDR",
        help="--sitl: where the autopilots send MAVLink (0.0.0.0: PX4 SITL on another host or "
        "in a container; --no-auth needs 127.0.0.1)",
    )
    parser.add_argument(
        "--instance",
        action="append",
        metavar="VID=K",
        help="--sitl: vehicle VID is SITL instance K (default: instance VID-1); repeatable",
    )
    parser.add_argument(
        "--home-tolerance-m",
        type=float,
        default=HOME_TOLERANCE_M,
        help="refuse to fly if an autopilot's home is farther than this from its layout home",
    )
    parser.add_argument(
        "--home-timeout-s", type=float, default=60.0, help="wait this long for every home"
    )
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="output directory (required to fly)"
    )
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (recorded)")
    parser.add_argument(
        "--loss", type=float, default=0.0, metavar="P",
        help="each state/status sample lost with probability P at every receiving agent "
        "(seeded by --seed; --sim/--sitl: seed + vehicle id per agent; commands are never "
        "lost); recorded in summary.json",
    )  # fmt: skip
    parser.add_argument(
        "--delay-s", type=float, default=0.0, metavar="S",
        help="every bus sample delivered S seconds late at every receiving agent (virtual "
        "seconds with --in-process)",
    )  # fmt: skip
    add_renamed(
        parser, "--start-in-s", "--start-in", type=float, default=3.0, metavar="S",
        help="START this many seconds after every vehicle is READY (default 3, at most 60; "
             "less than a vehicle's run-up and it starts from the hover: warned about)",
    )  # fmt: skip
    add_renamed(
        parser, "--ready-timeout-s", "--ready-timeout", type=float, default=180.0, metavar="S",
        help="give up if not every vehicle is READY within this many seconds of the first "
             "agent's start (default 180)",
    )  # fmt: skip
    parser.add_argument(
        "--start-at-once", type=int, metavar="N",
        help="start at most N agents at a time: the next when one is past CONNECT (default: 2 "
             f"per core this process may use, {START_PER_CORE * cores()} here)",
    )  # fmt: skip
    parser.add_argument(
        "--no-auth",
        action="store_true",
        help="do not authenticate messages (the agents run with --insecure: loopback only)",
    )
    parser.add_argument(
        "--plain-tcp",
        action="store_true",
        help="Zenoh over plain TCP on loopback instead of TLS with throw-away certificates "
        "(for hosts without the openssl command; anyone on this host can then read the bus)",
    )
    logs.add_log_level_option(parser)  # also the agents' and the router's --log-level
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument(
        "--force", action="store_true", help="move a previous run in --out aside and fly anyway"
    )


def _check_host(args: argparse.Namespace) -> None:
    import ipaddress

    try:
        address = ipaddress.IPv4Address(args.mavlink_host)
    except ValueError:
        raise ConfigError(
            f"--mavlink-host {args.mavlink_host!r}: give an IPv4 address (127.0.0.1, 0.0.0.0)"
        ) from None
    if args.no_auth and not address.is_loopback:
        raise ConfigError(
            f"--no-auth: not with --mavlink-host {address}; unauthenticated agents are only "
            "allowed with autopilots on loopback"
        )


def _check_tls(args: argparse.Namespace) -> None:
    import shutil

    if not args.plain_tcp and shutil.which("openssl") is None:
        raise ConfigError(
            "cpf fleet: TLS needs the openssl command to make the run's throw-away certificates "
            "(apt install openssl), or give --plain-tcp to use unencrypted TCP on loopback"
        )


def check_args(args: argparse.Namespace) -> None:
    """Refuse bad options (ConfigError, one line) before anything is made."""
    in_process = getattr(args, "in_process", False)
    if not (args.sim or args.sitl or in_process):
        raise ConfigError(
            "cpf fleet: give --sim (start the bundled simulator), --sitl (autopilots already "
            "running, PX4 SITL instance k on UDP --base-port + k) or --in-process (everything "
            "in this process, on virtual time)"
        )
    loss, delay_s = getattr(args, "loss", 0.0), getattr(args, "delay_s", 0.0)
    if not 0.0 <= loss <= 1.0:
        raise ConfigError(f"--loss {loss:g}: give a probability, from 0 to 1")
    if not 0.0 <= delay_s <= 10.0:
        raise ConfigError(f"--delay-s {delay_s:g}: give seconds, from 0 to 10")
    if args.out is None:
        raise ConfigError("cpf fleet: give --out DIR, where the logs and the report go")
    if not 0.0 < args.start_in_s <= START_IN_MAX_S:
        raise ConfigError(
            f"--start-in-s {args.start_in_s:g}: give the START lead in seconds, "
            f"more than 0 and at most {START_IN_MAX_S:g}"
        )
    if not 0.0 < args.home_tolerance_m <= 1000.0:
        raise ConfigError(
            f"--home-tolerance-m {args.home_tolerance_m:g}: give metres, more than 0, at most 1000"
        )
    if not 0.0 < args.home_timeout_s <= 600.0:
        raise ConfigError(
            f"--home-timeout-s {args.home_timeout_s:g}: give seconds, more than 0, at most 600"
        )
    gcs_base = getattr(args, "gcs_base_port", 0)
    if gcs_base and not 1024 <= gcs_base <= 65000:
        raise ConfigError(f"--gcs-base-port {gcs_base}: give a UDP port from 1024 to 65000, "
                          "or 0 for no ground-station link")  # fmt: skip
    at_once = getattr(args, "start_at_once", None)
    if at_once is not None and at_once < 1:
        raise ConfigError(f"--start-at-once {at_once}: give how many agents may start at a time, "
                          "1 or more")  # fmt: skip
    if not 0 <= args.seed < 2**32 - 1000:
        raise ConfigError(f"--seed {args.seed}: give a whole number from 0 to {2**32 - 1001}")
    _check_host(args)
    if not in_process:  # no network in process, so no TLS to set up
        _check_tls(args)


def bus_faults(args: argparse.Namespace, vid: int):
    """The [bus_faults] of vehicle `vid`'s agent file for --loss/--delay-s/--seed (seed + vid,
    so each receiver draws its own losses), or None without loss or delay."""
    from agent.runtime.config import BusFaults

    loss, delay_s = getattr(args, "loss", 0.0), getattr(args, "delay_s", 0.0)
    if not (loss or delay_s):
        return None
    return BusFaults(loss=loss, delay_s=delay_s, seed=args.seed + vid)


def start_lead_warning(mission, start_in_s: float) -> str | None:
    """A warning when the START lead is shorter than a vehicle's run-up at the agents' default
    acceleration: such a vehicle skips its flying start and starts from the hover (its agent
    writes `run_up_skipped`), later and less together than planned."""
    from agent.core.coordination import CoordinatorParams
    from agent.core.maneuvers import staging_point
    from agent.runtime.config import FlightTuning
    from agent.runtime.guidance import vehicle_run_up

    accel = FlightTuning().run_up_accel_m_s2
    needs = {}
    for vid in mission.ids:
        p = CoordinatorParams.from_mission(mission, vid)
        staging = staging_point(p.trajectory, mission.vehicle(vid).initial_offset_enu_m)
        seg = vehicle_run_up(p, staging, accel, 1.0 / mission.rate_hz)  # the agent's run-up
        if seg.duration_s > start_in_s:
            needs[vid] = seg.duration_s
    if not needs:
        return None
    longest = max(needs.values())
    return (f"--start-in-s {start_in_s:g} is shorter than the run-up of vehicles "
            f"{', '.join(map(str, needs))} (up to {longest:.2f} s at {accel:g} m/s²): they will "
            f"start from the hover, later and less together than planned; give --start-in-s "
            f"{int(longest) + 1} or more")  # fmt: skip


def start_at_once(args: argparse.Namespace) -> int:
    """How many agents `cpf fleet` lets start at a time (`--start-at-once`, default 2 a core)."""
    given = getattr(args, "start_at_once", None)
    return given if given is not None else START_PER_CORE * cores()
