"""`cpf fleet MISSION --sim --out DIR`: a whole mission flown by real processes on one machine.

What a user would otherwise do in eight terminals: a `cpf router` on a free loopback TCP port,
the bundled simulator (`cpf sim`) with one vehicle per mission vehicle spawned under its staging
point, each with its own home, on a block of free UDP ports, and one `cpf agent` per vehicle
(client sessions to the router, a fresh pre-shared key, agent files written into DIR/agents).
It waits until every vehicle is READY, publishes START (epoch `--start-in` seconds ahead,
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
import json
import math
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from agent.netutil import free_tcp_port, free_udp_block
from protocol.errors import ConfigError, CpfError

CPF = [sys.executable, "-m", "agent.cli"]
START_IN_MAX_S = 60.0
LAND_WAIT_S = 60.0  # how long the agents get to hold and land before they are stopped
ESCALATE_WAIT_S = 5.0  # after a second Ctrl-C: SIGTERM to every child, SIGKILL after this
RUN_FILES = ("summary.json", "flight-*.csv", "events-*.jsonl", "*.png", "agents", "logs")


def phase_name(code: int | None) -> str:
    """The agent's lifecycle phase for the state code its STATUS carries ("-" if unknown)."""
    from agent.runtime.agent import Phase

    try:
        return Phase(code).name
    except ValueError:
        return "-"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission file (TOML)")
    parser.add_argument("--sim", action="store_true", help="fly the bundled simulator")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (recorded)")
    parser.add_argument("--start-in", type=float, default=3.0, help="START epoch lead, s")
    parser.add_argument("--ready-timeout", type=float, default=180.0, help="s until all READY")
    parser.add_argument("--no-auth", action="store_true", help="do not authenticate messages")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument(
        "--force", action="store_true", help="move a previous run in --out aside and fly anyway"
    )


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path


