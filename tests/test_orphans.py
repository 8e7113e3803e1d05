"""No orphan left in the air (issue 10), in process on virtual time: pre-flight sets or verifies
the autopilot's offboard-loss action (COM_OBL_RC_ACT), so the vehicle of an agent that dies
mid-flight lands and disarms by itself through the simulator's PX4 failsafe; and a fleet's
summary gives coordination figures over the vehicles that completed only."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path
from typing import Any

import pytest
from inprocess_util import soon

from agent.inprocess.fleet import InProcessFleet, Options, Result
from agent.inprocess.loop import VirtualTimeLoop
from agent.runtime.events import read_events
from protocol.lifecycle import Phase
from protocol.mission import load_mission

PAIR = Path(__file__).resolve().parent / "missions" / "pair.toml"
ORPHAN_LANDS_WITHIN_S = 60.0  # issue 10: a killed agent's vehicle lands and disarms within this


def events(out: Path, vid: int, name: str) -> list[dict]:
    return [e for e in read_events(out / f"events-{vid}.jsonl") if e["event"] == name]


def offboard_loss(choice: str):
    return lambda c: dataclasses.replace(c, safety=dataclasses.replace(c.safety,
                                                                       offboard_loss=choice))


def kill(fleet: InProcessFleet, vid: int) -> None:
    """What kill -9 does to an agent process: its task ends at once (no hold, no land), the
    MAVSDK resend of its last setpoint stops with it, and its bus session goes away."""
    (task,) = [t for t in asyncio.all_tasks() if t.get_name() == f"agent-{vid}"]
    task.cancel()
    fleet.links[vid]._stop_stream()
    fleet.buses[vid].close()


def build(tmp_path: Path, options: Options, action: int | None) -> tuple[InProcessFleet, Any]:
    loop = VirtualTimeLoop()
    runner = asyncio.Runner(loop_factory=lambda: loop)
    runner.get_loop()
    # Two vehicles: the survivor cannot tell its neighbour's death from the bus's, so it would
    # land bus_lost_s after it (agent.runtime.liveness); here it flies on to the end, so the
    # report has a vehicle that completed.
    mission = tmp_path / "pair.toml"
    mission.write_text(PAIR.read_text() + "\n[faults]\nbus_lost_s = 60\n")
    fleet = InProcessFleet(load_mission(mission), mission, tmp_path, loop, options)
    if action is not None:  # the autopilots as someone left them
        for vid in fleet.mission.ids:
            fleet.world.endpoint(vid).vehicle.params["COM_OBL_RC_ACT"] = action
    return fleet, runner


def on_ground(fleet: InProcessFleet, vid: int) -> bool:
    v = fleet.world.endpoint(vid).vehicle
    return v.land_detector.landed and not v.armed


def test_preflight_sets_a_hold_failsafe_to_land_and_a_killed_agents_vehicle_lands_by_itself(
    tmp_path,
):
    # COM_OBL_RC_ACT = 5 (Hold): with no agent and no RC nobody would ever land the vehicle.
    fleet, runner = build(tmp_path, soon(), action=5)
    killed_at: list[float] = []
    down_at: list[float] = []  # when the simulator shows it landed and disarmed

    async def kill_mid_flight(fleet: InProcessFleet) -> None:
        while fleet.agents[1].phase is not Phase.COORDINATING:  # noqa: ASYNC110 (virtual time)
            await asyncio.sleep(0.02)
        await asyncio.sleep(2.0)
        fleet.world.sync()
        killed_at.append(fleet.world.sim_t_s)
        kill(fleet, 1)
        while not on_ground(fleet, 1):  # noqa: ASYNC110 (virtual time)
            await asyncio.sleep(0.1)
            fleet.world.sync()
        down_at.append(fleet.world.sim_t_s)

    with runner:
        result: Result = runner.run(fleet.run(kill_mid_flight(fleet)))
    for vid in (1, 2):
        (record,) = events(tmp_path, vid, "autopilot_failsafe")
        assert (record["COM_OBL_RC_ACT_found"], record["COM_OBL_RC_ACT"]) == (5, 4)
        assert record["changed"] and record["action"] == "Land" and record["refused"] is None
        assert fleet.world.endpoint(vid).vehicle.params["COM_OBL_RC_ACT"] == 4
    assert killed_at and result.exit_codes[1] is None and result.exit_codes[2] == 0
    v1 = fleet.world.endpoint(1).vehicle
    assert v1.armed and -v1.state.pos_ned_m[2] > 3.0 or on_ground(fleet, 1)
    # the agents are gone; the simulator's PX4 failsafe goes on stepping on its own
    sim = fleet.world.fleet
    while not down_at and sim.t_s < killed_at[0] + 2 * ORPHAN_LANDS_WITHIN_S:
        sim.advance(sim.t_s + 0.1)  # the run ended first: step on (nobody flies it now)
        if on_ground(fleet, 1):
            down_at.append(sim.t_s)
    landed_after_s = (down_at or [sim.t_s])[0] - killed_at[0]
    print(f"vehicle 1 landed and disarmed {landed_after_s:.1f} s after its agent was killed")
    assert on_ground(fleet, 1) and landed_after_s <= ORPHAN_LANDS_WITHIN_S
    assert abs(v1.state.pos_ned_m[0]) < 40.0  # it came down near where it was, not at home
    # The report: per vehicle what its agent said, figures over the one that completed only.
    from agent.outcomes import vehicle_outcomes
    from agent.report import write_report

    outcomes = vehicle_outcomes(fleet.mission, tmp_path, {"exit_codes": result.exit_codes})
    assert not outcomes[1]["on_ground"] and not outcomes[1]["completed"]  # never claimed
    completed = [v for v, o in outcomes.items() if o["completed"]]
    assert completed == [2]
    summary = write_report(fleet.mission, tmp_path, figures=False, vehicles=completed)
    assert summary["vehicles"] == summary["figures_over"] == [2] and summary["lost"] == [1]
    assert len(summary["arrival_s"]) == 1 and summary["arrival_spread_s"] == 0.0
    everyone = write_report(fleet.mission, tmp_path, figures=False)
    assert everyone["arrival_spread_s"] is None  # vehicle 1 never arrived: no spread at all


def test_preflight_can_set_the_position_descend_failsafe_instead(tmp_path):
    fleet, runner = build(tmp_path, Options(configure=offboard_loss("descend"),
                                            operator=False), action=5)

    async def until_checked(fleet: InProcessFleet) -> None:
        while not all(a.phase in (Phase.TAKEOFF, Phase.STAGING, Phase.READY)  # noqa: ASYNC110
                      for a in fleet.agents.values()):  # fmt: skip
            await asyncio.sleep(0.1)
        for agent in fleet.agents.values():
            agent.request_stop("SIGTERM")

    with runner:
        runner.run(fleet.run(until_checked(fleet)))
    for vid in (1, 2):
        (record,) = events(tmp_path, vid, "autopilot_failsafe")
        assert (record["COM_OBL_RC_ACT_found"], record["COM_OBL_RC_ACT"]) == (5, 0)
        assert fleet.world.endpoint(vid).vehicle.params["COM_OBL_RC_ACT"] == 0


@pytest.mark.parametrize(("action", "name"), [(5, "Hold"), (6, "Terminate"), (7, "Disarm")])
def test_verify_refuses_to_arm_on_a_failsafe_that_would_not_land_an_orphan(
    tmp_path, action, name
):
    fleet, runner = build(tmp_path, soon(configure=offboard_loss("verify")), action=action)
    with runner:
        result = runner.run(fleet.run())
    for vid in (1, 2):
        (abort,) = [e for e in events(tmp_path, vid, "transition") if e["to"] == "ABORT"]
        assert abort["kind"] == "preflight"
        assert abort["why"] == (
            f"vehicle {vid}: refusing to arm: the autopilot's offboard-loss action "
            f"COM_OBL_RC_ACT = {action} ({name}) would not land the vehicle if this agent "
            'died; set COM_OBL_RC_ACT to 4 (Land), or safety.offboard_loss = "land" in the '
            "agent file"
        )
        assert not fleet.world.endpoint(vid).vehicle.armed and result.exit_codes[vid] == 1
        assert fleet.world.endpoint(vid).vehicle.params["COM_OBL_RC_ACT"] == action  # untouched
        assert not any(e["to"] == "ARM" for e in events(tmp_path, vid, "transition"))


def test_verify_keeps_a_landing_failsafe_and_refuses_a_long_offboard_loss_timeout(tmp_path):
    fleet, runner = build(tmp_path, soon(configure=offboard_loss("verify")), action=3)
    fleet.world.endpoint(2).vehicle.params["COM_OF_LOSS_T"] = 30.0

    async def stop_the_other(fleet: InProcessFleet) -> None:
        while fleet.agents[2].phase is not Phase.DONE:  # noqa: ASYNC110 (virtual time)
            await asyncio.sleep(0.1)
        fleet.agents[1].request_stop("SIGTERM")

    with runner:
        result = runner.run(fleet.run(stop_the_other(fleet)))
    (one,) = events(tmp_path, 1, "autopilot_failsafe")
    assert one["COM_OBL_RC_ACT"] == 3 and not one["changed"] and one["refused"] is None
    (two,) = events(tmp_path, 2, "autopilot_failsafe")
    assert two["refused"].startswith("vehicle 2: refusing to arm: the autopilot's "
                                     "COM_OF_LOSS_T = 30 s")  # fmt: skip
    assert result.exit_codes[2] == 1 and not fleet.world.endpoint(2).vehicle.armed


# --- the ground station's parts ------------------------------------------------------------


def test_px4_modes_are_named_as_px4_names_them():
    from agent.gcs import px4_mode

    assert px4_mode(4 << 16 | 6 << 24) == "AUTO.LAND"
    assert px4_mode(4 << 16 | 3 << 24) == "AUTO.LOITER"
    assert (px4_mode(3 << 16), px4_mode(6 << 16)) == ("POSCTL", "OFFBOARD")


@pytest.mark.parametrize("url", ["udp://127.0.0.1", "udp://:14550", "serial:///dev/ttyACM0",
                                 "udp://127.0.0.1:0", "udpin://h:99999"])
def test_a_bad_mavlink_url_is_one_line_naming_both_forms(url):
    from agent.gcs import parse_url
    from protocol.errors import ConfigError

    with pytest.raises(ConfigError, match=r"expected udp://HOST:PORT .* or udpin://HOST:PORT"):
        parse_url(url)


def test_the_ground_station_counts_junk_and_reads_what_an_autopilot_says():
    import socket

    from pymavlink.dialects.v20 import common as mav

    from agent.gcs import GroundStation

    async def exchange() -> GroundStation:
        async with GroundStation() as gcs:
            assert gcs.transport is not None
            addr = gcs.transport.get_extra_info("sockname")
            px4 = mav.MAVLink(None, srcSystem=3, srcComponent=1)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.sendto(b"\xfd\x09junk that is no MAVLink" * 3, addr)
                s.sendto(bytes(range(256)), addr)
                beat = px4.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                            mav.MAV_MODE_FLAG_SAFETY_ARMED, 4 << 16 | 6 << 24,
                                            mav.MAV_STATE_ACTIVE)  # fmt: skip
                s.sendto(px4.global_position_int_encode(0, 0, 0, 0, 7250, 0, 0, 0, 0).pack(px4),
                         addr)  # fmt: skip
                s.sendto(beat.pack(px4), addr)
                s.sendto(px4.extended_sys_state_encode(0, 4).pack(px4), addr)
            assert await gcs.wait_heartbeat(3, 2.0)
            return gcs

    gcs = asyncio.run(exchange())
    seen = gcs.seen[3]
    assert seen.armed is True and seen.mode == "AUTO.LAND" and seen.landed_state == 4
    assert seen.describe(seen.heard_s).startswith("landing 7.2 m above home, mode AUTO.LAND, armed")
    assert not seen.down_since(-1e9) and gcs.dropped >= 1


def test_the_ground_station_skips_only_whole_packets_it_does_not_read():
    from pymavlink.dialects.v20 import common as mav

    from agent.gcsstreams import may_hold_read_messages, read_ids

    px4 = mav.MAVLink(None, srcSystem=3, srcComponent=1)
    attitude = px4.attitude_encode(0, 0.1, 0.2, 0.3, 0, 0, 0).pack(px4)
    altitude = px4.altitude_encode(0, 1, 2, 3, 4, 5, 6).pack(px4)
    beat = px4.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0,
                                mav.MAV_STATE_ACTIVE).pack(px4)  # fmt: skip
    landed = px4.extended_sys_state_encode(0, 1).pack(px4)
    ids = read_ids(mav)
    assert not may_hold_read_messages(attitude, ids)
    assert not may_hold_read_messages(attitude + altitude, ids)  # PX4 packs several in one
    assert may_hold_read_messages(attitude + beat, ids)  # a read one after an unread one
    assert may_hold_read_messages(altitude + landed, ids)
    assert may_hold_read_messages(attitude[:-1], ids)  # cut: to the parser, which counts it
    assert may_hold_read_messages(attitude + b"\x00", ids)  # trailing junk
    assert may_hold_read_messages(bytes(range(256)), ids)


def test_a_frozen_agent_is_one_silent_while_the_others_are_heard():
    import time
    from types import SimpleNamespace

    from agent.fleetgcs import FREEZE_S, FleetGround

    now = time.monotonic()
    heard = {1: now - FREEZE_S - 1, 2: now - 0.5, 3: None}
    watch = SimpleNamespace(mission=SimpleNamespace(ids=(1, 2, 3)),
                            vehicle=lambda v: SimpleNamespace(heard_s=heard[v]))  # fmt: skip
    ground = FleetGround({})
    assert ground.frozen(watch, [1, 2, 3]) == [1]
    assert ground.frozen(watch, [2, 3]) == []  # agent 1 is no longer running
    heard[2] = now - FREEZE_S - 1  # nobody heard: the bus is the problem, not an agent
    assert ground.frozen(watch, [1, 2, 3]) == []
