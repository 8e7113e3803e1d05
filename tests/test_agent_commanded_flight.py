"""What the agent commanded, against the bundled simulator's vehicle, in process on virtual time
(`tests/inprocess_util.py`: the real `Agent`, the simulator's own MAVLink command handling and
PX4 behaviour, the memory bus):

- takeoff_abort: SIGTERM (`Agent.request_stop`) 0.2 s after the agent logs TAKEOFF. PX4 reports
  `armed` from its 1 Hz HEARTBEAT (so it may still read disarmed then) and does not stop a
  takeoff already commanded on HOLD: the agent must land the vehicle it armed and wait until
  the simulator's own state says landed and disarmed.
- land_timeout: the same with land_timeout_s = 0.5 (the vehicle cannot be down and disarmed
  that soon): the agent says it did not see the vehicle landed and disarmed, and exits 1.
- clamped: MPC_XY_VEL_MAX set below the plan's peak speed on the vehicle (as a PARAM_SET from a
  ground station would) → the agent refuses to arm with one line naming the parameter, figure
  and vehicle.
"""

from __future__ import annotations

import asyncio

from inprocess_util import aborts, events, fly, phase_reached, soon, transitions, with_safety

from agent.inprocess.fleet import InProcessFleet
from agent.runtime.agent import Phase
from sim.px4modes import Mode


async def _sigterm_after_takeoff(fleet: InProcessFleet) -> None:
    await phase_reached(fleet, 1, Phase.TAKEOFF)
    await asyncio.sleep(0.2)
    fleet.agents[1].request_stop("SIGTERM")


def test_sigterm_right_after_takeoff_lands_and_disarms_the_vehicle(tmp_path):
    fleet, result = fly(tmp_path, soon(vehicles=(1,)), _sigterm_after_takeoff)
    vehicle = fleet.world.endpoint(1).vehicle
    # The simulator's own state: disarmed, on the ground, still.
    assert not vehicle.armed, f"the simulator's vehicle after the agent exited: {vehicle.state}"
    assert abs(vehicle.state.pos_ned_m[2]) < 0.3
    assert max(map(abs, vehicle.state.vel_ned_m_s)) < 0.1
    abort = aborts(tmp_path, 1)[0]
    assert abort["from"] == "TAKEOFF" and abort["kind"] == "shutdown"
    assert transitions(tmp_path, 1)[-3:] == ["ABORT", "LAND", "DONE"]
    done = [e for e in events(tmp_path, 1, "transition") if e["to"] == "DONE"][0]
    assert done["why"] == "landed and disarmed per telemetry after the LAND command"
    finished = events(tmp_path, 1)[-1]
    assert finished["event"] == "agent_finished" and finished["on_ground"] is True
    assert finished["outcome"] == done["why"]
    assert result.exit_codes == {1: 0}


def test_a_landing_not_confirmed_in_time_is_reported_not_claimed(tmp_path):
    hurried = soon(vehicles=(1,), configure=with_safety(land_timeout_s=0.5))
    fleet, result = fly(tmp_path, hurried, _sigterm_after_takeoff)
    (abort,) = aborts(tmp_path, 1)
    assert abort["from"] == "TAKEOFF" and abort["kind"] == "shutdown"
    assert "DONE" not in transitions(tmp_path, 1)
    (failed,) = events(tmp_path, 1, "land_failed")
    assert failed["why"].startswith("not landed and disarmed within land_timeout_s = 0.5 s: ")
    finished = events(tmp_path, 1)[-1]
    assert finished["event"] == "agent_finished" and finished["on_ground"] is False
    assert finished["outcome"] == f"land failed: {failed['why']}"
    assert result.exit_codes == {1: 1}


def test_autopilot_speed_limit_below_the_plan_is_refused_before_arming(tmp_path):
    echoed: list[float] = []

    def clamp(fleet: InProcessFleet) -> None:
        vehicle = fleet.world.endpoint(1).vehicle
        assert vehicle.set_param("MPC_XY_VEL_MAX", 3.0)  # the simulator took the PARAM_SET
        echoed.append(vehicle.params["MPC_XY_VEL_MAX"])

    fleet, result = fly(tmp_path, soon(vehicles=(1,)), prepare=clamp)
    assert echoed == [3.0]
    abort = aborts(tmp_path, 1)[0]
    assert abort["kind"] == "preflight" and abort["from"] == "HEALTH"
    assert abort["why"] == (
        "vehicle 1: refusing to arm: the plan needs 3.6 m/s horizontally at pace 1.2, "
        "above the autopilot's MPC_XY_VEL_MAX = 3 m/s"
    )
    assert "ARM" not in transitions(tmp_path, 1)
    assert result.exit_codes == {1: 1}
    vehicle = fleet.world.endpoint(1).vehicle
    assert not vehicle.armed and vehicle.mode != Mode.TAKEOFF
