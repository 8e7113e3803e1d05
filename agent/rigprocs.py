"""Processes started and stopped from synchronous code: the rigs of real processes that tests
and benchmarks build (`tests/agent_util.Rig`, `scripts/bench_agent.py`), which stop them from
a `finally:` without an event loop of their own. `cpf fleet` itself uses the asyncio
`agent.supervise.Supervisor`; both read a child's readiness from its one JSON ready line
(`agent.supervise.ready_of`), stop every child by PID, agents first, and SIGKILL after a bound.
"""

from __future__ import annotations

import asyncio
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from agent.supervise import ESCALATE_WAIT_S, LAND_WAIT_S, REST_WAIT_S, ready_of, tail
from protocol.errors import CpfError


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    ready: dict[str, Any] | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid


def _copy_output(stream: IO[bytes], log_path: Path, found: list, seen: threading.Event) -> None:
    """A thread: the child's stdout into its log; the first ready line into `found`."""
    with stream, log_path.open("ab", buffering=0) as log:
        for line in stream:
            log.write(line)
            if not seen.is_set() and (doc := ready_of(line)) is not None:
                found.append(doc)
                seen.set()
    seen.set()  # EOF: the child is gone (or closed stdout) without a ready line


@dataclass
class Processes:
    """Every process a rig started, stopped by PID in reverse order of importance."""

    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def start(self, name: str, argv: list[str], stdout: int | None = None) -> Child:
        path = self.log_dir / f"{name}.log"
        path.write_bytes(b"")  # then O_APPEND for every writer: stderr and copied stdout
        with path.open("ab") as log:
            proc = subprocess.Popen(
                argv,
                stdout=log if stdout is None else stdout,
                stderr=log,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        child = Child(name, proc, path)
        self.children.append(child)
        return child

    async def start_ready(
        self, name: str, argv: list[str], *, ready: str, timeout_s: float = 60.0
    ) -> Child:
        """Start `argv` and wait (off the loop) for its JSON ready line saying `ready`."""
        child = self.start(name, argv, stdout=subprocess.PIPE)
        found: list[dict] = []
        seen = threading.Event()
        assert child.proc.stdout is not None
        threading.Thread(
            target=_copy_output, args=(child.proc.stdout, child.log_path, found, seen),
            name=f"out-{name}", daemon=True,
        ).start()  # fmt: skip
        if not await asyncio.to_thread(seen.wait, timeout_s):
            raise CpfError(f"{name} (pid {child.pid}) printed no ready line within "
                           f"{timeout_s:g} s:\n{tail(child.log_path)}")  # fmt: skip
        if not found:
            code = await asyncio.to_thread(child.proc.wait, 5.0)
            raise CpfError(f"{name} exited with {code} before it was ready:\n"
                           f"{tail(child.log_path)}")  # fmt: skip
        if found[0].get("ready") != ready:
            raise CpfError(f"{name}: expected a {ready!r} ready line, got {found[0]!r}")
        child.ready = found[0]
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

    @staticmethod
    def _wait(children: list[Child], timeout_s: float) -> bool:
        """Wait until `children` are gone; False if `timeout_s` passed first."""
        deadline = time.monotonic() + timeout_s
        for child in children:
            try:
                child.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                return False
        return True

    def stop_all(self, agent_timeout_s: float = LAND_WAIT_S) -> None:
        """Agents first (SIGTERM: they hold and land while the simulator still runs; up to
        `agent_timeout_s` each), then the rest; SIGTERM to everyone left and SIGKILL after
        ESCALATE_WAIT_S. Returns when every child is gone."""
        agents = self.agents()
        for child in agents:
            self._signal(child, signal.SIGTERM)
        if self._wait(agents, agent_timeout_s):
            rest = [c for c in reversed(self.children) if c not in agents]
            for child in rest:
                self._signal(child, signal.SIGTERM)
            if self._wait(rest, REST_WAIT_S):
                return
        for child in self.children:
            self._signal(child, signal.SIGTERM)
        self._wait(self.children, ESCALATE_WAIT_S)
        for child in self.children:
            self._signal(child, signal.SIGKILL)
        for child in self.children:
            child.proc.wait()
