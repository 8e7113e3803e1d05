"""The processes of a fleet run, on asyncio subprocesses: each started in its own session with
its output in DIR/logs/<name>.log, its exit awaited (never polled), and stopped by its PID by
the code that started it: agents first (SIGTERM: they hold and land while the simulator still
runs), then the rest; SIGKILL to whoever outlives a bound. `async with Supervisor(...)` stops
every child on every way out of the block (return, exception, cancellation).

A child that has sockets to offer (`cpf router`, `cpf sim`, both with `--ready-json`) binds
them on port 0 and prints one JSON ready line on stdout, `{"ready": "<what>", ...}`, naming
what it bound; `start(..., ready=...)` returns that object. Nothing reads the logs to learn
whether a child is up, and nobody picks a free port for a child that can bind its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent import logs
from protocol.errors import CpfError

CPF = [sys.executable, "-m", "agent.cli"]
LAND_WAIT_S = 60.0  # how long the agents get to hold and land before they are stopped
REST_WAIT_S = 10.0  # how long the router and simulator get after SIGTERM
ESCALATE_WAIT_S = 5.0  # after a second Ctrl-C: SIGTERM to every child, SIGKILL after this


def ready_of(line: bytes | str) -> dict[str, Any] | None:
    """The ready object of one output line (a JSON object with a "ready" key), else None."""
    text = line.decode(errors="replace") if isinstance(line, bytes) else line
    text = text.strip()
    if not text.startswith("{"):
        return None
    try:
        doc = json.loads(text)
    except ValueError:
        return None
    return doc if isinstance(doc, dict) and "ready" in doc else None


def tail(path: Path, lines: int = 8) -> str:
    """The last lines of a child's log, indented, for an error message."""
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join("    " + line for line in text[-lines:])


@dataclass
class Child:
    """One started process; `exited` completes with its exit code when it is gone."""

    name: str
    proc: asyncio.subprocess.Process
    log_path: Path
    exited: asyncio.Task[int]
    ready: dict[str, Any] | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode if self.exited.done() else None

    def running(self) -> bool:
        return not self.exited.done()

    def is_agent(self) -> bool:
        return self.name.startswith("agent-")

    @property
    def vehicle_id(self) -> int:
        """The vehicle an agent child flies (its name is `agent-<id>`)."""
        return int(self.name.removeprefix("agent-"))

    def signal(self, sig: int) -> None:
        """`sig` to this child's PID, if it still runs (never to a reaped PID)."""
        if self.running():
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)


def died(child: Child) -> str:
    return f"{child.name} (pid {child.pid}) exited with {child.returncode}"


async def _copy_output(stream: asyncio.StreamReader, log_path: Path, ready: asyncio.Future) -> None:
    """Copy a child's stdout into its log; the first ready line resolves `ready` (None at EOF)."""
    pending = b""
    with log_path.open("ab", buffering=0) as log:
        while chunk := await stream.read(65536):
            log.write(chunk)
            if ready.done():
                continue
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for line in lines:
                doc = ready_of(line)
                if doc is not None and not ready.done():
                    ready.set_result(doc)
            pending = pending[-65536:]
    if not ready.done():
        ready.set_result(ready_of(pending))


