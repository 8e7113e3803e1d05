"""START only when the fleet is really ready: a vehicle flying with another key is never READY
to the others, so nobody starts, and both the agents and the fleet name it."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from agent.inprocess.fleet import InProcessFleet, Options
from agent.inprocess.loop import VirtualTimeLoop
from agent.inprocess.watchdog import VirtualWatchdog
from agent.progress import UNHEARD_AFTER_S, FleetWatch
from agent.runtime.agent import Agent
from agent.runtime.events import read_events
from protocol import keys
from protocol.lifecycle import Phase
from protocol.mission import load_mission
from protocol.wire import Kind, Sender, with_state

MISSIONS = Path(__file__).resolve().parent / "missions"
PAIR = MISSIONS / "pair.toml"
KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))


def events(out: Path, vid: int, name: str) -> list[dict]:
    return [e for e in read_events(out / f"events-{vid}.jsonl") if e["event"] == name]


def test_a_vehicle_with_another_key_is_named_and_nobody_starts(tmp_path):
    """Vehicle 2 signs with another key; with auto-start, vehicle 1 (the leader) would start
    the mission the moment both are READY. Neither may: each hovers, names the other after
    ten seconds, and lands when told to stop."""
    mission = load_mission(PAIR)
    loop = VirtualTimeLoop()
    hovered: dict[int, float] = {}

    async def wait_then_stop(fleet: InProcessFleet) -> None:
        while not all(a.phase is Phase.READY for a in fleet.agents.values()):  # noqa: ASYNC110
            await asyncio.sleep(0.1)
        t0 = loop.time()
        while loop.time() - t0 < 25.0:
            await asyncio.sleep(0.1)
            for vid, agent in fleet.agents.items():
                assert agent.phase is Phase.READY, f"vehicle {vid} left READY ({agent.phase})"
        hovered.update({vid: loop.time() - t0 for vid in fleet.agents})
        fleet._interrupt("SIGTERM")  # as Ctrl-C on `cpf fleet`: every vehicle lands

    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(mission, PAIR, tmp_path, loop,
                               Options(auto_start=True, operator=False), key=KEY)  # fmt: skip
        old = fleet.agents[2]
        fleet.agents[2] = Agent(old.cfg, mission, old.vehicle, old.bus, old.clock, old.events,
                                key=OTHER_KEY, auto_start=True, tuning=old.tuning,
                                watchdog_factory=VirtualWatchdog)  # fmt: skip
        result = runner.run(fleet.run(wait_then_stop(fleet)))
    assert hovered, "the vehicles never both reached READY"
    assert not events(tmp_path, 1, "auto_start")
    for vid, other in ((1, 2), (2, 1)):
        (said,) = events(tmp_path, vid, "unheard_vehicles")
        assert said["vehicles"] == [other]
        assert said["why"].startswith(
            f"no authenticated message from vehicles [{other}]: different key or mission file?"
        )
        assert said["auth_failures"] > 0  # its STATUS records were refused for their tag
        finished = events(tmp_path, vid, "agent_finished")[0]
        assert finished["on_ground"]
        assert finished["rx_dropped"]["status"]["bus_tag"] > 0
        assert not [e for e in events(tmp_path, vid, "transition") if e["to"] == "COORDINATING"]
    assert result.exit_codes == {1: 0, 2: 0}  # a clean shutdown


def test_the_fleet_names_a_vehicle_it_never_heard_and_counts_failed_records(tmp_path):
    """The operator side (`cpf fleet`'s watch): READY from vehicle 1, vehicle 2's records with
    another key: never all READY, and the lines name vehicle 2."""
    mission = load_mission(PAIR)
    watch = FleetWatch(mission, KEY)
    good, bad = Sender(mission.mission_id, 1, key=KEY), Sender(mission.mission_id, 2,
                                                                key=OTHER_KEY)  # fmt: skip
    for _ in range(3):
        watch.on_record(keys.status(mission.mission_id, 1), good.encode(Kind.READY, -1.0))
        watch.on_record(keys.status(mission.mission_id, 2), bad.encode(Kind.READY, -1.0))
    assert not watch.all_ready()
    assert watch.unheard_warning(time.monotonic()) is None  # too early to say
    later = watch.since_s + UNHEARD_AFTER_S + 0.1
    line = watch.unheard_warning(later)
    assert line == ("no authenticated message from vehicles [2]: different key or mission "
                    "file? (3 records failed authentication or named another mission)")  # fmt: skip
    assert watch.unheard_warning(later + 1.0) is None  # said once
    assert "vehicles [2]" in watch.not_ready_line() and "1: 'READY'" in watch.not_ready_line()


def test_agents_started_a_few_at_a_time_are_starting_until_past_connect_and_not_named_early():
    """`cpf fleet` starts the next agent when fewer than its limit are still starting: an
    agent is starting until its STATUS says it left CONNECT (or its process is gone), and
    one not yet started is not named as unheard; one started and silent is, ten seconds on."""
    mission = load_mission(PAIR)
    watch = FleetWatch(mission, KEY)
    watch.agent_started(1)
    status = keys.status(mission.mission_id, 1)
    one = Sender(mission.mission_id, 1, key=KEY)
    assert watch.starting([1]) == [1]  # not heard yet
    watch.on_record(status, one.encode(Kind.STATUS, -1.0, flags=with_state(0, Phase.CONNECT)))
    assert watch.starting([1]) == [1]
    watch.on_record(status, one.encode(Kind.STATUS, -1.0, flags=with_state(0, Phase.HEALTH)))
    assert watch.starting([1]) == []
    watch.agent_started(2)
    assert watch.starting([1, 2]) == [2]
    watch.agent_exited(2, 1)
    assert watch.starting([1, 2]) == []  # gone: the fleet fails on its exit, not waits
    # Vehicle 2 started at once but never heard: named ten seconds after its start, not
    # before; a vehicle whose agent has not been started is never named.
    watch = FleetWatch(mission, KEY)
    watch.agent_started(2)
    assert watch.unheard_warning(watch.started_s[2] + UNHEARD_AFTER_S - 0.5) is None
    line = watch.unheard_warning(watch.started_s[2] + UNHEARD_AFTER_S + 0.1)
    assert line is not None and line.startswith("no authenticated message from vehicles [2]:")
