"""The agent's bus intake: decode, authenticate and file each message, keep what it says.

Three keys, each accepting only its kinds (state: EVENT and KEEPALIVE, status: STATUS and
READY, cmd: START and ABORT); a message of another kind, or published on another vehicle's
key, counts as malformed (in the final report) and the first of each kind per channel is
logged. What is kept: the latest sample per in-neighbour (consumed by the next coordinating
tick), every peer's phase (for auto-start), the first ABORT, and STARTs handed to the START
negotiation (`start.StartNegotiation`). Callbacks run on the event loop (the bus bridges).

Subscriptions are exact keys, never wildcards: one state key per in-neighbour (a periodic
trigger's N − 1 streams cost a vehicle only its in-degree), one status key per other vehicle
(READY and liveness of the whole fleet, at about 1 Hz each) and the command key; junk on any
other key never reaches this process. Each channel has an `admit.Admission`: size, tag,
mission, replay and a per-key rate bound are checked on the bus's receiving thread before a
sample is queued, and every refusal is counted and reported (`bus_dropped` events, at most one
per second per channel and reason, with counts). Those counts appear in `drops()` as `bus_*`
next to the receivers' own.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from agent.core.coordination import Sample
from agent.runtime.admit import Admission
from agent.runtime.bus import Bus
from agent.runtime.clock import Clock
from agent.runtime.safety import OPERATOR_ABORT
from agent.runtime.start import StartNegotiation
from protocol import keys
from protocol.lifecycle import Phase
from protocol.wire import COMMAND_KINDS, OPERATOR_ID, STATE_KINDS, Kind, Message, Receiver

STATUS_KINDS = frozenset({Kind.STATUS, Kind.READY})
Callback = Callable[[str, bytes], None]


class Listener(Protocol):
    """Another reader of the intake's state and status samples (`subscribe(also=...)`)."""

    def on_state(self, key: str, payload: bytes) -> None: ...

    def on_status(self, key: str, payload: bytes) -> None: ...


def _both(first: Callback, second: Callback) -> Callback:
    def both(key: str, payload: bytes) -> None:
        first(key, payload)
        second(key, payload)

    return both


class Inbox:
    def __init__(
        self,
        mission_id: int,
        vehicle_id: int,
        neighbours: tuple[int, ...] | list[int],
        start: StartNegotiation,
        clock: Clock,
        events: Any,  # agent.runtime.events.EventLog
        *,
        key: bytes | None = None,
    ) -> None:
        self.mid = mission_id
        self.vid = vehicle_id
        self.start = start
        self.clock = clock
        self.events = events
        self.key = key
        self.neighbours = tuple(neighbours)
        self.admissions: dict[str, Admission] = {}
        self.state_rx = Receiver(mission_id, key=key, neighbours=neighbours)
        self.status_rx = Receiver(mission_id, key=key)
        self.cmd_rx = Receiver(mission_id, key=key)
        self.pending: dict[int, Sample] = {}  # latest Sample per in-neighbour, not yet consumed
        self.rx_messages = 0
        self.abort_request: str | None = None
        self._misfiled_seen: set[tuple[str, Kind]] = set()

    def subscribe(self, bus: Bus, also: Listener | None = None) -> None:
        """Exact keys only (module docstring), each channel behind its admission. `also`
        (the agent's `liveness.Liveness`) gets every state and status sample after the
        intake, from the same subscription: one Zenoh callback and one wake-up of the loop
        per sample instead of two, which is what two subscriptions to a key cost."""
        loop = getattr(bus, "loop", None)
        for channel in ("state", "status", "cmd"):
            self.admissions[channel] = Admission(
                self.mid, self.key, report=self._report, loop=loop, channel=channel
            )
        on_state: Callback = self.on_state
        on_status: Callback = self.on_status
        if also is not None:
            on_state, on_status = _both(on_state, also.on_state), _both(on_status, also.on_status)
        for j in self.neighbours:
            bus.subscribe(keys.state(self.mid, j), on_state, self.admissions["state"])
        for j in self.start.ids:
            if j != self.vid:
                bus.subscribe(keys.status(self.mid, j), on_status, self.admissions["status"])
        bus.subscribe(keys.cmd(self.mid), self.on_cmd, self.admissions["cmd"])

    def _report(self, event: str, fields: dict) -> None:
        self.events.write(event, **fields)
        if fields["reason"] == "tag":
            self.start.auth_failures = self.auth_failures()

    def auth_failures(self) -> int:
        """Records refused for their authentication tag, on every channel."""
        return sum(a.drops["tag"] for a in self.admissions.values()) + sum(
            rx.drops["bad_tag"] for rx in (self.state_rx, self.status_rx, self.cmd_rx)
        )

    def take_samples(self) -> list[Sample]:
        """The samples received since the last call, one per in-neighbour."""
        received = list(self.pending.values())
        self.pending.clear()
        return received

    def drops(self) -> dict[str, dict[str, int]]:
        out = {"state": dict(self.state_rx.drops), "status": dict(self.status_rx.drops),
               "cmd": dict(self.cmd_rx.drops)}  # fmt: skip
        for channel, admission in self.admissions.items():
            out[channel].update({f"bus_{why}": n for why, n in admission.drops.items()})
        return out

    def _accept(
        self, rx: Receiver, key: str, payload: bytes, kinds: frozenset[Kind], channel: str
    ) -> Message | None:
        """The message if it passes the receiver's checks, was published on its sender's own
        key and is a kind that belongs on this channel; else counted as malformed."""
        message = rx.accept(payload)
        if message is None:
            return None
        if keys.vehicle_of(key) not in (None, message.sender):
            why = f"sender {message.sender} published on {key}"
        elif message.kind not in kinds:
            why = f"{message.kind.name} from {message.sender} on the {channel} key {key}"
        else:
            return message
        rx.drops["malformed"] += 1
        rx.last_error = why
        if (channel, message.kind) not in self._misfiled_seen:
            self._misfiled_seen.add((channel, message.kind))
            self.events.write("message_dropped", channel=channel, why=why)
        return None

    def on_state(self, key: str, payload: bytes) -> None:
        if keys.vehicle_of(key) == self.vid:
            return  # our own publication, delivered back locally
        message = self._accept(self.state_rx, key, payload, STATE_KINDS, "state")
        if message is None:
            return
        self.rx_messages += 1
        held = self.pending.get(message.sender)
        if held is None or message.t_s > held.t_s:  # a repeat never displaces a newer sample
            self.pending[message.sender] = Sample(
                message.sender, message.seq, message.t_s, message.gamma, message.gamma_dot
            )

    def on_status(self, key: str, payload: bytes) -> None:
        if keys.vehicle_of(key) == self.vid:
            return
        message = self._accept(self.status_rx, key, payload, STATUS_KINDS, "status")
        if message is not None:
            code = Phase.READY if message.kind is Kind.READY else message.state_code
            self.start.on_peer(message.sender, code, self.clock.monotonic_s(), message,
                               self.clock.wall_s())  # fmt: skip

    def on_cmd(self, key: str, payload: bytes) -> None:
        message = self._accept(self.cmd_rx, key, payload, COMMAND_KINDS, "cmd")
        if message is None:
            return
        if message.kind is Kind.ABORT and self.abort_request is None:
            self.abort_request = OPERATOR_ABORT if message.sender == OPERATOR_ID \
                else f"ABORT from vehicle {message.sender}"  # fmt: skip
        elif message.kind is Kind.START:
            for event, fields in self.start.on_start(
                message.t_s, message.sender, self.clock.wall_s()
            ):
                self.events.write(event, **fields)
