"""`cpf agent` processes flying the bundled simulator over real UDP MAVLink and real Zenoh.

Five independent rigs (each its own router, simulator and agents on free ports) fly at the same
time, so the whole module costs about one flight of wall time:

- happy: both vehicles of tests/missions/pair.toml with --auto-start, through every phase;
- no_start: one vehicle that never gets START, ignores SIGUSR1 (no --fault-injection), then
  SIGTERM while it hovers;
- sigterm: one vehicle told to stop (SIGTERM) in the middle of the coordinated flight;
- sim_killed: one vehicle whose simulator is killed in the middle of the coordinated flight;
- abort: one vehicle that gets `cpf mission abort` in the middle of the coordinated flight.

The watchdog, fatal-error and takeoff paths are in tests/test_agent_safety.py.
"""

from __future__ import annotations

import asyncio
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from agent_util import KEY_HEX, Rig, gone

from agent.fleet import CPF

PAIR = Path(__file__).parent / "missions" / "pair.toml"
NOMINAL = [
    "CONNECT",
    "HEALTH",
    "ARM",
    "TAKEOFF",
    "STAGING",
    "READY",
    "COORDINATING",
    "ARRIVED",
    "LAND",
    "DONE",
]
pytestmark = pytest.mark.integration


async def _happy(out: Path) -> dict:
    rig = await Rig(out, PAIR, (1, 2), auto_start=True).start()
    try:
        codes = await rig.wait_agents(180)
        armed = {vid: rig.armed(vid) for vid in rig.vehicles}
        return {"rig": rig, "codes": codes, "armed": armed}
    finally:
        rig.stop()


async def _no_start(out: Path) -> dict:
    rig = await Rig(out, PAIR, (1,)).start()
    try:
        waits = lambda: [e for e in rig.events(1) if e["event"] == "waiting_for_start"]  # noqa: E731
        await rig.wait_until(lambda: len(waits()) >= 2, 150, "two waiting_for_start reports")
        _publish_misfiled(rig)  # a START on a state key, an EVENT on the command key
        rig.signal_agent(1, signal.SIGUSR1)  # fault injection is off: logged, nothing else
        await rig.wait_until(
            lambda: any(e["event"] == "signal_ignored" for e in rig.events(1)), 30, "SIGUSR1 log"
        )
        # A START an hour ahead is refused; one 50 s ahead is reported while hovering; another
        # epoch after it is a conflict. SIGTERM comes long before that epoch.
        now = time.time()
        _publish_start(rig, now + 3600.0)
        _publish_start(rig, now + 50.0)
        await rig.wait_until(
            lambda: any(e["event"] == "start_pending" for e in rig.events(1)), 30, "START report"
        )
        _publish_start(rig, now + 40.0)
        await rig.wait_until(
            lambda: any(e["event"] == "start_conflict" for e in rig.events(1)), 30, "conflict"
        )
        phase_before_signal = rig.transitions(1)[-1]
        rig.signal_agent(1)
        codes = await rig.wait_agents(90)
        return {
            "rig": rig,
            "codes": codes,
            "before": phase_before_signal,
            "armed": rig.armed(1),
            "waits": waits(),
        }
    finally:
        rig.stop()


def _publish_start(rig: Rig, epoch_s: float) -> None:
    """As the operator (sender 0): one START with this epoch."""
    from agent.runtime.bus import ZenohBus, ZenohSettings
    from protocol import keys
    from protocol.wire import Kind, Sender, mission_id_of_file

    _, mid = mission_id_of_file(PAIR)
    sender = Sender(mid, 0, key=bytes.fromhex(KEY_HEX))
    bus = ZenohBus(ZenohSettings(mode="client", connect=(rig.router,)))
    try:
        bus.publish(keys.cmd(mid), sender.encode(Kind.START, epoch_s))
    finally:
        bus.close()


def _publish_misfiled(rig: Rig) -> None:
    """As vehicle 2 (which is not flying): kinds on keys they do not belong on."""
    from agent.runtime.bus import ZenohBus, ZenohSettings
    from protocol import keys
    from protocol.wire import Kind, Sender, mission_id_of_file

    _, mid = mission_id_of_file(PAIR)
    sender = Sender(mid, 2, key=bytes.fromhex(KEY_HEX))
    bus = ZenohBus(ZenohSettings(mode="client", connect=(rig.router,)))
    try:
        bus.publish(keys.state(mid, 2), sender.encode(Kind.START, 1e9))
        bus.publish(keys.cmd(mid), sender.encode(Kind.EVENT, 0.0, 0.5, 1.0))
    finally:
        bus.close()


