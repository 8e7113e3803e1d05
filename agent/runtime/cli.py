"""`cpf agent --config FILE`: run the agent of one vehicle until it has landed.

Reads the agent file (command-line overrides win) and the mission it names, opens the Zenoh
session and the MAVSDK link, and flies `agent.runtime.agent.Agent`. Writes
`<log_dir>/flight-<id>.csv` and `<log_dir>/events-<id>.jsonl`. SIGINT/SIGTERM: hold and land;
a second signal stops waiting for touchdown. With the hidden test-only `--fault-injection`
flag, SIGUSR1 blocks the event loop for longer than the watchdog allows (so the watchdog's hold
can be seen to work) and SIGUSR2 raises an unexpected error in the control loop (so the fatal
path's hold and land can be seen to work); without it both signals are logged and ignored.
Exit code 0 after a planned landing or a clean shutdown, 1 after an abort (operator, safety
limit, lost link, stall), 2 for bad input.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
from dataclasses import replace
from pathlib import Path

from agent.runtime.config import (
    AgentConfig,
    add_override_options,
    apply_overrides,
    load_agent_config,
)
from agent.runtime.tls import (
    add_tls_options,
    check_tls,
    open_agent_bus,
    with_mission_acl,
    with_tls,
)
from protocol.errors import ConfigError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="FILE", help="the agent file (TOML)")
    parser.add_argument(
        "--auto-start",
        action="store_true",
        help="start once every vehicle of the mission is READY (lowest id sends START)",
    )
    parser.add_argument("--fault-injection", action="store_true", help=argparse.SUPPRESS)
    add_override_options(parser)
    add_tls_options(parser)
    parser.add_argument(
        "--acl",
        action="store_true",
        help="with mutual TLS: accept on this agent's own links only what the mission's "
        "vehicles (certificates vehicle-<id>, each for its own keys), the operator and a "
        "router may publish (see cpf router --acl-mission)",
    )


def events_path(log_dir: str | Path, vehicle_id: int) -> Path:
    return Path(log_dir) / f"events-{vehicle_id}.jsonl"


async def main(
    config: AgentConfig,
    mission,
    key: bytes | None,
    auto_start: bool,
    fault_injection: bool = False,
) -> int:
    from agent.runtime.agent import Agent
    from agent.runtime.clock import WallClock
    from agent.runtime.events import EventLog
    from agent.runtime.vehicle import MavsdkVehicle

    events = EventLog(events_path(config.log_dir, config.vehicle_id), config.vehicle_id)
    bus = await open_agent_bus(config.zenoh, events, config.vehicle_id)
    vehicle = MavsdkVehicle(
        config.mavsdk_url,
        own_system_id=config.own_system_id,
        log=lambda level, text: events.write("mavsdk", level=level, text=text),
    )
    agent = Agent(
        config, mission, vehicle, bus, WallClock(), events, key=key, auto_start=auto_start
    )
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, agent.request_stop, sig.name)
    faults = {signal.SIGUSR1: agent.inject_stall, signal.SIGUSR2: agent.inject_error}
    for sig, inject in faults.items():
        if fault_injection:
            loop.add_signal_handler(sig, inject)
        else:
            loop.add_signal_handler(
                sig,
                lambda name=sig.name: events.write(
                    "signal_ignored", signal=name, why="fault injection is off"
                ),
            )
    try:
        return await agent.run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM, *faults):
            loop.remove_signal_handler(sig)
        await vehicle.close()
        bus.close()
        events.close()


def run(args: argparse.Namespace) -> int:
    from protocol.mission import load_mission
    from protocol.wire import load_key

    config = apply_overrides(load_agent_config(args.config), args)
    config = replace(config, zenoh=with_tls(config.zenoh, args))
    check_tls(config.zenoh, config.path)
    if getattr(args, "acl", False):
        config = replace(config, zenoh=with_mission_acl(config.zenoh, config.mission))
    mission = load_mission(config.mission)
    if config.vehicle_id not in mission.ids:
        raise ConfigError(
            f"{config.path}: agent.vehicle_id: mission {mission.name!r} has no vehicle "
            f"{config.vehicle_id} (it has {', '.join(map(str, mission.ids))})"
        )
    key = load_key(config.key_file) if config.key_file else None
    try:
        Path(config.log_dir).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{config.path}: agent.log_dir: cannot create it ({exc})") from None
    return asyncio.run(
        main(config, mission, key, args.auto_start, getattr(args, "fault_injection", False))
    )
