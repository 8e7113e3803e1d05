"""`cpf fleet MISSION --sim|--sitl --out DIR`: a whole mission flown by real processes.

`--sitl` flies autopilots that are already running: PX4 SITL instance k sends MAVLink to UDP
`--base-port` + k (PX4: 14540 + k), and is vehicle k+1 unless `--instance VID=K` says otherwise.
`--sim` first starts the bundled simulator with one vehicle per mission vehicle on free ports;
from there both are the same flight. Before any agent starts, each autopilot's HOME_POSITION is
compared with the home the mission's layout gives its vehicle (`protocol.homes`, listed by
`--print-homes` with the PX4_HOME_* of each instance); one farther than `--home-tolerance-m`
refuses the flight with one line (`agent.homecheck`).

What a user would otherwise do in eight terminals: a `cpf router` on a free loopback port
(mutual TLS with certificates made for this run in DIR/tls, and Zenoh access control for the
mission; `--plain-tcp`: plain TCP, for a host without the openssl command), the bundled
simulator (`cpf sim`) with one vehicle per mission vehicle at the home `protocol.homes` gives
it (under its staging point), on a block of free UDP ports, and one `cpf agent` per vehicle
(a client session to the router with its vehicle's certificate, a fresh pre-shared key, agent
files written into DIR/agents; `--no-auth` runs them unauthenticated with `cpf agent
--insecure`, loopback only).
It waits until every vehicle is READY, publishes START (epoch `--start-in-s` seconds ahead,
0 < lead <= 60), prints a progress line (per vehicle: phase, γ, γ̇ − γ̇_d, e_PF, events sent)
when a phase changes and every 3 s while coordinating, waits for everyone to land, stops every
process it started by PID, and writes DIR/summary.json and the figures from the flight logs
with `agent.report.write_report`, exactly as `cpf simulate` does. DIR must not hold a previous
run (summary, flight logs, figures): it is refused, or moved into DIR/previous-<time>/ with
`--force`; nothing is deleted.

Failures: if any agent exits with a failure code, or the simulator or router exits, during the
flight, the fleet publishes ABORT (the agents hold, then land), waits up to 60 s for them,
stops everything by PID and exits 1 with one line naming the dead process and its exit code.
Ctrl-C / SIGTERM: the agents are told to hold and land (SIGTERM), the rest stops after them;
signals stay handled until every child is gone, and a second Ctrl-C no longer waits for the
landing (SIGTERM to every child, SIGKILL 5 s later).

Children run in their own sessions so a terminal's Ctrl-C reaches only this process, which then
lands the vehicles before it stops the simulator. Their output goes to DIR/logs/<name>.log.
"""

from __future__ import annotations

import argparse
import asyncio
import time
from pathlib import Path

from agent import logs
from agent.fleetdir import (  # noqa: F401  (re-exported: tests and scripts start rigs from them)
    Plan,
    agent_file,
    fleet_file,
    prepare,
    previous_run,
    start_router,
    start_sim,
)
from agent.fleetopts import (  # noqa: F401  (configure: the command's options)
    PX4_BASE_PORT,
    START_IN_MAX_S,
    check_args,
    configure,
)
from agent.progress import LogTail, Progress, phase_name, progress_line
from agent.report import TRUTH_FILE
from agent.sitl import heard_home, home_lines, homes_line, print_homes, sitl_instances
from agent.supervise import (  # noqa: F401  (re-exported)
    CPF,
    ESCALATE_WAIT_S,
    LAND_WAIT_S,
    Child,
    Interrupts,
    Processes,
    died,
)
from protocol.errors import ConfigError, CpfError
from protocol.homes import layout

log = logs.get("fleet")  # on the terminal as `cpf fleet: ...`; DIR/logs/fleet.jsonl as JSON


