"""What the agent commanded, against the bundled simulator: real processes, real UDP MAVLink,
real MAVSDK, real Zenoh, every process stopped by PID. Both rigs fly at the same time.

- takeoff_abort: SIGTERM 0.2 s after the agent logs TAKEOFF. PX4 reports `armed` from its 1 Hz
  HEARTBEAT (so it may still read disarmed then) and does not stop a takeoff already commanded
  on HOLD: the agent must land the vehicle it armed and wait until the simulator's own state
  says landed and disarmed.
- land_timeout: the same with land_timeout_s = 0.5 (the vehicle cannot be down and disarmed
  that soon): the agent says it did not see the vehicle landed and disarmed, and exits 1.
- clamped: MPC_XY_VEL_MAX set below the plan's peak speed (PARAM_SET over MAVLink, as a user
  would) → the agent refuses to arm with one line naming the parameter, figure and vehicle.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from agent_util import Rig, fly_concurrently, gone, result

PAIR = Path(__file__).parent / "missions" / "pair.toml"
pytestmark = pytest.mark.integration


async def _takeoff_abort(out: Path, agent_extra: str = "") -> dict:
    rig = await Rig(out, PAIR, (1,), agent_extra=agent_extra).start()
    try:
        takeoff = lambda: [e for e in rig.events(1) if e.get("to") == "TAKEOFF"]  # noqa: E731
        deadline = time.monotonic() + 150
        while not takeoff():
            assert time.monotonic() < deadline, "no TAKEOFF within 150 s"
            await asyncio.sleep(0.02)
        await asyncio.sleep(max(0.0, takeoff()[0]["wall_s"] + 0.2 - time.time()))
        rig.signal_agent(1)
        signalled = time.time()
        codes = await rig.wait_agents(120)
        return {"rig": rig, "codes": codes, "sim": rig.sim_vehicle(1), "signalled": signalled}
    finally:
        rig.stop()


async def _land_timeout(out: Path) -> dict:
    return await _takeoff_abort(out, "[safety]\nland_timeout_s = 0.5\n")


@dataclass
class ClampedRig(Rig):
    """A rig whose vehicle's MPC_XY_VEL_MAX is set over MAVLink before its agent starts."""

    echoed: float = 0.0

    async def link_port(self, vid: int, sim_port: int) -> int:
        self.echoed = await asyncio.to_thread(self.set_param, vid, "MPC_XY_VEL_MAX", 3.0)
        return sim_port


async def _clamped(out: Path) -> dict:
    rig = await ClampedRig(out, PAIR, (1,)).start()
    try:
        codes = await rig.wait_agents(90)
        return {"rig": rig, "codes": codes, "sim": rig.sim_vehicle(1)}
    finally:
        rig.stop()


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    runs = {"takeoff_abort": _takeoff_abort, "land_timeout": _land_timeout, "clamped": _clamped}
    return fly_concurrently(tmp_path_factory.mktemp("commanded"), runs)


def test_sigterm_right_after_takeoff_lands_and_disarms_the_vehicle(flights):
    r = result(flights, "takeoff_abort")
    rig, sim = r["rig"], r["sim"]
    # The simulator's own state: disarmed, on the ground, still.
    assert sim["armed"] is False, f"the simulator's vehicle after the agent exited: {sim}"
    assert abs(sim["pos_ned_m"][2]) < 0.3 and max(map(abs, sim["vel_ned_m_s"])) < 0.1, sim
    events = rig.events(1)
    abort = [e for e in events if e.get("to") == "ABORT"][0]
    assert abort["from"] == "TAKEOFF" and abort["kind"] == "shutdown"
    assert rig.transitions(1)[-3:] == ["ABORT", "LAND", "DONE"]
    done = [e for e in events if e.get("to") == "DONE"][0]
    assert done["why"] == "landed and disarmed per telemetry after the LAND command"
    finished = events[-1]
    assert finished["event"] == "agent_finished" and finished["on_ground"] is True
    assert finished["outcome"] == done["why"]
    assert r["codes"] == {1: 0}
    assert all(gone(pid) for pid in rig.pids())


def test_a_landing_not_confirmed_in_time_is_reported_not_claimed(flights):
    r = result(flights, "land_timeout")
    rig = r["rig"]
    events = rig.events(1)
    assert "DONE" not in rig.transitions(1)
    failed = [e for e in events if e["event"] == "land_failed"]
    assert len(failed) == 1
    assert failed[0]["why"].startswith("not landed and disarmed within land_timeout_s = 0.5 s: ")
    finished = events[-1]
    assert finished["event"] == "agent_finished" and finished["on_ground"] is False
    assert finished["outcome"] == f"land failed: {failed[0]['why']}"
    assert r["codes"] == {1: 1}
    assert all(gone(pid) for pid in rig.pids())


def test_autopilot_speed_limit_below_the_plan_is_refused_before_arming(flights):
    r = result(flights, "clamped")
    rig = r["rig"]
    assert rig.echoed == 3.0  # the simulator took the PARAM_SET
    abort = [e for e in rig.events(1) if e.get("to") == "ABORT"][0]
    assert abort["kind"] == "preflight" and abort["from"] == "HEALTH"
    assert abort["why"] == (
        "vehicle 1: refusing to arm: the plan needs 3.6 m/s horizontally at pace 1.2, "
        "above the autopilot's MPC_XY_VEL_MAX = 3 m/s"
    )
    assert "ARM" not in rig.transitions(1)
    assert r["codes"] == {1: 1}
    assert r["sim"]["armed"] is False and r["sim"]["mode"] != "TAKEOFF"
    assert all(gone(pid) for pid in rig.pids())
