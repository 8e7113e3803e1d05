"""The in-memory bus: Zenoh's delivery rules without sockets, with seeded loss and delay.

`MemoryNetwork` is a shared in-process "network" that several `MemoryBus` endpoints (one per
agent, the operator, ...) join. A `MemoryBus` satisfies `agent.runtime.bus.Bus` and follows
the rules of `agent.runtime.bus` (its module docstring): state and status keys are coalesced
to the latest sample per key between two turns of the loop (`superseded` counts the rest),
command keys are queued in order (at most `COMMAND_QUEUE` between two turns, `overflowed`
counts the rest) and delivered before the state samples of the same turn; every callback runs
on the bus's event loop, never inside `publish`. Liveliness tokens (`declare_alive`,
`watch_alive`) come and go with the bus that declared them.

Loss and delay are the network's (`Delivery`, the one definition of lossy in-memory delivery;
`cpf simulate`'s buses in `agent.headless` draw from it too, so a seed gives the same draws):
a sample published by one bus reaches every other bus with a matching subscription, each
independently lost with probability `loss` (one seeded draw per receiving bus, in the order
the buses joined, only when loss > 0) and otherwise delivered `delay_s` later on the loop's
clock (`call_later`, virtual time on `agent.inprocess.loop`). Command samples are delayed but
never lost (Zenoh sends them reliably). A bus's own publications reach its own subscribers at
once, as in a Zenoh session. Publish on the loop's thread. `MemoryNetwork.fail_router()` is a
dead router: from then on each bus hears only itself, and every bus's watchers see every
other bus's tokens go (as a Zenoh client's remote tokens go with its router).
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from protocol.keys import is_command

if TYPE_CHECKING:
    import numpy as np

    from agent.runtime.admit import Admission

SampleCallback = Callable[[str, bytes], None]
AliveCallback = Callable[[str, bool], None]

COMMAND_QUEUE = 64  # command samples held between two turns of the loop, per subscription
MAX_KEYS = 256  # distinct state/status keys held between two turns, per subscription
MATCH_CACHE_KEYS = 4096  # keys whose matching subscriptions a bus remembers


class Delivery:
    """Seeded loss and a fixed delay: which copies of a sample arrive, and when."""

    def __init__(self, loss: float = 0.0, delay_s: float = 0.0, seed: int = 0) -> None:
        if not 0.0 <= loss <= 1.0:
            raise ValueError("loss must be within [0, 1]")
        if delay_s < 0.0:
            raise ValueError("delay_s must not be negative")
        self.loss, self.delay_s, self.seed = float(loss), float(delay_s), seed
        # Drawn from only with loss; without, no generator is made (importing numpy.random
        # was 10 ms of a headless run). The same seed makes the same draws whenever it is made.
        self._rng = _numpy().random.default_rng(seed) if self.loss else None
        self.lost = 0

    def kept(self, copies: int) -> np.ndarray:
        """Which of `copies` receivers get the sample (one draw each, none without loss)."""
        np = _numpy()
        if self._rng is None:
            return np.ones(copies, dtype=bool)
        keep = self._rng.random(copies) >= self.loss
        self.lost += int(copies - keep.sum())
        return keep

    def keep(self) -> bool:
        """One receiver: `kept(1)`, the same draw."""
        if self._rng is None:
            return True
        if self._rng.random() >= self.loss:
            return True
        self.lost += 1
        return False


def _numpy() -> Any:
    # Imported on first use, not with the module: `cpf router`, `cpf mission` and `cpf certs`
    # import this module (through agent.runtime.bus) and never use numpy, which was 0.1 s of
    # CPU of each of their starts.
    import numpy

    return numpy


def key_matches(key_expr: str, key: str) -> bool:
    """Whether concrete `key` is matched by `key_expr` (Zenoh: `*` one chunk, `**` any)."""
    return _match(key_expr.split("/"), key.split("/"))


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head = pattern[0]
    if head == "**":
        return any(_match(pattern[1:], chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    return (head == "*" or head == chunks[0]) and _match(pattern[1:], chunks[1:])


class Coalescer:
    """Latest value per state key, every value of a command key (at most `COMMAND_QUEUE`),
    at most `MAX_KEYS` distinct keys, drained on the loop in one batch per wake-up (commands
    first, in arrival order). `threadsafe`: `offer` is called from library threads (Zenoh's),
    so it takes a lock and wakes the loop thread-safely; else it is called on the loop.
    Superseded and overflowed samples are counted on `counts` (default: itself).

    `defer(True)` (a control loop ticks): a state or status sample no longer wakes the loop;
    it waits, coalesced as ever, for `deliver()` at the loop's next tick, or for the next
    command's wake-up. Commands wake the loop at once either way. `defer(False)` wakes it for
    whatever waits. A deferred sample puts its coalescer in `waiting` (a dict used as an
    ordered set, which the bus shares among its coalescers): a tick with nothing new costs the
    bus one test of it, and `deliver_waiting` takes the coalescers in the order their first
    sample waited, as the wake-ups they replace would have run (a set's order follows memory
    addresses, and made an in-process run differ from one process to the next)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, callback: Callable[[str, Any], None],
                 admission: Admission | None = None, *, counts: Any = None,
                 threadsafe: bool = False, waiting: dict | None = None) -> None:  # fmt: skip
        self._loop = loop
        self._waiting = {} if waiting is None else waiting  # deferred: those holding some
        self._callback = callback
        self._admission = admission
        self._counts = self if counts is None else counts
        self._threadsafe = threadsafe
        self._lock = threading.Lock()
        self._latest: dict[str, Any] = {}
        self._commands: list[tuple[str, Any]] = []
        self._pending = False
        self._deferred = False
        self.superseded = 0
        self.overflowed = 0

    def offer(self, key: str, value: Any) -> None:
        """Never blocks beyond a list or dict update under a lock."""
        admission = self._admission
        if admission is not None and not admission.admit(key, value):
            return
        with self._lock:
            if is_command(key):
                if len(self._commands) >= COMMAND_QUEUE:
                    self._counts.overflowed += 1
                    if admission is not None:
                        admission.drop("overflow")
                    return
                self._commands.append((key, value))
            else:
                if key in self._latest:
                    self._counts.superseded += 1
                elif len(self._latest) >= MAX_KEYS:
                    if admission is not None:
                        admission.drop("keys")
                    return
                self._latest[key] = value
                if self._deferred:
                    self._waiting[self] = None
                    return
            if self._pending:
                return
            self._pending = True
        self._wake()

    def _wake(self) -> None:
        if not self._threadsafe:
            self._loop.call_soon(self._drain)
            return
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closed: the process is shutting down
            pass

    def defer(self, on: bool) -> None:
        """On the loop (class docstring)."""
        with self._lock:
            self._deferred = on
            if on or self._pending or not (self._latest or self._commands):
                return
            self._pending = True
        self._wake()

    def deliver(self) -> None:
        """On the loop: what waits, delivered now (a wake-up already scheduled then finds
        nothing)."""
        if self._latest or self._commands:  # (read without the lock: `_drain` takes it)
            self._drain()

    def _drain(self) -> None:
        with self._lock:
            commands, self._commands = self._commands, []
            batch, self._latest, self._pending = self._latest, {}, False
        for key, value in commands:
            self._callback(key, value)
        for key, value in batch.items():
            self._callback(key, value)


