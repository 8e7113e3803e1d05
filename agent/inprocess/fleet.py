"""`cpf fleet MISSION --in-process --out DIR`: the whole fleet in one process, on virtual time.

The real `Agent` of every vehicle (`agent.runtime.agent`, constructed as `cpf agent` does, from
the agent file `cpf fleet --sim` writes for it), each with an in-process vehicle link
(`agent.inprocess.link`: the bundled simulator's vehicle, its physics and PX4 behaviour) and
a bus of one in-memory network (`agent.runtime.membus`, seeded loss and delay), plus the
operator `cpf fleet` is (waits for every READY, sends START `start_in_s` ahead and repeats it
for up to 2 s), all on one virtual-time event loop (`agent.inprocess.loop`). It writes what
`cpf fleet --sim` writes: DIR/agents (fleet file, agent files, key), flight-<id>.csv and
events-<id>.jsonl, the simulator's ground truth sim-truth.csv, and the report
(`agent.report.write_report`: summary.json, figures).

`InProcessFleet` is the same run for tests: build it, reach its `world`, `links`, `agents`
and `operator` bus, add coroutines of your own (faults at chosen phases), run it. Faults of
the fleet itself: `kill(vid)` (kill -9 of one agent), `freeze(vid, seconds)` (SIGSTOP, then
SIGCONT: each agent has its own clock, whose sleeps all wait out the pause) and
`fail_router()` (every bus hears only itself from then on); `restart(vid)` starts a new agent
for a killed one (`cpf agent` run again with the same files: a new bus, link and clock, the
same event log appended to), which `run` waits for too.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import signal
import threading
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent import logs
from agent.inprocess.link import InProcessVehicle
from agent.inprocess.loop import DEFAULT_EPOCH_WALL_S, VirtualClock, VirtualTimeLoop
from agent.inprocess.watchdog import VirtualWatchdog
from agent.inprocess.world import World
from agent.runtime.config import AgentConfig
from agent.runtime.membus import MemoryBus, MemoryNetwork
from protocol import keys
from protocol.wire import OPERATOR_ID, Kind, Receiver, Sender
from sim.config import FleetConfig

log = logs.get("fleet")


class AgentClock(VirtualClock):
    """One agent's clock: every sleep ends no earlier than `paused_until` (`freeze`)."""

    paused_until = float("-inf")

    async def sleep(self, seconds: float) -> None:
        await super().sleep(seconds)
        if self.paused_until > self.loop.time():  # only while frozen: saves a coroutine a sleep
            await self._held()

    async def sleep_until(self, monotonic_s: float) -> None:
        await super().sleep_until(monotonic_s)
        if self.paused_until > self.loop.time():
            await self._held()

    async def _held(self) -> None:
        while (left := self.paused_until - self.loop.time()) > 0:  # noqa: ASYNC110
            await asyncio.sleep(left)  # (the pause may be extended meanwhile)


TRUTH_RATE_HZ = 20.0  # as `cpf fleet --sim` asks the simulator (--log-rate 20)


@dataclass(frozen=True)
class Options:
    seed: int = 0
    loss: float = 0.0
    delay_s: float = 0.0
    start_in_s: float = 3.0
    ready_timeout_s: float = 180.0
    epoch_wall_s: float = DEFAULT_EPOCH_WALL_S
    auto_start: bool = False  # the agents' --auto-start (the operator then sends no START)
    operator: bool = True  # the fleet's operator: START once every vehicle is READY
    # Only these vehicles of the mission fly (None: all): the others' agents never start and
    # their vehicles are not simulated, as when a test runs some of a mission's agents.
    vehicles: tuple[int, ...] | None = None
    echo: bool = False  # agent events also through `logging` (as `cpf agent` prints them)
    # Each agent's config as the fleet wrote it → the config it flies (tests change limits).
    configure: Callable[[AgentConfig], AgentConfig] | None = field(default=None, compare=False)
    # The simulator's fleet as the fleet file gives it → the one flown (wind, faults).
    adjust_fleet: Callable[[FleetConfig], FleetConfig] | None = field(default=None,
                                                                      compare=False)


@dataclass
class Result:
    exit_codes: dict[int, int | None]
    virtual_s: float  # virtual time from the first heartbeat to the last agent's exit
    wall_s: float
    ready: bool  # every vehicle READY and START sent
    start_epoch_s: float | None
    blocked_worst_s: float
    blocked_by: str
    interrupted: bool = False  # SIGINT/SIGTERM: every agent was told to hold and land


