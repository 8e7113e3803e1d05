"""`cpf fleet`'s last sweep (`agent.fleetgcs.FleetGround.sweep`) over real UDP MAVLink to the
bundled simulator, run in this process: a vehicle left armed in the air by an agent that is gone
is landed even when its ground-station telemetry was starved (the supervisor's one event loop
overloaded, datagrams dropped) so that its last HEARTBEAT is more than 3 s old; and a vehicle
whose link never answers again is reported as not seen landed, never as landed."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Callable
from types import SimpleNamespace

import pytest
from pymavlink.dialects.v20 import common as mav

from agent.fleetgcs import FleetGround
from agent.gcs import IN_AIR, GroundStation, Seen
from agent.netutil import LOOPBACK, free_port, free_udp_block
from agent.outcomes import outcome_line, vehicle_outcomes
from sim.config import FleetConfig, line_fleet
from sim.fleet import Fleet

SPEED = 4.0  # simulation time runs this much faster than the wall clock (the loop's clock)
STALE_S = 3.0  # the age past which the old sweep took a HEARTBEAT for a dead link
HEIGHT_M = 3.0


class Relay(asyncio.DatagramProtocol):
    """A UDP relay between the ground station and one vehicle's ground-station link of the
    simulator. While `starved` it drops everything the vehicle sends (as an overloaded
    receiver does) and passes the ground station's datagrams on; while `cut` it drops both
    ways (as a simulator that was killed)."""

    def __init__(self, sim_addr: tuple[str, int]) -> None:
        self.sim_addr = sim_addr
        self.ground: tuple[str, int] | None = None
        self.starved = self.cut = False
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        assert self.transport is not None
        if self.cut:
            return
        if addr != self.sim_addr:
            self.ground = addr
            self.transport.sendto(data, self.sim_addr)
        elif not self.starved and self.ground is not None:
            self.transport.sendto(data, self.ground)


class Gone:
    """An agent whose process has exited (what the sweep reads of a supervisor's `Child`)."""

    returncode = -9

    def running(self) -> bool:
        return False


@contextlib.asynccontextmanager
async def rig(n: int, starved: bool = False
              ) -> AsyncIterator[tuple[Fleet, dict[int, Relay], FleetGround]]:  # fmt: skip
    """The bundled simulator stepping n vehicles in this loop, a relay in front of each one's
    ground-station link (`starved` from the start: the ground station hears nothing), and the
    fleet's ground station speaking through the relays; all of it closed on the way out (the
    simulator after its stepping has stopped)."""
    loop = asyncio.get_running_loop()
    cfg = FleetConfig(vehicles=line_fleet(n), offboard_base_port=free_udp_block(n),
                      gcs_port=free_port())  # fmt: skip
    sim = Fleet(cfg, speed=SPEED)
    stop = asyncio.Event()
    stepping = asyncio.create_task(sim.run(stop), name="sim")
    relays: dict[int, Relay] = {}
    try:
        for ep in sim.endpoints:
            (link,) = [x for x in ep.links if x.name == "gcs"]
            sim_addr = link.sock.getsockname()[:2]
            _, relay = await loop.create_datagram_endpoint(
                lambda a=sim_addr: Relay(a), local_addr=(LOOPBACK, free_port())
            )
            relay.starved = starved
            relays[ep.vehicle.sysid] = relay
        addresses = {vid: r.transport.get_extra_info("sockname")[:2]
                     for vid, r in relays.items() if r.transport is not None}  # fmt: skip
        ground = FleetGround(addresses)
        await ground.open()
        assert ground.gcs is not None
        try:
            yield sim, relays, ground
        finally:
            ground.close()
    finally:
        stop.set()
        await stepping
        for relay in relays.values():
            if relay.transport is not None:
                relay.transport.close()
        sim.close()


async def until(seen: Seen, ok: Callable[[Seen], bool], timeout_s: float = 30.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not ok(seen):
            seen.changed.clear()
            await seen.changed.wait()


async def fly_up(gcs: GroundStation, sim: Fleet, vid: int) -> None:
    """Arm and take off over the ground-station link, as an agent would; then it hovers."""
    nan = math.nan
    assert await gcs.wait_heartbeat(vid, 10.0)
    assert await gcs.command(vid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    amsl_m = sim.endpoint(vid).home.alt_m + HEIGHT_M
    takeoff = await gcs.command(vid, mav.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, amsl_m)
    assert takeoff == mav.MAV_RESULT_ACCEPTED
    await until(gcs.seen[vid], lambda s: s.landed_state == IN_AIR
                and (s.height_m or 0.0) > HEIGHT_M - 0.5)  # fmt: skip


@pytest.mark.integration
def test_sweep_lands_a_vehicle_whose_telemetry_was_starved_and_reports_a_dead_link(tmp_path):
    """Vehicles 1 and 2 hover, their agents gone; the ground station has heard nothing from
    either for more than 3 s (their datagrams dropped). Vehicle 1's link carries again once the
    sweep runs: it is landed, and the result says so. Vehicle 2's never does: its LAND is not
    acknowledged, it is still in the air, and nothing claims it landed."""
    async def scenario() -> tuple[FleetGround, Fleet]:
        async with rig(2) as (sim, relays, ground):
            gcs = ground.gcs
            assert gcs is not None
            await asyncio.gather(*(fly_up(gcs, sim, vid) for vid in relays))
            for relay in relays.values():
                relay.starved = True
            await asyncio.sleep(STALE_S + 0.5)
            for vid in relays:  # the telemetry it last gave, and the truth: flying
                seen, truth = gcs.seen[vid], sim.endpoint(vid).vehicle
                assert gcs.now() - seen.heartbeat_s > STALE_S  # nothing heard since
                assert seen.armed and seen.landed_state == IN_AIR
                assert truth.armed and truth.in_air
            # The link of vehicle 1 carries again from the sweep on (the loop has time for
            # it once the agents are gone); vehicle 2's is dead, as under a killed
            # simulator. The sweep chooses what to land before it yields to the loop.
            relays[1].starved, relays[2].cut = False, True
            await ground.sweep({1: Gone(), 2: Gone()})
        return ground, sim

    ground, sim = asyncio.run(scenario())
    one, two = sim.endpoint(1).vehicle, sim.endpoint(2).vehicle
    assert not one.armed and one.land_detector.landed  # the simulator agrees: it is down
    assert two.armed and two.in_air  # nobody could land vehicle 2: it still flies
    outcomes = vehicle_outcomes(
        SimpleNamespace(ids=(1, 2)),
        tmp_path,
        {"exit_codes": {1: -9, 2: -9}, "orphans": ground.results},
    )
    lines = {vid: outcome_line(vid, o) for vid, o in outcomes.items()}
    print(*lines.values(), sep="\n")
    assert outcomes[1]["on_ground"] is True and outcomes[1]["landed_by_fleet"] is True
    assert lines[1] == (
        "vehicle 1: not completed; landed and disarmed per telemetry (landed by "
        "cpf fleet after its agent exited (-9) leaving it armed in the air)"
    )
    assert outcomes[2]["on_ground"] is False and outcomes[2]["landed_by_fleet"] is False
    # What the agent said comes first, then what became of the fleet's LAND.
    assert lines[2].startswith("vehicle 2: not completed; NOT seen landed and disarmed: "
                               "its agent reported no end of flight; then cpf fleet's LAND "
                               "not acknowledged")  # fmt: skip
    assert "landed and disarmed per telemetry" not in lines[2]


@pytest.mark.integration
def test_sweep_watches_an_orphan_it_never_heard_and_lands_it_once_heard_flying(tmp_path):
    """Vehicle 1 took off and its agent is gone, but the ground station never heard it (its
    datagrams dropped from the start): the sweep's first look cannot tell it flies. Its link
    carries again a second into the sweep: the sweep, still watching a vehicle it could not
    judge, sees it armed in the air, lands it and follows it down."""
    async def scenario() -> tuple[FleetGround, Fleet]:
        async with rig(1, starved=True) as (sim, relays, ground):
            assert ground.gcs is not None
            vehicle = sim.endpoint(1).vehicle  # flown up as its agent would, not over this link
            assert vehicle.arm(sim.t_s) == mav.MAV_RESULT_ACCEPTED
            assert vehicle.takeoff(sim.t_s) == mav.MAV_RESULT_ACCEPTED
            async with asyncio.timeout(30.0):
                while not (vehicle.in_air and -vehicle.state.pos_ned_m[2] > 1.5):  # noqa: ASYNC110
                    await asyncio.sleep(0.05)  # (the simulator steps in this loop)
            assert ground.gcs.seen[1].armed is None  # never heard

            async def carry_again() -> None:
                await asyncio.sleep(1.0)
                relays[1].starved = False

            again = asyncio.create_task(carry_again())
            await ground.sweep({1: Gone()})
            await again
        return ground, sim

    ground, sim = asyncio.run(scenario())
    one = sim.endpoint(1).vehicle
    assert not one.armed and one.land_detector.landed  # the simulator agrees: it is down
    assert ground.results[1]["on_ground"] is True
    assert "leaving it armed in the air" in ground.results[1]["outcome"]
