"""What the agent publishes: events on its state key, STATUS/READY on its status key, START.

STATUS (READY while hovering for START) goes out every `status_period_s` with the lifecycle
code in its flags (`protocol.lifecycle.Phase`, `protocol.wire.with_state`), FLAG_ARRIVED once
the vehicle has arrived, FLAG_HOLDING while aborting, and the vehicle's γ and mission time
(−1 before START). It is not coordination traffic: events are.

The STATUS goes out on a grid of the wall clock, `turn·period_s + k·period_s` (`turn` is the
vehicle's `agent.runtime.clock.slot`), so the fleet's vehicles take turns; a new phase is
announced at the vehicle's next step of a grid of `announce_s` (offset by `turn` in the same
way), as a poll of the phase that often would find it, and the STATUS after it is again on
the period's grid. A grid from the last STATUS instead made every phase the fleet enters at
once (COORDINATING at START, ARRIVED) line all the STATUS up within 0.1 s for the rest of the
flight: with 40 agents on two cores, 1,560 deliveries at the same instant every second made
half the late ticks. `announce_s` is `PHASE_POLL_S`, or `ANNOUNCE_S_PER_VEHICLE` per vehicle
of the fleet if longer (at most a period), so such an announcement costs the fleet no more a
second than its periodic STATUS: 40 ARRIVED within 0.1 s held every agent's next tick up
past half a period. ABORT is announced within `PHASE_POLL_S` whatever the fleet's size. The
loop sleeps until the period's step or until the agent says the phase changed
(`phase_changed`), not polling: a wake-up of the loop costs ~0.1–0.25 ms of CPU on an idle
core, and ten polls a second were ~0.1–0.25 % of a core per agent.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Sequence

from agent.core.coordination import Sample
from agent.runtime.bus import Bus
from agent.runtime.clock import Clock, next_on_grid, slot
from protocol import keys
from protocol.lifecycle import Phase
from protocol.wire import FLAG_ARRIVED, FLAG_HOLDING, Kind, Sender, with_state

PHASE_POLL_S = 0.1  # a new phase is announced at most this late, or (module docstring)
ANNOUNCE_S_PER_VEHICLE = 0.02  # this long per vehicle of the fleet


def status_flags(phase: Phase, arrived: bool) -> int:
    """The flags of a STATUS in `phase` (`arrived`: the coordination reached t_f)."""
    flags = 0
    if phase in (Phase.ARRIVED, Phase.LAND, Phase.DONE) and arrived:
        flags |= FLAG_ARRIVED
    if phase is Phase.ABORT:
        flags |= FLAG_HOLDING
    return with_state(flags, int(phase))


class Outbox:
    def __init__(
        self,
        bus: Bus,
        sender: Sender,
        mission_id: int,
        vehicle_id: int,
        fleet: Sequence[int] = (),  # the mission's vehicle ids (default: this one alone)
    ) -> None:
        self.bus, self.sender, self.mid, self.vid = bus, sender, mission_id, vehicle_id
        fleet = fleet or (vehicle_id,)
        self.turn = slot(fleet, vehicle_id)  # where on the fleet's grids its STATUS goes
        self.vehicles = len(fleet)  # how long a phase change the fleet shares is spread
        self.gamma = 0.0  # what STATUS and START carry: the newest (γ, γ̇)
        self.gamma_dot = 0.0
        self._changed: asyncio.Future | None = None  # set by `phase_changed`

    def publish(self, key: str, kind: Kind, t_s: float, flags: int = 0) -> None:
        payload = self.sender.encode(kind, t_s, self.gamma, self.gamma_dot, flags)
        self.bus.publish(key, payload)

    def send_event(self, sample: Sample, flags: int) -> None:
        payload = self.sender.encode(Kind.EVENT, sample.t_s, sample.gamma, sample.gamma_dot, flags)
        self.bus.publish(keys.state(self.mid, self.vid), payload)

    def send_keepalive(self, sample: Sample, flags: int) -> None:
        """The last event sample again (its own t_s, γ, γ̇; a new seq): repairs a loss."""
        payload = self.sender.encode(
            Kind.KEEPALIVE, sample.t_s, sample.gamma, sample.gamma_dot, flags
        )
        self.bus.publish(keys.state(self.mid, self.vid), payload)

    def start(self, epoch_s: float) -> None:
        self.publish(keys.cmd(self.mid), Kind.START, epoch_s)

    async def status_loop(
        self,
        clock: Clock,
        period_s: float,
        now: Callable[[], tuple[Phase, float, bool, float, float]],
    ) -> None:
        """Forever: `now()` gives (phase, mission time or −1, arrived, γ, γ̇) to announce;
        every `period_s`, and at the vehicle's next step of the announcing grid after a change
        of phase (within `PHASE_POLL_S` for a small fleet and for ABORT: READY heard soon lets
        the fleet send START without waiting out a period; module docstring)."""
        offset = clock.wall_s() - clock.monotonic_s()  # the grids are on the wall clock
        announce_s = min(period_s, max(PHASE_POLL_S, ANNOUNCE_S_PER_VEHICLE * self.vehicles))
        period_phase = self.turn * period_s - offset
        # The last step of the period's grid slept to: the next STATUS is on a later one, not
        # the same again after a timer that fired a hair early.
        reached = -math.inf
        while True:
            phase, t_s, arrived, self.gamma, self.gamma_dot = now()
            kind = Kind.READY if phase is Phase.READY else Kind.STATUS
            self.publish(keys.status(self.mid, self.vid), kind, t_s, status_flags(phase, arrived))
            due = next_on_grid(period_s, period_phase, max(clock.monotonic_s(), reached))
            if await self._sleep_unless_changed(clock, due):
                reached = due
            elif now()[0] is not phase:
                # the vehicle's step of the announcing grid (at most `due`), the short one
                # once the phase is ABORT, also if it became ABORT meanwhile
                while True:
                    step_s = PHASE_POLL_S if now()[0] is Phase.ABORT else announce_s
                    step = next_on_grid(step_s, self.turn * step_s - offset, clock.monotonic_s())
                    if await self._sleep_unless_changed(clock, min(step, due)):
                        break
                if step >= due:
                    reached = due

    async def _sleep_unless_changed(self, clock: Clock, until: float) -> bool:
        """Sleep until `until` or until `phase_changed`; True if slept to `until`."""
        self._changed = changed = asyncio.get_running_loop().create_future()
        sleep = asyncio.ensure_future(clock.sleep_until(until))
        try:
            await asyncio.wait((sleep, changed), return_when=asyncio.FIRST_COMPLETED)
            return sleep.done()
        finally:
            sleep.cancel()

    def phase_changed(self) -> None:
        """The agent entered a new phase: the status loop announces it (`status_loop`)."""
        if self._changed is not None and not self._changed.done():
            self._changed.set_result(None)
