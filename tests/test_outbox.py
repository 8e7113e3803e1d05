"""The agent's STATUS loop (`agent.runtime.outbox`): once a period on the vehicle's own turn of
the fleet's grid, a new phase announced within `PHASE_POLL_S` at that turn too, so a fleet
that changes phase at one instant does not line its STATUS up for the rest of the flight."""

from __future__ import annotations

import asyncio

import pytest

from agent.inprocess.loop import DEFAULT_EPOCH_WALL_S, VirtualClock, run_virtual
from agent.runtime.outbox import PHASE_POLL_S, Outbox
from protocol.lifecycle import Phase
from protocol.wire import Sender, decode

MISSION = 0x1234
IDS = (1, 2, 3, 4)
PERIOD_S = 1.0
CHANGE_AT_S = 2.37  # every vehicle enters COORDINATING at this instant (a START heard by all)


class Recorder:
    """A bus that notes when each STATUS went out and the phase it announced."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.sent: list[tuple[float, int]] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.sent.append((self.loop.time(), decode(payload, None).state_code))


async def fleet_status(loop) -> dict[int, list[tuple[float, int]]]:
    clock = VirtualClock(loop)
    phase = {vid: Phase.READY for vid in IDS}
    buses = {vid: Recorder(loop) for vid in IDS}
    boxes = {
        vid: Outbox(buses[vid], Sender(MISSION, vid), MISSION, vid, (vid - 1) / len(IDS))
        for vid in IDS
    }
    loops = [
        asyncio.create_task(
            boxes[vid].status_loop(clock, PERIOD_S, lambda v=vid: (phase[v], -1.0, False, 0, 0))
        )
        for vid in IDS  # all started at one instant
    ]
    await asyncio.sleep(CHANGE_AT_S)
    for vid in IDS:
        phase[vid] = Phase.COORDINATING
        boxes[vid].phase_changed()
    await asyncio.sleep(6.0)
    for task in loops:
        task.cancel()
    await asyncio.gather(*loops, return_exceptions=True)
    return {vid: bus.sent for vid, bus in buses.items()}


def gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in zip(times, times[1:], strict=False)]


def test_status_goes_out_on_each_vehicle_turn_and_a_phase_change_keeps_the_turns():
    sent, _ = run_virtual(fleet_status)
    wall0 = DEFAULT_EPOCH_WALL_S  # the virtual clock's wall time at 0: the grids are on it
    for vid, notes in sent.items():
        times = [t for t, _ in notes]
        turn = (vid - 1) / len(IDS)
        assert times[0] == 0.0  # the first one at once
        assert max(gaps(times)) <= PERIOD_S + 1e-9  # never rarer than a period
        (announced,) = [t for t, code in notes if code == Phase.COORDINATING
                        and CHANGE_AT_S < t <= CHANGE_AT_S + PHASE_POLL_S]  # fmt: skip
        assert ((wall0 + announced) / PHASE_POLL_S - turn) % 1.0 == pytest.approx(0, abs=1e-6)
        periodic = [t for t in times[1:] if t != announced]
        # One a period, before the change and after it: the announcement moved none of them.
        steps = gaps(periodic)
        assert len(steps) >= 7 and steps == pytest.approx([PERIOD_S] * len(steps), abs=1e-9)
        for t in periodic:  # each on the vehicle's own turn of the period, before and after
            assert ((wall0 + t) / PERIOD_S - turn) % 1.0 == pytest.approx(0, abs=1e-6)
    # Taking turns: no two vehicles' STATUS within a quarter period of each other after the
    # first, and the announcements of one change spread over the poll interval.
    later = sorted(t for notes in sent.values() for t, _ in notes if t > 0.0)
    first_s = CHANGE_AT_S + PHASE_POLL_S
    coordinating = sorted(t for notes in sent.values() for t, c in notes
                          if c == Phase.COORDINATING and t <= first_s)  # fmt: skip
    assert len(set(coordinating)) == len(IDS)
    periodic_all = [t for t in later if t not in coordinating]
    assert min(gaps(periodic_all)) >= PERIOD_S / 4 - 1e-6