class InProcessFleet:
    """Every agent, vehicle and bus of a mission on one `VirtualTimeLoop` (module docstring)."""

    def __init__(self, mission, mission_path: Path, out: Path, loop: VirtualTimeLoop,
                 options: Options | None = None, key: bytes | None = None,
                 key_path: Path | None = None) -> None:  # fmt: skip
        from agent.fleetdir import agent_file, fleet_file
        from agent.runtime.agent import Agent
        from agent.runtime.cli import events_path
        from agent.runtime.config import load_agent_config
        from agent.runtime.events import EventLog
        from protocol.mission import load_toml
        from sim.config import fleet_from_doc

        self.mission = mission
        self.out = out
        self.loop = loop
        self.opts = opts = options or Options()
        self.clock = VirtualClock(loop, opts.epoch_wall_s)
        (out / "agents").mkdir(parents=True, exist_ok=True)
        fleet_path = out / "agents" / "fleet.toml"
        fleet_path.write_text(fleet_file(mission, 14540, 14550, opts.seed))
        cfg = fleet_from_doc(load_toml(fleet_path.read_bytes(), str(fleet_path)), str(fleet_path))
        self.ids = tuple(mission.ids if opts.vehicles is None else opts.vehicles)
        if unknown := set(self.ids) - set(mission.ids):
            raise ValueError(f"vehicles {sorted(unknown)} are not in mission {mission.name!r}")
        cfg = dataclasses.replace(cfg, vehicles=tuple(v for v in cfg.vehicles
                                                      if v.sysid in self.ids))  # fmt: skip
        if opts.adjust_fleet is not None:
            cfg = opts.adjust_fleet(cfg)
        from agent.report import TRUTH_FILE

        self._truth = (out / TRUTH_FILE).open("w", newline="")
        self.world = World(cfg, loop, self._truth, TRUTH_RATE_HZ)
        self.network = MemoryNetwork(opts.loss, opts.delay_s, opts.seed)
        self.links: dict[int, InProcessVehicle] = {}
        self.buses: dict[int, MemoryBus] = {}
        self.agents: dict[int, Any] = {}
        self.clocks: dict[int, AgentClock] = {}
        self.tasks: dict[int, asyncio.Task] = {}
        self._events: list[EventLog] = []
        self._make_agent: dict[int, Callable[..., Any]] = {}  # a new agent, as first built
        for k, vid in enumerate(mission.ids):
            if vid not in self.ids:
                continue
            path = out / "agents" / f"agent-{vid}.toml"
            text = agent_file(mission_path.resolve(), vid, 14540 + k, "tcp/127.0.0.1:7447",
                              key_path, out.resolve())  # fmt: skip
            path.write_text(text.replace("# Written by cpf fleet.",
                                         "# Written by cpf fleet --in-process (the MAVSDK URL "
                                         "and [zenoh] are not used in process)."))  # fmt: skip
            config = load_agent_config(path)
            if opts.configure is not None:
                config = opts.configure(config)

            def make(vid: int = vid, config: AgentConfig = config,
                     edit: Callable[[AgentConfig], AgentConfig] | None = None) -> Any:
                config = config if edit is None else edit(config)
                events = EventLog(events_path(config.log_dir, vid), vid, echo=opts.echo,
                                  clock=self.clock)  # fmt: skip
                self._events.append(events)
                self.links[vid] = link = InProcessVehicle(self.world, vid, self.clock)
                self.buses[vid] = bus = self.network.bus(loop)
                self.clocks[vid] = agent_clock = AgentClock(loop, opts.epoch_wall_s)
                self.agents[vid] = Agent(config, mission, link, bus, agent_clock, events,
                                         key=key, auto_start=opts.auto_start,
                                         tuning=config.flight,
                                         watchdog_factory=VirtualWatchdog)  # fmt: skip
                return self.agents[vid]

            self._make_agent[vid] = make
            make()
        self.operator = self.network.bus(loop)
        self.sender = Sender(mission.mission_id, OPERATOR_ID, key=key)
        self._rx = Receiver(mission.mission_id, key=key)
        self.phases: dict[int, int] = {}
        self.operator.subscribe(keys.all_status(mission.mission_id), self._on_status)
        self.start_epoch_s: float | None = None
        self.interrupted = False

    def _on_status(self, key: str, payload: bytes) -> None:
        from protocol.lifecycle import Phase

        m = self._rx.accept(payload)
        if m is not None:
            self.phases[m.sender] = Phase.READY if m.kind is Kind.READY else m.state_code

    def command(self, kind: Kind, t_s: float) -> None:
        """The operator publishes START (epoch `t_s`) or ABORT on the mission's command key."""
        self.operator.publish(keys.cmd(self.mission.mission_id), self.sender.encode(kind, t_s))

    async def _operate(self, tasks: list[asyncio.Task]) -> bool:
        """`cpf fleet`'s operator: every READY, then START `start_in_s` ahead, repeated."""
        from protocol.lifecycle import Phase

        deadline = self.loop.time() + self.opts.ready_timeout_s
        while not all(self.phases.get(v) == Phase.READY for v in self.ids):
            if self.loop.time() > deadline or any(t.done() for t in tasks):
                return False
            await asyncio.sleep(0.1)
        self.start_epoch_s = epoch = self.clock.wall_s() + self.opts.start_in_s
        log.info(f"all READY at {self.loop.time():.2f} s (virtual); START at epoch {epoch:.3f} "
                 f"(in {self.opts.start_in_s:g} s)")  # fmt: skip
        repeat_until = self.loop.time() + min(self.opts.start_in_s, 2.0)
        while self.loop.time() < repeat_until:
            self.command(Kind.START, epoch)
            await asyncio.sleep(0.1)
        return True

    async def run(self, *extra: Coroutine[Any, Any, Any]) -> Result:
        """Fly until every agent has finished; `extra`: coroutines run alongside (cancelled
        when the agents are done)."""
        wall0 = time.perf_counter()
        t0 = self.loop.time()
        signals = self._handle_signals()
        try:
            self.tasks = {v: asyncio.create_task(a.run(), name=f"agent-{v}")
                          for v, a in self.agents.items()}  # fmt: skip
            tasks = list(self.tasks.values())
            side = [asyncio.create_task(c) for c in extra]
            operator = None
            if self.opts.operator:
                operator = asyncio.create_task(self._operate(tasks), name="operator")
            codes = await self._wait_agents()
            ready = False
            if operator is not None:
                if not operator.done():
                    operator.cancel()
                done = await asyncio.gather(operator, return_exceptions=True)
                ready = done[0] is True
            for task in side:
                task.cancel()
            await asyncio.gather(*side, return_exceptions=True)
            for link in self.links.values():
                await link.close()
        finally:
            for sig in signals:
                self.loop.remove_signal_handler(sig)
        self.close()
        exit_codes = {v: (c if isinstance(c, int) else None)
                      for v, c in zip(self.agents, codes, strict=True)}  # fmt: skip
        log.info(f"every agent finished at {self.loop.time():.2f} s (virtual), exit codes "
                 + ", ".join(f"{v}:{c}" for v, c in exit_codes.items()))  # fmt: skip
        for v, c in zip(self.agents, codes, strict=True):
            if isinstance(c, BaseException):
                log.error(f"agent {v} raised {type(c).__name__}: {c}")
        b = self.loop.blocking
        return Result(exit_codes, self.loop.time() - t0, time.perf_counter() - wall0, ready,
                      self.start_epoch_s, b.worst_s, b.worst, self.interrupted)  # fmt: skip

    async def _wait_agents(self) -> list[Any]:
        """Every agent's result (exit code or exception), restarted ones' last."""
        while not all(t.done() for t in self.tasks.values()):
            await asyncio.gather(*self.tasks.values(), return_exceptions=True)
        return [None if t.cancelled() else (t.exception() or t.result())
                for t in self.tasks.values()]  # fmt: skip

    def restart(self, vid: int,
                configure: Callable[[AgentConfig], AgentConfig] | None = None) -> None:
        """A new agent for vehicle `vid` (killed before), flying from where it is; `configure`:
        its agent file edited before the restart."""
        if not self.tasks[vid].done():
            raise RuntimeError(f"agent {vid} is still running: kill it first")
        agent = self._make_agent[vid](edit=configure)
        self.tasks[vid] = asyncio.create_task(agent.run(), name=f"agent-{vid}-restarted")

    def kill(self, vid: int) -> None:
        """kill -9 of agent `vid`: its bus goes (and its liveliness token), its vehicle link
        is cut (the simulator's offboard-loss failsafe acts), its task is cancelled."""
        self.buses[vid].close()
        self.links[vid].cut()
        self.tasks[vid].cancel()

    def freeze(self, vid: int, seconds: float) -> None:
        """SIGSTOP agent `vid` for `seconds`, then SIGCONT: none of its sleeps ends before
        then (its bus callbacks still run: deliveries queue, as in the kernel)."""
        self.clocks[vid].paused_until = self.loop.time() + seconds

    def fail_router(self) -> None:
        """kill -9 of the router: every bus hears only itself from now on."""
        self.network.fail_router()

    def _handle_signals(self) -> list[signal.Signals]:
        """Ctrl-C / SIGTERM as `cpf fleet` handles them: every agent holds and lands (a
        second one stops waiting for touchdown). Only on the main thread."""
        if threading.current_thread() is not threading.main_thread():
            return []
        sigs = [signal.SIGINT, signal.SIGTERM]
        for sig in sigs:
            self.loop.add_signal_handler(sig, self._interrupt, sig.name)
        return sigs

    def _interrupt(self, name: str) -> None:
        if not self.interrupted:
            log.warning("interrupted; landing every vehicle")
        self.interrupted = True
        for agent in self.agents.values():
            agent.request_stop(name)

    def close(self) -> None:
        self.world.close()
        for link in self.links.values():
            link._stop_stream()
        for bus in (*self.buses.values(), self.operator):
            bus.close()
        for events in self._events:
            events.close()
        if not self._truth.closed:
            self._truth.close()


