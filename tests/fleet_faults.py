"""Helpers of the fault tests (tests/test_liveness.py, tests/test_policy.py): the trio mission
(a star: vehicle 1 is heard by 2 and 3) flown in process with a fault injected a few seconds
into the coordinated flight, and what a user reads afterwards."""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

from inprocess_util import soon

from agent.inprocess.fleet import InProcessFleet, Options, Result
from agent.inprocess.loop import VirtualTimeLoop
from agent.runtime.events import read_events
from protocol.lifecycle import Phase
from protocol.mission import Faults, load_mission

TRIO = Path(__file__).resolve().parent / "missions" / "trio.toml"
FAULT_AFTER_S = 3.0  # into the coordinated flight (t_f = 10 s)


def fly_with_fault(
    tmp_path: Path,
    fault: Callable[[InProcessFleet], None],
    options: Options | None = None,
    **faults: object,
) -> tuple[InProcessFleet, Result, float]:
    """The trio with `[faults]` fields `faults`; `fault(fleet)` is called FAULT_AFTER_S after
    vehicle 1 starts coordinating. Returns the fleet, its result and the mission time of the
    fault."""
    mission = load_mission(TRIO)
    mission = dataclasses.replace(mission, faults=dataclasses.replace(Faults(), **faults))
    at: list[float] = []

    async def inject(fleet: InProcessFleet) -> None:
        while fleet.agents[1].phase is not Phase.COORDINATING:  # noqa: ASYNC110
            await asyncio.sleep(0.02)
        await asyncio.sleep(FAULT_AFTER_S)
        at.append(fleet.agents[2].mission_clock.t_s(fleet.loop.time()))
        fault(fleet)

    loop = VirtualTimeLoop()
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(mission, TRIO, tmp_path, loop, options or soon(TRIO))
        result = runner.run(fleet.run(inject(fleet)))
    return fleet, result, at[0]


def events(out: Path, vid: int, name: str) -> list[dict]:
    return [e for e in read_events(out / f"events-{vid}.jsonl") if e["event"] == name]


def aborts(out: Path, vid: int) -> list[dict]:
    return [e for e in events(out, vid, "transition") if e["to"] == "ABORT"]


def phases(out: Path, vid: int) -> list[str]:
    return [e["to"] for e in events(out, vid, "transition")]


def on_ground_in_the_simulator(fleet: InProcessFleet, after_s: float = 60.0) -> dict[int, bool]:
    """Each vehicle landed and disarmed per the simulator's own state, within `after_s` of
    simulated time after the agents finished (a vehicle left to its failsafe needs the time)."""
    def down() -> dict[int, bool]:
        vehicles = {vid: fleet.world.endpoint(vid).vehicle for vid in fleet.mission.ids}
        return {vid: bool(v.landed and not v.armed) for vid, v in vehicles.items()}

    until = fleet.world.sim_t_s + after_s
    while not all(down().values()) and fleet.world.sim_t_s < until:  # no longer than needed
        fleet.world.fleet.advance(min(until, fleet.world.sim_t_s + 0.5))
    return down()


def estimates(out: Path, receiver: int, sender: int) -> list[tuple[float, float]]:
    """(t_s, γ̂ of `sender`) from `receiver`'s flight log."""
    with (out / f"flight-{receiver}.csv").open() as f:
        return [(float(r["t_s"]), float(r[f"gamma_hat_{sender}"])) for r in csv.DictReader(f)]


def used_until(rows: list[tuple[float, float]]) -> float:
    """The last time the estimate was still used (a number, not NaN)."""
    return max(t for t, g in rows if not math.isnan(g))
