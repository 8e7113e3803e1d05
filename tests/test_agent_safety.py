"""Safety paths of the agent, with the real `Agent`, the bundled simulator's vehicle and the
memory bus in one process on virtual time (`tests/inprocess_util.py`):

- fatal: an unexpected error in the control loop mid-flight (`Agent.inject_error`, what SIGUSR2
  does with --fault-injection); the link records, in order, the vehicle's flight mode (its
  heartbeats), each setpoint that reached it and the agent's commands, so the test sees that no
  setpoint follows the agent's command to hold (`InProcessVehicle.wire`);
- takeoff: SIGTERM (`Agent.request_stop`) while the vehicle is taking off;
- fence: a geofence the planned trajectory leaves, so the agent refuses to arm.

The stalled event loop held by the watchdog needs a real event loop that really stalls, a
watchdog thread on real time and real MAVSDK: it is in tests/test_agent_e2e.py.
"""

from __future__ import annotations

import pytest
from inprocess_util import (
    aborts,
    events,
    finished,
    flown_s,
    fly,
    on_the_ground,
    phase_reached,
    setpoints_around_hold,
    soon,
    transitions,
    with_safety,
)

from agent.inprocess.fleet import InProcessFleet
from agent.runtime.agent import Phase

ONE = soon(vehicles=(1,))


@pytest.fixture(scope="module")
def fatal(tmp_path_factory):
    """One flight for both fatal-path tests."""
    out = tmp_path_factory.mktemp("fatal")

    async def error(fleet: InProcessFleet) -> None:
        await flown_s(fleet, 1, 3.0)
        fleet.agents[1].inject_error()

    def tap(fleet: InProcessFleet) -> None:
        fleet.links[1].wire = []

    fleet, result = fly(out, ONE, error, prepare=tap)
    return out, fleet, result


def test_unexpected_error_mid_flight_logs_it_holds_and_lands(fatal):
    tmp_path, fleet, result = fatal
    (error,) = events(tmp_path, 1, "fatal_error")
    assert error["why"] == "RuntimeError: injected fault (SIGUSR2)"
    assert "Traceback" in error["traceback"] and "_check" in error["traceback"]
    abort = aborts(tmp_path, 1)[0]
    assert abort["kind"] == "fatal" and abort["from"] == "COORDINATING"
    assert transitions(tmp_path, 1)[-3:] == ["ABORT", "LAND", "DONE"]
    assert result.exit_codes == {1: 1}
    assert on_the_ground(fleet, 1)  # the simulator says: landed and disarmed


def test_unexpected_error_stops_the_setpoint_stream_before_landing(fatal):
    _, fleet, _ = fatal
    before, after = setpoints_around_hold(fleet.links[1])
    assert before > 0
    assert after == 0  # the stream was stopped before the command to hold, not after
    assert [c for c in fleet.links[1].wire or [] if c[0] == "command"][-1] == ("command", "land")


def test_sigterm_during_takeoff_lands_and_disarms(tmp_path):
    async def sigterm(fleet: InProcessFleet) -> None:
        await phase_reached(fleet, 1, Phase.TAKEOFF)
        fleet.agents[1].request_stop("SIGTERM")

    fleet, result = fly(tmp_path, ONE, sigterm)
    abort = aborts(tmp_path, 1)[0]
    assert abort["from"] == "TAKEOFF" and abort["kind"] == "shutdown"
    assert transitions(tmp_path, 1)[-3:] == ["ABORT", "LAND", "DONE"]
    assert result.exit_codes == {1: 0}
    assert on_the_ground(fleet, 1)  # not left climbing or hovering after the takeoff


def test_trajectory_outside_the_geofence_is_refused_before_arming(tmp_path):
    # pair.toml flies vehicle 1 from 0 to 30 m north of the mission origin.
    fenced = soon(vehicles=(1,), configure=with_safety(geofence_radius_m=20.0))
    fleet, result = fly(tmp_path, fenced)
    abort = aborts(tmp_path, 1)[0]
    assert abort["kind"] == "preflight" and abort["from"] == "HEALTH"
    assert abort["why"] == (
        "refusing to arm: the planned trajectory reaches 30.0 m from the mission origin, "
        "outside geofence_radius_m = 20"
    )
    assert "ARM" not in transitions(tmp_path, 1)
    assert transitions(tmp_path, 1)[-2:] == ["ABORT", "DONE"]
    assert result.exit_codes == {1: 1}
    assert finished(tmp_path, 1)["exit_code"] == 1
    assert not fleet.world.endpoint(1).vehicle.armed  # never armed
    assert "arm" not in [name for _, name, _ in fleet.links[1].commands]
