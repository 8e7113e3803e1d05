"""The bus between agents: a `Bus` protocol and its Zenoh adapter (the in-memory adapter is
`agent.runtime.membus`, re-exported here).

Both adapters deliver every sample on the asyncio event loop they were made for, never on a
library thread, one callback call per delivered sample, and both follow the same two rules:

- State and status keys (`cpf/<m>/<vehicle>/state|status`) are lossy: between two turns of the
  loop only the latest sample per key is kept (a newer event of a neighbour supersedes an older
  one), so a burst can never queue up behind a busy loop. `superseded` counts the samples
  dropped that way. Zenoh publishes them with congestion control DROP: state as express
  messages (each sent at once, its own batch), status batched at priority DATA_LOW. A link's
  queue holds two batches per priority (Zenoh's default) and a DROP message that finds it
  full waits 1 ms and is dropped, so express status to every vehicle did not fit: with 40
  agents on two cores the router dropped 857 of 81,816 status deliveries (1 %) and every
  agent reported about 85 healthy vehicles silent a flight; batched, none of 115,101.
- Command keys (`protocol.keys.is_command`: `cpf/<m>/cmd`) are never coalesced: every sample is
  queued and delivered, in arrival order, before the state samples of the same wake-up, so an
  ABORT followed by a START within one turn of the loop reaches the callback as two calls,
  ABORT first. Each subscription has its own queue, so state traffic never shares one with
  commands; it holds at most `COMMAND_QUEUE` samples between two turns; a sample arriving at
  a full queue is dropped and counted in `overflowed` (the operator tools repeat every
  command, so the next copy gets through). Zenoh publishes commands reliably with congestion
  control BLOCK and high priority.

While a control loop ticks, the agent asks its bus to `defer(True)`: a state or status sample
then wakes nobody and waits, coalesced by the same rule, for `deliver()` at the start of the
next tick, which is where the samples are used (the coordination step, the liveness judgement):
one wake-up of the loop a tick, where each sample was one more (a woken loop costs this VM's
agent about 0.1 ms of CPU whatever it does). Commands still wake the loop at once, and take
what waits with them. `defer(False)` (the loop stopped) wakes the loop for what waits.

A subscription may carry an `Admission` (`agent.runtime.admit`): the cheap checks (size,
HMAC tag, mission, replay, a rate bound per key) run on the receiving thread before a sample
is queued, so junk never reaches the queues, let alone the loop; refusals and overflows are
counted and reported as they happen. One subscription holds at most `MAX_KEYS` distinct keys
between two turns (a wildcard cannot be made to queue without bound by many junk keys); the
agent subscribes to exact keys only, so junk on other keys never reaches it at all. The work
of one wake-up is bounded by that: at most `COMMAND_QUEUE` commands and `MAX_KEYS` samples.

Zenoh runs its Python callbacks on its own threads. Those callbacks only check admission,
store the payload under a short lock and, when no wake-up is pending, schedule one with
`call_soon_threadsafe`; they never block and never touch agent state. Liveliness tokens are
kept referenced by the bus (dropping a token undeclares it). Publishing never blocks the loop:
state and status go out with congestion control DROP, commands (reliable, BLOCK) are handed in
order to one publishing thread of the bus; `open_bus` and `ZenohBus.aclose` open and close the
session on a worker thread (`close` first lets the commands already handed over go out).
"""

from __future__ import annotations

import asyncio
import json
import queue
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from agent.runtime.admit import Admission
from agent.runtime.membus import (  # noqa: F401  (the in-memory bus, re-exported)
    COMMAND_QUEUE,
    MAX_KEYS,
    Coalescer,
    MemoryBus,
    MemoryNetwork,
    deliver_waiting,
    key_matches,
)
from protocol.keys import is_command, is_status

COMMAND_DRAIN_S = 2.0  # close() waits this long for the commands handed over to go out
SampleCallback = Callable[[str, bytes], None]
AliveCallback = Callable[[str, bool], None]


