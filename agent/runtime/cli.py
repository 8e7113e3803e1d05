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

Authenticated by default: an agent file without `key_file` (and no `--key-file`) refuses to
start. `--insecure` lets it run unauthenticated, but only where nobody else can speak to it:
the autopilot on a loopback UDP MAVLink URL (the bundled simulator, or PX4 SITL, on this
machine: a real flight controller is on serial or another host), every Zenoh endpoint on
loopback and multicast scouting off. Anything else with --insecure is refused too.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import logging
import os
import random
import signal
import time
from dataclasses import replace
from pathlib import Path

from agent import logs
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
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="run without a key file (unauthenticated): only with a simulator on loopback",
    )
    parser.add_argument("--fault-injection", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--nice",
        type=_nice_steps,
        default=0,
        metavar="N",
        help="run N steps nicer (0-19) than what started it, every thread of it alike, so an "
        "autopilot or simulator on the same machine keeps real time (cpf fleet: 3)",
    )
    add_override_options(parser)
    add_tls_options(parser)
    logs.add_log_level_option(parser)
    parser.add_argument(
        "--acl",
        action="store_true",
        help="with mutual TLS: accept on this agent's own links only what the mission's "
        "vehicles (certificates vehicle-<id>, each for its own keys), the operator and a "
        "router may publish (see cpf router --acl-mission)",
    )


def _nice_steps(text: str) -> int:
    try:
        steps = int(text)
    except ValueError:
        steps = -1
    if not 0 <= steps <= 19:
        raise argparse.ArgumentTypeError(f"expected a whole number from 0 to 19, got {text!r}")
    return steps


GROUP_NICE_TRIES_S = 10.0  # an agent of 40 started at once waits its turn this long at most


def _nicer_group(nice: int) -> None:
    """The nice of the agent's scheduling group too, under Linux's autogroup scheduling: one
    group per session, the CPU shared between groups before nice orders the threads within
    one, so a nice process alone in its session gets no less than any other group. Only when
    the agent leads its own session (as cpf fleet starts it): a terminal's other jobs keep
    theirs. Without autogroup (disabled, or not Linux) there is nothing to do."""
    if os.getsid(0) != os.getpid():
        return
    deadline = time.monotonic() + GROUP_NICE_TRIES_S
    while True:
        try:
            with open("/proc/self/autogroup", "w") as group:
                group.write(str(nice))
            return
        except OSError as exc:  # EAGAIN: one such write per 0.1 s on the machine, unless
            if exc.errno != errno.EAGAIN or time.monotonic() > deadline:  # privileged
                return  # (`group_nice` in agent_process says what it is)
        time.sleep(random.uniform(0.1, 0.2))  # a fleet's agents, started at once, take turns


def group_nice() -> int | None:
    """The nice of this process's autogroup, None without autogroup scheduling."""
    try:
        with open("/proc/self/autogroup") as group:  # "/autogroup-123 nice 10"
            return int(group.read().split()[-1])
    except (OSError, ValueError, IndexError):
        return None


def _loopback_host(host: str) -> bool:
    host = host.strip("[]")
    return host == "localhost" or host == "::1" or host.startswith("127.")


def _mavsdk_host(url: str) -> str | None:
    """The host of a UDP MAVSDK URL (udpin://H:P, udpout://H:P, udp://H:P), else None."""
    for scheme in ("udpin://", "udpout://", "udp://"):
        if url.startswith(scheme):
            host, _, _ = url[len(scheme) :].rpartition(":")
            return host
    return None


