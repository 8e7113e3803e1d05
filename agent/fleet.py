"""`cpf fleet MISSION --sim|--sitl --out DIR`: a whole mission flown by real processes.

`--sitl` flies autopilots that are already running: PX4 SITL instance k sends MAVLink to UDP
`--base-port` + k (PX4: 14540 + k), and is vehicle k+1 unless `--instance VID=K` says otherwise.
`--sim` first starts the bundled simulator with one vehicle per mission vehicle; from there both
are the same flight. Before any agent starts, each autopilot's HOME_POSITION is compared with
the home the mission's layout gives its vehicle (`protocol.homes`, listed by `--print-homes`
with the PX4_HOME_* of each instance); one farther than `--home-tolerance-m` refuses the flight
with one line (`agent.homecheck`).

What a user would otherwise do in eight terminals: a `cpf router` on loopback (mutual TLS with
certificates made for this run in DIR/tls, and Zenoh access control for the mission;
`--plain-tcp`: plain TCP, for a host without the openssl command), the bundled simulator
(`cpf sim`) with one vehicle per mission vehicle at the home `protocol.homes` gives it (under
its staging point), and one `cpf agent` per vehicle (a client session to the router with its
vehicle's certificate, a fresh pre-shared key, agent files written into DIR/agents;
`--no-auth` runs them unauthenticated with `cpf agent --insecure`, loopback only).

The processes are asyncio subprocesses of `agent.supervise.Supervisor`: their exits are
awaited, each is stopped by its PID by the code that started it. The agents run
`AGENT_NICE` steps nicer than the rest (`cpf agent --nice`, which sets its session's
autogroup too: each child leads its own session, and Linux shares the CPU between sessions
before nice counts): the autopilots, or the simulator that stands in for them, and the router
come first when the fleet fills the machine, as an autopilot on its own board would. At equal
priority 40 agents on two cores left the simulator (about 30 % of a core for 40 vehicles)
10–30 % of a core while it waited on the run queue 50–100 % of the time; its telemetry came
0.2–0.6 s old, then stopped for 1.5 s, and every agent aborted on the lost link. At 10 steps
the agents waited behind the simulator instead (the worst had 88 % of its ticks late); at 3
the simulator kept up (telemetry 25 ms old at the median) and ticks started 1.1 ms late.
The agents start a few at a time (`--start-at-once`, default 2 per core): the next when the bus
says fewer are still starting (unheard, or in CONNECT: imports, MAVSDK, the autopilot's
streams). Started all at once, 40 agents' imports filled both cores for many seconds, and in 3
of about 15 runs one agent, already waiting on the ground, went 1.5 s without telemetry or
10 s without its stream-rate requests answered, and the fleet stopped before START.

The router and the simulator bind their sockets on ports the system picks and say so in one JSON
ready line (`--ready-json`). With `--sim` each agent's MAVSDK speaks first (`udpout://`) to the
socket the simulator bound for its vehicle, which answers whoever spoke last, as PX4 does; until
then the simulator sends to a block of free ports, where the home check listens for HOME_POSITION
before any agent starts. With `--sitl` the agents listen (`udpin://`) where PX4 sends. An agent is
ready when its READY is heard over the bus. Everything the fleet knows about the vehicles in flight
comes from the agents' authenticated STATUS and event records (`agent.progress`), not from their log
files.

It waits until every vehicle is READY, publishes START (epoch `--start-in-s` seconds ahead,
0 < lead <= 60; repeated until every vehicle is seen to take it, `agent.repeat`), prints a
progress line (per vehicle: phase, γ, γ̇ − γ̇_d, events sent; e_PF is not on the wire) when a
phase changes and every 3 s while coordinating, waits for every agent to finish, stops every
process it started by PID, and writes DIR/summary.json and the figures from the flight logs
with `agent.report.write_report`, exactly as `cpf simulate` does. It ends with one line per
vehicle saying what its agent reported from telemetry (`agent.outcomes`: completed or not,
landed and disarmed or not known to be), and exits 1 unless every vehicle completed. DIR must
not hold a previous run (summary, flight logs, figures): it is refused, or moved into
DIR/previous-<time>/ with `--force`; nothing is deleted.

Failures: an agent that dies or freezes mid-flight leaves an orphan: the fleet lands it over its
autopilot's ground-station MAVLink link and follows it until telemetry says landed and
disarmed (`agent.fleetgcs`); the others follow the mission's [faults] policy themselves; the
fleet waits for them and exits 1 naming the dead agent. If the simulator or router
exits during the flight, the fleet publishes ABORT (the agents hold, then land; repeated until
every running agent says it holds or lands, at most 5 s), waits up to 60 s for them, stops
everything by PID and exits 1 with one line naming the dead process and its exit code. Then
one line per vehicle says what telemetry showed.
Ctrl-C / SIGTERM: the agents are told to hold and land (SIGTERM), the rest stops after them;
signals stay handled until every child is gone, and a second Ctrl-C no longer waits for the
landing (SIGTERM to every child, SIGKILL 5 s later).

Children run in their own sessions so a terminal's Ctrl-C reaches only this process, which then
lands the vehicles before it stops the simulator. Their output goes to DIR/logs/<name>.log.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import signal
import time
from pathlib import Path

from agent import logs
from agent.fleetdir import (  # noqa: F401  (re-exported: tests and scripts start rigs from them)
    Plan,
    agent_file,
    fleet_file,
    prepare,
    previous_run,
    sim_ports,
    sim_urls,
    start_router,
    start_sim,
)
from agent.fleetgcs import FREEZE_S, FleetGround, abort_and_land, gcs_addresses
from agent.fleetopts import (  # noqa: F401  (configure: the command's options)
    PX4_BASE_PORT,
    START_IN_MAX_S,
    bus_faults,
    check_args,
    configure,
    start_at_once,
    start_lead_warning,
)
from agent.fleetreport import fly_and_report
from agent.progress import FleetWatch, Progress, show_progress  # noqa: F401  (Progress: tests)
from agent.repeat import repeat_until
from agent.report import TRUTH_FILE
from agent.rigprocs import Child as RigChild  # noqa: F401  (re-exported: the test rigs)
from agent.rigprocs import Processes  # noqa: F401  (re-exported: the test rigs)
from agent.sitl import heard_home, home_lines, homes_line, print_homes, sitl_instances
from agent.supervise import (  # noqa: F401  (re-exported)
    CPF,
    ESCALATE_WAIT_S,
    LAND_WAIT_S,
    Child,
    Interrupts,
    Supervisor,
    died,
    first_of,
)
from protocol.errors import ConfigError, CpfError
from protocol.homes import layout

log = logs.get("fleet")  # on the terminal as `cpf fleet: ...`; DIR/logs/fleet.jsonl as JSON
AGENT_NICE = 3  # the agents' `cpf agent --nice` (module docstring)
START_REPEAT_AFTER_S = 2.0  # START is repeated until taken, at most until epoch + this


def _exited(watch: FleetWatch, vid: int, task: asyncio.Task[int]) -> None:
    watch.agent_exited(vid, task.result())


def _before_start(args, watch: FleetWatch, what: str, got, not_started=()) -> None:
    """Raises what ended a wait before START, unless it was what was waited for (CpfError)."""
    if what == "exited":
        raise CpfError(f"before START: {died(got)}")
    if what == "stop":
        raise CpfError("interrupted before START")
    if what == "timeout":
        rest = f"; agents {not_started} not started" if not_started else ""
        raise CpfError(
            f"not every vehicle READY within {args.ready_timeout_s:g} s, no START sent: "
            f"{watch.not_ready_line()}{rest}"
        )


def failed(child: Child) -> bool:
    """The simulator or router gone, or an agent gone with a failure code (an agent that
    landed and finished exits 0 while the others may still land)."""
    return child.returncode is not None and (not child.is_agent() or child.returncode != 0)


async def fly_fleet(
    args: argparse.Namespace, mission, out: Path, plan: Plan, record: dict | None = None
) -> dict:
    """The flight; its result. `record` gets the exit codes, pids and last phases heard also
    when the flight fails (CpfError), for the final lines."""
    from agent.homecheck import HomeListeners, check_homes
    from agent.netutil import free_udp_block
    from agent.runtime.bus import ZenohBus, ZenohSettings
    from agent.runtime.clock import WallClock
    from protocol import keys
    from protocol.wire import OPERATOR_ID, Kind, Sender

    wall0 = time.monotonic()
    n = len(mission.vehicles)
    sup = Supervisor(out / "logs")
    agents: dict[int, Child] = {}
    heard: dict = {}
    bus = None
    watch = FleetWatch(mission, plan.key)
    ground: FleetGround | None = None
    sender = Sender(mission.mission_id, OPERATOR_ID, key=plan.key)
    command_key = keys.cmd(mission.mission_id)
    with Interrupts(asyncio.get_running_loop()) as interrupts:
        stop = interrupts.stop
        tasks: list[asyncio.Task] = []  # progress lines, START repeats: ended on the way out
        listeners = None  # --sim: the simulator's default remotes, held (`HomeListeners.hold`)
        try:
            sim: Child | None = None
            certs = plan.certs
            mission_path = args.mission.resolve()
            level = getattr(args, "log_level", "info")
            # The router comes up while the simulator starts and the homes are checked: nothing
            # of either needs the other (the agents, which need both, start after the check).
            router_up = asyncio.create_task(
                start_router(sup, certs, (mission_path,), level), name="router start"
            )
            tasks.append(router_up)  # ended on the way out if the simulator or a home fails

            def sim_gone() -> str | None:
                return died(sim) if sim is not None and not sim.running() else None

            if args.sim:
                # The home check listens before the simulator starts: the HOME_POSITION of its
                # first tick is heard, not lost (the next comes 2 s later, at 0.5 Hz).
                base = free_udp_block(n)
                ports = {vid: base + k for k, vid in enumerate(mission.ids)}
                listeners = HomeListeners(ports)
                await listeners.bind()  # (closed on the way out, whatever happens)
                sim, _ = await start_sim(
                    sup, mission, plan.fleet_path, plan.gcs_port, args.seed, base=base,
                    extra=("--log", str(out / TRUTH_FILE), "--log-rate", "20"),
                )  # fmt: skip
                assert sim.ready is not None
                ports, urls = sim_ports(sim.ready), sim_urls(sim.ready)
                where = {vid: f"simulator vehicle {k}" for k, vid in enumerate(mission.ids)}
                autopilots = "simulator at " + ", ".join(
                    v["mavlink"] for v in sim.ready["vehicles"].values()
                )
            else:
                ports = {vid: args.base_port + k for vid, k in plan.instances.items()}
                where = {vid: f"PX4 SITL instance {k}" for vid, k in plan.instances.items()}
                autopilots = "autopilots on UDP " + ", ".join(map(str, ports.values()))
                urls = {}
                for line in home_lines(mission, plan.instances, args.base_port):
                    log.info(line)
            host = "127.0.0.1" if args.sim else args.mavlink_host
            heard = await check_homes(
                ports, layout(mission), args.home_tolerance_m, args.home_timeout_s, where, stop,
                host=host, failed=sim_gone, listeners=listeners, hold=args.sim,
            )  # fmt: skip
            log.info(homes_line(mission, heard))
            ground = FleetGround(gcs_addresses(args, mission, sim.ready if sim else None,
                                               plan.instances))  # fmt: skip
            await ground.open()
            try:
                _, router = await router_up
            finally:
                tasks.remove(router_up)  # its failure is raised here, not logged again
            # The operator's session first: the agents are started a few at a time, each when
            # the bus says fewer than `at_once` are still starting (module docstring).
            operator = None if certs is None else certs.tls("operator")
            bus = ZenohBus(ZenohSettings(mode="client", connect=(router,), tls=operator))
            watch.subscribe(bus)
            watch.started_s = {}
            ready_by = time.monotonic() + args.ready_timeout_s
            at_once = start_at_once(args)
            if n > at_once:
                log.info(f"starting {n} agents, {at_once} at a time (each past CONNECT lets "
                         "the next start)")  # fmt: skip
            tasks.append(asyncio.create_task(show_progress(args, mission, watch), name="progress"))
            for vid in mission.ids:
                path = out / "agents" / f"agent-{vid}.toml"
                tls = None if certs is None else certs.vehicle(vid)
                path.write_text(
                    agent_file(mission_path, vid, ports[vid], router, plan.key_path, out, host,
                               tls, urls.get(vid), bus_faults(args, vid))  # fmt: skip
                )
                argv = [*CPF, "agent", "--config", str(path), "--log-level", level,
                        "--nice", str(AGENT_NICE)]  # fmt: skip
                argv += ["--insecure"] * args.no_auth
                if len(watch.starting(agents)) >= at_once:
                    _before_start(args, watch, *await first_of(
                        max(0.0, ready_by - time.monotonic()),
                        turn=watch.until(lambda: len(watch.starting(agents)) < at_once),
                        exited=sup.first_exit(sup.children), stop=stop.wait(),
                    ), not_started=[v for v in mission.ids if v not in agents])  # fmt: skip
                agents[vid] = await sup.start(f"agent-{vid}", argv)
                watch.agent_started(vid)
                agents[vid].exited.add_done_callback(functools.partial(_exited, watch, vid))
            log.info(
                f"router {router}, {autopilots}, "
                f"{n} agents (pids {', '.join(str(c.pid) for c in agents.values())})"
            )

            _before_start(args, watch, *await first_of(
                max(0.0, ready_by - time.monotonic()), ready=watch.until(watch.all_ready),
                exited=sup.first_exit(sup.children), stop=stop.wait(),
            ))  # fmt: skip

            epoch = WallClock().wall_s() + args.start_in_s
            log.info(f"all READY; START at epoch {epoch:.3f} (in {args.start_in_s:g} s)")
            start = asyncio.create_task(repeat_until(
                lambda: bus.publish(command_key, sender.encode(Kind.START, epoch)),
                watch.started, max_s=args.start_in_s + START_REPEAT_AFTER_S, stop=stop,
            ), name="start")  # fmt: skip
            tasks.append(start)
            flight_deadline = time.monotonic() + args.start_in_s + 2 * mission.duration_s + 120.0
            watched = list(sup.children)
            frozen: dict[int, str] = {}
            lost_agents: list[str] = []  # agents that died mid-flight (their orphans landed)
            while any(c.running() for c in agents.values()):
                what, got = await first_of(
                    min(1.0, flight_deadline - time.monotonic()),
                    exited=sup.first_exit([c for c in watched if c.running()]),
                    stop=stop.wait(),
                )
                if what == "timeout" and time.monotonic() < flight_deadline:
                    running = [v for v, c in agents.items() if c.running()]
                    for vid in ground.frozen(watch, running) if watch.started() else []:
                        frozen[vid] = f"froze (no STATUS for {FREEZE_S:g} s; killed, pid " \
                                      f"{agents[vid].pid})"  # fmt: skip
                        log.error(f"agent-{vid} {frozen[vid]}")
                        agents[vid].signal(signal.SIGKILL)
                elif what == "exited":
                    child: Child = got
                    if failed(child) and child.is_agent():
                        # Its orphan is landed here; the others follow the [faults] policy.
                        vid, policy = child.vehicle_id, mission.faults.on_vehicle_lost
                        lost_agents.append(died(child))
                        why = frozen.get(vid, f"died (exit code {child.returncode})")
                        if ground is not None:
                            ground.land(vid, why)
                        watched.remove(child)
                        log.warning(f"{died(child)}; the others follow on_vehicle_lost = {policy}")
                    elif failed(child):
                        start.cancel()
                        for vid, c in agents.items():
                            if not c.running() and c.returncode != 0:
                                why = frozen.get(vid, f"died (exit code {c.returncode})")
                                ground.land(vid, why)
                        silent = await abort_and_land(bus, sender, command_key, watch, sup,
                                                      interrupts, ground)  # fmt: skip
                        raise CpfError(f"during the flight: {died(child)}; ABORT sent" + (
                            f", never acknowledged by vehicles {silent}" if silent else ""))
                elif what == "stop":
                    log.warning("interrupted; landing every vehicle")
                    break
                else:
                    raise CpfError("the flight did not end in time; landing every vehicle")
            start.cancel()
            if lost_agents:
                raise CpfError(f"during the flight: {'; '.join(lost_agents)}")
            if not args.quiet and not stop.is_set():
                codes = ", ".join(f"{v}:{c.returncode}" for v, c in agents.items())
                log.info(f"every agent finished (exit codes {codes})")
        finally:
            for task in tasks:
                task.cancel()
            ended = await asyncio.gather(*tasks, return_exceptions=True)
            for task, exc in zip(tasks, ended, strict=True):  # a failure is logged, not lost
                if isinstance(exc, Exception):
                    log.warning(f"{task.get_name()} failed: {type(exc).__name__}: {exc}")
            if bus is not None:
                bus.close()
            telemetry: dict[int, str] = {}

            async def agents_gone() -> None:  # before the simulator is stopped
                if ground is not None:
                    await ground.sweep(agents, interrupts.hurry)
                    telemetry.update(ground.telemetry())

            # Signals stay handled until every child is gone; a second one hurries this up.
            await sup.stop_all(LAND_WAIT_S, interrupts.hurry, agents_gone=agents_gone)
            if listeners is not None:
                listeners.close()
            if ground is not None:
                ground.close()
            result = {
                "wall_time_s": time.monotonic() - wall0,
                "homes": {vid: heard_home(h) for vid, h in heard.items()},
                "exit_codes": {vid: c.returncode for vid, c in agents.items()},
                "pids": sup.pids(),
                "interrupted": stop.is_set(),
                "last_phases": watch.waiting(),
                "telemetry": telemetry,
                "orphans": {} if ground is None else ground.results,
            }
            if record is not None:
                record.update(result)
    return result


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
        if (lead := start_lead_warning(mission, args.start_in_s)) is not None:
            log.warning(lead)
        return fly_and_report(args, mission, out, plan, fly_fleet)
