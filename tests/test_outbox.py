"""The agent's STATUS loop (`agent.runtime.outbox`): once a period on the vehicle's own turn of
the fleet's grid, a new phase announced at that turn too (within `PHASE_POLL_S`, or longer in
a large fleet, but never for an ABORT), so a fleet that changes phase at one instant does not
line its STATUS up for the rest of the flight."""

from __future__ import annotations

import asyncio

import pytest

from agent.inprocess.loop import DEFAULT_EPOCH_WALL_S, VirtualClock, run_virtual
from agent.runtime.outbox import ANNOUNCE_S_PER_VEHICLE, PHASE_POLL_S, Outbox
from protocol.lifecycle import Phase
from protocol.wire import Sender, decode

MISSION = 0x1234
IDS = (1, 2, 3, 4)
PERIOD_S = 1.0
CHANGE_AT_S = 2.37  # every vehicle enters a new phase at this instant (a START heard by all)


class Recorder:
    """A bus that notes when each STATUS went out and the phase it announced."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.sent: list[tuple[float, int]] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.sent.append((self.loop.time(), decode(payload, None).state_code))


def fleet_status(fleet=IDS, flown=IDS, to=Phase.COORDINATING) -> dict[int, list]:
    """The STATUS of vehicles `flown` of mission `fleet`: READY, then `to` at CHANGE_AT_S."""

    async def fly(loop) -> dict[int, list[tuple[float, int]]]:
        clock = VirtualClock(loop)
        phase = {vid: Phase.READY for vid in flown}
        buses = {vid: Recorder(loop) for vid in flown}
        boxes = {vid: Outbox(buses[vid], Sender(MISSION, vid), MISSION, vid, fleet)
                 for vid in flown}  # fmt: skip
        loops = [
            asyncio.create_task(
                boxes[v].status_loop(clock, PERIOD_S, lambda v=v: (phase[v], -1.0, False, 0, 0))
            )
            for v in flown  # all started at one instant
        ]
        await asyncio.sleep(CHANGE_AT_S)
        for vid in flown:
            phase[vid] = to
            boxes[vid].phase_changed()
        await asyncio.sleep(6.0)
        for task in loops:
            task.cancel()
        await asyncio.gather(*loops, return_exceptions=True)
        return {vid: bus.sent for vid, bus in buses.items()}

    return run_virtual(fly)[0]


def gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in zip(times, times[1:], strict=False)]


def on_turn(t: float, step_s: float, turn: float) -> bool:
    """Whether `t` (virtual seconds) is on the grid of `step_s` at `turn`, on the wall clock."""
    r = ((DEFAULT_EPOCH_WALL_S + t) / step_s - turn) % 1.0
    return min(r, 1.0 - r) < 1e-5  # (a hair under a whole step wraps to nearly 1)


def test_status_goes_out_on_each_vehicle_turn_and_a_phase_change_keeps_the_turns():
    sent = fleet_status()
    for vid, notes in sent.items():
        times = [t for t, _ in notes]
        turn = (vid - 1) / len(IDS)
        assert times[0] == 0.0  # the first one at once
        assert max(gaps(times)) <= PERIOD_S + 1e-9  # never rarer than a period
        (announced,) = [t for t, code in notes if code == Phase.COORDINATING
                        and CHANGE_AT_S < t <= CHANGE_AT_S + PHASE_POLL_S]  # fmt: skip
        assert on_turn(announced, PHASE_POLL_S, turn)  # (4 vehicles: the shortest step)
        periodic = [t for t in times[1:] if t != announced]
        # One a period, before the change and after it: the announcement moved none of them,
        # each on the vehicle's own turn of the period.
        steps = gaps(periodic)
        assert len(steps) >= 7 and steps == pytest.approx([PERIOD_S] * len(steps), abs=1e-9)
        assert all(on_turn(t, PERIOD_S, turn) for t in periodic)
    # Taking turns: no two vehicles' STATUS within a quarter period of each other after the
    # first, and the announcements of one change at distinct instants.
    later = sorted(t for notes in sent.values() for t, _ in notes if t > 0.0)
    first_s = CHANGE_AT_S + PHASE_POLL_S
    coordinating = sorted(t for notes in sent.values() for t, c in notes
                          if c == Phase.COORDINATING and t <= first_s)  # fmt: skip
    assert len(set(coordinating)) == len(IDS)
    periodic_all = [t for t in later if t not in coordinating]
    assert min(gaps(periodic_all)) >= PERIOD_S / 4 - 1e-6


@pytest.mark.parametrize("to", [Phase.ARRIVED, Phase.ABORT])
def test_a_large_fleet_spreads_what_it_announces_together_but_not_an_abort(to):
    fleet = tuple(range(1, 41))  # 40 vehicles: announcements spread over 0.8 s, ABORT's 0.1 s
    step_s = PHASE_POLL_S if to is Phase.ABORT else ANNOUNCE_S_PER_VEHICLE * len(fleet)
    assert step_s == pytest.approx(0.8 if to is Phase.ARRIVED else 0.1)
    sent = fleet_status(fleet, flown=(1, 11, 21, 31), to=to)
    for vid, notes in sent.items():
        turn = (vid - 1) / len(fleet)
        announced = min(t for t, code in notes if code == to)
        assert CHANGE_AT_S < announced <= CHANGE_AT_S + step_s
        # on its turn of the announcing step, or of the period if that came first
        assert on_turn(announced, step_s, turn) or on_turn(announced, PERIOD_S, turn)


def test_an_abort_while_an_announcement_waits_its_turn_goes_out_within_the_short_step():
    fleet = tuple(range(1, 41))  # announcements spread over 0.8 s
    vid, abort_at_s = 31, CHANGE_AT_S + 0.05  # its turn of 0.8 s is 0.6 s after the change

    async def fly(loop) -> list[tuple[float, int]]:
        clock, bus = VirtualClock(loop), Recorder(loop)
        box = Outbox(bus, Sender(MISSION, vid), MISSION, vid, fleet)
        phase = [Phase.READY]
        task = asyncio.create_task(
            box.status_loop(clock, PERIOD_S, lambda: (phase[0], -1.0, False, 0, 0))
        )
        for at_s, to in ((CHANGE_AT_S, Phase.COORDINATING), (abort_at_s, Phase.ABORT)):
            await asyncio.sleep(at_s - loop.time())
            phase[0] = to
            box.phase_changed()
        await asyncio.sleep(2.0)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return bus.sent

    sent, _ = run_virtual(fly)
    aborted = min(t for t, code in sent if code == Phase.ABORT)
    assert abort_at_s < aborted <= abort_at_s + PHASE_POLL_S
    assert on_turn(aborted, PHASE_POLL_S, (vid - 1) / len(fleet))