@dataclass
class Supervisor:
    """Every process of one run, in start order; `async with` stops them all on the way out."""

    log_dir: Path
    children: list[Child] = field(default_factory=list)
    _readers: list[asyncio.Task] = field(default_factory=list)

    async def __aenter__(self) -> Supervisor:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop_all(REST_WAIT_S)

    async def start(
        self, name: str, argv: list[str], *, ready: str | None = None, timeout_s: float = 60.0
    ) -> Child:
        """Start `argv` as `name`. With `ready` (what the child calls itself in its ready line),
        wait up to `timeout_s` for that line: CpfError with the log's tail if the child exits,
        says something else, or stays silent."""
        path = self.log_dir / f"{name}.log"
        path.write_bytes(b"")  # then O_APPEND for every writer: stderr and copied stdout
        with path.open("ab") as log:
            proc = await asyncio.create_subprocess_exec(
                *argv,
                stdout=asyncio.subprocess.PIPE if ready else log,
                stderr=log,
                stdin=asyncio.subprocess.DEVNULL,
                start_new_session=True,  # a terminal's Ctrl-C reaches only the supervisor
            )
        child = Child(name, proc, path, asyncio.create_task(proc.wait(), name=f"wait-{name}"))
        self.children.append(child)
        if ready is None:
            return child
        assert proc.stdout is not None
        line: asyncio.Future[dict | None] = asyncio.get_running_loop().create_future()
        self._readers.append(
            asyncio.create_task(_copy_output(proc.stdout, path, line), name=f"out-{name}")
        )
        try:
            async with asyncio.timeout(timeout_s):
                doc = await line
        except TimeoutError:
            raise CpfError(f"{name} (pid {proc.pid}) printed no ready line within "
                           f"{timeout_s:g} s:\n{tail(path)}") from None  # fmt: skip
        if doc is None:
            await asyncio.wait({child.exited}, timeout=2.0)
            raise CpfError(f"{name} exited with {child.returncode} before it was ready:\n"
                           f"{tail(path)}")  # fmt: skip
        if doc.get("ready") != ready:
            raise CpfError(f"{name}: expected a {ready!r} ready line, got {doc!r}")
        child.ready = doc
        return child

    async def start_ready(
        self, name: str, argv: list[str], *, ready: str, timeout_s: float = 60.0
    ) -> Child:
        """`start` waiting for the ready line (the same call as `rigprocs.Processes`')."""
        return await self.start(name, argv, ready=ready, timeout_s=timeout_s)

    def pids(self) -> list[int]:
        return [c.pid for c in self.children]

    def agents(self) -> list[Child]:
        return [c for c in self.children if c.is_agent()]

    async def first_exit(self, children: Iterable[Child]) -> Child:
        """The first of `children` to exit (awaited; one already gone returns at once)."""
        by_task = {c.exited: c for c in children}
        done, _ = await asyncio.wait(by_task, return_when=asyncio.FIRST_COMPLETED)
        return by_task[next(iter(done))]

    @staticmethod
    async def wait_all(
        children: Iterable[Child], timeout_s: float, hurry: asyncio.Event | None = None
    ) -> bool:
        """Until every one of `children` is gone: True; False once `timeout_s` passed or
        `hurry` is set."""
        exits = {c.exited for c in children if c.running()}
        if not exits:
            return True
        gone = asyncio.ensure_future(asyncio.wait(exits))
        waits: set[asyncio.Future] = {gone}
        hurried = asyncio.ensure_future(hurry.wait()) if hurry is not None else None
        if hurried is not None:
            waits.add(hurried)
        try:
            await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()  # `gone` only: the exit tasks it waits on are not cancelled
        return all(e.done() for e in exits)

    async def stop_all(
        self,
        agent_timeout_s: float = LAND_WAIT_S,
        hurry: asyncio.Event | None = None,
        escalate_s: float = ESCALATE_WAIT_S,
        agents_gone: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        """Agents first (SIGTERM: they hold and land while the simulator still runs; up to
        `agent_timeout_s`), then `agents_gone()` (the fleet lands what they left flying and
        reads telemetry, while the simulator still runs), then the rest in reverse start
        order. Once `hurry` is set (a second
        Ctrl-C) nobody waits for a landing any more: SIGTERM to every child, SIGKILL to whoever
        is left after `escalate_s`. Returns when every child is gone, also if cancelled."""
        try:
            await asyncio.shield(self._stop_all(agent_timeout_s, hurry, escalate_s, agents_gone))
        finally:
            for child in self.children:  # cancelled or failed mid-way: nobody is left behind
                child.signal(signal.SIGKILL)
            for task in self._readers:
                if not task.done():
                    task.cancel()

    async def _stop_all(
        self, agent_timeout_s: float, hurry: asyncio.Event | None, escalate_s: float,
        agents_gone: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        agents = self.agents()
        for child in agents:
            child.signal(signal.SIGTERM)
        gone = await self.wait_all(agents, agent_timeout_s, hurry)
        if agents_gone is not None:
            try:
                await agents_gone()
            except Exception as exc:  # stopping the rest must not depend on it
                logs.get("fleet").warning(f"after the agents: {type(exc).__name__}: {exc}")
        if gone:
            rest = [c for c in reversed(self.children) if not c.is_agent()]
            for child in rest:
                child.signal(signal.SIGTERM)
            if await self.wait_all(rest, REST_WAIT_S, hurry):
                return
        for child in self.children:
            child.signal(signal.SIGTERM)
        await self.wait_all(self.children, escalate_s)
        for child in self.children:
            child.signal(signal.SIGKILL)
        await self.wait_all(self.children, ESCALATE_WAIT_S)


async def first_of(timeout_s: float | None, **waits: Awaitable) -> tuple[str, Any]:
    """The name and result of the first of `waits` to finish ("timeout", None after
    `timeout_s`); the others are cancelled."""
    tasks = {asyncio.ensure_future(w): name for name, w in waits.items()}
    try:
        done, _ = await asyncio.wait(tasks, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            if not task.done():
                task.cancel()
    if not done:
        return "timeout", None
    task = next(iter(done))
    return tasks[task], task.result()


class Interrupts:
    """SIGINT/SIGTERM for the whole life of a fleet, until every child is gone: the first
    asks for a landing (`stop`), a second one no longer waits for it (`hurry`)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.stop = asyncio.Event()
        self.hurry = asyncio.Event()
        self.count = 0

    def __enter__(self) -> Interrupts:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.loop.add_signal_handler(sig, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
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