class Bus(Protocol):
    """Publish/subscribe with liveliness; callbacks run on the owning event loop, one call per
    delivered sample: latest per state/status key, every command sample (module docstring)."""

    superseded: int  # state samples replaced by a newer one before delivery
    overflowed: int  # command samples dropped at a full queue

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(
        self, key_expr: str, callback: SampleCallback, admission: Admission | None = None
    ) -> None: ...

    def defer(self, on: bool) -> None: ...

    def deliver(self) -> None: ...

    def declare_alive(self, key: str) -> None: ...

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> None: ...

    def close(self) -> None: ...


# --- Zenoh ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TlsFiles:
    """PEM files for Zenoh's TLS links (`tls/host:port` endpoints); mutual TLS when both
    certificate and private key are given."""

    root_ca: str
    certificate: str | None = None
    private_key: str | None = None


@dataclass(frozen=True)
class ZenohSettings:
    """How one process joins the Zenoh network."""

    mode: str = "peer"  # "peer", "client" or "router"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    tls: TlsFiles | None = None
    multicast_scouting: bool = False
    # Further Zenoh settings as (key path, JSON) pairs, inserted last, e.g. access_control.
    extra: tuple[tuple[str, str], ...] = ()


ZENOH_MODES = ("peer", "client", "router")


