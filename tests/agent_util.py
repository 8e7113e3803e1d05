"""Helpers shared by the agent, bus and fleet tests."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import io
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.fleet import CPF, Child, Processes, agent_file, start_router, start_sim
from agent.netutil import LOOPBACK, free_port, free_udp_block
from agent.runtime.cli import events_path


async def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
    """Poll `predicate` on the loop until it holds; TimeoutError after `timeout_s`."""
    for _ in range(int(timeout_s / 0.02) + 1):
        if predicate():
            return
        await asyncio.sleep(0.02)
    raise TimeoutError(f"condition not met within {timeout_s} s")


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGTERM `proc` (by its PID), SIGKILL it if it outlives `timeout_s`, close its pipes."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for pipe in (proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()


def cpf_here(*args: str) -> subprocess.CompletedProcess:
    """`cpf ARGS` run in this process (`agent.cli.main`, what the console script calls), with
    its exit code and output as `subprocess.run` would give them: for the commands that end
    before anything starts or only make files, without a new interpreter importing the package
    each time. A traceback here is an exception out of main, which fails the test."""
    from agent.cli import main

    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse's own usage errors
                code = exc.code if isinstance(exc.code, int) else 2
    except BaseException:  # what it printed goes with the failure pytest reports
        sys.stdout.write(out.getvalue())
        sys.stderr.write(err.getvalue())
        raise
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


# --- a rig of real processes: Zenoh router, bundled simulator, agents ----------------------


KEY_HEX = "5a" * 32


@dataclass
class Rig:
    """Router + simulator + one `cpf agent` per chosen vehicle of a mission, all stopped by PID."""

    out: Path
    mission_path: Path
    vehicles: tuple[int, ...]
    auto_start: bool = False
    args: list[str] = field(default_factory=list)  # extra `cpf agent` arguments
    agent_extra: str = ""  # extra agent-file text
    # an agent file to run as it is (a shipped one), pointed at the rig's simulator, router
    # and output directory by `cpf agent`'s overrides; None: one written for the rig
    agent_config: Path | None = None
    procs: Processes = field(init=False)
    router: str = ""
    gcs_port: int = 0
    control_port: int = 0  # the simulator's JSON control channel (its own state: stats)
    sim: Child | None = None
    agents: dict[int, Child] = field(default_factory=dict)

    async def start(self) -> Rig:
        """Router, simulator and agents; if any of them fails to start, whatever did start is
        stopped before the error propagates (a failed set-up must not leak processes)."""
        try:
            return await self._start()
        except BaseException:
            if hasattr(self, "procs"):
                self.procs.stop_all(agent_timeout_s=5.0)
            raise

    async def _start(self) -> Rig:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "logs").mkdir(exist_ok=True)
        self.procs = Processes(self.out / "logs")
        from protocol.mission import load_mission

        mission = load_mission(self.mission_path)
        self.gcs_port = free_udp_block(1)
        key = self.out / "mission.key"
        key.write_text(KEY_HEX)
        _, self.router = await start_router(self.procs)
        self.control_port = free_port()
        self.sim, base = await start_sim(
            self.procs,
            mission,
            self.out / "fleet.toml",
            self.gcs_port,
            0,
            self.vehicles,
            ("--control-port", str(self.control_port)),
        )
        for k, vid in enumerate(self.vehicles):
            port = await self.link_port(vid, base + k)
            if self.agent_config is None:
                path = self.out / f"agent-{vid}.toml"
                text = agent_file(self.mission_path.resolve(), vid, port, self.router, key,
                                  self.out)  # fmt: skip
                path.write_text(text + self.agent_extra)
                argv = [*CPF, "agent", "--config", str(path), *self.args]
            else:
                argv = [*CPF, "agent", "--config", str(self.agent_config), "--mavsdk-url",
                        f"udpin://127.0.0.1:{port}", "--connect", self.router, "--log-dir",
                        str(self.out), *self.args]  # fmt: skip
            if self.auto_start:
                argv.append("--auto-start")
            self.agents[vid] = self.procs.start(f"agent-{vid}", argv)
        return self

    async def link_port(self, vid: int, sim_port: int) -> int:
        """The UDP port vehicle `vid`'s agent listens on; the simulator sends to `sim_port`."""
        return sim_port

    def events(self, vid: int) -> list[dict]:
        from agent.runtime.events import read_events

        path = events_path(self.out, vid)
        return read_events(path) if path.exists() else []

    def transitions(self, vid: int) -> list[str]:
        return [e["to"] for e in self.events(vid) if e["event"] == "transition"]

    def flight_t_s(self, vid: int) -> float:
        path = self.out / f"flight-{vid}.csv"
        if not path.exists():
            return -1.0
        lines = path.read_text().splitlines()
        try:
            return float(lines[-1].split(",")[0]) if len(lines) > 1 else -1.0
        except ValueError:
            return -1.0

    async def wait_until(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                tails = {c.name: c.log_path.read_text()[-800:] for c in self.procs.children}
                raise AssertionError(f"{what} not within {timeout_s} s; logs: {json.dumps(tails)}")
            await asyncio.sleep(0.2)

    async def wait_agents(self, timeout_s: float) -> dict[int, int]:
        await self.wait_until(
            lambda: all(c.proc.poll() is not None for c in self.agents.values()),
            timeout_s,
            "agents exiting",
        )
        return {vid: c.proc.returncode for vid, c in self.agents.items()}

    def signal_agent(self, vid: int, sig: int = signal.SIGTERM) -> None:
        self.agents[vid].proc.send_signal(sig)

    def sim_vehicle(self, sysid: int) -> dict:
        """The simulator's own state of vehicle `sysid` (armed, mode, pos_ned_m, ...)."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(5.0)
            sock.sendto(json.dumps({"cmd": "stats"}).encode(), (LOOPBACK, self.control_port))
            stats = json.loads(sock.recv(65535))
        return stats["vehicles"][str(sysid)]

    def stop(self) -> None:
        self.procs.stop_all(agent_timeout_s=20.0)

    def pids(self) -> list[int]:
        return self.procs.pids()


def gone(pid: int) -> bool:
    """True if no process with this PID runs any more (or it is a zombie of someone else).
    The state is the field after the command name's closing parenthesis (a name may hold
    spaces)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def simulate_apart(
    mission: Path, out: Path, *extra: str
) -> tuple[subprocess.CompletedProcess, bool]:
    """`cpf simulate MISSION --out OUT *extra` through `agent.cli.main` in a Python process of
    its own: the finished process, and whether that process (not its figure worker) had
    imported matplotlib by its end. Its exit code is the run's."""
    import sys

    code = (
        "import sys\nfrom agent.cli import main\n"
        f"rc = main(['simulate', {str(mission)!r}, '--out', {str(out)!r}, *{list(extra)!r}])\n"
        "print('matplotlib' in sys.modules)\nsys.exit(rc)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).parents[1])  # fmt: skip
    lines = done.stdout.strip().splitlines()
    return done, bool(lines) and lines[-1] == "True"


def children(pid: int) -> dict[int, str]:
    """The child processes of `pid` (a test's `cpf fleet`), by PID, with their command lines."""
    out = {}
    for kid in map(int, Path(f"/proc/{pid}/task/{pid}/children").read_text().split()):
        try:
            out[kid] = Path(f"/proc/{kid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
    return out


# What the real-process fleet tests give `cpf fleet` when they look at neither the START lead
# nor the figures: START one second after every vehicle is READY (not 3), no PNGs.
QUICK = ("--start-in-s", "1", "--no-figures")


def variant(mission: Path, tmp_path: Path, **fields: Any) -> Path:
    """`mission` with `fields` of its `Mission` replaced, written to `tmp_path` (by
    protocol's format_mission) under the same file name."""
    from protocol.mission import format_mission, load_mission

    m = dataclasses.replace(load_mission(mission), **fields)
    path = tmp_path / mission.name
    path.write_text(format_mission(m, f"{mission.name}, changed: {', '.join(fields)}"))
    return path
