"""HOLD and LAND on their own path: a MAVSDK call hung on the command thread (an ARM nobody
acknowledges) must not queue them behind it.

The adapter is given stand-ins for MAVSDK's Action and Offboard plugin objects (what MAVSDK
itself does with them is covered by the flights against the bundled simulator); what is under
test is which thread runs which call, and that the hung call still times out."""

from __future__ import annotations

import threading

import pytest

from agent.runtime.vehicle import MavsdkVehicle, VehicleRefused


class HungArm:
    """`arm()` blocks until released; `hold()` and `land()` answer at once."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.calls: list[tuple[str, str]] = []

    def _log(self, name: str) -> None:
        self.calls.append((name, threading.current_thread().name))

    def arm(self) -> None:
        self._log("arm")
        self.release.wait(30.0)

    def hold(self) -> None:
        self._log("hold")

    def land(self) -> None:
        self._log("land")

    def stop(self) -> None:  # Offboard.stop: ends MAVSDK's resending and asks HOLD
        self._log("offboard_stop")


@pytest.fixture
async def link():
    vehicle = MavsdkVehicle("udpin://127.0.0.1:1", command_timeout_s=1.0)
    plugin = HungArm()
    vehicle._action = vehicle._offboard = plugin
    yield vehicle, plugin
    plugin.release.set()
    await vehicle.close(timeout_s=5.0)


async def test_hold_land_and_offboard_stop_are_not_queued_behind_a_hung_arm(link):
    vehicle, plugin = link
    with pytest.raises(VehicleRefused, match="arm not acknowledged within 1 s"):
        await vehicle.arm()  # still blocked inside MAVSDK on the command thread
    assert not plugin.release.is_set()
    await vehicle.hold()
    await vehicle.land()
    await vehicle.stop_offboard()
    assert plugin.calls == [
        ("arm", "cpf-command"), ("hold", "cpf-urgent"), ("land", "cpf-urgent"),
        ("offboard_stop", "cpf-urgent"),
    ]  # fmt: skip


async def test_a_command_that_times_out_is_named_by_what_it_does(link):
    vehicle, plugin = link
    plugin.stop = lambda: plugin.release.wait(30.0)  # offboard stop: nobody answers
    with pytest.raises(VehicleRefused, match="^offboard stop not acknowledged within 1 s$"):
        await vehicle.stop_offboard()
