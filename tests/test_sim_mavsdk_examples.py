"""The flows of MAVSDK-Python's own examples, run with the installed MAVSDK against `cpf sim`
as a PX4 SITL user would run them: telemetry/info/params/failure injection, takeoff → goto →
orbit → RTL → land, offboard started from the ground on one setpoint, mission and
mission_raw upload / download / clear and flown in MISSION mode, offboard attitude.

Each flow its own simulator process with one vehicle (so no flow depends on another's end
state, and the flows run side by side under pytest-xdist) and its own MAVSDK. Simulation at
twice real time where MAVSDK streams offboard setpoints (20 Hz of wall time: 10 Hz of
simulation time; and the simulator's skip-ahead on a stalled CPU, at most 0.25 s of wall time,
stays below PX4's 1 s offboard-loss timeout), four times in the flows PX4 flies by itself
(goto, orbit, RTL, missions: nothing of MAVSDK's runs against simulation time there);
positions are judged on the simulator's ground truth in simulation time.
"""

from __future__ import annotations

import asyncio
import math

import pytest
from mavsdk.asyncio.plugins.failure import FailureAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardError, PositionNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode
from mavsdk.plugins.failure import FailureError, FailureResult, FailureType, FailureUnit
from mavsdk.plugins.mission import MissionItem, MissionPlan
from mavsdk.plugins.mission_raw import MissionItem as RawItem
from mavsdk.plugins.param import ParamError, ParamResult
from sim_mavsdk_flight import VelocityBodyYawspeed, connect
from sim_process import run_sim

from protocol.frames import Geodetic, enu_to_geodetic, geodetic_to_px4_local
from sim.link_commands import ATTITUDE_FORM
from sim.vehicle import Vehicle

pytestmark = pytest.mark.timeout(180)  # the flights are e2e; the telemetry test does not fly
SPEED = 2.0  # offboard: MAVSDK's setpoint stream against PX4's offboard-loss timeout
AUTO_SPEED = 4.0  # PX4's own modes
NORTH_M = 25.0  # the goto: long enough to cruise at MPC_XY_CRUISE between accelerating and braking


@pytest.fixture
def sim():
    with run_sim("--speed", str(SPEED)) as s:
        yield s
        assert s.stop() == 0


@pytest.fixture
def auto_sim():
    """The simulator at AUTO_SPEED, for the flows without offboard."""
    with run_sim("--speed", str(AUTO_SPEED)) as s:
        yield s
        assert s.stop() == 0


def _geo(sim, sysid: int, north: float, east: float, up: float) -> Geodetic:
    return enu_to_geodetic((east, north, up), Geodetic(*sim.homes[sysid]))


async def _max_alt_until(sim, sysid: int, done, timeout_s: float) -> float:
    """Poll ground truth until `done()` (an awaitable) is true; the highest altitude seen
    (`timeout_s` of simulation time at AUTO_SPEED)."""
    top = 0.0
    async with asyncio.timeout(timeout_s / AUTO_SPEED):
        while not await done():
            _, p, _ = await sim.truth(sysid)
            top = max(top, -p[2])
            await asyncio.sleep(0.1)
    return top


