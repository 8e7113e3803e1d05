"""The in-process vehicle link obeys the PX4 behaviour the agent relies on (on virtual time),
and the virtual-time loop itself: sleeps cost no real time, blocking is caught, a stuck world
is reported instead of hanging."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from agent.inprocess.link import InProcessVehicle
from agent.inprocess.loop import (
    VirtualClock,
    VirtualDeadlock,
    VirtualTimeLoop,
    assert_not_blocked,
    run_virtual,
)
from agent.inprocess.world import World
from agent.runtime.vehicle import VehicleDenied, VehicleRefused
from sim.config import DEFAULT_ORIGIN, FleetConfig, VehicleSpec
from sim.px4modes import MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED, Mode

ZERO = np.zeros(3)


def one_vehicle(loop: VirtualTimeLoop) -> tuple[World, InProcessVehicle]:
    world = World(FleetConfig(vehicles=(VehicleSpec(1, DEFAULT_ORIGIN),)), loop)
    return world, InProcessVehicle(world, 1, VirtualClock(loop))


async def until(predicate, timeout_s: float, step_s: float = 0.02) -> float:
    """Virtual seconds waited until `predicate()` holds; fails after `timeout_s`."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    while not predicate():
        assert loop.time() - t0 < timeout_s, "condition not met in time"
        await asyncio.sleep(step_s)
    return loop.time() - t0


async def airborne(link: InProcessVehicle, height_m: float = 5.0) -> None:
    await link.connect(5.0)
    await until(lambda: link.state.healthy, 5.0)
    await link.arm()
    await link.takeoff(height_m)
    await until(lambda: link.state.flight_mode == "HOLD" and link.state.landed == "in_air", 30.0)


async def in_offboard(link: InProcessVehicle) -> np.ndarray:
    """Airborne, then OFFBOARD holding where it was (as telemetry reports the mode); that
    position."""
    await airborne(link)
    here = np.array(link.state.pos_ned_m)
    await link.start_offboard(here, 0.0)
    await until(lambda: link.state.flight_mode == "OFFBOARD", 2.0)
    return here


def distance_moved(link: InProcessVehicle, since: np.ndarray) -> float:
    """How far the simulated vehicle (not telemetry) is from `since`."""
    return float(np.linalg.norm(np.array(link.vehicle.state.pos_ned_m) - since))


def test_a_stream_asked_between_the_grids_rates_gets_the_next_faster_one():
    from agent.inprocess.link import _grid_steps

    assert [_grid_steps(hz) for hz in (20.0, 30.0, 35.0, 40.0, 50.0)] == [5, 3, 2, 2, 2]


def test_armed_follows_the_1_hz_heartbeat_not_the_acknowledgement():
    async def main(loop):
        world, link = one_vehicle(loop)
        await link.connect(5.0)
        await until(lambda: link.state.healthy, 5.0)
        await asyncio.sleep(0.3)  # between two heartbeats
        await link.arm()
        acked = loop.time()
        assert link.vehicle.armed and not link.state.armed  # PX4 armed, telemetry not yet
        lag = await until(lambda: link.state.armed, 1.5, 0.01)
        return acked, lag, link.state.armed_monotonic_s

    (acked, lag, stamp), _ = run_virtual(main)
    assert 0.5 < lag <= 1.0 + 1e-6 and stamp >= acked


def test_offboard_entry_needs_one_fresh_setpoint_and_mavsdk_keeps_it_fresh():
    async def main(loop):
        world, link = one_vehicle(loop)
        await airborne(link)
        offboard = link._mode_params(Mode.OFFBOARD)
        refused = await link._command("offboard", mav.MAV_CMD_DO_SET_MODE, offboard)
        here = np.array(link.state.pos_ned_m)
        link.send_setpoint(here, ZERO, ZERO, 0.0)  # one setpoint, then the switch
        accepted = await link._command("offboard", mav.MAV_CMD_DO_SET_MODE, offboard)
        await asyncio.sleep(3.0)  # no more setpoints from us: MAVSDK resends at 20 Hz
        return refused, accepted, link.vehicle.mode, link.state.flight_mode, link.setpoints_sent

    (refused, accepted, mode, reported, sent), _ = run_virtual(main)
    assert refused == MAV_RESULT_TEMPORARILY_REJECTED and accepted == MAV_RESULT_ACCEPTED
    assert mode == Mode.OFFBOARD and reported == "OFFBOARD" and sent == 1