async def _operator(rig: Rig, action: str) -> None:
    key = rig.out / "mission.key"
    key.write_text(KEY_HEX)
    proc = await asyncio.create_subprocess_exec(
        *CPF, "mission", action, str(PAIR), "--in-s", "2", "--connect", rig.router,
        "--key-file", str(key), "--repeat-s", "0.5", stdout=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    assert await proc.wait() == 0


async def _start_when_ready(rig: Rig) -> None:
    await rig.wait_until(lambda: "READY" in rig.transitions(1), 150, "READY")
    await _operator(rig, "start")


async def _sigterm(out: Path) -> dict:
    rig = await Rig(out, PAIR, (1,)).start()
    try:
        await _start_when_ready(rig)
        await rig.wait_until(lambda: rig.flight_t_s(1) >= 3.0, 60, "3 s of coordinated flight")
        rig.signal_agent(1)
        codes = await rig.wait_agents(90)
        return {"rig": rig, "codes": codes, "armed": rig.armed(1)}
    finally:
        rig.stop()


async def _sim_killed(out: Path) -> dict:
    rig = await Rig(out, PAIR, (1,)).start()
    try:
        await _start_when_ready(rig)
        await rig.wait_until(lambda: rig.flight_t_s(1) >= 3.0, 60, "3 s of coordinated flight")
        rig.kill_sim()
        codes = await rig.wait_agents(60)
        return {"rig": rig, "codes": codes}
    finally:
        rig.stop()


async def _abort(out: Path) -> dict:
    rig = await Rig(out, PAIR, (1,)).start()
    try:
        await _start_when_ready(rig)
        await rig.wait_until(lambda: rig.flight_t_s(1) >= 3.0, 60, "3 s of coordinated flight")
        await _operator(rig, "abort")
        codes = await rig.wait_agents(90)
        return {"rig": rig, "codes": codes, "armed": rig.armed(1)}
    finally:
        rig.stop()


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    base = tmp_path_factory.mktemp("flights")

    async def all_five():
        names = ("happy", "no_start", "sigterm", "sim_killed", "abort")
        runs = (_happy, _no_start, _sigterm, _sim_killed, _abort)
        results = await asyncio.gather(
            *(run(base / name) for name, run in zip(names, runs, strict=True)),
            return_exceptions=True,
        )
        return dict(zip(names, results, strict=True))

    return asyncio.run(all_five())


def _result(flights, name: str) -> dict:
    result = flights[name]
    if isinstance(result, BaseException):
        raise result
    return result


def test_lifecycle_happy_path(flights):
    r = _result(flights, "happy")
    rig = r["rig"]
    assert r["codes"] == {1: 0, 2: 0}
    for vid in (1, 2):
        assert rig.transitions(vid) == NOMINAL
        finished = [e for e in rig.events(vid) if e["event"] == "agent_finished"][0]
        assert finished["rx_messages"] > 0  # it heard its neighbour
        assert r["armed"][vid] is False  # the simulator says: landed and disarmed
    from agent.flightlog import read_flight_log

    log = read_flight_log(rig.out / "flight-1.csv")
    used = np.column_stack([log["loop_pos_e_m"], log["loop_pos_n_m"], log["loop_pos_u_m"]])
    carried_m = np.linalg.norm(used - log.pos_enu_m(), axis=1)
    # pos_* is the measured sample; loop_pos_* carried it forward by its age (at most 0.1 s,
    # at well under 10 m/s).
    assert np.any(carried_m > 0) and np.all(carried_m < 0.1 * 10.0)
    started = [e for e in rig.events(2) if e["event"] == "transition" and e["to"] == "COORDINATING"]
    assert started[0]["start_from"] == 1  # --auto-start: the lowest id sent START
    assert all(gone(pid) for pid in rig.pids())


def test_start_never_received_keeps_hovering_and_says_why(flights):
    r = _result(flights, "no_start")
    rig = r["rig"]
    assert r["before"] == "READY"  # SIGUSR1 neither stalled nor stopped it
    dropped = {e["channel"]: e["why"] for e in rig.events(1) if e["event"] == "message_dropped"}
    assert dropped["state"].startswith("START from 2 on the state key")
    assert dropped["cmd"].startswith("EVENT from 2 on the cmd key")
    finished = [e for e in rig.events(1) if e["event"] == "agent_finished"][0]
    assert finished["rx_dropped"]["state"]["malformed"] == 1
    assert finished["rx_dropped"]["cmd"]["malformed"] == 1
    events = rig.events(1)
    refused = [e for e in events if e["event"] == "start_refused"]
    assert len(refused) == 1 and "s ahead, more than 60 s" in refused[0]["why"]
    received = [e for e in events if e["event"] == "start_received"]
    assert len(received) == 1 and received[0]["sender"] == 0  # the 50 s one
    pending = [e for e in events if e["event"] == "start_pending"][0]
    assert pending["why"].startswith("START at ") and "(from 0), in " in pending["why"]
    assert abs(pending["epoch_s"] - received[0]["epoch_s"]) < 1e-3
    assert 0 < pending["in_s"] < 50
    conflict = [e for e in events if e["event"] == "start_conflict"]
    assert len(conflict) == 1 and conflict[0]["why"].startswith("ignored: already starting")
    assert not [e for e in rig.events(1) if e["event"] in ("stall_injected", "watchdog")]
    for wait in r["waits"]:
        assert "no START received" in wait["why"]
        assert "vehicles not READY: [2]" in wait["why"]
    assert r["waits"][-1]["hovering_s"] > r["waits"][0]["hovering_s"]
    assert not (rig.out / "flight-1.csv").exists()  # never started coordinating
    assert rig.transitions(1)[-3:] == ["ABORT", "LAND", "DONE"]
    abort = [e for e in rig.events(1) if e.get("to") == "ABORT"][0]
    assert abort["kind"] == "shutdown"
    assert r["codes"] == {1: 0}
    assert r["armed"] is False


def test_sigterm_mid_flight_holds_and_lands(flights):
    r = _result(flights, "sigterm")
    rig = r["rig"]
    transitions = rig.transitions(1)
    assert transitions[-4:] == ["COORDINATING", "ABORT", "LAND", "DONE"]
    assert 3.0 <= rig.flight_t_s(1) < 10.0  # stopped before the mission's end
    assert r["codes"] == {1: 0}
    assert r["armed"] is False  # on the ground, disarmed: not flying an old setpoint
    assert all(gone(pid) for pid in rig.pids())


def test_simulator_killed_mid_flight_is_a_lost_link_within_3_s(flights):
    r = _result(flights, "sim_killed")
    rig = r["rig"]
    abort = [e for e in rig.events(1) if e.get("to") == "ABORT"]
    assert len(abort) == 1 and abort[0]["kind"] == "link"
    assert abort[0]["silent_s"] <= 3.0
    assert "vehicle link lost" in abort[0]["why"]
    assert rig.transitions(1)[-1] == "DONE"
    assert r["codes"] == {1: 1}
    assert all(gone(pid) for pid in rig.pids())


def test_operator_abort_mid_flight_holds_and_lands(flights):
    r = _result(flights, "abort")
    rig = r["rig"]
    assert rig.transitions(1)[-4:] == ["COORDINATING", "ABORT", "LAND", "DONE"]
    abort = [e for e in rig.events(1) if e.get("to") == "ABORT"][0]
    assert abort["kind"] == "operator" and abort["why"] == "ABORT from operator"
    assert r["codes"] == {1: 1}
    assert r["armed"] is False


def test_agent_file_for_another_mission_vehicle_is_refused(tmp_path):
    path = tmp_path / "agent.toml"
    path.write_text(
        f'[agent]\nvehicle_id = 7\nmission = "{PAIR}"\nmavsdk_url = "udpin://127.0.0.1:1"\n'
    )
    proc = subprocess.run(
        [*CPF, "agent", "--config", str(path)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert "agent.vehicle_id: mission 'pair' has no vehicle 7 (it has 1, 2)" in proc.stderr