@pytest.mark.integration
async def test_telemetry_info_params_and_failure_injection(auto_sim):
    mavsdk, f = await connect(auto_sim.port(0), AUTO_SPEED)
    try:
        assert all(vars(await f.wait_health()).values())
        # telemetry.py: the first sample of each stream it prints
        async def first(stream):
            async with asyncio.timeout(5.0):
                async for value in stream:
                    return value

        pos = await first(f.tel.subscribe_position())
        lat, lon, alt = auto_sim.homes[1]
        assert (pos.latitude_deg, pos.longitude_deg) == pytest.approx((lat, lon), abs=1e-6)
        assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.1)
        assert 0.0 < (await first(f.tel.subscribe_battery())).remaining_percent <= 100.0
        assert (await first(f.tel.subscribe_gps_info())).num_satellites > 5
        assert await first(f.tel.subscribe_flight_mode()) == FlightMode.HOLD
        assert await first(f.tel.subscribe_in_air()) is False
        version = await InfoAsync(f.system).get_version()
        assert (version.flight_sw_major, version.flight_sw_minor) == (1, 15)
        params = ParamAsync(f.system)
        allp = await params.get_all_params()
        names = {p.name for p in allp.int_params} | {p.name for p in allp.float_params}
        assert names == set(Vehicle(1).params)  # every parameter, each once
        ints = {p.name: p.value for p in allp.int_params}
        assert ints["SYS_FAILURE_EN"] == 0 and "MPC_XY_VEL_MAX" not in ints  # types as PX4
        with pytest.raises(ParamError) as unknown:  # PARAM_ERROR: answered, not a timeout
            await params.get_param_int("NO_SUCH_PARAM")
        assert unknown.value.result == ParamResult.DOES_NOT_EXIST
        failure = FailureAsync(f.system)
        with pytest.raises(FailureError) as refused:  # disabled, as on PX4: refused at once
            await failure.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
        assert refused.value.result in (FailureResult.DENIED, FailureResult.DISABLED)
        await params.set_param_int("SYS_FAILURE_EN", 1)  # the failure_injection example
        assert await params.get_param_int("SYS_FAILURE_EN") == 1
        failure = FailureAsync(f.system)  # MAVSDK reads SYS_FAILURE_EN when it is created
        with pytest.raises(FailureError) as refused:  # GPS is not simulated: a clean refusal
            await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
        assert refused.value.result == FailureResult.UNSUPPORTED
    finally:
        await f.close()
        mavsdk.destroy()


@pytest.mark.e2e
async def test_takeoff_goto_orbit_then_return_near_home_without_climbing(auto_sim):
    sysid = 1
    mavsdk, f = await connect(auto_sim.port(0), AUTO_SPEED)
    try:
        await f.wait_health()
        await f.takeoff(2.5)
        home_amsl = auto_sim.homes[sysid][2]
        g = _geo(auto_sim, sysid, NORTH_M, 0.0, 8.0)
        await f.action.goto_location(g.lat_deg, g.lon_deg, g.alt_m, 0.0)  # DO_REPOSITION
        speeds = []
        t0 = (await auto_sim.truth(sysid))[0]
        while True:
            t, p, v = await auto_sim.truth(sysid)
            speeds.append(math.hypot(v[0], v[1]))
            if math.dist(p, (NORTH_M, 0.0, -8.0)) < 0.5:
                break
            assert t - t0 < 40.0, p
            await asyncio.sleep(0.05)
        assert 4.0 < max(speeds) < 5.6  # MPC_XY_CRUISE (5 m/s), not full tilt
        assert await f.tel.flight_mode() == FlightMode.HOLD

        # "Around here" is where the vehicle is when PX4 takes the orbit: it orbits that point,
        # so the orbit is ordered once the vehicle has come to rest (the loop above ends within
        # 0.5 m of the goto's target while it still moves; it stops about 1 m past it) and the
        # radii are measured from there. Measured from the target, the radii depended on how
        # late a starved test loop sent the command: 5.21-5.55 m once at AUTO_SPEED.
        while math.hypot(*v) >= 0.05:
            t, p, v = await auto_sim.truth(sysid)
            assert t - t0 < 60.0, v
            await asyncio.sleep(0.05)
        centre = p
        await f.action.do_orbit(5.0, 2.0, 0, math.nan, math.nan, math.nan)  # around here
        await f.sim_sleep(12.0)
        radii, tangential = [], []
        for _ in range(20):
            _, p, v = await auto_sim.truth(sysid)
            radii.append(math.hypot(p[0] - centre[0], p[1] - centre[1]))
            tangential.append(math.hypot(v[0], v[1]))
            await f.sim_sleep(0.25)
        assert min(radii) > 4.5 and max(radii) < 5.5
        assert sum(tangential) / len(tangential) == pytest.approx(2.0, abs=0.3)

        near = _geo(auto_sim, sysid, 1.0, 0.0, 8.0)
        await f.action.goto_location(near.lat_deg, near.lon_deg, near.alt_m, 0.0)
        await f.wait_for("over home", lambda pv: math.dist(
            (pv.position.north_m, pv.position.east_m, pv.position.down_m), (1.0, 0.0, -8.0)
        ) < 0.5, 40.0)  # fmt: skip
        await f.action.return_to_launch()

        async def landed() -> bool:
            return not await f.tel.armed()

        top = await _max_alt_until(auto_sim, sysid, landed, 90.0)
        assert top < 8.6  # PX4's cone rule near home: no climb to RTL_RETURN_ALT
        _, p, _ = await auto_sim.truth(sysid)
        assert math.hypot(p[0], p[1]) < 0.6 and -p[2] < 0.3
        assert home_amsl == pytest.approx(g.alt_m - 8.0)
    finally:
        await f.close()
        mavsdk.destroy()


