"""The processes of a fleet run: started in their own sessions with their output in a log
file, stopped by PID (agents first, so they land while the simulator still runs), and the
signals that ask for a landing or, a second time, for no more waiting."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from agent import logs
from protocol.errors import CpfError

CPF = [sys.executable, "-m", "agent.cli"]
LAND_WAIT_S = 60.0  # how long the agents get to hold and land before they are stopped
ESCALATE_WAIT_S = 5.0  # after a second Ctrl-C: SIGTERM to every child, SIGKILL after this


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
            logs.get("fleet").warning(
                "second interrupt; no longer waiting for the landing: SIGTERM to "
                f"every process, SIGKILL after {ESCALATE_WAIT_S:g} s"
            )


def died(child: Child) -> str:
    return f"{child.name} (pid {child.proc.pid}) exited with {child.proc.returncode}"