async def fly_fleet(args: argparse.Namespace, mission, out: Path, plan: Plan) -> dict:
    from agent.homecheck import check_homes
    from agent.runtime.bus import ZenohBus, ZenohSettings
    from agent.runtime.clock import WallClock
    from protocol import keys
    from protocol.lifecycle import Phase
    from protocol.wire import OPERATOR_ID, Kind, Receiver, Sender

    wall0 = time.monotonic()
    key = plan.key
    n = len(mission.vehicles)
    procs = Processes(out / "logs")
    exit_codes: dict[int, int | None] = {}
    heard: dict = {}
    bus = None
    sender = Sender(mission.mission_id, OPERATOR_ID, key=key)
    with Interrupts(asyncio.get_running_loop()) as interrupts:
        stop = interrupts.stop
        try:
            sim: Child | None = None

            def sim_gone() -> str | None:
                return died(sim) if sim is not None and sim.proc.poll() is not None else None

            if args.sim:
                sim, base = await start_sim(
                    procs, mission, plan.fleet_path, plan.gcs_port, args.seed,
                    extra=("--log", str(out / TRUTH_FILE), "--log-rate", "20"),
                )
                ports = {vid: base + k for k, vid in enumerate(mission.ids)}
                where = {vid: f"simulator vehicle {k}" for k, vid in enumerate(mission.ids)}
                autopilots = f"simulator on UDP {base}..{base + n - 1}"
            else:
                ports = {vid: args.base_port + k for vid, k in plan.instances.items()}
                where = {vid: f"PX4 SITL instance {k}" for vid, k in plan.instances.items()}
                autopilots = "autopilots on UDP " + ", ".join(map(str, ports.values()))
                for line in home_lines(mission, plan.instances, args.base_port):
                    log.info(line)
            host = "127.0.0.1" if args.sim else args.mavlink_host
            heard = await check_homes(
                ports,
                layout(mission),
                args.home_tolerance_m,
                args.home_timeout_s,
                where,
                stop,
                host=host,
                failed=sim_gone,
            )
            homes_ok = homes_line(mission, heard)
            log.info(homes_ok)
            certs = plan.certs
            mission_path = args.mission.resolve()
            level = getattr(args, "log_level", "info")
            _, router = await start_router(procs, certs, (mission_path,), level)
            agents = {}
            for vid, port in ports.items():
                path = out / "agents" / f"agent-{vid}.toml"
                tls = None if certs is None else certs.agent_toml(vid)
                path.write_text(
                    agent_file(mission_path, vid, port, router, plan.key_path, out, host, tls)
                )
                argv = [*CPF, "agent", "--config", str(path), "--log-level", level]
                agents[vid] = procs.start(f"agent-{vid}", argv + (["--insecure"] * args.no_auth))
            log.info(
                f"router {router}, {autopilots}, "
                f"{n} agents (pids {', '.join(str(c.proc.pid) for c in agents.values())})"
            )
            operator = None if certs is None else certs.tls("operator")
            bus = ZenohBus(ZenohSettings(mode="client", connect=(router,), tls=operator))
            rx = Receiver(mission.mission_id, key=key)
            phases: dict[int, int] = {}

            def on_status(key_str: str, payload: bytes) -> None:
                m = rx.accept(payload)
                if m is not None:
                    phases[m.sender] = Phase.READY if m.kind is Kind.READY else m.state_code

            bus.subscribe(keys.all_status(mission.mission_id), on_status)
            tails = {vid: LogTail(out / f"flight-{vid}.csv") for vid in mission.ids}
            progress = Progress()

            def show() -> None:
                if not args.quiet and phases and progress.due(phases, time.monotonic()):
                    log.info(progress_line(mission, phases, tails))

            def failed_child() -> Child | None:
                """The simulator or router gone, or an agent gone with a failure code (an
                agent that landed and finished exits 0 while the others may still land)."""
                for child in procs.children:
                    code = child.proc.poll()
                    if code is not None and (not child.name.startswith("agent-") or code != 0):
                        return child
                return None

            deadline = time.monotonic() + args.ready_timeout_s
            while not all(phases.get(v) == Phase.READY for v in mission.ids):
                dead = failed_child() or next(
                    (c for c in agents.values() if c.proc.poll() is not None), None
                )
                if dead is not None:
                    raise CpfError(f"before START: {died(dead)}")
                if stop.is_set():
                    raise CpfError("interrupted before START")
                if time.monotonic() > deadline:
                    waiting = {v: phase_name(phases.get(v)) for v in mission.ids}
                    raise CpfError(
                        f"not every vehicle READY within {args.ready_timeout_s:g} s: {waiting}"
                    )
                show()
                await asyncio.sleep(0.1)

            epoch = WallClock().wall_s() + args.start_in_s
            log.info(f"all READY; START at epoch {epoch:.3f} (in {args.start_in_s:g} s)")
            repeat_until = time.monotonic() + min(args.start_in_s, 2.0)
            flight_deadline = time.monotonic() + args.start_in_s + 2 * mission.duration_s + 120.0
            while any(c.proc.poll() is None for c in agents.values()):
                now = time.monotonic()
                if now < repeat_until:
                    bus.publish(keys.cmd(mission.mission_id), sender.encode(Kind.START, epoch))
                dead = failed_child()
                if dead is not None:
                    landed = await abort_and_land(bus, sender, mission, procs, interrupts)
                    raise CpfError(
                        f"during the flight: {died(dead)}; ABORT sent, "
                        + ("the others landed" if landed else "the others were stopped")
                    )
                if stop.is_set():
                    log.warning("interrupted; landing every vehicle")
                    break
                if now > flight_deadline:
                    raise CpfError("the flight did not end in time; landing every vehicle")
                show()
                await asyncio.sleep(0.1)
            if not args.quiet and not stop.is_set():
                codes = ", ".join(f"{v}:{c.proc.returncode}" for v, c in agents.items())
                log.info(f"every agent finished (exit codes {codes})")
        finally:
            if bus is not None:
                bus.close()
            # Signals stay handled until every child is gone; a second one hurries this up.
            await asyncio.to_thread(procs.stop_all, LAND_WAIT_S, interrupts.hurry)
            for child in procs.agents():
                exit_codes[int(child.name.split("-")[1])] = child.proc.returncode
    return {
        "wall_time_s": time.monotonic() - wall0,
        "homes": {vid: heard_home(h) for vid, h in heard.items()},
        "exit_codes": exit_codes,
        "pids": procs.pids(),
        "interrupted": stop.is_set(),
    }