def fly(mission, mission_path: Path, out: Path, options: Options | None = None,
        key: bytes | None = None, key_path: Path | None = None) -> Result:  # fmt: skip
    """Build and fly the in-process fleet on a fresh virtual-time loop."""
    loop = VirtualTimeLoop()
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(mission, mission_path, out, loop, options, key, key_path)
        return runner.run(fleet.run())


def run(args: argparse.Namespace) -> int:
    """`cpf fleet MISSION --in-process --out DIR` (options checked by `agent.fleetopts`)."""
    from agent.fleetdir import prepare
    from agent.fleetopts import start_lead_warning
    from protocol.errors import ConfigError
    from protocol.mission import load_mission

    mission = load_mission(args.mission)
    out = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror})") from None
    plan = prepare(replace_args(args), mission, out)
    opts = Options(seed=args.seed, loss=args.loss, delay_s=args.delay_s,
                   start_in_s=args.start_in_s, ready_timeout_s=args.ready_timeout_s)  # fmt: skip
    with logs.json_lines(out / "logs" / "fleet.jsonl"):
        log.info(f"{len(mission.ids)} agents in process on virtual time "
                 f"(seed {opts.seed}, loss {opts.loss:g}, delay {opts.delay_s:g} s)")  # fmt: skip
        if (lead := start_lead_warning(mission, args.start_in_s)) is not None:
            log.warning(lead)
        result = fly(mission, args.mission, out, opts, plan.key, plan.key_path)
        missing = [v for v in mission.ids if not (out / f"flight-{v}.csv").is_file()]
        if missing:
            log.error(f"no flight log from vehicles {missing}; see the events in {out}")
            return 1
        try:
            summary = report(mission, out, result, opts, plan.key is not None, args.no_figures)
        except ConfigError as exc:
            if not result.interrupted:
                raise
            log.error(f"interrupted; every agent has finished, no report: {exc}")
            return 1
        log.info(
            f"arrival mean {summary['arrival_mean_s']} s, spread {summary['arrival_spread_s']} s,"
            f" message ratio {summary['message_ratio']}, min separation "
            f"{summary['min_separation_m']} m; {result.virtual_s:.1f} s of virtual time in "
            f"{result.wall_s:.1f} s ({result.virtual_s / max(result.wall_s, 1e-9):.1f}× real time)"
        )
        log.info(f"report in {out}")
        ok = result.ready and all(result.exit_codes.get(v) == 0 for v in mission.ids)
        return 0 if ok and not result.interrupted else 1


