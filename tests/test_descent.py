"""The descent before LAND (and every offboard leg) never asks more than the autopilot allows:
the legs' trapezoidal profile agrees with itself, their speed is cut to the autopilot's own
MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN, and in process (the real agents, the
bundled simulator, virtual time) the vehicle descends within the MPC_Z_VEL_MAX_DN it reads
from the vehicle — also when that is lowered — hands over low, and lands and disarms."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest
from inprocess_util import events, fly, on_the_ground, phase_reached, soon, transitions

from agent.inprocess.fleet import InProcessFleet
from agent.runtime.guidance import Leg, go_to, leg_done, within_autopilot
from protocol.lifecycle import Phase
from sim.px4modes import Mode

LIMITS = {"MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5}


@pytest.mark.parametrize("distance_m", [0.5, 4.0, 30.0])
def test_a_profiled_leg_starts_and_ends_at_rest_and_its_velocity_integrates_to_its_position(
    distance_m,
):
    leg = Leg(np.zeros(3), np.array([0.0, 0.0, distance_m]), 1.5, 2.0)
    dt = 0.001
    t = np.arange(0.0, leg.duration_s + 0.5, dt)
    sps = [go_to(leg, x)[0] for x in t]
    pos = np.array([s.pos_ned_m[2] for s in sps])
    vel = np.array([s.vel_ned_m_s[2] for s in sps])
    acc = np.array([s.acc_ned_m_s2[2] for s in sps])
    assert vel[0] == 0.0 and vel[-1] == 0.0 and pos[-1] == pytest.approx(distance_m)
    assert vel.max() <= 1.5 + 1e-12 and np.abs(acc).max() <= 2.0 + 1e-12
    assert np.allclose(np.cumsum(vel) * dt, pos, atol=5e-3)
    assert np.allclose(np.cumsum(acc) * dt, vel, atol=5e-3)
    assert not leg_done(leg, leg.duration_s - 0.01, leg.target_ned_m, np.zeros(3), 1.0)
    assert leg_done(leg, leg.duration_s, leg.target_ned_m, np.zeros(3), 1.0)


def test_legs_are_cut_to_the_autopilots_velocity_limits_per_axis():
    down = within_autopilot(Leg(np.zeros(3), np.array([0.0, 0.0, 20.0]), 3.0), LIMITS, 2.0)
    assert down.speed_m_s == pytest.approx(1.5) and down.accel_m_s2 == 2.0
    up = within_autopilot(Leg(np.zeros(3), np.array([0.0, 0.0, -20.0]), 5.0), LIMITS, 2.0)
    assert up.speed_m_s == pytest.approx(3.0)
    # 3-4-5: the vertical share 0.8 of a 4 m/s leg would climb at 3.2 m/s, above 3
    slant = within_autopilot(Leg(np.zeros(3), np.array([3.0, 0.0, -4.0]), 4.0), LIMITS, 0.0)
    assert slant.speed_m_s * 0.8 == pytest.approx(3.0)
    slow = within_autopilot(Leg(np.zeros(3), np.array([0.0, 0.0, 20.0]), 1.0), LIMITS, 0.0)
    assert slow.speed_m_s == 1.0  # never faster than asked
    assert within_autopilot(slow, {}, 0.0).speed_m_s == 1.0  # nothing read: nothing cut


def _watch_descent(samples: dict[int, list[tuple[str, float, float]]]):
    """A side task: (mode, setpoint vz, true vz) of every vehicle from ARRIVED until the end."""

    async def watch(fleet: InProcessFleet) -> None:
        for vid in fleet.ids:
            await phase_reached(fleet, vid, Phase.ARRIVED)
        while any(a.phase is not Phase.DONE for a in fleet.agents.values()):
            for vid in fleet.ids:
                v = fleet.world.endpoint(vid).vehicle
                sp = v._sp  # the setpoint the simulated PX4 holds in OFFBOARD
                sp_vz = float(sp.vel_ned_m_s[2]) if sp is not None else float("nan")
                samples[vid].append((v.mode.name, sp_vz, float(v.state.vel_ned_m_s[2])))
            await asyncio.sleep(0.02)

    return watch


@pytest.mark.parametrize(("max_down_m_s", "accel_m_s2"), [(1.5, 0.0), (0.9, 3.0)])
def test_the_descent_keeps_within_the_autopilots_descent_limit_and_the_vehicle_lands(
    tmp_path, max_down_m_s, accel_m_s2
):
    samples: dict[int, list[tuple[str, float, float]]] = {2: []}

    def lower_limit(fleet: InProcessFleet) -> None:
        for vid in fleet.ids:
            assert fleet.world.endpoint(vid).vehicle.set_param("MPC_Z_VEL_MAX_DN", max_down_m_s)

    def tuned(c):  # the default carrot, or the trapezoidal profile
        flight = dataclasses.replace(c.flight, leg_accel_m_s2=accel_m_s2)
        return dataclasses.replace(c, flight=flight)

    # Vehicle 2 of the pair alone (staged 2 m behind its path: a climb and a leg to its
    # staging point, then the descent): the descent is each agent's own, whoever else flies.
    options = soon(configure=tuned, vehicles=(2,))
    fleet, result = fly(tmp_path, options, _watch_descent(samples), prepare=lower_limit)
    assert result.exit_codes == {2: 0}
    for vid in fleet.ids:
        assert transitions(tmp_path, vid)[-3:] == ["ARRIVED", "LAND", "DONE"]
        assert on_the_ground(fleet, vid)  # the simulator's own state: landed and disarmed
        (limits,) = events(tmp_path, vid, "autopilot_limits")
        assert limits["MPC_Z_VEL_MAX_DN"] == pytest.approx(max_down_m_s)
        legs = {e["what"]: e for e in events(tmp_path, vid, "leg")}
        assert legs["descent"]["down_m_s"] <= max_down_m_s + 1e-6
        assert -legs["staging point not reached"]["down_m_s"] <= limits["MPC_Z_VEL_MAX_UP"]
        assert not events(tmp_path, vid, "autopilot_limits_unread")  # pre-flight's values
        offboard = [s for s in samples[vid] if s[0] == Mode.OFFBOARD.name]
        assert offboard, "no offboard descent seen"
        assert max(sp_vz for _, sp_vz, _ in offboard) <= max_down_m_s + 1e-6
        # it does use the allowance (not a crawl) ...
        assert max(vz for _, _, vz in offboard) > 0.9 * max_down_m_s
        # ... and the vehicle itself keeps within it (the velocity loop's overshoot aside)
        assert max(vz for _, _, vz in offboard) <= max_down_m_s + 0.1
        (land,) = events(tmp_path, vid, "land_command")
        assert 0.3 < land["height_above_home_m"] < 1.2  # the low hand-over
