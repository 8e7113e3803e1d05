"""Rejoin, in process on virtual time: the trio (a star, and vehicle 3 also hears 2) flies,
vehicle 2's agent is killed (kill -9) while coordinating, its vehicle's offboard-loss failsafe
holds it, and a new agent for it (the same agent file and mission) starts within the Hold
window: it takes the vehicle back in offboard, re-enters the coordination from the vehicle's
place on its path, the others take it back, and the fleet still arrives together and lands."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

from fleet_faults import TRIO, aborts, events, on_ground_in_the_simulator, phases

from agent.inprocess.fleet import InProcessFleet, Options
from agent.inprocess.loop import VirtualTimeLoop
from agent.report import write_report
from protocol.lifecycle import Phase
from protocol.mission import load_mission
from sim.config import Fault

KILL_AFTER_S = 2.0  # into the coordinated flight (t_f = 10 s)
RESTART_AFTER_S = 1.5  # after the kill: Hold from +1 s (COM_OF_LOSS_T), Land at +6 s
# START as soon as the run-ups allow (agent.fleet.start_lead_warning: none for the trio), not
# the operator's default 3 s: the faults come after the start.
TRIO_START = Options(start_in_s=1.0)


def trio_heard_by_three(tmp_path: Path) -> Path:
    """The trio with one more edge, vehicle 3 also hears vehicle 2 (so a vehicle hears the one
    restarted, and a spanning tree, 1 → 2 and 1 → 3, is left while it is gone), flown in 16 s
    instead of 10 (time to converge again after the rejoin)."""
    path = tmp_path / "mission" / "trio.toml"
    path.parent.mkdir()
    text = TRIO.read_text()
    for old, new in (("edges = [[2, 1], [3, 1]]", "edges = [[2, 1], [3, 1], [3, 2]]"),
                     ("duration_s = 10.0", "duration_s = 16.0")):  # fmt: skip
        assert old in text
        text = text.replace(old, new)
    path.write_text(text)
    return path


def fly_kill_restart(tmp_path, path: Path, vid: int, configure=None, push=None):
    """Kill agent `vid` KILL_AFTER_S into the coordinated flight and restart it RESTART_AFTER_S
    later; `push`: (force_ned_n, duration_s) on its vehicle from half a second after the kill,
    while the failsafe holds it."""
    mission = load_mission(path)
    seen: dict[str, object] = {}

    async def fault(fleet: InProcessFleet) -> None:
        while fleet.agents[1].phase is not Phase.COORDINATING:  # noqa: ASYNC110
            await asyncio.sleep(0.02)
        await asyncio.sleep(KILL_AFTER_S)
        seen["t_kill"] = fleet.agents[1].mission_clock.t_s(fleet.loop.time())
        fleet.kill(vid)
        if push is not None:
            await asyncio.sleep(0.5)
            force, duration_s = push
            fleet.world.inject(Fault("push", vid, 0.0, duration_s=duration_s, force_ned_n=force))
            await asyncio.sleep(RESTART_AFTER_S - 0.5)
        else:
            await asyncio.sleep(RESTART_AFTER_S)
        seen["mode_at_restart"] = fleet.world.endpoint(vid).vehicle.mode
        fleet.restart(vid, configure)
        while fleet.agents[vid].phase not in (Phase.COORDINATING, Phase.DONE):  # noqa: ASYNC110
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.5)
        seen["mode_after"] = fleet.world.endpoint(vid).vehicle.mode

    loop = VirtualTimeLoop()
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(mission, path, tmp_path, loop, TRIO_START)
        result = runner.run(fleet.run(fault(fleet)))
    return mission, fleet, result, seen


def test_a_restarted_agent_rejoins_and_the_fleet_still_arrives_together(tmp_path):
    from sim.px4modes import Mode

    vid = 2
    mission, fleet, result, seen = fly_kill_restart(tmp_path, trio_heard_by_three(tmp_path), vid)
    others = [v for v in mission.ids if v != vid]
    assert seen["mode_at_restart"] == Mode.HOLD  # the failsafe held it, not yet landing
    (found,) = [e for e in events(tmp_path, vid, "rejoin") if e.get("decision") == "coordinate"]
    assert found["mode"] == "HOLD" and found["epoch_from"].startswith("STATUS of vehicles")
    assert found["distance_m"] < 3.0 and 0.0 < found["gamma"] < found["fleet_gamma"]
    assert seen["mode_after"] == Mode.OFFBOARD  # taken back
    # The restart never armed or took off: HEALTH → REJOIN → COORDINATING.
    second = phases(tmp_path, vid)[phases(tmp_path, vid).index("CONNECT", 1):]
    assert second[:4] == ["CONNECT", "HEALTH", "REJOIN", "COORDINATING"]
    assert "ARM" not in second and "TAKEOFF" not in second
    for other in others:
        (lost,) = events(tmp_path, other, "vehicle_lost")
        assert lost["peer"] == vid and lost["action"] == "continue"
        (back,) = [e for e in events(tmp_path, other, "vehicle_back") if e["peer"] == vid]
        assert back["how"] == "rejoined" and back["t_s"] > lost["t_s"]
        assert not aborts(tmp_path, other)
    assert not aborts(tmp_path, vid)
    assert result.exit_codes == dict.fromkeys(mission.ids, 0)
    summary = write_report(mission, tmp_path, wall_time_s=result.wall_s, figures=False)
    assert all(a is not None for a in summary["arrival_s"])
    print(f"arrival spread after rejoin: {summary['arrival_spread_s']} s, found {found}")
    assert summary["arrival_spread_s"] <= 0.2
    assert all(on_ground_in_the_simulator(fleet, 0.0).values())


def test_a_restart_on_the_ground_mid_mission_says_so_and_does_not_take_off(tmp_path):
    """Vehicle 2's agent killed, its vehicle landed by the failsafe; a new agent for it while
    the others still fly refuses to arm again, with one line saying why."""
    mission = load_mission(TRIO)
    seen: dict[str, object] = {}

    async def fault(fleet: InProcessFleet) -> None:
        while fleet.agents[1].phase is not Phase.COORDINATING:  # noqa: ASYNC110
            await asyncio.sleep(0.02)
        await asyncio.sleep(KILL_AFTER_S)
        fleet.kill(2)
        vehicle = fleet.world.endpoint(2).vehicle
        while vehicle.armed or not vehicle.landed:  # noqa: ASYNC110 (failsafe: Hold, Land)
            await asyncio.sleep(0.1)
        seen["others"] = {v: fleet.agents[v].phase for v in (1, 3)}
        fleet.restart(2)

    loop = VirtualTimeLoop()
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(mission, TRIO, tmp_path, loop, TRIO_START)
        result = runner.run(fleet.run(fault(fleet)))
    assert Phase.DONE not in seen["others"].values()  # the restart came while they flew
    (refused,) = events(tmp_path, 2, "rejoin")
    assert refused["landed"] == "on_ground" and not refused["armed"]
    assert "mission started" in refused["refused"] and "not taking off" in refused["refused"]
    second = phases(tmp_path, 2)[phases(tmp_path, 2).index("CONNECT", 1):]
    assert second == ["CONNECT", "HEALTH", "ABORT", "DONE"]  # never ARM, never TAKEOFF
    (abort,) = aborts(tmp_path, 2)
    assert abort["kind"] == "rejoin" and abort["why"] == refused["refused"]
    assert result.exit_codes == {1: 0, 2: 1, 3: 0}
    assert not fleet.world.endpoint(2).vehicle.armed


def test_a_restart_in_the_air_after_the_mission_is_over_refuses_to_rejoin_and_lands(tmp_path):
    """Killed near the end, restarted (still in Hold) after t_f: no rejoin, hold and land."""
    mission = load_mission(TRIO)

    async def fault(fleet: InProcessFleet) -> None:
        while fleet.agents[1].phase is not Phase.COORDINATING:  # noqa: ASYNC110
            await asyncio.sleep(0.02)
        clock = fleet.agents[1].mission_clock
        while clock.t_s(fleet.loop.time()) < mission.duration_s - 2.5:  # noqa: ASYNC110
            await asyncio.sleep(0.05)
        fleet.kill(2)
        await asyncio.sleep(RESTART_AFTER_S)
        fleet.restart(2)

    loop = VirtualTimeLoop()
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(mission, TRIO, tmp_path, loop, TRIO_START)
        result = runner.run(fleet.run(fault(fleet)))
    (refused,) = events(tmp_path, 2, "rejoin")
    assert refused["mode"] == "HOLD" and refused["landed"] == "in_air"
    assert "the mission is over" in refused["refused"] and refused["t_s"] >= mission.duration_s
    second = phases(tmp_path, 2)[phases(tmp_path, 2).index("CONNECT", 1):]
    assert second == ["CONNECT", "HEALTH", "REJOIN", "ABORT", "LAND", "DONE"]
    assert aborts(tmp_path, 2)[-1]["kind"] == "rejoin"
    assert result.exit_codes == {1: 0, 2: 1, 3: 0}
    assert all(on_ground_in_the_simulator(fleet, 0.0).values())


def test_a_restart_too_far_from_its_path_refuses_to_rejoin_and_lands(tmp_path):
    """Vehicle 2 of the trio is pushed sideways (18 N east for 1 s) while the failsafe holds
    it. The restarted agent's file says max_e_pf_m = 3 m: its vehicle, about 2.2 m from its
    path, is within that limit but beyond the rejoin bound (half of it); it holds and lands,
    the others fly on."""
    tight = lambda c: dataclasses.replace(  # noqa: E731
        c, safety=dataclasses.replace(c.safety, max_e_pf_m=3.0))
    _, fleet, result, _ = fly_kill_restart(tmp_path, TRIO, 2, tight,
                                           push=((0.0, 18.0, 0.0), 1.0))  # fmt: skip
    (refused,) = events(tmp_path, 2, "rejoin")
    assert refused["mode"] == "HOLD" and refused["landed"] == "in_air"
    assert 1.5 < refused["distance_m"] < 3.0 and "more than 1.5 m" in refused["refused"]
    second = phases(tmp_path, 2)[phases(tmp_path, 2).index("CONNECT", 1):]
    assert second == ["CONNECT", "HEALTH", "REJOIN", "ABORT", "LAND", "DONE"]
    assert aborts(tmp_path, 2)[-1]["kind"] == "rejoin" and result.exit_codes[2] == 1
    assert all(result.exit_codes[v] == 0 for v in (1, 3))
    assert all(on_ground_in_the_simulator(fleet, 0.0).values())


def test_the_epoch_is_the_earliest_wall_minus_t_s_and_a_start_heard_wins():
    from agent.runtime.config import FlightTuning
    from agent.runtime.start import StartNegotiation
    from protocol.wire import Kind, Message, with_state

    start = StartNegotiation(2, (1, 2, 3), FlightTuning(), 0.02)
    assert start.under_way() is None

    def status(sender, phase, t_s, wall):
        m = Message(Kind.STATUS, 1, sender, 1, t_s, t_s, 1.0, with_state(0, int(phase)))
        start.on_peer(sender, int(phase), 0.0, m, wall)

    status(1, Phase.READY, -1.0, 100.0)  # not started: says nothing about an epoch
    assert start.under_way() is None and not start.peer_clock
    status(1, Phase.COORDINATING, 3.0, 103.02)  # delivered 20 ms late
    status(3, Phase.COORDINATING, 3.5, 103.5)  # on time
    status(1, Phase.COORDINATING, 4.0, 104.01)
    assert start.under_way() == (100.0, "STATUS of vehicles [1, 3]")
    assert set(start.peer_clock) == {1, 3} and start.peer_clock[1].t_s == 4.0
    status(3, Phase.LAND, 12.0, 112.0)  # landing: its clock still counts, not its γ
    assert set(start.peer_clock) == {1} and start.under_way()[0] == 100.0
    start.on_start(99.9, 0, 104.0)
    assert start.under_way() == (99.9, "START from 0")


def test_nearest_gamma_finds_the_place_on_the_path_within_the_window():
    import numpy as np

    from agent.core.coordination import vehicle_trajectory
    from agent.runtime.rejoin import nearest_gamma

    mission = load_mission(TRIO)
    traj = vehicle_trajectory(mission, 2)  # x = 12 m, y from 0 to 30 m in 10 s, 3 m up
    gamma, d = nearest_gamma(traj, traj.position(3.7) + np.array([0.5, 0.0, 0.0]), 0.0, 8.0)
    assert abs(gamma - 3.7) < 1e-3 and abs(d - 0.5) < 1e-6
    gamma, d = nearest_gamma(traj, traj.position(3.7), 5.0, 9.0)  # outside: the window's edge
    assert gamma == 5.0 and d > 1.0
