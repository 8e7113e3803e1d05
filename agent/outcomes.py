"""What a fleet run can truthfully say about each vehicle when it ends: only what its agent
reported from telemetry (the `agent_finished` event in events-<id>.jsonl: `on_ground` means
landed and disarmed per telemetry after the agent's LAND, `outcome` says why) and what its
transitions show (ARRIVED or an ABORT). A process exit proves nothing about a vehicle: an
agent killed mid-flight leaves no report, and then the line says so instead of guessing.

A vehicle *completed* the mission when its agent reports it arrived, was not aborted, and saw
it landed and disarmed.

The fleet's own ground-station link (`agent.fleetgcs`) adds what the autopilot itself said:
a vehicle the fleet landed after its agent died is "landed and disarmed per telemetry (landed
by cpf fleet after its agent died ...)" (still not completed), and a vehicle not known to be
down gets where telemetry last put it and in which mode."""

from __future__ import annotations

import json
from pathlib import Path


def _events(out: Path, vid: int) -> list[dict]:
    from agent.runtime.events import read_events

    path = out / f"events-{vid}.jsonl"
    try:
        return read_events(path) if path.is_file() else []
    except OSError:
        return []


def vehicle_outcome(out: Path, vid: int, exit_code: int | None, last_phase: str = "-") -> dict:
    """One vehicle's outcome for summary.json: completed, on_ground (None: no report), what
    its agent said, its last phase, its agent's exit code."""
    events = _events(out, vid)
    if exit_code is None and not events:
        return {"completed": False, "on_ground": None, "outcome": "no agent was started for it",
                "arrived": False, "aborted": False, "phase": last_phase, "exit_code": None}
    transitions = [e.get("to") for e in events if e.get("event") == "transition"]
    finished = next((e for e in reversed(events) if e.get("event") == "agent_finished"), None)
    arrived = "ARRIVED" in transitions
    aborted = "ABORT" in transitions
    if finished is None:
        return {
            "completed": False,
            "on_ground": None,
            "outcome": "its agent reported no end of flight",
            "arrived": arrived,
            "aborted": aborted,
            "phase": transitions[-1] if transitions else last_phase,
            "exit_code": exit_code,
        }
    on_ground = bool(finished.get("on_ground"))
    return {
        "completed": arrived and not aborted and on_ground,
        "on_ground": on_ground,
        "outcome": str(finished.get("outcome") or ""),
        "arrived": arrived,
        "aborted": aborted,
        "phase": str(finished.get("phase")),
        "exit_code": exit_code if exit_code is not None else finished.get("exit_code"),
    }


def vehicle_outcomes(mission, out: Path, result: dict) -> dict[int, dict]:
    """Every vehicle's outcome, from the run's logs in `out` and what the fleet recorded
    (`result`: exit_codes, last_phases heard on the bus)."""
    codes, phases = result.get("exit_codes", {}), result.get("last_phases", {})
    outcomes = {vid: vehicle_outcome(out, vid, codes.get(vid), phases.get(vid, "-"))
                for vid in mission.ids}  # fmt: skip
    telemetry, orphans = result.get("telemetry", {}), result.get("orphans", {})
    for vid, o in outcomes.items():
        landing = orphans.get(vid)
        if landing is not None and not o["on_ground"]:
            # A landing that failed keeps what the agent said first (e.g. why its link went).
            said = o["outcome"] if not landing["on_ground"] and o["outcome"] else None
            outcome = landing["outcome"] if said is None else \
                f"{said}; then cpf fleet's {landing['outcome']}"  # fmt: skip
            o.update(on_ground=landing["on_ground"], outcome=outcome,
                     landed_by_fleet=landing["on_ground"],
                     landed_after_s=landing["landed_after_s"])  # fmt: skip
        if vid in telemetry:
            o["telemetry"] = telemetry[vid]
    return outcomes


def run_facts(args, mission, result: dict, outcomes: dict[int, dict]) -> dict:
    """What summary.json says about a `cpf fleet` run itself, whether it flew or failed."""
    codes = result.get("exit_codes", {})
    return {
        "runner": "cpf fleet --sim" if args.sim else "cpf fleet --sitl",
        "seed": args.seed,
        "loss": getattr(args, "loss", 0.0),  # injected at every receiving agent (--loss)
        "delay_s": getattr(args, "delay_s", 0.0),
        "homes_reported": [result.get("homes", {}).get(v) for v in mission.ids],
        "authenticated": not args.no_auth,
        "tls": not args.plain_tcp,
        "agent_exit_codes": [codes.get(v) for v in mission.ids],
        "pids": result.get("pids", []),
        "outcomes": {str(v): o for v, o in outcomes.items()},
        "completed": [v for v, o in outcomes.items() if o["completed"]],
    }


def write_failure_summary(out: Path, mission, why: str, facts: dict) -> None:
    """summary.json of a run that failed: `"ok": false`, why, the outcomes; no coordination
    figures (they would describe a flight that did not happen as planned)."""
    doc = {"mission": mission.name, "vehicles": list(mission.ids), "ok": False, "failure": why}
    (out / "summary.json").write_text(json.dumps({**doc, **facts}, indent=2) + "\n")


def outcome_line(vid: int, o: dict) -> str:
    """One line a user can act on: what telemetry showed, never what a process exit implies."""
    flight = "completed" if o["completed"] else (
        "aborted" if o["aborted"] else "arrived" if o["arrived"] else "not completed")
    if o["on_ground"] is None:
        ground = (f"NOT KNOWN to be on the ground: {o['outcome']} (agent exit code "
                  f"{o['exit_code']}, last phase {o['phase']})")  # fmt: skip
    elif o["on_ground"]:
        ground = o["outcome"] if "disarmed" in o["outcome"] else (
            f"on the ground per telemetry ({o['outcome'] or 'no reason given'})")
    else:
        ground = f"NOT seen landed and disarmed: {o['outcome']} (last phase {o['phase']})"
    if not o["on_ground"] and o.get("telemetry"):
        ground += f"; its autopilot last said: {o['telemetry']}"
    return f"vehicle {vid}: {flight}; {ground}"


def outcome_lines(outcomes: dict[int, dict]) -> list[str]:
    return [outcome_line(vid, o) for vid, o in outcomes.items()]