def test_hold_stops_the_stream_and_holds_position():
    async def main(loop):
        world, link = one_vehicle(loop)
        await in_offboard(link)
        await link.stop_offboard()
        held_at = np.array(link.vehicle.state.pos_ned_m)
        link.send_setpoint(held_at + [0.0, 20.0, 0.0], ZERO, ZERO, 0.0)  # dropped: gate closed
        await asyncio.sleep(4.0)
        return link.state.flight_mode, distance_moved(link, held_at)

    (mode, moved_m), _ = run_virtual(main)
    assert mode == "HOLD" and moved_m < 0.3


def test_a_setpoint_beyond_float32_goes_out_as_inf_and_the_autopilot_ignores_it():
    async def main(loop):
        world, link = one_vehicle(loop)
        here = await in_offboard(link)
        held_at = np.array(link.vehicle.state.pos_ned_m)
        with pytest.warns(RuntimeWarning, match="overflow"):  # numpy's float32 cast: inf
            link.send_setpoint(here + [1e39, 0.0, 0.0], ZERO, ZERO, 0.0)
        await asyncio.sleep(0.5)  # resent at 20 Hz meanwhile, each ignored
        return link.vehicle.mode, distance_moved(link, held_at)

    (mode, moved_m), _ = run_virtual(main)
    assert mode == Mode.OFFBOARD and moved_m < 0.3


def test_land_touches_down_then_disarms_and_telemetry_says_so():
    async def main(loop):
        world, link = one_vehicle(loop)
        await airborne(link)
        await link.land()
        t_ground = await until(lambda: link.state.landed == "on_ground", 30.0)
        t_disarmed = await until(lambda: not link.state.armed, 5.0) + t_ground
        return t_ground, t_disarmed, link.vehicle.params["COM_DISARM_LAND"]

    (t_ground, t_disarmed, disarm_after_s), _ = run_virtual(main)
    assert t_disarmed >= t_ground + disarm_after_s - 1.0  # landed first, disarmed after it


def test_offboard_loss_failsafe_acts_after_com_of_loss_t_when_the_link_dies():
    async def main(loop):
        world, link = one_vehicle(loop)
        await airborne(link)
        here = np.array(link.state.pos_ned_m)
        await link.start_offboard(here, 0.0)
        await until(lambda: link.vehicle.mode == Mode.OFFBOARD, 2.0)
        await asyncio.sleep(0.5)
        link.cut()
        loss_t = link.vehicle.params["COM_OF_LOSS_T"]
        await asyncio.sleep(0.8 * loss_t)
        world.sync()
        before = link.vehicle.mode
        await asyncio.sleep(0.2 * loss_t + 0.1)
        world.sync()
        after = link.vehicle.mode
        seen = link.state.pos_monotonic_s
        await until(lambda: not link.vehicle.armed, 60.0)  # POSCTL without RC: lands, disarms
        return before, after, seen == link.state.pos_monotonic_s, link.vehicle.landed

    (before, after, silent, landed), _ = run_virtual(main)
    assert before == Mode.OFFBOARD and after == Mode.POSCTL  # COM_OBL_RC_ACT 0
    assert silent and landed


