"""The vehicle link without a vehicle: what the user sees when nothing answers, and the
watchdog that catches a stalled event loop."""

from __future__ import annotations

import asyncio
import dataclasses
import threading
import time

import numpy as np
import pytest

from agent.netutil import free_port
from agent.runtime.vehicle import MavsdkVehicle, VehicleState, Watchdog
from protocol.errors import LinkLost
from protocol.frames import Geodetic, VehicleFrame


@pytest.mark.integration
async def test_no_autopilot_is_a_link_lost_naming_the_url():
    url = f"udpin://127.0.0.1:{free_port()}"
    vehicle = MavsdkVehicle(url, own_system_id=201)
    try:
        with pytest.raises(LinkLost, match=f"no autopilot heard on {url} within 0.5 s"):
            await vehicle.connect(0.5)
    finally:
        await vehicle.close()


def test_local_origin_is_home_moved_back_by_its_local_position():
    home = Geodetic(47.397742, 8.545594, 488.0)
    state = VehicleState(home=home)
    assert state.local_origin() == home
    state = dataclasses.replace(state, home_local_ned_m=[10.0, -4.0, 0.5])
    origin = state.local_origin()
    frame = VehicleFrame(mission_origin=home, local_origin=origin)
    # Home, expressed in that vehicle's local NED frame, is where the autopilot says it is.
    assert frame.ned_pos_from_mission([0.0, 0.0, 0.0]) == pytest.approx([10.0, -4.0, 0.5], abs=1e-4)


def test_watchdog_fires_once_when_no_longer_kicked():
    fired: list[float] = []
    done = threading.Event()
    dog = Watchdog(0.5, lambda silent: (fired.append(silent), done.set()))
    dog.start()
    try:
        for _ in range(50):  # kicked for 1 s: no alarm
            dog.kick()
            time.sleep(0.02)
        assert fired == []
        assert done.wait(10)
        time.sleep(0.2)
        assert len(fired) == 1 and fired[0] > 0.5
    finally:
        dog.stop()


async def test_watchdog_catches_a_blocked_event_loop():
    fired = threading.Event()
    dog = Watchdog(0.3, lambda _silent: fired.set())
    dog.start()
    try:
        await asyncio.sleep(0)
        time.sleep(1.0)  # noqa: ASYNC251 - the stall under test
        assert fired.is_set()
    finally:
        dog.stop()


def test_a_position_sample_replaces_only_the_position_fields():
    """`with_position` (the telemetry thread's path at the control rate) is the same snapshot
    `dataclasses.replace` makes, and leaves the one it copies untouched."""
    home = Geodetic(47.397742, 8.545594, 488.0)
    before = VehicleState(home=home, armed=True, flight_mode="OFFBOARD", pos_samples=7)
    pos, vel = np.array([1.0, 2.0, -3.0]), np.array([0.5, 0.0, -0.1])
    after = before.with_position(pos, vel, 12.5)
    expected = dataclasses.replace(before, pos_ned_m=pos, vel_ned_m_s=vel, pos_monotonic_s=12.5,
                                   pos_samples=8)  # fmt: skip
    assert type(after) is VehicleState and after == expected
    assert before.pos_ned_m is None and before.pos_samples == 7
    with pytest.raises(dataclasses.FrozenInstanceError):
        after.armed = False  # type: ignore[misc]