def deliver_waiting(waiting: dict[Coalescer, None]) -> None:
    """On the loop: every coalescer in `waiting` delivers what waits (`Coalescer.defer`), in
    the order they began to wait; what comes meanwhile waits for the next call. Library
    threads only add to `waiting` (the copy is one C call, which their adding cannot split)."""
    if waiting:
        for inbox in list(waiting):
            del waiting[inbox]
            inbox.deliver()


class MemoryNetwork:
    """Buses that hear each other, through one `Delivery` (loss, delay, seed)."""

    def __init__(self, loss: float = 0.0, delay_s: float = 0.0, seed: int = 0) -> None:
        self.delivery = Delivery(loss, delay_s, seed)
        self.buses: list[MemoryBus] = []
        self.tokens: dict[str, int] = {}
        self.published = 0
        self.router_failed = False

    def bus(self, loop: asyncio.AbstractEventLoop | None = None) -> MemoryBus:
        bus = MemoryBus(self, loop or asyncio.get_running_loop())
        self.buses.append(bus)
        return bus

    def carry(self, source: MemoryBus, key: str, payload: bytes) -> None:
        """One publication from `source` to every bus that subscribes to `key`."""
        self.published += 1
        if self.router_failed:
            if inboxes := source.matching(key):
                source.offer(inboxes, key, payload)
            return
        command = is_command(key)
        delay_s = self.delivery.delay_s
        for bus in self.buses:
            inboxes = bus.matching(key)
            if not inboxes:
                continue
            if bus is source:
                bus.offer(inboxes, key, payload)
            elif command or self.delivery.keep():
                if delay_s:
                    bus.loop.call_later(delay_s, bus.offer, inboxes, key, payload)
                else:
                    bus.offer(inboxes, key, payload)


    def fail_router(self) -> None:
        """The router dies (module docstring)."""
        self.router_failed = True
        for bus in self.buses:
            for key, count in self.tokens.items():
                if count and key not in bus._own_tokens:
                    for expr, inbox in bus._watchers:
                        if key_matches(expr, key):
                            inbox.offer(key, False)


