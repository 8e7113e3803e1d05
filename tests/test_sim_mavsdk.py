"""MAVSDK 4.1 flies `cpf sim` unchanged, as it would fly PX4 SITL.

One vehicle through every NED offboard setpoint call MAVSDK has, the offboard-loss failsafe,
landing and auto-disarm; then MAVSDK's canonical flow on three vehicles at once, each flown
by its own MAVSDK process: connect, health, arm, takeoff, one set_position_ned and
offboard.start() at once, track, offboard.stop() → HOLD, land, disarm.
The simulator runs at twice real time: MAVSDK still streams setpoints at 20 Hz of wall time,
10 Hz of simulation time, well above PX4's 2 Hz. Tracking is judged in simulation time on
the simulator's ground truth (its control channel), so a loaded machine cannot fake a lag.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from mavsdk.asyncio.plugins.offboard import PositionNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode
from sim_mavsdk_flight import (
    AccelerationNed,
    VelocityBodyYawspeed,
    VelocityNedYaw,
    connect,
    dist,
)
from sim_process import run_sim

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(240)]
SPEED = 2.0


def _vel_err(pv, want) -> float:
    v = pv.velocity
    return math.dist((v.north_m_s, v.east_m_s, v.down_m_s), want)


async def test_mavsdk_flies_every_ned_offboard_call_and_fails_safe():
    with run_sim("--speed", str(SPEED)) as sim:
        mavsdk, f = await connect(sim.port(0), SPEED)
        try:
            assert await f.system.get_system_id() == 1
            health = await f.wait_health()
            assert all(vars(health).values()), health
            home = await f.tel.home()
            assert (home.latitude_deg, home.longitude_deg) == pytest.approx(sim.homes[1][:2])

            params = ParamAsync(f.system)  # PX4 INT32 parameters travel byte-wise
            await params.set_param_int("COM_OBL_RC_ACT", 5)  # offboard loss: hold
            assert await params.get_param_int("COM_OBL_RC_ACT") == 5
            assert await params.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0)
            # A loaded CI machine can stall MAVSDK's 20 Hz stream; allow 2 s while tracking.
            await params.set_param_float("COM_OF_LOSS_T", 2.0)

            await f.takeoff(3.0)
            assert await f.action.get_takeoff_altitude() == pytest.approx(3.0)
            pv = await f.pv()
            assert pv.position.down_m == pytest.approx(-3.0, abs=0.25)
            assert await f.tel.in_air()

            # 1. position + yaw (type_mask 0x9F8)
            target = (4.0, 2.0, -4.0)
            await f.offboard.set_position_ned(PositionNedYaw(*target, 30.0))
            await f.start_offboard()
            await f.wait_mode(FlightMode.OFFBOARD)
            # PX4's SIH quad overshoots a position step and creeps back: it holds within
            # 0.49 m (0.35 m rms) of a stepped position (px4-reference/position_step.json).
            await f.wait_for("position setpoint", lambda pv: dist(pv.position, target) < 0.3)
            await f.sim_sleep(2.0)
            assert dist((await f.pv()).position, target) < 0.5
            yaw = (await f.tel.attitude_euler()).yaw_deg
            assert yaw == pytest.approx(30.0, abs=3.0)

            # 2. velocity (0x9C7)
            want = (1.0, -0.5, 0.0)
            await f.offboard.set_velocity_ned(VelocityNedYaw(*want, 30.0))
            await f.sim_sleep(4.0)
            # Drag against PX4's slow velocity integrator: PX4 makes 80 % of a velocity step in
            # ~3.6 s and 86-88 % after 8 s (px4-reference/velocity_horizontal.json).
            assert _vel_err(await f.pv(), want) < 0.2 * math.hypot(*want)

            # Tracking is judged on the simulator's ground truth in simulation time (one
            # control-channel snapshot gives t_s and the state together), never on wall time.
            # 3. position + velocity feed-forward (0x9C0): a ramp is tracked with PX4's drag lag
            # (SIH drag KDV/m = 1/s against MPC_XY_P·MPC_XY_VEL_P_ACC = 1.71/s²: ~0.6 m at
            # 1 m/s), which the velocity integrator then wears down.
            t0, start, _ = await sim.truth()
            p0, v = (start[0], start[1], -4.0), (0.0, 1.0, 0.0)
            errs = []
            while (t := (now := await sim.truth())[0] - t0) < 8.0:
                p = tuple(p0[i] + v[i] * t for i in range(3))
                if t > 5.0:
                    errs.append(math.dist(now[1], p))
                await f.offboard.set_position_velocity_ned(
                    PositionNedYaw(*p, 30.0), VelocityNedYaw(*v, 30.0)
                )
                await asyncio.sleep(0.05)
            assert len(errs) > 5 and max(errs) < 0.8 and errs[-1] < errs[0]

            # 4. position + velocity + acceleration feed-forward (0x800): a circle
            t0, c, _ = await sim.truth()
            r, w = 2.0, 0.5
            center = (c[0] - r, c[1], -4.0)
            errs = []
            while (t := (now := await sim.truth())[0] - t0) < 14.0:
                ph = w * t
                p = (center[0] + r * math.cos(ph), center[1] + r * math.sin(ph), -4.0)
                vv = (-r * w * math.sin(ph), r * w * math.cos(ph), 0.0)
                a = (-r * w * w * math.cos(ph), -r * w * w * math.sin(ph), 0.0)
                if t > 8.0:
                    errs.append(math.dist(now[1], p))
                await f.offboard.set_position_velocity_acceleration_ned(
                    PositionNedYaw(*p, 30.0), VelocityNedYaw(*vv, 30.0), AccelerationNed(*a)
                )
                await asyncio.sleep(0.05)
            # The same drag lag as the ramp (PX4 feeds acceleration forward, not drag): PX4's
            # own 6 m/s circle lags 1.9 m (px4-reference/trajectory_circle_6.json).
            assert len(errs) > 5 and max(errs) < 0.8

            # 5. acceleration only (0xC3F): PX4 turns it into thrust and feeds no drag forward,
            # so the vehicle speeds up towards a / (SIH_KDV / SIH_MASS), where drag balances it
            await f.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 30.0))
            await f.wait_for("stop", lambda pv: _vel_err(pv, (0, 0, 0)) < 0.1)
            drag_per_s = await params.get_param_float("SIH_KDV") / await params.get_param_float(
                "SIH_MASS"
            )
            await f.offboard.set_acceleration_ned(AccelerationNed(0.5, 0.0, 0.0))
            await f.sim_sleep(0.5)
            t_a, _, v_a = await sim.truth()
            await f.sim_sleep(4.0)
            t_b, _, v_b = await sim.truth()
            assert t_b - t_a > 3.0 and v_b[0] > v_a[0] > 0.0
            assert v_b[0] == pytest.approx(0.5 / drag_per_s, rel=0.25)

            # 6. velocity in the body frame: forward at 30° heading
            await f.offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
            await f.sim_sleep(4.0)
            want = (math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0)
            assert _vel_err(await f.pv(), want) < 0.2

            # 7. offboard loss (PX4's default COM_OF_LOSS_T again): the stream stops, no mode change
            await params.set_param_float("COM_OF_LOSS_T", 1.0)
            await f.offboard.set_position_ned(PositionNedYaw(*target, 30.0))
            await f.wait_for(
                "settled at target",
                lambda pv: dist(pv.position, target) < 0.2 and _vel_err(pv, (0, 0, 0)) < 0.1,
            )
            f.offboard.destroy()  # MAVSDK stops streaming; the vehicle stays in OFFBOARD
            await f.wait_mode(FlightMode.HOLD, sim_timeout_s=5.0)
            await f.sim_sleep(3.0)
            assert "Failsafe activated" in f.status, f.status  # PX4's words for it
            assert dist((await f.pv()).position, target) < 0.3
            assert await f.tel.in_air()

            await f.land()
            assert not await f.tel.in_air()
            assert not await f.tel.armed()
        finally:
            await f.close()
            mavsdk.destroy()
        assert sim.stop() == 0
        assert "sim stopped" in sim.stopped


def test_three_vehicles_each_flown_by_its_own_mavsdk_process():
    script = Path(__file__).with_name("sim_mavsdk_flight.py")
    targets = [(3.0, 0.0, 3.0), (0.0, 3.0, 4.0), (-3.0, -1.0, 5.0)]
    with run_sim("--speed", str(SPEED), vehicles=3) as sim:
        procs = [
            subprocess.Popen(
                [sys.executable, str(script), str(sim.port(k)), str(SPEED), *map(str, t)],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
            )  # fmt: skip
            for k, t in enumerate(targets)
        ]
        try:
            outs = [p.communicate(timeout=150)[0] for p in procs]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        assert [p.returncode for p in procs] == [0, 0, 0], outs
        results = [json.loads(o.strip().splitlines()[-1]) for o in outs]
        assert [r["sysid"] for r in results] == [1, 2, 3]
        homes = {tuple(r["home"][:2]) for r in results}
        assert len(homes) == 3  # each vehicle has its own home / local origin
        for r, (n, e, alt) in zip(results, targets, strict=True):
            assert r["health_ok"]
            assert r["home"][:2] == pytest.approx(sim.homes[r["sysid"]][:2])
            assert math.dist(r["reached"], (n, e, -alt)) < 0.3
            assert r["mode_after_stop"] == "HOLD"
            assert not r["armed_after"] and not r["in_air_after"]
        assert sim.stop() == 0
