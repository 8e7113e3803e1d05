"""The lifecycle table: every legal path, ABORT from every phase, illegal events refused."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from agent.runtime.link import VehicleState
from protocol.lifecycle import (
    NOMINAL,
    TABLE,
    AbortKind,
    Action,
    Event,
    IllegalTransition,
    Phase,
    name_of,
    step,
    successors,
)
from protocol.wire import Kind, Message, with_state

NOMINAL_EVENTS = (
    Event.CONNECTED, Event.ON_GROUND, Event.ARMED, Event.TAKEN_OFF, Event.STAGED,
    Event.START_DUE, Event.ARRIVED, Event.HOLD_DONE, Event.LANDED,
)  # fmt: skip


def run(phase: Phase, events) -> tuple[list[Phase], list[Action]]:
    phases, actions = [phase], []
    for event in events:
        edge = step(phases[-1], event)
        phases.append(edge.phase)
        actions += edge.actions
    return phases, actions


def test_the_nominal_flight_visits_every_phase_in_order_with_its_actions():
    phases, actions = run(Phase.CONNECT, NOMINAL_EVENTS)
    assert tuple(phases) == NOMINAL
    assert actions == [
        Action.START_OFFBOARD, Action.DECLARE_ALIVE, Action.OPEN_FLIGHT_LOG, Action.DESCEND
    ]


def test_a_vehicle_already_flying_skips_arm_and_takeoff():
    events = (Event.CONNECTED, Event.IN_AIR, Event.NOT_STARTED, Event.STAGED)
    phases, actions = run(Phase.CONNECT, events)
    assert phases == [Phase.CONNECT, Phase.HEALTH, Phase.REJOIN, Phase.STAGING, Phase.READY]
    assert actions == [Action.START_OFFBOARD, Action.DECLARE_ALIVE]


def test_a_restart_mid_mission_rejoins_the_coordination_without_arming():
    events = (Event.CONNECTED, Event.IN_AIR, Event.REJOINED, Event.ARRIVED)
    phases, actions = run(Phase.CONNECT, events)
    assert phases == [Phase.CONNECT, Phase.HEALTH, Phase.REJOIN, Phase.COORDINATING,
                      Phase.ARRIVED]  # fmt: skip
    assert actions == [Action.START_OFFBOARD, Action.DECLARE_ALIVE, Action.OPEN_FLIGHT_LOG]
    assert step(Phase.REJOIN, Event.ABORT).phase is Phase.ABORT  # too far, or mission over
    assert successors(Phase.REJOIN) == {Phase.COORDINATING, Phase.STAGING, Phase.ABORT}


@pytest.mark.parametrize("phase", [p for p in Phase if p not in (Phase.DONE, Phase.ABORT)])
def test_abort_from_every_phase_then_land_or_settle(phase):
    assert step(phase, Event.ABORT).phase is Phase.ABORT
    assert run(Phase.ABORT, (Event.HELD, Event.LANDED))[0] == [Phase.ABORT, Phase.LAND, Phase.DONE]
    assert step(Phase.ABORT, Event.SETTLED).phase is Phase.DONE
    # An abort's landing does not descend in offboard first (the nominal LAND does).
    assert step(Phase.ABORT, Event.HELD).actions == ()


@pytest.mark.parametrize("phase", [Phase.DONE, Phase.ABORT])
def test_no_abort_once_done_or_already_aborting(phase):
    with pytest.raises(IllegalTransition, match=f"ABORT in phase {phase.name}"):
        step(phase, Event.ABORT)


def test_every_event_a_phase_does_not_expect_raises_naming_what_it_expects():
    legal = set(TABLE)
    for phase in Phase:
        for event in Event:
            if (phase, event) in legal:
                continue
            with pytest.raises(IllegalTransition) as info:
                step(phase, event)
            assert event.name in str(info.value) and phase.name in str(info.value)
    with pytest.raises(IllegalTransition, match=r"expected one of \['ABORT', 'TAKEN_OFF'\]"):
        step(Phase.TAKEOFF, Event.ARRIVED)


def test_done_is_terminal_and_every_phase_is_reachable_from_connect():
    assert successors(Phase.DONE) == frozenset()
    seen, frontier = {Phase.CONNECT}, [Phase.CONNECT]
    while frontier:
        for nxt in successors(frontier.pop()):
            if nxt not in seen:
                seen.add(nxt)
                frontier.append(nxt)
    assert seen == set(Phase)


def test_codes_are_the_ones_on_the_wire_and_survive_a_status():
    assert [int(p) for p in NOMINAL] == list(range(1, 11)) and Phase.ABORT == 11
    assert Phase.REJOIN == 12
    message = Message(Kind.STATUS, 1, 3, 7, 2.0, 1.0, 1.0, with_state(0, int(Phase.LAND)))
    assert Phase(message.state_code) is Phase.LAND
    assert name_of(message.state_code) == "LAND" and name_of(99) == "?99"


def test_abort_kinds_keep_the_strings_of_the_event_logs():
    assert {k.value for k in AbortKind} == {
        "operator", "safety", "link", "stall", "shutdown", "vehicle", "preflight", "fatal",
        "fleet", "bus", "rejoin",
    }
    assert AbortKind("link") is AbortKind.LINK and AbortKind.LINK == "link"


def _agent(tmp_path):
    from agent.runtime.agent import Agent
    from agent.runtime.clock import WallClock
    from agent.runtime.config import AgentConfig
    from agent.runtime.events import EventLog
    from protocol.mission import load_mission

    mission = load_mission(Path(__file__).parent / "missions" / "pair.toml")
    config = AgentConfig(path="agent.toml", vehicle_id=1, mission="pair.toml",
                         mavsdk_url="udpin://127.0.0.1:1", log_dir=str(tmp_path))  # fmt: skip
    events = EventLog(tmp_path / "events-1.jsonl", 1, echo=False)
    return Agent(config, mission, vehicle=None, bus=None, clock=WallClock(), events=events)


def test_the_agent_accepts_only_the_transitions_of_the_table(tmp_path):
    from agent.runtime.events import read_events

    agent = _agent(tmp_path)
    events = agent.events
    agent.transition(Phase.HEALTH)
    with pytest.raises(IllegalTransition, match="HEALTH → COORDINATING"):
        agent.transition(Phase.COORDINATING)
    assert agent.phase is Phase.HEALTH
    agent.transition(Phase.ABORT, kind=AbortKind.OPERATOR, why="test")
    events.close()
    (record,) = [e for e in read_events(tmp_path / "events-1.jsonl") if e.get("to") == "ABORT"]
    assert record["from"] == "HEALTH" and record["kind"] == "operator"


async def test_a_dead_status_loop_or_an_injected_fault_is_raised_by_the_next_check(tmp_path):
    """Not swallowed: the error reaches the flight's fatal path (logged, hold and land)."""
    agent = _agent(tmp_path)

    async def broken() -> None:
        raise OSError("bus gone")

    task = asyncio.ensure_future(broken())
    await asyncio.gather(task, return_exceptions=True)
    agent._on_status_done(task)
    with pytest.raises(OSError, match="bus gone"):
        agent._check(0.0, VehicleState(), link=False)
    agent._check(0.0, VehicleState(), link=False)  # raised once
    agent.inject_error()
    with pytest.raises(RuntimeError, match="injected fault"):
        agent._check(0.0, VehicleState(), link=False)
    agent.events.close()
