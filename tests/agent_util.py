"""Helpers shared by the agent, bus and fleet tests."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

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
            path = self.out / f"agent-{vid}.toml"
            text = agent_file(self.mission_path.resolve(), vid, port, self.router, key, self.out)
            path.write_text(text + self.agent_extra)
            argv = [*CPF, "agent", "--config", str(path), *self.args]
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

    def rows(self, vid: int) -> int:
        path = self.out / f"flight-{vid}.csv"
        return max(0, len(path.read_text().splitlines()) - 1) if path.exists() else 0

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

    def kill_sim(self) -> None:
        assert self.sim is not None
        self.sim.proc.kill()
        self.sim.proc.wait()

    def armed(self, sysid: int, timeout_s: float = 5.0) -> bool | None:
        """What the simulator tells a ground station: is vehicle `sysid` armed? None if silent."""
        from pymavlink.dialects.v20 import common as mav

        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", self.gcs_port))
            sock.settimeout(0.5)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                try:
                    data = sock.recv(4096)
                except TimeoutError:
                    continue
                for msg in parser.parse_buffer(data) or []:
                    if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == sysid:
                        return bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        return None

    def sim_vehicle(self, sysid: int) -> dict:
        """The simulator's own state of vehicle `sysid` (armed, mode, pos_ned_m, ...)."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(5.0)
            sock.sendto(json.dumps({"cmd": "stats"}).encode(), (LOOPBACK, self.control_port))
            stats = json.loads(sock.recv(65535))
        return stats["vehicles"][str(sysid)]

    def set_param(self, sysid: int, name: str, value: float, timeout_s: float = 10.0) -> float:
        """PARAM_SET over the ground-station link, as a user would; returns the value the
        simulator echoes in its PARAM_VALUE."""
        from pymavlink.dialects.v20 import common as mav

        codec = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        codec.robust_parsing = True
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind((LOOPBACK, self.gcs_port))
            sock.settimeout(0.5)
            deadline = time.monotonic() + timeout_s
            sim_addr, sent_at = None, -1.0
            while time.monotonic() < deadline:
                if sim_addr is not None and time.monotonic() - sent_at > 0.5:
                    sent_at = time.monotonic()
                    msg = codec.param_set_encode(
                        sysid, 1, name.encode(), float(value), mav.MAV_PARAM_TYPE_REAL32
                    )
                    sock.sendto(msg.pack(codec), sim_addr)
                try:
                    data, addr = sock.recvfrom(65535)
                except TimeoutError:
                    continue
                for msg in codec.parse_buffer(data) or []:
                    if msg.get_srcSystem() != sysid:
                        continue
                    sim_addr = sim_addr or addr
                    if msg.get_type() == "PARAM_VALUE" and msg.param_id == name:
                        return float(msg.param_value)
        raise TimeoutError(f"no PARAM_VALUE for {name} from vehicle {sysid}")

    def stop(self) -> None:
        self.procs.stop_all(agent_timeout_s=20.0)

    def pids(self) -> list[int]:
        return self.procs.pids()


def gone(pid: int) -> bool:
    """True if no process with this PID runs any more (or it is a zombie of someone else)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"
    except FileNotFoundError:
        return True


def fly_concurrently(base: Path, runs: dict[str, Callable]) -> dict:
    """Run each `runs[name](base / name)` coroutine at once (the rigs share the machine's
    idle time); a failure is kept as its exception and raised by `result()`."""

    async def all_of_them():
        results = await asyncio.gather(
            *(run(base / name) for name, run in runs.items()), return_exceptions=True
        )
        return dict(zip(runs, results, strict=True))

    return asyncio.run(all_of_them())


def result(flights: dict, name: str) -> dict:
    outcome = flights[name]
    if isinstance(outcome, BaseException):
        raise outcome
    return outcome
