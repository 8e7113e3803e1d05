"""Helpers of the agent's in-process tests: the real `Agent`s of a mission, the bundled
simulator's vehicles and the memory bus on virtual time (`agent.inprocess`), and what a user
reads afterwards (the event log, exit codes, the simulator's own state of a vehicle).

`fly` runs one flight and then fails the test if any callback of the event loop blocked it for
more than `BLOCK_LIMIT_S` (`agent.inprocess.loop.assert_not_blocked`: CPU time, or real time
spent waiting of its own accord; a machine busy with other work does not count).

`soon(mission_path, **fields)` is `Options(**fields)` with START given `shortest_lead_s` ahead,
the shortest lead `cpf fleet`'s start-lead warning accepts for the mission, instead of the 3 s
default: every vehicle still flies its whole run-up, and the fleet hovers READY (every agent at
the mission's rate, the simulator at 250 Hz per vehicle, on real CPU) no longer than that needs.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import math
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

from agent.fleetopts import START_IN_MAX_S, start_lead_warning
from agent.inprocess.fleet import InProcessFleet, Options, Result
from agent.inprocess.link import InProcessVehicle
from agent.inprocess.loop import VirtualTimeLoop, assert_not_blocked
from agent.runtime.agent import Phase
from agent.runtime.events import read_events
from protocol.mission import load_mission
from sim.px4modes import Mode

PAIR = Path(__file__).resolve().parent / "missions" / "pair.toml"
KEY = bytes.fromhex("5a" * 32)  # every in-process flight is authenticated, as cpf fleet's
BLOCK_LIMIT_S = 0.05  # the rule: a test fails when the loop blocks for longer
NOMINAL = ["CONNECT", "HEALTH", "ARM", "TAKEOFF", "STAGING", "READY", "COORDINATING",
           "ARRIVED", "LAND", "DONE"]  # fmt: skip
HOLD_COMMANDS = ("offboard stop", "hold")  # DO_SET_MODE AUTO.LOITER, as the agent sends it

Side = Callable[[InProcessFleet], Coroutine[Any, Any, Any]]


@functools.cache
def shortest_lead_s(mission_path: Path = PAIR) -> float:
    """The shortest START lead, in 0.1 s steps, that `agent.fleetopts.start_lead_warning`
    accepts for the mission: no vehicle's run-up is longer (pair, trio: 1.0 s; paper: 1.9 s)."""
    mission = load_mission(mission_path)
    for k in range(int(START_IN_MAX_S * 10) + 1):
        if start_lead_warning(mission, k / 10) is None:
            return k / 10
    raise ValueError(f"{mission_path}: no START lead up to {START_IN_MAX_S:g} s fits its run-ups")


def soon(mission_path: Path = PAIR, **fields: Any) -> Options:
    """`Options(**fields)` with START `shortest_lead_s(mission_path)` ahead (module docstring),
    plus the bus delay the options give rounded up to 0.1 s: START reaches the agents that much
    later, and the agent's two-tick tolerance alone would leave a few ms before it skips the
    run-up."""
    delay = math.ceil(fields.get("delay_s", 0.0) * 10 - 1e-9) / 10
    return Options(start_in_s=shortest_lead_s(mission_path) + delay, **fields)


def fly(
    out: Path,
    options: Options | None = None,
    *side: Side,
    mission_path: Path = PAIR,
    prepare: Callable[[InProcessFleet], None] | None = None,
) -> tuple[InProcessFleet, Result]:
    """Fly `mission_path` in process into `out`; `prepare(fleet)` before the agents start,
    `side`: functions of the fleet giving coroutines run alongside the agents. Asserts
    afterwards that the loop was never blocked for more than `BLOCK_LIMIT_S`."""
    loop = VirtualTimeLoop()
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(load_mission(mission_path), mission_path, out, loop,
                               options or soon(mission_path), key=KEY)  # fmt: skip
        if prepare is not None:
            prepare(fleet)
        result = runner.run(fleet.run(*(make(fleet) for make in side)))
    assert_not_blocked(loop, BLOCK_LIMIT_S)
    return fleet, result


def with_safety(**limits: Any) -> Callable:
    """`Options.configure`: the agents' safety limits changed."""
    return lambda c: dataclasses.replace(c, safety=dataclasses.replace(c.safety, **limits))


async def phase_reached(fleet: InProcessFleet, vid: int, phase: Phase) -> None:
    while fleet.agents[vid].phase is not phase:  # noqa: ASYNC110  (virtual time: polls are free)
        await asyncio.sleep(0.01)


async def flown_s(fleet: InProcessFleet, vid: int, t_s: float) -> None:
    """Until vehicle `vid` has flown `t_s` of coordinated flight (its mission time)."""
    await phase_reached(fleet, vid, Phase.COORDINATING)
    while (fleet.agents[vid].events.mission_t_s or -math.inf) < t_s:  # noqa: ASYNC110
        await asyncio.sleep(0.01)


def events(out: Path, vid: int, name: str | None = None) -> list[dict]:
    every = read_events(out / f"events-{vid}.jsonl")
    return every if name is None else [e for e in every if e["event"] == name]


def transitions(out: Path, vid: int) -> list[str]:
    return [e["to"] for e in events(out, vid, "transition")]


def aborts(out: Path, vid: int) -> list[dict]:
    return [e for e in events(out, vid, "transition") if e["to"] == "ABORT"]


def finished(out: Path, vid: int) -> dict:
    (record,) = events(out, vid, "agent_finished")
    return record


def on_the_ground(fleet: InProcessFleet, vid: int) -> bool:
    """The simulator's own state (not the agent's telemetry): landed, disarmed and still."""
    vehicle = fleet.world.endpoint(vid).vehicle
    speed = max(abs(v) for v in vehicle.state.vel_ned_m_s)
    return vehicle.landed and not vehicle.armed and speed < 0.1


def setpoints_around_hold(link: InProcessVehicle) -> tuple[int, int]:
    """(setpoints before, setpoints after) the agent's first command to HOLD once the vehicle
    was in OFFBOARD, from `link.wire`; asserts that the vehicle then reported HOLD."""
    assert link.wire is not None, "set link.wire = [] before the flight"
    seen_offboard, asked, held, before, after = False, False, False, 0, 0
    for what, detail in link.wire:
        if what == "mode":
            seen_offboard |= detail == Mode.OFFBOARD
            held |= asked and detail == Mode.HOLD
        elif what == "command":
            asked |= seen_offboard and detail in HOLD_COMMANDS
        elif asked:
            after += 1
        else:
            before += 1
    assert held, "the agent never held the vehicle from OFFBOARD"
    return before, after
