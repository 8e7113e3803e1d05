"""Agent behaviours no real-process rig could reach cheaply, tested with the real `Agent`s in
process on virtual time (`agent.inprocess`): the e_PF limit, a START that comes too late, the
staging timeout, and the vehicle link lost while landing."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import pytest
from inprocess_util import BLOCK_LIMIT_S, assert_not_blocked, soon

from agent.inprocess.fleet import InProcessFleet, Options, Result
from agent.inprocess.loop import VirtualTimeLoop
from agent.runtime.events import read_events
from protocol.lifecycle import Phase
from protocol.mission import load_mission
from protocol.wire import Kind
from sim.config import Fault, Wind

PAIR = Path(__file__).resolve().parent / "missions" / "pair.toml"


def fly(
    tmp_path: Path, options: Options, *side, path: Path = PAIR
) -> tuple[InProcessFleet, Result]:
    """The pair mission (or `path`'s) in process; `side`: functions of the fleet giving
    coroutines run alongside the agents; fails if the loop was blocked for more than
    `BLOCK_LIMIT_S`."""
    loop = VirtualTimeLoop()
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(load_mission(path), path, tmp_path, loop, options)
        result = runner.run(fleet.run(*(make(fleet) for make in side)))
    assert_not_blocked(loop, BLOCK_LIMIT_S)  # no callback blocked the loop (computing, waiting)
    return fleet, result


async def phase_reached(fleet: InProcessFleet, vid: int, phase: Phase) -> None:
    while fleet.agents[vid].phase is not phase:  # noqa: ASYNC110  (virtual time: polls are free)
        await asyncio.sleep(0.02)


def events(out: Path, vid: int, name: str) -> list[dict]:
    return [e for e in read_events(out / f"events-{vid}.jsonl") if e["event"] == name]


def aborts(out: Path, vid: int) -> list[dict]:
    return [e for e in events(out, vid, "transition") if e["to"] == "ABORT"]


def finished(out: Path, vid: int) -> dict:
    (record,) = events(out, vid, "agent_finished")
    return record


def with_safety(**limits):
    return lambda c: dataclasses.replace(c, safety=dataclasses.replace(c.safety, **limits))


def test_a_vehicle_pushed_off_its_path_aborts_on_the_e_pf_limit_and_lands(tmp_path):
    pushed_at: list[float] = []

    async def push(fleet: InProcessFleet) -> None:
        await phase_reached(fleet, 1, Phase.COORDINATING)
        await asyncio.sleep(2.0)
        pushed_at.append(fleet.agents[1].events.mission_t_s)
        fleet.world.inject(Fault("push", 1, 0.0, duration_s=3.0, force_ned_n=(0.0, 30.0, 0.0)))

    fleet, result = fly(tmp_path, soon(configure=with_safety(max_e_pf_m=6.0)), push)
    (abort,) = aborts(tmp_path, 1)
    assert abort["kind"] == "safety" and "path-following error" in abort["why"]
    assert abort["e_pf_m"] > 6.0 and abort["t_s"] > pushed_at[0] > 0.0
    assert finished(tmp_path, 1)["on_ground"] and result.exit_codes[1] == 1
    assert not aborts(tmp_path, 2) and result.exit_codes[2] == 0  # the other one flies on


def test_a_start_older_than_max_late_start_s_is_refused_and_nobody_moves(tmp_path):
    """Flown at a 10 Hz control rate, whose agents ask for position at 20 Hz (the least,
    `agent.runtime.link.position_rate_hz`) and get it."""
    slow = tmp_path / "pair-10hz.toml"
    slow.write_text(PAIR.read_text().replace("rate_hz = 20", "rate_hz = 10", 1))
    out = tmp_path / "run"

    async def late_start(fleet: InProcessFleet) -> None:
        while not all(fleet.phases.get(v) == Phase.READY for v in fleet.mission.ids):  # noqa: ASYNC110
            await asyncio.sleep(0.1)
        fleet.command(Kind.START, fleet.clock.wall_s() - 5.0)  # 5 s ago: γ would jump
        await asyncio.sleep(2.0)
        fleet.command(Kind.ABORT, fleet.clock.wall_s())

    fleet, result = fly(out, Options(operator=False), late_start, path=slow)
    assert fleet.mission.rate_hz == 10.0
    for vid in (1, 2):
        (refused,) = events(out, vid, "start_refused")
        assert "in the past" in refused["why"] and "Send a new START" in refused["why"]
        phases = [e["to"] for e in events(out, vid, "transition")]
        assert "COORDINATING" not in phases and phases[-3:] == ["ABORT", "LAND", "DONE"]
        assert aborts(out, vid)[0]["kind"] == "operator"
        assert finished(out, vid)["on_ground"]
        assert not (out / f"flight-{vid}.csv").exists()  # never coordinated
        connected = events(out, vid, "transition")[1]
        assert connected["from"] == "CONNECT" and connected["position_asked_hz"] == 20.0
    for link in fleet.world.links:  # 20 samples a second of virtual time, not 50
        assert link.state.pos_samples == pytest.approx(20.0 * fleet.world.sim_t_s, abs=2)


def test_a_vehicle_that_cannot_settle_at_its_staging_point_times_out_and_lands(tmp_path):
    gusty = soon(
        configure=with_safety(staging_timeout_s=8.0, staging_tolerance_m=0.05),
        adjust_fleet=lambda f: dataclasses.replace(f, wind=Wind(gust_sigma_m_s=2.0)),
        vehicles=(2,),  # vehicle 2 of the pair alone: the staging timeout is each agent's own
    )
    fleet, result = fly(tmp_path, gusty)
    vid = 2
    (abort,) = aborts(tmp_path, vid)
    assert abort["kind"] == "vehicle"
    assert abort["why"].startswith("staging point not reached: still")
    phases = [e["to"] for e in events(tmp_path, vid, "transition")]
    assert "READY" not in phases and phases[-2:] == ["LAND", "DONE"]
    assert finished(tmp_path, vid)["on_ground"] and result.exit_codes[vid] == 1
    assert not result.ready


def test_the_link_lost_while_landing_leaves_the_vehicle_to_its_failsafe(tmp_path):
    async def cut_during_land(fleet: InProcessFleet) -> None:
        await phase_reached(fleet, 2, Phase.LAND)
        while not fleet.links[2].commands or fleet.links[2].commands[-1][1] != "land":  # noqa: ASYNC110
            await asyncio.sleep(0.02)
        fleet.links[2].cut()

    fleet, result = fly(tmp_path, soon(), cut_during_land)
    (abort,) = aborts(tmp_path, 2)
    assert abort["kind"] == "link" and abort["why"] == "vehicle link lost while landing"
    record = finished(tmp_path, 2)
    assert record["outcome"] == "link lost; vehicle left to its failsafe"
    assert not record["on_ground"] and result.exit_codes[2] == 1
    vehicle = fleet.world.endpoint(2).vehicle
    fleet.world.fleet.advance(fleet.world.sim_t_s + 20.0)  # the simulator, without the agent
    assert vehicle.landed and not vehicle.armed  # PX4's LAND went on without the link
    assert result.exit_codes[1] == 0


def test_telemetry_that_stalls_and_comes_back_after_a_lost_link_abort_lands_the_vehicle(tmp_path):
    """Vehicle 2's telemetry stops for 2 s while it hovers READY (its commands still reach it,
    as under an overloaded host): the lost link aborts it and the hold takes it out of
    offboard, where no offboard-loss failsafe would ever land it. The telemetry is back within
    the link-loss limit, so the agent lands it and says so."""

    async def stall_in_ready(fleet: InProcessFleet) -> None:
        await phase_reached(fleet, 2, Phase.READY)
        fleet.links[2].freeze()
        await asyncio.sleep(2.0)
        fleet.links[2].restore()

    fleet, result = fly(tmp_path, soon(), stall_in_ready)
    (abort,) = aborts(tmp_path, 2)
    assert abort["kind"] == "link" and abort["why"].startswith("vehicle link lost")
    (back,) = events(tmp_path, 2, "link_back")
    assert back["telemetry_age_s"] <= 1.5
    phases = [e["to"] for e in events(tmp_path, 2, "transition")]
    assert phases[-3:] == ["ABORT", "LAND", "DONE"]
    assert finished(tmp_path, 2)["on_ground"] and result.exit_codes[2] == 1
    vehicle = fleet.world.endpoint(2).vehicle
    assert vehicle.landed and not vehicle.armed  # the simulator agrees


def test_a_vehicle_pushed_down_in_flight_aborts_below_min_altitude(tmp_path):
    async def push_down(fleet: InProcessFleet) -> None:
        await phase_reached(fleet, 2, Phase.COORDINATING)
        await asyncio.sleep(3.0)
        fleet.world.inject(Fault("push", 2, 0.0, duration_s=2.0, force_ned_n=(0.0, 0.0, 40.0)))

    fleet, result = fly(tmp_path, soon(), push_down)
    (abort,) = aborts(tmp_path, 2)
    assert abort["kind"] == "safety" and "below min_altitude_m = 2" in abort["why"]
    assert finished(tmp_path, 2)["on_ground"] and result.exit_codes[2] == 1
    assert result.exit_codes[1] == 0


def test_an_abort_whose_hold_is_not_acknowledged_reports_hold_failed(tmp_path):
    async def abort_into_a_dead_link(fleet: InProcessFleet) -> None:
        await phase_reached(fleet, 1, Phase.READY)
        fleet.links[1].cut()  # the ABORT reaches the agent, nothing reaches the vehicle
        fleet.command(Kind.ABORT, fleet.clock.wall_s())

    fleet, result = fly(tmp_path, Options(operator=False), abort_into_a_dead_link)
    (abort,) = aborts(tmp_path, 1)
    assert abort["kind"] == "operator"
    (hold_failed,) = events(tmp_path, 1, "hold_failed")
    assert hold_failed["why"] == "not acknowledged"
    record = finished(tmp_path, 1)
    assert record["outcome"].startswith("land failed") and not record["on_ground"]
    assert result.exit_codes[1] == 1 and finished(tmp_path, 2)["on_ground"]
