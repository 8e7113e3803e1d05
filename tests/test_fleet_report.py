"""How `cpf fleet` ends a flight in which one vehicle stopped early but every agent exited 0
(`agent.fleetreport.fly_and_report`, given the flight of an in-process fleet on virtual time
as `cpf fleet --sim` would have returned it): a clean exit is not a completed mission, the
coordination figures are over the vehicles that completed, the others are named, and the
fleet exits 1. The real SIGTERM to an agent process is tests/test_fleet_run.py's."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
from pathlib import Path

from inprocess_util import soon

from agent.fleetreport import fly_and_report
from agent.inprocess.fleet import InProcessFleet
from agent.inprocess.loop import VirtualTimeLoop
from protocol.lifecycle import Phase
from protocol.mission import load_mission

PAIR = Path(__file__).parent / "missions" / "pair.toml"


def test_a_vehicle_stopped_mid_flight_is_named_and_the_figures_are_over_the_one_that_completed(
    tmp_path, caplog
):
    mission = load_mission(PAIR)

    async def stop_one(fleet: InProcessFleet) -> None:
        while fleet.agents[1].phase is not Phase.COORDINATING:  # noqa: ASYNC110
            await asyncio.sleep(0.02)
        await asyncio.sleep(1.0)
        fleet.agents[1].request_stop("SIGTERM")  # what its signal handler calls

    loop = VirtualTimeLoop()
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        fleet = InProcessFleet(mission, PAIR, tmp_path, loop, soon(PAIR))
        result = runner.run(fleet.run(stop_one(fleet)))
    assert result.exit_codes == {1: 0, 2: 0}  # both exited cleanly

    async def flown(args, mission, out, plan, record) -> dict:  # what fly_fleet returns
        return {"exit_codes": dict(result.exit_codes), "wall_time_s": result.wall_s,
                "interrupted": False}  # fmt: skip

    args = argparse.Namespace(sim=True, seed=0, no_auth=False, plain_tcp=True, no_figures=True,
                              loss=0.0, delay_s=0.0)  # fmt: skip
    with caplog.at_level(logging.INFO):
        code = fly_and_report(args, mission, tmp_path, None, flown)
    assert code == 1
    assert "vehicle 1: aborted; landed and disarmed per telemetry" in caplog.text
    assert "vehicle 2: completed; landed and disarmed per telemetry" in caplog.text
    assert "over vehicles [2] (not completed: [1])" in caplog.text
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ok"] is False and summary["completed"] == [2]
    assert summary["agent_exit_codes"] == [0, 0]
    assert summary["figures_over"] == summary["vehicles"] == [2] and summary["lost"] == [1]
    assert len(summary["arrival_s"]) == 1
