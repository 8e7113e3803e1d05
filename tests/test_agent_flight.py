"""The agent's lifecycle paths, with the real `Agent`s, the bundled simulator's vehicles and the
memory bus in one process on virtual time (`tests/inprocess_util.py`):

- the happy path: both vehicles of tests/missions/pair.toml with auto-start (the lowest id
  starts the mission), through every phase;
- START never received: one vehicle hovering READY, misfiled messages, a START too far ahead,
  one pending and a conflicting one, then SIGTERM (`Agent.request_stop`, what `cpf agent`'s
  signal handler calls) while it hovers;
- SIGTERM, the simulator's link cut, and an operator ABORT, each 3 s into the coordinated flight.

Real processes only where the process is what is tested: `cpf agent`'s own signal handling
(SIGUSR1 without --fault-injection ignored, SIGTERM ends it cleanly) and its refusal of an agent
file for another mission's vehicle. One real flight through the router, MAVSDK and the simulator
is in tests/test_agent_e2e.py.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from agent_util import cpf_here, stop_process
from inprocess_util import (
    KEY,
    NOMINAL,
    PAIR,
    aborts,
    events,
    finished,
    flown_s,
    fly,
    on_the_ground,
    soon,
    transitions,
)

from agent.fleet import CPF
from agent.inprocess.fleet import InProcessFleet, Options
from agent.netutil import free_port, free_udp_block
from agent.runtime.agent import Phase
from protocol import keys
from protocol.wire import Kind, Sender
from sim.px4modes import Mode

ONE = soon(vehicles=(1,))  # vehicle 1 of the pair alone, as when its peer never starts


def last_flight_t_s(out: Path, vid: int) -> float:
    lines = (out / f"flight-{vid}.csv").read_text().splitlines()
    return float(lines[-1].split(",")[0])


def test_lifecycle_happy_path(tmp_path):
    fleet, result = fly(tmp_path, Options(auto_start=True, operator=False))
    assert result.exit_codes == {1: 0, 2: 0}
    for vid in (1, 2):
        assert transitions(tmp_path, vid) == NOMINAL
        assert finished(tmp_path, vid)["rx_messages"] > 0  # it heard its neighbour
        assert on_the_ground(fleet, vid)  # the simulator says: landed and disarmed
    from agent.flightlog import read_flight_log

    log = read_flight_log(tmp_path / "flight-1.csv")
    used = np.column_stack([log["loop_pos_e_m"], log["loop_pos_n_m"], log["loop_pos_u_m"]])
    carried_m = np.linalg.norm(used - log.pos_enu_m(), axis=1)
    # pos_* is the measured sample; loop_pos_* carried it forward by its age (at most 0.1 s,
    # at well under 10 m/s).
    assert np.any(carried_m > 0) and np.all(carried_m < 0.1 * 10.0)
    # Auto-start: the lowest id starts the mission once everyone is READY, once, and both
    # start from its START (its epoch), and each agent reports itself on the ground.
    (auto,) = events(tmp_path, 1, "auto_start")
    assert not events(tmp_path, 2, "auto_start")
    for vid in (1, 2):
        (coordinating,) = [e for e in events(tmp_path, vid, "transition")
                           if e["to"] == "COORDINATING"]  # fmt: skip
        assert coordinating["start_from"] == 1 and coordinating["epoch_s"] == auto["epoch_s"]
        assert finished(tmp_path, vid)["on_ground"]


async def _until_logged(fleet: InProcessFleet, vid: int, event: str, count: int = 1) -> None:
    while len(events(fleet.out, vid, event)) < count:  # noqa: ASYNC110  (virtual time)
        await asyncio.sleep(0.1)


def test_start_never_received_keeps_hovering_and_says_why(tmp_path):
    seen: dict[str, object] = {}

    async def operator(fleet: InProcessFleet) -> None:
        await _until_logged(fleet, 1, "waiting_for_start", 2)
        mid = fleet.mission.mission_id
        impostor = Sender(mid, 2, key=KEY)  # vehicle 2 (not flying): kinds on the wrong keys
        fleet.operator.publish(keys.state(mid, 2), impostor.encode(Kind.START, 1e9))
        fleet.operator.publish(keys.cmd(mid), impostor.encode(Kind.EVENT, 0.0, 0.5, 1.0))
        # A START an hour ahead is refused; one 50 s ahead is reported while hovering; another
        # epoch after it is a conflict. SIGTERM comes long before that epoch.
        now = fleet.clock.wall_s()
        fleet.command(Kind.START, now + 3600.0)
        fleet.command(Kind.START, now + 50.0)
        await _until_logged(fleet, 1, "start_pending")
        fleet.command(Kind.START, now + 40.0)
        await _until_logged(fleet, 1, "start_conflict")
        seen["before"] = fleet.agents[1].phase
        seen["waits"] = events(tmp_path, 1, "waiting_for_start")
        fleet.agents[1].request_stop("SIGTERM")

    fleet, result = fly(tmp_path, Options(vehicles=(1,), operator=False), operator)
    assert seen["before"] is Phase.READY
    dropped = {e["channel"]: e["why"] for e in events(tmp_path, 1, "message_dropped")}
    assert dropped["state"].startswith("START from 2 on the state key")
    assert dropped["cmd"].startswith("EVENT from 2 on the cmd key")
    record = finished(tmp_path, 1)
    assert record["rx_dropped"]["state"]["malformed"] == 1
    assert record["rx_dropped"]["cmd"]["malformed"] == 1
    (refused,) = events(tmp_path, 1, "start_refused")
    assert "s ahead, more than 60 s" in refused["why"]
    (received,) = events(tmp_path, 1, "start_received")
    assert received["sender"] == 0  # the 50 s one
    pending = events(tmp_path, 1, "start_pending")[0]
    assert pending["why"].startswith("START at ") and "(from 0), in " in pending["why"]
    assert abs(pending["epoch_s"] - received["epoch_s"]) < 1e-3
    assert 0 < pending["in_s"] < 50
    (conflict,) = events(tmp_path, 1, "start_conflict")
    assert conflict["why"].startswith("ignored: already starting")
    waits = seen["waits"]
    assert isinstance(waits, list) and len(waits) >= 2
    for wait in waits:
        assert "no START received" in wait["why"]
        assert "vehicles not READY: [2]" in wait["why"]
    assert waits[-1]["hovering_s"] > waits[0]["hovering_s"]
    assert not (tmp_path / "flight-1.csv").exists()  # never started coordinating
    assert transitions(tmp_path, 1)[-3:] == ["ABORT", "LAND", "DONE"]
    assert aborts(tmp_path, 1)[0]["kind"] == "shutdown"
    assert result.exit_codes == {1: 0}
    assert on_the_ground(fleet, 1)


def test_sigterm_mid_flight_holds_and_lands(tmp_path):
    async def sigterm(fleet: InProcessFleet) -> None:
        await flown_s(fleet, 1, 3.0)
        fleet.agents[1].request_stop("SIGTERM")

    fleet, result = fly(tmp_path, ONE, sigterm)
    assert transitions(tmp_path, 1)[-4:] == ["COORDINATING", "ABORT", "LAND", "DONE"]
    (signalled,) = events(tmp_path, 1, "signal")
    assert signalled["signal"] == "SIGTERM" and signalled["action"] == "hold and land"
    assert 3.0 <= last_flight_t_s(tmp_path, 1) < 10.0  # stopped before the mission's end
    assert result.exit_codes == {1: 0}
    assert on_the_ground(fleet, 1)  # on the ground, disarmed: not flying an old setpoint


def test_simulator_killed_mid_flight_is_a_lost_link_within_3_s(tmp_path):
    async def cut(fleet: InProcessFleet) -> None:
        await flown_s(fleet, 1, 3.0)
        fleet.links[1].cut()  # nothing from or to the vehicle from now on

    fleet, result = fly(tmp_path, ONE, cut)
    (abort,) = aborts(tmp_path, 1)
    assert abort["kind"] == "link" and abort["silent_s"] <= 3.0
    assert "vehicle link lost" in abort["why"]
    assert transitions(tmp_path, 1)[-1] == "DONE"
    assert finished(tmp_path, 1)["outcome"] == "link lost; vehicle left to its failsafe"
    assert result.exit_codes == {1: 1}
    # No setpoint reached the vehicle after the cut: PX4's offboard-loss failsafe took over.
    assert fleet.world.endpoint(1).vehicle.mode != Mode.OFFBOARD


def test_operator_abort_mid_flight_holds_and_lands(tmp_path):
    async def abort(fleet: InProcessFleet) -> None:
        await flown_s(fleet, 1, 3.0)
        for _ in range(5):  # as `cpf mission abort` repeats it
            fleet.command(Kind.ABORT, fleet.clock.wall_s())
            await asyncio.sleep(0.1)

    fleet, result = fly(tmp_path, ONE, abort)
    assert transitions(tmp_path, 1)[-4:] == ["COORDINATING", "ABORT", "LAND", "DONE"]
    (record,) = aborts(tmp_path, 1)
    assert record["kind"] == "operator" and record["why"] == "ABORT from operator"
    assert result.exit_codes == {1: 1}
    assert on_the_ground(fleet, 1)


def test_agent_file_for_another_mission_vehicle_is_refused(tmp_path):
    path = tmp_path / "agent.toml"
    path.write_text(
        f'[agent]\nvehicle_id = 7\nmission = "{PAIR}"\nmavsdk_url = "udpin://127.0.0.1:1"\n'
    )
    proc = cpf_here("agent", "--config", str(path))
    assert proc.returncode == 2
    assert "agent.vehicle_id: mission 'pair' has no vehicle 7 (it has 1, 2)" in proc.stderr


def _logged(path: Path, event: str) -> list[dict]:
    if not path.exists():
        return []
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [e for e in lines if e["event"] == event]


def _wait_logged(proc: subprocess.Popen, path: Path, event: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while not (found := _logged(path, event)):
        assert proc.poll() is None, f"cpf agent exited {proc.returncode} before {event}"
        assert time.monotonic() < deadline, f"no {event} within {timeout_s} s"
        time.sleep(0.05)
    return found[0]


@pytest.mark.integration
def test_cpf_agent_ignores_sigusr1_without_fault_injection_and_ends_cleanly_on_sigterm(tmp_path):
    """The process's own signal handling (the in-process tests call what it calls): while it
    waits for an autopilot that is not there, SIGUSR1 is logged and ignored, SIGTERM ends it
    with exit code 0 after an ABORT of kind shutdown."""
    path = tmp_path / "agent.toml"
    path.write_text(
        f'[agent]\nvehicle_id = 1\nmission = "{PAIR}"\n'
        f'mavsdk_url = "udpin://127.0.0.1:{free_udp_block(1)}"\nlog_dir = "{tmp_path}"\n'
        f'[zenoh]\nmode = "peer"\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
    )
    log = tmp_path / "events-1.jsonl"
    argv = [*CPF, "agent", "--config", str(path), "--insecure"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_logged(proc, log, "agent_started", 60)
        proc.send_signal(signal.SIGUSR1)
        ignored = _wait_logged(proc, log, "signal_ignored", 30)
        assert ignored["signal"] == "SIGUSR1" and ignored["why"] == "fault injection is off"
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(60)
    finally:
        stop_process(proc)
    assert code == 0
    assert [e["to"] for e in _logged(log, "transition")] == ["CONNECT", "ABORT", "DONE"]
    (abort,) = [e for e in _logged(log, "transition") if e["to"] == "ABORT"]
    assert abort["kind"] == "shutdown" and abort["from"] == "CONNECT"
    assert not _logged(log, "stall_injected") and not _logged(log, "watchdog")
    assert _logged(log, "agent_finished")[0]["exit_code"] == 0