def report(mission, out: Path, result: Result, opts: Options, authenticated: bool,
           no_figures: bool) -> dict:  # fmt: skip
    """summary.json (and figures) as `cpf fleet --sim` writes them, with the run's figures."""
    from agent.report import write_report

    return write_report(
        mission, out, wall_time_s=result.wall_s, figures=not no_figures,
        extra={
            "runner": "cpf fleet --in-process", "seed": opts.seed, "loss": opts.loss,
            "delay_s": opts.delay_s, "virtual_time_s": round(result.virtual_s, 3),
            "speedup": round(result.virtual_s / max(result.wall_s, 1e-9), 1),
            "epoch_wall_s": opts.epoch_wall_s, "authenticated": authenticated,
            "tls": False, "agent_exit_codes": [result.exit_codes.get(v) for v in mission.ids],
            "loop_blocked_worst_ms": round(1000 * result.blocked_worst_s, 1),
            "loop_blocked_by": result.blocked_by,
        },
    )  # fmt: skip


def replace_args(args: argparse.Namespace) -> argparse.Namespace:
    """`prepare`'s view of the options: no TLS in process (no network to encrypt)."""
    return argparse.Namespace(**{**vars(args), "plain_tcp": True, "sitl": False})


__all__ = ["InProcessFleet", "Options", "Result", "fly", "run"]
