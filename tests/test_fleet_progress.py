"""What `cpf fleet` tells the operator as pure state: progress from the agents' authenticated
STATUS and event records (never from their log files), when START and ABORT count as taken,
and the final line per vehicle from what its agent reported from telemetry."""

from __future__ import annotations

import json
from pathlib import Path

from agent.outcomes import outcome_line, vehicle_outcomes
from agent.progress import FleetWatch, progress_line
from protocol import keys
from protocol.lifecycle import Phase
from protocol.mission import load_mission
from protocol.wire import FLAG_ARRIVED, Kind, Sender, with_state

PAIR = Path(__file__).parent / "missions" / "pair.toml"
KEY = bytes(range(32))


def _watch():
    mission = load_mission(PAIR)
    senders = {v: Sender(mission.mission_id, v, key=KEY) for v in mission.ids}
    watch = FleetWatch(mission, KEY)
    mid = mission.mission_id

    def status(v: int, phase: Phase, t_s=-1.0, gamma=0.0, rate=0.0, flags=0) -> None:
        kind = Kind.READY if phase is Phase.READY else Kind.STATUS
        payload = senders[v].encode(kind, t_s, gamma, rate, with_state(flags, int(phase)))
        watch.on_record(keys.status(mid, v), payload)

    def event(v: int, t_s: float, gamma: float, rate: float) -> None:
        watch.on_record(keys.state(mid, v), senders[v].encode(Kind.EVENT, t_s, gamma, rate))

    return mission, watch, status, event


def test_progress_comes_from_status_and_events_on_the_bus():
    mission, watch, status, event = _watch()
    assert progress_line(mission, watch) == "1:- | 2:-"
    status(1, Phase.READY)
    status(2, Phase.STAGING)
    assert not watch.all_ready() and watch.waiting() == {1: "READY", 2: "STAGING"}
    status(2, Phase.READY)
    assert watch.all_ready() and not watch.started()
    status(1, Phase.COORDINATING, 2.0, 2.0, 1.0)
    event(1, 2.5, 2.49, 0.98)  # a fresher γ from its event
    event(2, 0.0, 0.0, 1.0)  # vehicle 2's initial event: it has started, STATUS or not
    assert watch.started()
    line = progress_line(mission, watch)
    assert line.startswith("1:COORDINATING γ=2.49 γ̇−γ̇d=-0.020 events=1 | 2:READY")
    status(2, Phase.ARRIVED, 9.4, 9.4, 1.0, FLAG_ARRIVED)
    assert "2:ARRIVED γ=t_f (arrived) events=1" in progress_line(mission, watch)


def test_a_forged_record_moves_nothing():
    mission, watch, status, _ = _watch()
    forged = Sender(mission.mission_id, 1, key=b"x" * 32)  # another key
    payload = forged.encode(Kind.READY, -1.0, 0.0, 0.0, with_state(0, int(Phase.READY)))
    watch.on_record(keys.status(mission.mission_id, 1), payload)
    watch.on_record(keys.status(mission.mission_id, 1), b"junk")
    assert watch.phases() == {} and sum(watch.rx.drops.values()) == 2
    status(2, Phase.READY)  # vehicle 2 records on vehicle 2's key only
    watch.on_record(keys.status(mission.mission_id, 1), Sender(
        mission.mission_id, 2, key=KEY).encode(Kind.STATUS, 1.0, flags=with_state(0, 9)))
    assert watch.phases() == {2: Phase.READY}


def test_abort_is_taken_when_every_running_agent_says_it_holds_or_lands():
    mission, watch, status, _ = _watch()
    status(1, Phase.COORDINATING, 5.0)
    status(2, Phase.COORDINATING, 5.0)
    assert not watch.aborting([1, 2])
    status(2, Phase.ABORT, 5.5)
    assert watch.aborting([2]) and not watch.aborting([1, 2])
    status(1, Phase.LAND, 6.0)
    assert watch.aborting([1, 2])
    watch.agent_exited(2, -9)  # its last phase is not where its vehicle is
    assert watch.phases() == {1: Phase.LAND, 2: 0}
    assert progress_line(mission, watch) == "1:LAND | 2:ABORT (agent exited -9)"
    watch.view.check_quiet(1e9)
    (warning,) = watch.view.warnings  # the exited agent's silence is no news
    assert warning.startswith("vehicle 1 quiet for")


def _events(out: Path, vid: int, transitions: list[str], finished: dict | None) -> None:
    lines = [{"event": "transition", "to": t} for t in transitions]
    if finished is not None:
        lines.append({"event": "agent_finished", **finished})
    text = "\n".join(json.dumps(x) for x in lines) + "\n"
    (out / f"events-{vid}.jsonl").write_text(text)


def test_the_final_lines_say_only_what_telemetry_showed(tmp_path):
    mission = load_mission(PAIR)
    flown = ["CONNECT", "READY", "COORDINATING", "ARRIVED", "LAND", "DONE"]
    landed = "landed and disarmed per telemetry after the LAND command"
    _events(tmp_path, 1, flown, {"exit_code": 0, "phase": "DONE", "on_ground": True,
                                 "outcome": landed})  # fmt: skip
    _events(tmp_path, 2, flown[:3], None)  # killed -9 mid-flight: no report
    outcomes = vehicle_outcomes(
        mission, tmp_path, {"exit_codes": {1: 0, 2: -9}, "last_phases": {2: "COORDINATING"}})
    assert outcomes[1]["completed"] and outcomes[1]["on_ground"] is True
    assert outcome_line(1, outcomes[1]) == f"vehicle 1: completed; {landed}"
    assert not outcomes[2]["completed"] and outcomes[2]["on_ground"] is None
    line = outcome_line(2, outcomes[2])
    assert "NOT KNOWN to be on the ground" in line and "exit code -9" in line
    assert "landed" not in line  # a process exit proves nothing about a vehicle
    # SIGTERM mid-flight: held, landed, exit 0; on the ground, but the mission not completed
    _events(tmp_path, 2, [*flown[:3], "ABORT", "LAND", "DONE"],
            {"exit_code": 0, "phase": "DONE", "on_ground": True, "outcome": landed})  # fmt: skip
    o = vehicle_outcomes(mission, tmp_path, {"exit_codes": {2: 0}})[2]
    assert not o["completed"] and outcome_line(2, o) == f"vehicle 2: aborted; {landed}"
    # a landing that was never confirmed
    _events(tmp_path, 2, [*flown[:3], "ABORT", "LAND"],
            {"exit_code": 1, "phase": "LAND", "on_ground": False,
             "outcome": "land failed: not landed and disarmed within land_timeout_s"})  # fmt: skip
    line = outcome_line(2, vehicle_outcomes(mission, tmp_path, {"exit_codes": {2: 1}})[2])
    assert line.startswith("vehicle 2: aborted; NOT seen landed and disarmed: land failed")
