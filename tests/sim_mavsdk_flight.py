"""Flights of `cpf sim` with MAVSDK 4.1's asyncio API, as a user's script would fly them.

Used in-process by tests/test_sim_mavsdk.py, and as
`python tests/sim_mavsdk_flight.py PORT SPEED NORTH EAST ALT` (one MAVSDK per process) for the
three-vehicle test; the latter prints one JSON line.
Waits are on telemetry with timeouts, never bare sleeps to sequence the flight.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import (
    AccelerationNed,
    OffboardAsync,
    PositionNedYaw,
    VelocityBodyYawspeed,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync


class Flight:
    def __init__(self, system, speed: float) -> None:
        self.system = system
        self.speed = speed
        self.tel = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.status: list[str] = []
        self._status_task = asyncio.create_task(self._collect_status(), name="statustext")

    async def _collect_status(self) -> None:
        async for st in self.tel.subscribe_status_text():
            self.status.append(st.text)

    async def sim_sleep(self, sim_s: float) -> None:
        await asyncio.sleep(sim_s / self.speed)

    async def pv(self):
        return await self.tel.position_velocity_ned()

    async def wait_for(self, what: str, predicate, sim_timeout_s: float = 30.0):
        """Poll telemetry until `predicate(pv)` holds; TimeoutError names `what`."""
        deadline = time.monotonic() + sim_timeout_s / self.speed
        while time.monotonic() < deadline:
            pv = await self.pv()
            if predicate(pv):
                return pv
            await asyncio.sleep(0.02)
        raise TimeoutError(f"timed out waiting for {what}; last {await self.pv()}")

    async def wait_mode(self, mode: FlightMode, sim_timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + sim_timeout_s / self.speed
        while time.monotonic() < deadline:
            if await self.tel.flight_mode() == mode:
                return
            await asyncio.sleep(0.02)
        raise TimeoutError(f"mode {mode} not reached; is {await self.tel.flight_mode()}")

    async def wait_health(self, sim_timeout_s: float = 20.0):
        deadline = time.monotonic() + sim_timeout_s / self.speed
        while time.monotonic() < deadline:
            if await self.tel.health_all_ok():
                return await self.tel.health()
            await asyncio.sleep(0.05)
        raise TimeoutError(f"health not ok: {await self.tel.health()}")

    async def takeoff(self, alt_m: float) -> None:
        await self.action.set_takeoff_altitude(alt_m)
        await self.action.arm()
        await self.action.takeoff()
        await self.wait_for("takeoff altitude", lambda pv: pv.position.down_m < -alt_m + 0.2)
        await self.wait_mode(FlightMode.HOLD)

    async def start_offboard(self) -> None:
        """MAVSDK's canonical flow: offboard.start() right after one `set_*`; as on PX4
        (offboardCheck), one fresh setpoint is enough."""
        await self.offboard.start()

    async def land(self) -> None:
        await self.action.land()
        async with asyncio.timeout(40.0 / self.speed):
            async for in_air in self.tel.subscribe_in_air():
                if not in_air:
                    break
            async for armed in self.tel.subscribe_armed():  # PX4 disarms after touchdown
                if not armed:
                    break

    async def close(self) -> None:
        self._status_task.cancel()


async def connect(port: int, speed: float) -> tuple[Mavsdk, Flight]:
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await mavsdk.first_autopilot(timeout_s=15.0)
    if system is None:
        mavsdk.destroy()
        raise TimeoutError(f"no autopilot on udp port {port}")
    return mavsdk, Flight(system, speed)


def dist(a, b) -> float:
    return math.dist((a.north_m, a.east_m, a.down_m), b)


async def go_to(f: Flight, port: int, north: float, east: float, alt_m: float) -> dict:
    """Take off, fly offboard to a local NED position, land: the three-vehicle flight."""
    sysid = await f.system.get_system_id()
    health = await f.wait_health()
    home = await f.tel.home()
    await f.takeoff(alt_m)
    target = (north, east, -alt_m)
    await f.offboard.set_position_ned(PositionNedYaw(*target, 0.0))
    await f.start_offboard()
    pv = await f.wait_for("offboard target", lambda pv: dist(pv.position, target) < 0.3, 40.0)
    await f.offboard.stop()
    await f.wait_mode(FlightMode.HOLD)  # PX4: offboard.stop() asks HOLD
    mode_after_stop = (await f.tel.flight_mode()).name
    await f.land()
    return {
        "mode_after_stop": mode_after_stop,
        "port": port,
        "sysid": sysid,
        "home": [home.latitude_deg, home.longitude_deg, home.absolute_altitude_m],
        "health_ok": all(vars(health).values()),
        "reached": [pv.position.north_m, pv.position.east_m, pv.position.down_m],
        "armed_after": await f.tel.armed(),
        "in_air_after": await f.tel.in_air(),
    }


async def _main(argv: list[str]) -> None:
    port, speed, north, east, alt = int(argv[0]), float(argv[1]), *map(float, argv[2:5])
    mavsdk, f = await connect(port, speed)
    try:
        result = await go_to(f, port, north, east, alt)
    finally:
        await f.close()
        mavsdk.destroy()
    print(json.dumps(result), flush=True)


__all__ = ["AccelerationNed", "VelocityBodyYawspeed", "VelocityNedYaw", "Flight", "connect"]

if __name__ == "__main__":
    asyncio.run(_main(sys.argv[1:]))