def test_refusals_are_denied_and_a_dead_link_times_out():
    async def main(loop):
        world, link = one_vehicle(loop)
        await link.connect(5.0)
        link.vehicle.fail_motor(2)
        with pytest.raises(VehicleDenied, match="arm"):
            await link.arm()
        link.cut()
        t0 = loop.time()
        with pytest.raises(VehicleRefused, match="not acknowledged") as err:
            await link.land()
        return err.type, loop.time() - t0

    (kind, waited_s), _ = run_virtual(main)
    assert kind is VehicleRefused and waited_s == pytest.approx(10.0, abs=0.1)


def test_parameters_read_and_set_through_the_simulators_table():
    async def main(loop):
        world, link = one_vehicle(loop)
        await link.connect(5.0)
        speed = await link.get_param_float("MPC_XY_VEL_MAX")
        await link.set_param_int("COM_OBL_RC_ACT", 5)
        action = await link.get_param_int("COM_OBL_RC_ACT")
        errors = []
        for call in (link.get_param_int("MPC_XY_VEL_MAX"), link.get_param_float("NO_SUCH_P")):
            try:
                await call
            except VehicleRefused as exc:
                errors.append(str(exc))
        return speed, action, link.vehicle.params["COM_OBL_RC_ACT"], errors

    (speed, action, stored, errors), _ = run_virtual(main)
    assert speed == 12.0 and action == 5 and stored == 5
    assert errors == ["MPC_XY_VEL_MAX: WRONG_TYPE", "NO_SUCH_P: DOES_NOT_EXIST"]


def test_virtual_time_costs_no_real_time_and_threads_run_inline():
    async def main(loop):
        t0 = time.perf_counter()
        await asyncio.sleep(3600.0)
        async with asyncio.timeout(10.0):
            value = await asyncio.to_thread(lambda: 42)
        return loop.time(), value, time.perf_counter() - t0

    (virtual_s, value, real_s), loop = run_virtual(main)
    assert virtual_s == 3600.0 and value == 42 and real_s < 1.0
    assert_not_blocked(loop)


def test_a_blocking_callback_is_caught_and_a_stuck_world_raises():
    async def blocks(loop):
        await asyncio.sleep(1.0)
        time.sleep(0.08)  # noqa: ASYNC251  (the blocking call the check must catch)

    _, loop = run_virtual(blocks)
    with pytest.raises(AssertionError, match="blocked for"):
        assert_not_blocked(loop, 0.05)

    async def stuck(loop):
        await loop.create_future()  # nothing will ever set it

    with pytest.raises(VirtualDeadlock):
        run_virtual(stuck, idle_real_s=0.05)


def test_frozen_telemetry_goes_stale_while_commands_still_act():
    async def main(loop):
        world, link = one_vehicle(loop)
        await airborne(link)
        link.freeze()
        last = link.state.pos_monotonic_s
        await link.land()  # acknowledged: the link still carries commands
        await until(lambda: not link.vehicle.armed, 30.0)  # ground truth: landed, disarmed
        return last, link.state, loop.time()

    (last, state, now), _ = run_virtual(main)
    assert state.pos_monotonic_s == last and state.age_s(now) > 5.0
    assert state.armed and state.flight_mode == "HOLD"  # what telemetry last said


def test_the_virtual_watchdog_fires_once_on_a_silent_loop_and_not_while_kicked():
    from agent.inprocess.watchdog import VirtualWatchdog

    async def main(loop):
        stalls: list[tuple[float, float]] = []
        dog = VirtualWatchdog(1.0, lambda silent: stalls.append((loop.time(), silent)))
        dog.start()
        for _ in range(100):  # kicked at 50 Hz for 2 s: quiet
            await asyncio.sleep(0.02)
            dog.kick()
        kicked_until = loop.time()
        await asyncio.sleep(5.0)  # silent: one stall report, just after 1 s
        dog.stop()
        return stalls, kicked_until, dog.fired_after_s

    (stalls, kicked_until, fired), _ = run_virtual(main)
    assert len(stalls) == 1 and fired == stalls[0][1]
    assert stalls[0][0] == pytest.approx(kicked_until + 1.0, abs=1e-3) and 1.0 < fired < 1.01