def zenoh_config(settings: ZenohSettings) -> Any:
    """The `zenoh.Config` for `settings`: explicit endpoints, multicast scouting as given."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.mode))
    config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    if settings.tls is not None:
        tls: dict[str, Any] = {"root_ca_certificate": settings.tls.root_ca}
        if settings.tls.certificate and settings.tls.private_key:
            tls |= {
                "listen_certificate": settings.tls.certificate,
                "listen_private_key": settings.tls.private_key,
                "connect_certificate": settings.tls.certificate,
                "connect_private_key": settings.tls.private_key,
                "enable_mtls": True,
            }
        config.insert_json5("transport/link/tls", json.dumps(tls))
    for key, value in settings.extra:
        config.insert_json5(key, value)
    return config


def open_session(settings: ZenohSettings) -> Any:
    """A Zenoh session for `settings`; a failure says which endpoints could not be used."""
    return open_config(zenoh_config(settings), settings)


def open_config(config: Any, settings: ZenohSettings, what: str = "") -> Any:
    """`zenoh.open(config)`; a failure says which endpoints could not be used and why (the
    TLS refusal Zenoh logged, see `agent.runtime.zenoh_log`)."""
    import zenoh

    from agent.runtime.tls import failure_reason
    from agent.runtime.zenoh_log import clean
    from protocol.errors import ConfigError

    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        endpoints = ", ".join(settings.listen + settings.connect) or "no endpoints"
        what = what or f"a Zenoh {settings.mode} session"
        why = failure_reason() or clean(str(exc))
        raise ConfigError(f"cannot open {what} ({endpoints}): {why}") from None


class ZenohBus:
    """The real adapter over one Zenoh session."""

    def __init__(
        self, settings: ZenohSettings, loop: asyncio.AbstractEventLoop | None = None
    ) -> None:
        self.loop = loop or asyncio.get_running_loop()
        self.session = open_session(settings)
        self._publishers: dict[str, Any] = {}
        self._declared: list[Any] = []  # subscribers and liveliness tokens, kept referenced
        self._coalescers: list[Coalescer] = []
        self._samples: list[Coalescer] = []  # the subscriptions' (not liveliness watchers')
        self._waiting: dict[Coalescer, None] = {}  # deferred samples wait in these, in order
        self.closed = False
        self._commands: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
        self._command_thread: threading.Thread | None = None

    @property
    def superseded(self) -> int:
        return sum(c.superseded for c in self._coalescers)

    @property
    def overflowed(self) -> int:
        return sum(c.overflowed for c in self._coalescers)

    def publish(self, key: str, payload: bytes) -> None:
        if self.closed:
            return
        if is_command(key):  # reliable and blocking under congestion: off the loop, in order
            if self._command_thread is None:
                self._command_thread = threading.Thread(
                    target=self._publish_commands, name="cpf-bus-commands", daemon=True
                )
                self._command_thread.start()
            self._commands.put((key, bytes(payload)))
            return
        publisher = self._publishers.get(key)
        if publisher is None:
            import zenoh

            status = is_status(key)  # batched, behind events (module docstring)
            publisher = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                express=not status,
                priority=zenoh.Priority.DATA_LOW if status else zenoh.Priority.DATA,
            )
            self._publishers[key] = publisher
        publisher.put(payload)

    def _publish_commands(self) -> None:
        """The command publishing thread: never dropped by congestion (an ABORT must get
        through), so it may block, here rather than on the loop."""
        import zenoh

        publishers: dict[str, Any] = {}
        try:
            while (item := self._commands.get()) is not None:
                key, payload = item
                if key not in publishers:
                    publishers[key] = self.session.declare_publisher(
                        key,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        priority=zenoh.Priority.INTERACTIVE_HIGH,
                        reliability=zenoh.Reliability.RELIABLE,
                        express=True,
                    )
                publishers[key].put(payload)
        except zenoh.ZError:  # the session is closing under us
            pass
        finally:
            for publisher in publishers.values():
                try:
                    publisher.undeclare()
                except zenoh.ZError:
                    pass

    def subscribe(
        self, key_expr: str, callback: SampleCallback, admission: Admission | None = None
    ) -> None:
        coalescer = Coalescer(self.loop, callback, admission, threadsafe=True,
                              waiting=self._waiting)  # fmt: skip
        self._coalescers.append(coalescer)
        self._samples.append(coalescer)

        def on_sample(sample: Any) -> None:  # Zenoh thread
            coalescer.offer(str(sample.key_expr), sample.payload.to_bytes())

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def defer(self, on: bool) -> None:
        """State and status samples wait for `deliver` (module docstring)."""
        for coalescer in self._samples:
            coalescer.defer(on)

    def deliver(self) -> None:
        deliver_waiting(self._waiting)

    def declare_alive(self, key: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key))

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> None:
        import zenoh

        coalescer = Coalescer(self.loop, callback, threadsafe=True)
        self._coalescers.append(coalescer)

        def on_sample(sample: Any) -> None:  # Zenoh thread
            coalescer.offer(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._declared.append(
            self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        )

    async def aclose(self) -> None:
        """`close` on a worker thread: undeclaring and closing a session may wait on the
        network, and the event loop must not."""
        await asyncio.to_thread(self.close)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self._command_thread is not None:
            self._commands.put(None)
            self._command_thread.join(timeout=COMMAND_DRAIN_S)
        for entity in reversed(self._declared):
            entity.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._declared.clear()
        self._publishers.clear()
        self.session.close()


async def open_bus(
    settings: ZenohSettings, loop: asyncio.AbstractEventLoop | None = None
) -> ZenohBus:
    """A `ZenohBus` opened on a worker thread (opening a session can take a while: scouting,
    TLS handshakes), its callbacks bridged to `loop` (default: the running one)."""
    loop = loop or asyncio.get_running_loop()
    return await asyncio.to_thread(ZenohBus, settings, loop)


def endpoints(values: Sequence[str]) -> tuple[str, ...]:
    """Endpoints as given on a command line or in a file, each checked for a known scheme."""
    from protocol.errors import ConfigError

    out = []
    for value in values:
        scheme, sep, rest = value.partition("/")
        if not sep or scheme not in ("tcp", "udp", "tls", "quic", "unixsock-stream") or not rest:
            raise ConfigError(
                f"endpoint {value!r} must look like tcp/127.0.0.1:7447 (or tls/..., udp/...)"
            )
        out.append(value)
    return tuple(out)