@pytest.mark.e2e
async def test_offboard_examples_start_from_the_ground_on_one_setpoint(sim):
    """offboard_position_ned.py / offboard_velocity_body.py: arm, one initial setpoint,
    start() at once, fly, stop() → HOLD, land."""
    sysid = 1
    mavsdk, f = await connect(sim.port(0), SPEED)
    try:
        await f.wait_health()
        with pytest.raises(OffboardError):  # start() before any set_*: refused by MAVSDK
            await f.offboard.start()
        await f.action.arm()
        await f.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
        await f.offboard.start()  # one setpoint: accepted, as on PX4
        # 3 m up (the example climbs to 5: the same calls, a shorter climb and landing)
        await f.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))
        await f.wait_for("3 m up", lambda pv: pv.position.down_m < -2.8, 20.0)
        await f.offboard.set_position_ned(PositionNedYaw(5.0, 0.0, -3.0, 90.0))
        await f.wait_for("5 m north", lambda pv: pv.position.north_m > 4.8, 20.0)
        await f.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 2.0, 0.0, 0.0))
        await f.sim_sleep(6.0)
        _, _, v = await sim.truth(sysid)
        # right of east = south; PX4's SIH drag leaves it short of the 2 m/s asked
        assert -2.3 < v[0] < -1.4 and abs(v[1]) < 0.3
        await f.offboard.stop()
        await f.wait_mode(FlightMode.HOLD)
        await f.land()
    finally:
        await f.close()
        mavsdk.destroy()


@pytest.mark.e2e
async def test_mission_upload_download_fly_and_return(auto_sim):
    """mission.py: three waypoints at 10 m, return to launch after the mission; the last
    waypoint is near home, so PX4's RTL lands without first climbing to RTL_RETURN_ALT."""
    sysid = 1
    mavsdk, f = await connect(auto_sim.port(0), AUTO_SPEED)
    mission = MissionAsync(f.system)
    try:
        await f.wait_health()
        spots = [(15.0, 0.0), (15.0, 10.0), (1.0, 1.0)]
        items = []
        for n, e in spots:
            g = _geo(auto_sim, sysid, n, e, 0.0)
            items.append(MissionItem(g.lat_deg, g.lon_deg, 10.0, 4.0, True, math.nan,
                                     math.nan, MissionItem.CameraAction.NONE, math.nan,
                                     math.nan, math.nan, math.nan, math.nan,
                                     MissionItem.VehicleAction.NONE))  # fmt: skip
        await mission.set_return_to_launch_after_mission(True)
        await mission.upload_mission(MissionPlan(items))
        back = await mission.download_mission()
        assert len(back.mission_items) == 3
        for got, want in zip(back.mission_items, items, strict=True):
            assert (got.latitude_deg, got.longitude_deg) == pytest.approx(
                (want.latitude_deg, want.longitude_deg), abs=1e-6)
            assert got.relative_altitude_m == pytest.approx(10.0)
        await f.action.arm()
        await mission.start_mission()
        await f.wait_mode(FlightMode.MISSION)
        progress = []

        async def finished() -> bool:
            progress.append(await mission.mission_progress())
            return not await f.tel.armed()

        top = await _max_alt_until(auto_sim, sysid, finished, 150.0)
        assert (progress[-1].current, progress[-1].total) == (3, 3)
        assert any(p.current == 1 for p in progress)  # it went item by item
        assert top < 10.8  # the mission's altitude; RTL near home does not climb
        _, p, _ = await auto_sim.truth(sysid)
        assert math.hypot(p[0], p[1]) < 0.6
        await mission.clear_mission()
        assert len((await mission.download_mission()).mission_items) == 0
    finally:
        await f.close()
        mavsdk.destroy()