async def abort_and_land(bus, sender, mission, procs: Processes, interrupts: Interrupts) -> bool:
    """A part failed mid-flight: ABORT to every agent (they hold, then land), and wait a
    bounded time for them to finish before everything is stopped by PID. True if every
    agent finished within that time."""
    from protocol import keys
    from protocol.wire import Kind

    log.warning("a process failed; ABORT sent, waiting for the vehicles to land")
    deadline = time.monotonic() + LAND_WAIT_S
    repeat_until = time.monotonic() + 1.5
    while any(c.proc.poll() is None for c in procs.agents()):
        if time.monotonic() < repeat_until:
            bus.publish(keys.cmd(mission.mission_id), sender.encode(Kind.ABORT, time.time()))
        if interrupts.hurry.is_set() or time.monotonic() > deadline:
            return False
        await asyncio.sleep(0.1)
    return True


def run(args: argparse.Namespace) -> int:
    from protocol.mission import load_mission

    if args.print_homes:
        mission = load_mission(args.mission)
        print_homes(mission, sitl_instances(args, mission), args.base_port)
        return 0
    check_args(args)
    if getattr(args, "in_process", False):  # the whole fleet in this process (agent.inprocess)
        from agent.inprocess.fleet import run as run_in_process

        return run_in_process(args)
    mission = load_mission(args.mission)
    if args.sitl:
        sitl_instances(args, mission)  # bad --instance / --base-port: before anything is made
    out = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror})") from None
    plan = prepare(args, mission, out)
    with logs.json_lines(out / "logs" / "fleet.jsonl"):
        return fly_and_report(args, mission, out, plan)


def fly_and_report(args: argparse.Namespace, mission, out: Path, plan: Plan) -> int:
    """The flight, then the report from its logs; the exit code."""
    from agent.homecheck import HomeMismatch
    from agent.report import write_report

    try:
        result = asyncio.run(fly_fleet(args, mission, out, plan))
    except ConfigError:
        raise
    except HomeMismatch as exc:
        log.error(f"refused before arming: {exc}")
        return 1
    except CpfError as exc:
        log.error(f"failed: {exc}")
        log.error(f"every process it started is stopped; logs in {out / 'logs'}")
        return 1
    codes = result["exit_codes"]
    missing = [v for v in mission.ids if not (out / f"flight-{v}.csv").is_file()]
    if missing:
        log.error(f"no flight log from vehicles {missing}; see {out / 'logs'}")
        return 1
    summary = write_report(
        mission,
        out,
        wall_time_s=result["wall_time_s"],
        figures=not args.no_figures,
        extra={
            "runner": "cpf fleet --sim" if args.sim else "cpf fleet --sitl",
            "seed": args.seed,
            "homes_reported": [result["homes"].get(v) for v in mission.ids],
            "authenticated": not args.no_auth,
            "tls": not args.plain_tcp,
            "agent_exit_codes": [codes.get(v) for v in mission.ids],
            "pids": result["pids"],
        },
    )
    log.info(
        f"arrival mean {summary['arrival_mean_s']} s, spread "
        f"{summary['arrival_spread_s']} s, message ratio {summary['message_ratio']}, "
        f"min separation {summary['min_separation_m']} m"
        + (f" (every phase, simulator truth: {summary['min_separation_all_phases_m']} m)"
           if "min_separation_all_phases_m" in summary else ""),
    )
    log.info(f"report in {out}")
    ok = all(codes.get(v) == 0 for v in mission.ids) and not result["interrupted"]
    return 0 if ok else 1
