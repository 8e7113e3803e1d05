"""`cpf mission start|abort MISSION`: the operator's commands to a fleet (and `cpf mission land`,
over MAVLink instead of the bus: `agent.commands.missionland`).

START carries a start epoch (Unix seconds, `--in-s` seconds from now): every agent's mission clock
is wall-clock seconds since that epoch, so vehicles start together however late the command
reached each of them. ABORT makes every agent hold, then land. Both are published on
`cpf/<mission>/cmd` repeatedly for `--repeat-s` seconds (each copy with a new sequence
number), because a freshly opened Zenoh session may take a moment to reach every agent. If no
agent's liveliness was seen by then, it keeps publishing up to `--alive-wait-s` more seconds;
still none: the command exits 1 (wrong --connect, wrong mission file, or no agent running).
`cpf mission status` watches the fleet instead (`agent.commands.status`). Over `tls/`
endpoints give the operator's certificate (`--tls-root-ca`, `--tls-certificate`,
`--tls-private-key`; `agent.runtime.tls`).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time

from agent import logs
from agent.options import add_renamed
from agent.repeat import repeat_until
from agent.runtime.bus import ZENOH_MODES, ZenohBus, ZenohSettings, endpoints
from agent.runtime.tls import (
    add_tls_options,
    check_certificate,
    check_tls,
    refused_at_start,
    route_log,
    with_tls,
)
from protocol import keys
from protocol.errors import ConfigError
from protocol.wire import OPERATOR_ID, Kind, Sender, load_key, mission_id_of_file


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "action",
        choices=("start", "abort", "status", "land"),
        help="start or abort the fleet, or watch it (status: each vehicle's phase, γ, "
        "last-heard age; warns when one goes quiet or drops out); land: LAND over a "
        "vehicle's MAVLink ground-station link, followed until landed and disarmed",
    )
    parser.add_argument("mission", metavar="MISSION", help="the mission file the fleet flies")
    add_renamed(
        parser, "--in-s", "--in", type=float, default=3.0, metavar="S",
        help="start: the START epoch this many seconds from now (default 3)",
    )  # fmt: skip
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint of a router or agent, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    parser.add_argument(
        "--mode",
        choices=ZENOH_MODES[:2],
        default="client",
        help="Zenoh session mode: client of a router (default) or peer of the agents",
    )
    parser.add_argument("--key-file", help="the mission's pre-shared key (hex), if it uses one")
    parser.add_argument(
        "--repeat-s", type=float, default=1.5, help="keep publishing this long (default 1.5)"
    )
    parser.add_argument(
        "--alive-wait-s",
        type=float,
        default=3.0,
        help="if no agent was seen alive by then, keep publishing at most this much longer",
    )
    add_tls_options(parser)
    logs.add_log_level_option(parser)
    from agent.commands.status import add_status_options

    add_status_options(parser)
    from agent.commands.missionland import configure as configure_land

    configure_land(parser)


async def publish_command(
    settings: ZenohSettings,
    mission: int,
    kind: Kind,
    epoch_s: float,
    *,
    key: bytes | None = None,
    repeat_s: float = 1.5,
    alive_wait_s: float = 0.0,
) -> set[int]:
    """Publish one command repeatedly for `repeat_s`, and on for up to `alive_wait_s` more
    while no agent's liveliness was seen; returns the vehicles whose liveliness was seen."""
    bus = ZenohBus(settings)
    try:
        await refused_at_start(bus.session, settings)  # a peer's session opens regardless
    except ConfigError:
        bus.close()
        raise
    alive: set[int] = set()

    def on_alive(key_str: str, is_alive: bool) -> None:
        vehicle = keys.vehicle_of(key_str)
        if vehicle is not None:
            (alive.add if is_alive else alive.discard)(vehicle)

    try:
        bus.watch_alive(keys.all_alive(mission), on_alive)
        sender = Sender(mission, OPERATOR_ID, key=key)
        await repeat_until(
            lambda: bus.publish(keys.cmd(mission), sender.encode(kind, epoch_s)),
            lambda: bool(alive),
            min_s=repeat_s,
            max_s=repeat_s + alive_wait_s,
        )
    finally:
        bus.close()
    return alive


def run(args: argparse.Namespace) -> int:
    if args.action == "land":  # over MAVLink, not the bus (agent.commands.missionland)
        from agent.commands.missionland import run as land

        return land(args)
    name, mission = mission_id_of_file(args.mission)
    if not args.connect:
        raise ConfigError("cpf mission needs --connect ENDPOINT (a router or an agent)")
    if not (args.in_s >= 0 and args.repeat_s >= 0 and args.alive_wait_s >= 0):
        raise ConfigError("--in-s, --repeat-s and --alive-wait-s must be numbers, not negative")
    settings = with_tls(ZenohSettings(mode=args.mode, connect=endpoints(args.connect)), args)
    check_tls(settings)
    check_certificate(settings.tls)  # expired or not yet valid: say so before connecting
    key = load_key(args.key_file) if args.key_file else None
    route_log("cpf mission")
    if args.action == "status":
        from agent.commands.status import watch

        return watch(args, settings, mission, key)
    kind = Kind.START if args.action == "start" else Kind.ABORT
    epoch_s = time.time() + args.in_s if kind is Kind.START else time.time()
    alive = asyncio.run(
        publish_command(
            settings,
            mission,
            kind,
            epoch_s,
            key=key,
            repeat_s=args.repeat_s,
            alive_wait_s=args.alive_wait_s,
        )
    )
    what = f"START at epoch {epoch_s:.3f} (in {args.in_s:g} s)" if kind is Kind.START else "ABORT"
    where = f"{name} ({keys.mission_segment(mission)})"
    if not alive:
        waited = args.repeat_s + args.alive_wait_s
        print(
            f"cpf mission: {what} published for {where} but no agent of it was seen alive "
            f"within {waited:g} s; check --connect {' '.join(args.connect)} and the mission file",
            file=sys.stderr,
        )
        return 1
    seen = ", ".join(str(v) for v in sorted(alive))
    print(f"cpf mission: {what} sent to {where}; agents alive: {seen}")
    return 0