class MemoryBus:
    """One endpoint of a `MemoryNetwork`; satisfies `agent.runtime.bus.Bus`."""

    def __init__(self, network: MemoryNetwork, loop: asyncio.AbstractEventLoop) -> None:
        self.network = network
        self.loop = loop
        self._subs: list[tuple[str, Coalescer]] = []
        self._waiting: dict[Coalescer, None] = {}  # deferred samples wait in these, in order
        self._matching: dict[str, list[Coalescer]] = {}  # per key, until the next subscribe
        self._watchers: list[tuple[str, Coalescer]] = []
        self._own_tokens: list[str] = []
        self.closed = False
        self.superseded = 0  # state samples replaced by a newer one before delivery
        self.overflowed = 0  # command samples dropped at a full queue

    def matching(self, key: str) -> list[Coalescer]:
        """The subscriptions `key` reaches, in subscription order (worked out once per key:
        every publication asks every bus, ~0.5 s of an in-process paper flight's 5 s)."""
        if self.closed:
            return []
        found = self._matching.get(key)
        if found is None:
            if len(self._matching) >= MATCH_CACHE_KEYS:  # a flood of distinct keys
                self._matching.clear()
            found = self._matching[key] = [c for expr, c in self._subs if key_matches(expr, key)]
        return found

    def offer(self, inboxes: list[Coalescer], key: str, payload: bytes) -> None:
        if not self.closed:
            for inbox in inboxes:
                inbox.offer(key, payload)

    def publish(self, key: str, payload: bytes) -> None:
        if not self.closed:
            self.network.carry(self, key, bytes(payload))

    def subscribe(
        self, key_expr: str, callback: SampleCallback, admission: Admission | None = None
    ) -> None:
        inbox = Coalescer(self.loop, callback, admission, counts=self, waiting=self._waiting)
        self._subs.append((key_expr, inbox))
        self._matching.clear()

    def defer(self, on: bool) -> None:
        """State and status samples wait for `deliver` (`Coalescer`, `agent.runtime.bus`)."""
        for _, inbox in self._subs:
            inbox.defer(on)

    def deliver(self) -> None:
        deliver_waiting(self._waiting)

    def _announce(self, key: str, alive: bool) -> None:
        if self.network.router_failed:
            return
        for bus in self.network.buses:
            if bus.closed:
                continue
            for expr, inbox in bus._watchers:
                if key_matches(expr, key):
                    inbox.offer(key, alive)

    def declare_alive(self, key: str) -> None:
        self._own_tokens.append(key)
        self.network.tokens[key] = self.network.tokens.get(key, 0) + 1
        self._announce(key, True)

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> None:
        inbox = Coalescer(self.loop, callback)
        self._watchers.append((key_expr, inbox))
        for key, count in self.network.tokens.items():
            if count and key_matches(key_expr, key):
                inbox.offer(key, True)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for key in self._own_tokens:
            self.network.tokens[key] -= 1
            if not self.network.tokens[key]:
                self._announce(key, False)
        self._own_tokens.clear()


class LossyBus:
    """Another bus's deliveries through a `Delivery` at the receiving side: each state or
    status sample handed to a subscriber is lost with the delivery's seeded probability, and
    every kept sample (and every command, never lost: Zenoh sends them reliably) reaches the
    callback `delay_s` later on the loop. `cpf fleet --sim --loss P --delay-s D --seed S`
    wraps each agent's Zenoh bus in one (seed S + vehicle id). Publishing is untouched."""

    def __init__(self, bus: Any, delivery: Delivery) -> None:
        self.bus = bus
        self.delivery = delivery
        self.loop: asyncio.AbstractEventLoop = bus.loop

    @property
    def superseded(self) -> int:
        return int(self.bus.superseded)

    @property
    def overflowed(self) -> int:
        return int(self.bus.overflowed)

    @property
    def session(self) -> Any:
        return self.bus.session

    def publish(self, key: str, payload: bytes) -> None:
        self.bus.publish(key, payload)

    def subscribe(
        self, key_expr: str, callback: SampleCallback, admission: Admission | None = None
    ) -> None:
        delivery, loop = self.delivery, self.loop

        def deliver(key: str, payload: bytes) -> None:  # on the loop
            if not is_command(key) and not delivery.keep():
                return
            if delivery.delay_s:
                loop.call_later(delivery.delay_s, callback, key, payload)
            else:
                callback(key, payload)

        self.bus.subscribe(key_expr, deliver, admission)

    def defer(self, on: bool) -> None:
        self.bus.defer(on)

    def deliver(self) -> None:
        self.bus.deliver()

    def declare_alive(self, key: str) -> None:
        self.bus.declare_alive(key)

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> None:
        self.bus.watch_alive(key_expr, callback)

    def close(self) -> None:
        self.bus.close()