@dataclass
class Processes:
    """Every process the fleet started, stopped by PID in reverse order of importance."""

    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def start(self, name: str, argv: list[str]) -> Child:
        path = self.log_dir / f"{name}.log"
        with path.open("wb") as log:
            proc = subprocess.Popen(
                argv,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        child = Child(name, proc, path)
        self.children.append(child)
        return child

    def pids(self) -> list[int]:
        return [c.proc.pid for c in self.children]

    def agents(self) -> list[Child]:
        return [c for c in self.children if c.name.startswith("agent-")]

    @staticmethod
    def _signal(child: Child, sig: int) -> None:
        if child.proc.poll() is None:
            try:
                child.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def _wait(self, children: list[Child], timeout_s: float, hurry: threading.Event) -> bool:
        """Wait until `children` are gone; False if `timeout_s` passed or `hurry` was set."""
        deadline = time.monotonic() + timeout_s
        while any(c.proc.poll() is None for c in children):
            if hurry.is_set() or time.monotonic() >= deadline:
                return False
            time.sleep(0.05)
        return True

    def stop_all(
        self, agent_timeout_s: float = LAND_WAIT_S, hurry: threading.Event | None = None
    ) -> None:
        """Agents first (SIGTERM: they hold and land while the simulator still runs; up to
        `agent_timeout_s`), then the rest. Once `hurry` is set (a second Ctrl-C) nobody waits
        for a landing any more: SIGTERM to every child, SIGKILL to whoever is left after
        ESCALATE_WAIT_S. Returns when every child is gone."""
        hurry = hurry or threading.Event()
        agents = self.agents()
        for child in agents:
            self._signal(child, signal.SIGTERM)
        if self._wait(agents, agent_timeout_s, hurry):
            rest = [c for c in reversed(self.children) if c not in agents]
            for child in rest:
                self._signal(child, signal.SIGTERM)
            if self._wait(rest, 10.0, hurry):
                return
        for child in self.children:
            self._signal(child, signal.SIGTERM)
        self._wait(self.children, ESCALATE_WAIT_S, threading.Event())
        for child in self.children:
            self._signal(child, signal.SIGKILL)
        for child in self.children:
            child.proc.wait()


def _tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join("    " + line for line in text[-lines:])


async def wait_for_line(child: Child, needle: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = child.log_path.read_text(errors="replace")
        for line in text.splitlines():
            if needle in line:
                return line
        if child.proc.poll() is not None:
            raise CpfError(
                f"{child.name} exited with {child.proc.returncode}:\n{_tail(child.log_path)}"
            )
        await asyncio.sleep(0.1)
    raise CpfError(f"{child.name} did not say {needle!r} within {timeout_s:g} s")


class LogTail:
    """The last complete row of a growing flight-<id>.csv, read without blocking the writer."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.header: list[str] | None = None

    def last(self) -> dict[str, float] | None:
        try:
            with self.path.open("rb") as f:
                if self.header is None:
                    self.header = f.readline().decode().strip().split(",")
                f.seek(0, os.SEEK_END)
                size = f.tell()
                f.seek(max(0, size - 8192))
                chunk = f.read().decode(errors="replace")
        except OSError:
            return None
        rows = [r for r in chunk.split("\n")[:-1] if r and not r.startswith("t_s")]
        if not rows or self.header is None:
            return None
        cells = rows[-1].split(",")
        if len(cells) != len(self.header):
            return None
        try:
            return {k: float(v) for k, v in zip(self.header, cells, strict=True)}
        except ValueError:
            return None


def fleet_file(mission, base_port: int, gcs_port: int, seed: int, vehicles=None) -> str:
    """The simulator's fleet file: one vehicle per mission vehicle (or per id in `vehicles`),
    on the ground under its staging point (so staging is a vertical climb), system id =
    vehicle id; the k-th vehicle of the file talks to UDP base_port + k."""
    from agent.core.bezier import Bezier

    o = mission.origin
    lines = [
        "[sim]",
        f"seed = {seed}",
        f"origin = {{ lat_deg = {o.lat_deg!r}, lon_deg = {o.lon_deg!r}, alt_m = {o.alt_m!r} }}",
        'bind = "127.0.0.1"',
        f"offboard_base_port = {base_port}",
        f"gcs_port = {gcs_port}",
        "",
    ]
    for v in mission.vehicles:
        if vehicles is not None and v.id not in vehicles:
            continue
        start = Bezier(v.control_points_enu_m, mission.duration_s).position(0.0)
        e = float(start[0] + v.initial_offset_enu_m[0])
        n = float(start[1] + v.initial_offset_enu_m[1])
        lines += ["[[vehicles]]", f"sysid = {v.id}", f"offset_enu_m = [{e!r}, {n!r}, 0.0]", ""]
    return "\n".join(lines)


def agent_file(
    mission_path: Path, vid: int, port: int, router: str, key: Path | None, out: Path
) -> str:
    lines = [
        "# Written by cpf fleet.",
        "[agent]",
        f"vehicle_id = {vid}",
        f"mission = {json.dumps(str(mission_path))}",
        f'mavsdk_url = "udpin://127.0.0.1:{port}"',
        f"log_dir = {json.dumps(str(out))}",
    ]
    if key is not None:
        lines.append(f"key_file = {json.dumps(str(key))}")
    lines += ["", "[zenoh]", 'mode = "client"', f'connect = ["{router}"]', ""]
    return "\n".join(lines)


def _progress_line(mission, phases: dict[int, int], tails: dict[int, LogTail]) -> str:
    from agent.core.pace import PaceSchedule

    pace = PaceSchedule.from_spec(mission.pace)
    parts = []
    for vid in mission.ids:
        phase = phase_name(phases.get(vid))
        row = tails[vid].last()
        if row is None or phase not in ("COORDINATING", "ARRIVED"):
            parts.append(f"{vid}:{phase}")
            continue
        if row.get("arrived", 0.0) > 0.5:
            parts.append(f"{vid}:{phase} γ=t_f (arrived) tx={int(row.get('tx_messages', 0))}")
            continue
        d_rate = row["gamma_dot"] - pace.rate(row["t_s"])
        parts.append(
            f"{vid}:{phase} γ={row['gamma']:.2f} γ̇−γ̇d={d_rate:+.3f} "
            f"ePF={row['e_pf_m']:.2f}m tx={int(row.get('tx_messages', math.nan))}"
        )
    return " | ".join(parts)


class Progress:
    """When to print a progress line: whenever a vehicle's phase changes, and every
    `every_s` seconds while some vehicle is COORDINATING; never just because time passed
    while everyone sits in one phase (a plain terminal and a CI log stay readable)."""

    def __init__(self, every_s: float = 3.0) -> None:
        self.every_s = every_s
        self.last_phases: dict[int, int] | None = None
        self.last_t_s = -math.inf

    def due(self, phases: dict[int, int], now_s: float) -> bool:
        from agent.runtime.agent import Phase

        changed = phases != self.last_phases
        coordinating = any(code == Phase.COORDINATING for code in phases.values())
        if changed or (coordinating and now_s - self.last_t_s >= self.every_s):
            self.last_phases = dict(phases)
            self.last_t_s = now_s
            return True
        return False


@dataclass(frozen=True)
class Plan:
    """Key and output directories of one fleet run, prepared before any process starts."""

    fleet_path: Path
    gcs_port: int
    key: bytes | None
    key_path: Path | None


def previous_run(out: Path) -> list[Path]:
    """What a previous fleet (or simulate) run left in `out`: summary, logs, figures."""
    found: set[Path] = set()
    for pattern in RUN_FILES:
        found.update(out.glob(pattern))
    return sorted(found)


def prepare(args: argparse.Namespace, mission, out: Path) -> Plan:
    """Directories and key of a fresh run in `out`. A previous run there is never deleted:
    without --force it is refused (a failed run must not look finished thanks to an old
    summary.json), with --force it is moved into out/previous-<UTC time>/ and that is said."""
    old = previous_run(out)
    if old:
        names = ", ".join(p.name for p in old[:4]) + (", ..." if len(old) > 4 else "")
        if not args.force:
            raise ConfigError(
                f"--out {out}: holds a previous run ({names}); give a new directory, "
                "or --force to move the old run aside"
            )
        aside = out / time.strftime("previous-%Y%m%dT%H%M%SZ", time.gmtime())
        n = 1
        while aside.exists():
            n += 1
            aside = aside.with_name(aside.name.split("+")[0] + f"+{n}")
        aside.mkdir()
        for path in old:
            path.rename(aside / path.name)
        print(f"cpf fleet: moved the previous run in {out} ({names}) to {aside}", flush=True)
    (out / "agents").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    key = key_path = None
    if not args.no_auth:
        key = secrets.token_bytes(32)
        key_path = out / "agents" / "mission.key"
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(key.hex() + "\n")
    return Plan(out / "agents" / "fleet.toml", free_udp_block(1), key, key_path)


_PORT_TAKEN = ("Address already in use", "cannot open the simulator's sockets")


async def _start_retrying(procs: Processes, name: str, make_argv, ready: str, timeout_s: float):
    """Start a child on ports picked just now; if another process took them in the meantime
    (free ports are only free when asked), pick new ones and try again."""
    for attempt in range(5):
        argv, detail = make_argv()
        child = procs.start(name, argv)
        try:
            await wait_for_line(child, ready, timeout_s)
            return child, detail
        except CpfError as exc:
            if attempt == 4 or not any(t in str(exc) for t in _PORT_TAKEN):
                raise
            procs.children.remove(child)
    raise AssertionError("unreachable")


async def start_router(procs: Processes) -> tuple[Child, str]:
    """A `cpf router` on a free loopback TCP port; returns it and its endpoint."""

    def argv():
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        return [*CPF, "router", "--listen", endpoint], endpoint

    return await _start_retrying(procs, "router", argv, "listening", 30)


async def start_sim(
    procs: Processes,
    mission,
    fleet_path: Path,
    gcs_port: int,
    seed: int,
    vehicles=None,
    extra: tuple[str, ...] = (),
) -> tuple[Child, int]:
    """The bundled simulator for `mission` on a free block of UDP ports; returns it and the
    first port (vehicle k of the fleet file talks to first + k). `extra`: more `cpf sim`
    arguments (e.g. a control port for tests)."""
    count = len(vehicles) if vehicles is not None else len(mission.vehicles)

    def argv():
        base = free_udp_block(count)
        fleet_path.write_text(fleet_file(mission, base, gcs_port, seed, vehicles))
        return [*CPF, "sim", "--fleet", str(fleet_path), *extra], base

    return await _start_retrying(procs, "sim", argv, "sim ready", 60)


class Interrupts:
    """SIGINT/SIGTERM for the whole life of a fleet, until every child is gone: the first
    asks for a landing (`stop`), a second one no longer waits for it (`hurry`)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.stop = asyncio.Event()
        self.hurry = threading.Event()
        self.count = 0

    def __enter__(self) -> Interrupts:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.loop.add_signal_handler(sig, self._on_signal)
        return self

    def __exit__(self, *exc) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.loop.remove_signal_handler(sig)

    def _on_signal(self) -> None:
        self.count += 1
        if self.count == 1:
            self.stop.set()
        elif not self.hurry.is_set():
            self.hurry.set()
            print(
                "cpf fleet: second interrupt; no longer waiting for the landing: SIGTERM to "
                f"every process, SIGKILL after {ESCALATE_WAIT_S:g} s",
                flush=True,
            )


def _died(child: Child) -> str:
    return f"{child.name} (pid {child.proc.pid}) exited with {child.proc.returncode}"


async def fly_fleet(args: argparse.Namespace, mission, out: Path, plan: Plan) -> dict:
    from agent.runtime.agent import Phase
    from agent.runtime.bus import ZenohBus, ZenohSettings
    from agent.runtime.clock import WallClock
    from protocol import keys
    from protocol.wire import OPERATOR_ID, Kind, Receiver, Sender

    wall0 = time.monotonic()
    key = plan.key
    n = len(mission.vehicles)
    procs = Processes(out / "logs")
    exit_codes: dict[int, int | None] = {}
    bus = None
    sender = Sender(mission.mission_id, OPERATOR_ID, key=key)
    with Interrupts(asyncio.get_running_loop()) as interrupts:
        stop = interrupts.stop
        try:
            _, router = await start_router(procs)
            _, base = await start_sim(procs, mission, plan.fleet_path, plan.gcs_port, args.seed)
            agents = {}
            for k, vid in enumerate(mission.ids):
                path = out / "agents" / f"agent-{vid}.toml"
                path.write_text(
                    agent_file(args.mission.resolve(), vid, base + k, router, plan.key_path, out)
                )
                agents[vid] = procs.start(f"agent-{vid}", [*CPF, "agent", "--config", str(path)])
            print(
                f"cpf fleet: router {router}, simulator on UDP {base}..{base + n - 1}, "
                f"{n} agents (pids {', '.join(str(c.proc.pid) for c in agents.values())})",
                flush=True,
            )
            bus = ZenohBus(ZenohSettings(mode="client", connect=(router,)))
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
                    print("cpf fleet: " + _progress_line(mission, phases, tails), flush=True)

            def failed_child() -> Child | None:
                """The simulator or router gone, or an agent gone with a failure code (an
                agent that landed and finished exits 0 while the others may still land)."""
                for child in procs.children:
                    code = child.proc.poll()
                    if code is not None and (not child.name.startswith("agent-") or code != 0):
                        return child
                return None

            deadline = time.monotonic() + args.ready_timeout
            while not all(phases.get(v) == Phase.READY for v in mission.ids):
                dead = failed_child() or next(
                    (c for c in agents.values() if c.proc.poll() is not None), None
                )
                if dead is not None:
                    raise CpfError(f"before START: {_died(dead)}")
                if stop.is_set():
                    raise CpfError("interrupted before START")
                if time.monotonic() > deadline:
                    waiting = {v: phase_name(phases.get(v)) for v in mission.ids}
                    raise CpfError(
                        f"not every vehicle READY within {args.ready_timeout:g} s: {waiting}"
                    )
                show()
                await asyncio.sleep(0.1)

            epoch = WallClock().wall_s() + args.start_in
            print(
                f"cpf fleet: all READY; START at epoch {epoch:.3f} (in {args.start_in:g} s)",
                flush=True,
            )
            repeat_until = time.monotonic() + min(args.start_in, 2.0)
            flight_deadline = time.monotonic() + args.start_in + 2 * mission.duration_s + 120.0
            while any(c.proc.poll() is None for c in agents.values()):
                now = time.monotonic()
                if now < repeat_until:
                    bus.publish(keys.cmd(mission.mission_id), sender.encode(Kind.START, epoch))
                dead = failed_child()
                if dead is not None:
                    landed = await abort_and_land(bus, sender, mission, procs, interrupts)
                    raise CpfError(
                        f"during the flight: {_died(dead)}; ABORT sent, "
                        + ("the others landed" if landed else "the others were stopped")
                    )
                if stop.is_set():
                    print("cpf fleet: interrupted; landing every vehicle", flush=True)
                    break
                if now > flight_deadline:
                    raise CpfError("the flight did not end in time; landing every vehicle")
                show()
                await asyncio.sleep(0.1)
            if not args.quiet and not stop.is_set():
                codes = ", ".join(f"{v}:{c.proc.returncode}" for v, c in agents.items())
                print(f"cpf fleet: every agent finished (exit codes {codes})", flush=True)
        finally:
            if bus is not None:
                bus.close()
            # Signals stay handled until every child is gone; a second one hurries this up.
            await asyncio.to_thread(procs.stop_all, LAND_WAIT_S, interrupts.hurry)
            for child in procs.agents():
                exit_codes[int(child.name.split("-")[1])] = child.proc.returncode
    return {
        "wall_time_s": time.monotonic() - wall0,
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

    print("cpf fleet: a process failed; ABORT sent, waiting for the vehicles to land", flush=True)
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
    from agent.report import write_report
    from protocol.mission import load_mission

    if not args.sim:
        raise ConfigError(
            "cpf fleet flies the bundled simulator only (--sim); in the field run "
            "`cpf agent --config FILE` on each vehicle and `cpf mission start`"
        )
    if not 0.0 < args.start_in <= START_IN_MAX_S:
        raise ConfigError(
            f"--start-in {args.start_in:g}: give the START lead in seconds, "
            f"more than 0 and at most {START_IN_MAX_S:g}"
        )
    mission = load_mission(args.mission)
    out = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror})") from None
    try:
        result = asyncio.run(fly_fleet(args, mission, out, prepare(args, mission, out)))
    except ConfigError:
        raise
    except CpfError as exc:
        print(f"cpf fleet: failed: {exc}", file=sys.stderr, flush=True)
        print(
            f"cpf fleet: every process it started is stopped; logs in {out / 'logs'}",
            file=sys.stderr,
        )
        return 1
    codes = result["exit_codes"]
    missing = [v for v in mission.ids if not (out / f"flight-{v}.csv").is_file()]
    if missing:
        print(
            f"cpf fleet: no flight log from vehicles {missing}; see {out / 'logs'}", file=sys.stderr
        )
        return 1
    summary = write_report(
        mission,
        out,
        wall_time_s=result["wall_time_s"],
        figures=not args.no_figures,
        extra={
            "runner": "cpf fleet --sim",
            "seed": args.seed,
            "authenticated": not args.no_auth,
            "agent_exit_codes": [codes.get(v) for v in mission.ids],
            "pids": result["pids"],
        },
    )
    print(
        f"cpf fleet: arrival mean {summary['arrival_mean_s']} s, spread "
        f"{summary['arrival_spread_s']} s, message ratio {summary['message_ratio']}, "
        f"min separation {summary['min_separation_m']} m",
        flush=True,
    )
    print(f"cpf fleet: report in {out}", flush=True)
    ok = all(codes.get(v) == 0 for v in mission.ids) and not result["interrupted"]
    return 0 if ok else 1