@pytest.mark.e2e
async def test_mission_raw_takeoff_waypoint_land_with_item_reached(auto_sim):
    """mission_raw.py: raw MISSION_ITEM_INTs (takeoff, waypoint, land) uploaded and read
    back unchanged; flown in MISSION mode it lands and disarms; the ground-station link sees
    MISSION_CURRENT and MISSION_ITEM_REACHED for every item (MAVSDK's progress)."""
    sysid = 1
    mavsdk, f = await connect(auto_sim.port(0), AUTO_SPEED)
    raw = MissionRawAsync(f.system)
    try:
        await f.wait_health()
        wp = _geo(auto_sim, sysid, 8.0, -6.0, 0.0)
        lat, lon = round(wp.lat_deg * 1e7), round(wp.lon_deg * 1e7)
        items = [
            RawItem(0, 6, 22, 1, 1, 0.0, 0.0, 0.0, math.nan, 0, 0, 6.0, 0),  # takeoff 6 m
            RawItem(1, 6, 16, 0, 1, 1.0, 0.0, 0.0, math.nan, lat, lon, 6.0, 0),  # hold 1 s
            RawItem(2, 6, 21, 0, 1, 0.0, 0.0, 0.0, math.nan, lat, lon, 0.0, 0),  # land there
        ]
        await raw.upload_mission(items)
        back = await raw.download_mission()
        assert [(i.seq, i.command, i.x, i.y, i.z) for i in back] == [
            (i.seq, i.command, i.x, i.y, i.z) for i in items
        ]
        await f.action.arm()
        await raw.start_mission()
        await f.wait_mode(FlightMode.MISSION)

        async def disarmed() -> bool:
            return not await f.tel.armed()

        top = await _max_alt_until(auto_sim, sysid, disarmed, 120.0)
        assert top == pytest.approx(6.0, abs=0.8)
        _, p, _ = await auto_sim.truth(sysid)
        want = geodetic_to_px4_local(Geodetic(wp.lat_deg, wp.lon_deg, wp.alt_m),
                                     Geodetic(*auto_sim.homes[sysid]))  # fmt: skip
        assert math.hypot(p[0] - want[0], p[1] - want[1]) < 0.6
        assert (await raw.mission_progress()).current == 3
        await raw.clear_mission()
        assert len(await raw.download_mission()) == 0
    finally:
        await f.close()
        mavsdk.destroy()


@pytest.mark.e2e
@pytest.mark.skipif(not ATTITUDE_FORM, reason="needs sim.model.Setpoint's attitude form")
async def test_offboard_attitude_example(sim):
    """offboard_attitude.py: arm, one zero-thrust attitude setpoint, start(), 70 % thrust
    up, roll ±30° at 60 %, level, stop() → HOLD, land."""
    sysid = 1
    mavsdk, f = await connect(sim.port(0), SPEED)
    try:
        await f.wait_health()
        await f.action.arm()
        await f.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
        await f.offboard.start()
        await f.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.7))
        await f.sim_sleep(2.0)
        _, p, v = await sim.truth(sysid)
        assert -p[2] > 0.5 and v[2] < -0.5  # climbing
        for roll in (30.0, -30.0):
            await f.offboard.set_attitude(Attitude(roll, 0.0, 0.0, 0.6))
            await f.sim_sleep(1.5)
            assert (await f.tel.attitude_euler()).roll_deg == pytest.approx(roll, abs=4.0)
            _, _, v0 = await sim.truth(sysid)
            await f.sim_sleep(0.5)
            _, _, v1 = await sim.truth(sysid)
            assert (v1[1] - v0[1]) * roll > 0  # rolled right: accelerates east
        await f.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.6))
        await f.sim_sleep(1.0)
        await f.offboard.stop()
        await f.wait_mode(FlightMode.HOLD)
        await f.land()
    finally:
        await f.close()
        mavsdk.destroy()
