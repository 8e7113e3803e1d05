"""`cpf fleet MISSION --sim --out DIR`: a whole mission flown by real processes on one machine.

What a user would otherwise do in eight terminals: a `cpf router` on a free loopback TCP port,
the bundled simulator (`cpf sim`) with one vehicle per mission vehicle spawned under its staging
point, each with its own home, on a block of free UDP ports, and one `cpf agent` per vehicle
(client sessions to the router, a fresh pre-shared key, agent files written into DIR/agents).
It waits until every vehicle is READY, publishes START (epoch a few seconds ahead), prints a
progress line per vehicle every second (phase, γ, γ̇ − γ̇_d, e_PF, events sent), waits for
everyone to land, stops every process it started by PID — also on Ctrl-C, on SIGTERM and when
any part fails — and writes DIR/summary.json and the figures from the flight logs with
`agent.report.write_report`, exactly as `cpf simulate` does.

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
import time
from dataclasses import dataclass, field
from pathlib import Path

from agent.netutil import free_tcp_port, free_udp_block
from protocol.errors import ConfigError, CpfError

CPF = [sys.executable, "-m", "agent.cli"]
PHASES = {
    1: "CONNECT",
    2: "HEALTH",
    3: "ARM",
    4: "TAKEOFF",
    5: "STAGING",
    6: "READY",
    7: "COORDINATING",
    8: "ARRIVED",
    9: "LAND",
    10: "DONE",
    11: "ABORT",
}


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

    @staticmethod
    def stop(child: Child, timeout_s: float) -> int:
        proc = child.proc
        if proc.poll() is None:
            try:
                proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def stop_all(self, agent_timeout_s: float = 60.0) -> None:
        """Agents first (they hold and land while the simulator still runs), then the rest."""
        agents = [c for c in self.children if c.name.startswith("agent-")]
        for child in agents:
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + agent_timeout_s
        for child in agents:
            self.stop(child, max(0.1, deadline - time.monotonic()))
        for child in reversed(self.children):
            if child not in agents:
                self.stop(child, 10.0)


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
        phase = PHASES.get(phases.get(vid, 0), "-")
        row = tails[vid].last()
        if row is None:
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


@dataclass(frozen=True)
class Plan:
    """Key and output directories of one fleet run, prepared before any process starts."""

    fleet_path: Path
    gcs_port: int
    key: bytes | None
    key_path: Path | None


def prepare(args: argparse.Namespace, mission, out: Path) -> Plan:
    (out / "agents").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    for old in list(out.glob("flight-*.csv")) + list(out.glob("events-*.jsonl")):
        old.unlink()
    key = key_path = None
    if not args.no_auth:
        key = secrets.token_bytes(32)
        key_path = out / "agents" / "mission.key"
        key_path.write_text(key.hex() + "\n")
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
    procs: Processes, mission, fleet_path: Path, gcs_port: int, seed: int, vehicles=None
) -> tuple[Child, int]:
    """The bundled simulator for `mission` on a free block of UDP ports; returns it and the
    first port (vehicle k of the fleet file talks to first + k)."""
    count = len(vehicles) if vehicles is not None else len(mission.vehicles)

    def argv():
        base = free_udp_block(count)
        fleet_path.write_text(fleet_file(mission, base, gcs_port, seed, vehicles))
        return [*CPF, "sim", "--fleet", str(fleet_path)], base

    return await _start_retrying(procs, "sim", argv, "sim ready", 60)


async def fly_fleet(args: argparse.Namespace, mission, out: Path, plan: Plan) -> dict:
    from agent.runtime.bus import ZenohBus, ZenohSettings
    from agent.runtime.clock import WallClock
    from protocol import keys
    from protocol.wire import OPERATOR_ID, Kind, Receiver, Sender

    wall0 = time.monotonic()
    key = plan.key
    n = len(mission.vehicles)
    procs = Processes(out / "logs")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    exit_codes: dict[int, int | None] = {}
    bus = None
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
                phases[m.sender] = 6 if m.kind is Kind.READY else m.state_code

        bus.subscribe(keys.all_status(mission.mission_id), on_status)
        tails = {vid: LogTail(out / f"flight-{vid}.csv") for vid in mission.ids}

        def check_children() -> None:
            for child in procs.children:
                code = child.proc.poll()
                if code is not None and not child.name.startswith("agent-"):
                    raise CpfError(f"{child.name} exited with {code}:\n{_tail(child.log_path)}")

        deadline = time.monotonic() + args.ready_timeout
        next_line = 0.0
        while not all(phases.get(v) == 6 for v in mission.ids):
            check_children()
            for vid, child in agents.items():
                if child.proc.poll() is not None:
                    raise CpfError(
                        f"agent {vid} exited with {child.proc.returncode} before "
                        f"READY:\n{_tail(child.log_path)}"
                    )
            if stop.is_set():
                raise CpfError("interrupted before START")
            if time.monotonic() > deadline:
                waiting = {v: PHASES.get(phases.get(v, 0), "-") for v in mission.ids}
                raise CpfError(
                    f"not every vehicle READY within {args.ready_timeout:g} s: {waiting}"
                )
            if not args.quiet and time.monotonic() >= next_line:
                next_line = time.monotonic() + 2.0
                print("cpf fleet: " + _progress_line(mission, phases, tails), flush=True)
            await asyncio.sleep(0.1)

        epoch = WallClock().wall_s() + args.start_in
        sender = Sender(mission.mission_id, OPERATOR_ID, key=key)
        print(
            f"cpf fleet: all READY; START at epoch {epoch:.3f} (in {args.start_in:g} s)", flush=True
        )
        repeat_until = time.monotonic() + min(args.start_in, 2.0)
        next_line = 0.0
        flight_deadline = time.monotonic() + args.start_in + 2 * mission.duration_s + 120.0
        while any(c.proc.poll() is None for c in agents.values()):
            now = time.monotonic()
            if now < repeat_until:
                bus.publish(keys.cmd(mission.mission_id), sender.encode(Kind.START, epoch))
            check_children()
            if stop.is_set():
                print("cpf fleet: interrupted; landing every vehicle", flush=True)
                break
            if now > flight_deadline:
                raise CpfError("the flight did not end in time; landing every vehicle")
            if not args.quiet and now >= next_line:
                next_line = now + 1.0
                print("cpf fleet: " + _progress_line(mission, phases, tails), flush=True)
            await asyncio.sleep(0.1)
    finally:
        if bus is not None:
            bus.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await asyncio.to_thread(procs.stop_all)
        for child in procs.children:
            if child.name.startswith("agent-"):
                exit_codes[int(child.name.split("-")[1])] = child.proc.returncode
    return {
        "wall_time_s": time.monotonic() - wall0,
        "exit_codes": exit_codes,
        "pids": procs.pids(),
        "interrupted": stop.is_set(),
    }


def run(args: argparse.Namespace) -> int:
    from agent.report import write_report
    from protocol.mission import load_mission

    if not args.sim:
        raise ConfigError(
            "cpf fleet flies the bundled simulator only (--sim); in the field run "
            "`cpf agent --config FILE` on each vehicle and `cpf mission start`"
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
        print(f"cpf fleet: failed: {exc}", file=sys.stderr)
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