def check_authentication(config: AgentConfig, insecure: bool) -> None:
    """Refuse an agent without a key unless --insecure, and --insecure unless everything the
    agent talks to is on this machine (see the module docstring)."""
    if config.key_file is not None:
        if insecure:
            raise ConfigError(
                f"--insecure: {config.path} names agent.key_file (or --key-file was given); "
                "drop --insecure to fly authenticated"
            )
        return
    if not insecure:
        raise ConfigError(
            f"{config.path}: agent.key_file: missing; every message is authenticated with the "
            "mission key: give key_file (or --key-file), or --insecure for a simulator on "
            "loopback"
        )
    host = _mavsdk_host(config.mavsdk_url)
    if host is None or not _loopback_host(host):
        raise ConfigError(
            f"--insecure: agent.mavsdk_url {config.mavsdk_url!r} is not a loopback UDP address; "
            "unauthenticated only with a simulator on this machine (udpin://127.0.0.1:PORT)"
        )
    for endpoint in (*config.zenoh.listen, *config.zenoh.connect):
        _, _, address = endpoint.partition("/")
        if not _loopback_host(address.rpartition(":")[0]):
            raise ConfigError(
                f"--insecure: Zenoh endpoint {endpoint!r} is not on loopback; unauthenticated "
                "only when every endpoint is 127.0.0.1"
            )
    if config.zenoh.multicast_scouting:
        raise ConfigError(
            "--insecure: zenoh.multicast_scouting is on, so peers on the network can join; "
            "turn it off or give a key file"
        )


def _ignored(events, name: str) -> None:
    events.write("signal_ignored", signal=name, why="fault injection is off")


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

    clock = WallClock()
    vid = config.vehicle_id
    events = EventLog(events_path(config.log_dir, vid), vid, clock=clock)
    events.write("agent_process", pid=os.getpid(), nice=os.nice(0), group_nice=group_nice())
    bus = await open_agent_bus(config.zenoh, events, config.vehicle_id)
    zenoh_bus = bus
    if config.bus_faults.active:  # injected loss/delay at the receiving side (tests)
        from agent.runtime.membus import Delivery, LossyBus

        f = config.bus_faults
        bus = LossyBus(bus, Delivery(f.loss, f.delay_s, f.seed))
        events.write("bus_faults", loss=f.loss, delay_s=f.delay_s, seed=f.seed)
    mavsdk_log = logs.get("mavsdk")
    prog = {"prog": f"cpf agent {config.vehicle_id}"}

    def on_mavsdk(level: str, text: str) -> None:  # MAVSDK's thread
        """MAVSDK's own log to the `cpf.mavsdk` logger; its warnings and errors also in the
        event log, as before."""
        py_level = logs.level_of(level)
        mavsdk_log.log(py_level, f"mavsdk {level.upper()}: {text}", extra=prog)
        if py_level >= logging.WARNING:
            events.write("mavsdk", echo=False, level=level, text=text)

    vehicle = MavsdkVehicle(
        config.mavsdk_url,
        clock=clock,
        own_system_id=config.own_system_id,
        log=on_mavsdk,
        log_least="debug" if mavsdk_log.isEnabledFor(logging.DEBUG) else "warn",
    )
    agent = Agent(
        config, mission, vehicle, bus, clock, events, key=key, auto_start=auto_start
    )
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, agent.request_stop, sig.name)
    faults = {signal.SIGUSR1: agent.inject_stall, signal.SIGUSR2: agent.inject_error}
    for sig, inject in faults.items():
        if fault_injection:
            loop.add_signal_handler(sig, inject)
        else:
            loop.add_signal_handler(sig, _ignored, events, sig.name)
    try:
        return await agent.run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM, *faults):
            loop.remove_signal_handler(sig)
        await vehicle.close()
        await zenoh_bus.aclose()
        if bus is not zenoh_bus:
            events.write("bus_faults_lost", lost=bus.delivery.lost)
        events.close()


def run(args: argparse.Namespace) -> int:
    from protocol.mission import load_mission
    from protocol.wire import load_key

    if args.nice:  # before the first thread (MAVSDK's, Zenoh's): each inherits its creator's
        _nicer_group(os.nice(args.nice))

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
    check_authentication(config, getattr(args, "insecure", False))
    key = load_key(config.key_file) if config.key_file else None
    try:
        Path(config.log_dir).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{config.path}: agent.log_dir: cannot create it ({exc})") from None
    return asyncio.run(
        main(config, mission, key, args.auto_start, getattr(args, "fault_injection", False))
    )
