"""`cpf fleet` around the flight: its output directory, key file, progress lines, bad input,
and what it does when a part dies mid-flight or the user presses Ctrl-C twice (real
processes, stopped by PID)."""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import stat
import subprocess
import time
from pathlib import Path

import pytest
from agent_util import QUICK, children, cpf_here, gone

from agent.fleet import CPF, Progress, prepare
from agent.runtime.events import read_events
from protocol.errors import ConfigError
from protocol.lifecycle import Phase
from protocol.mission import load_mission

PAIR = Path(__file__).parent / "missions" / "pair.toml"
TRIO = Path(__file__).parent / "missions" / "trio.toml"


def _args(**kw) -> argparse.Namespace:
    return argparse.Namespace(**({"no_auth": False, "force": False} | kw))


def test_key_file_is_readable_only_by_its_owner(tmp_path):
    plan = prepare(_args(), load_mission(PAIR), tmp_path)
    mode = stat.S_IMODE(plan.key_path.stat().st_mode)
    assert mode == 0o600
    assert bytes.fromhex(plan.key_path.read_text().strip()) == plan.key


def test_a_fleet_run_gets_its_own_throw_away_certificates_unless_plain_tcp(tmp_path):
    from agent.fleet import agent_file
    from agent.runtime.config import load_agent_config

    mission = load_mission(PAIR)
    plan = prepare(_args(), mission, tmp_path / "tls-run")
    assert plan.certs is not None and plan.certs.dir == tmp_path / "tls-run" / "tls"
    for name in ("ca", "router", "operator", "vehicle-1", "vehicle-2"):
        assert (plan.certs.dir / f"{name}.pem").stat().st_size > 0
        if name != "ca":
            key = plan.certs.dir / f"{name}-key.pem"
            assert stat.S_IMODE(key.stat().st_mode) == 0o600
    # the agent file the fleet writes names vehicle 1's certificate and a tls/ router
    path = tmp_path / "tls-run" / "agents" / "agent-1.toml"
    path.write_text(
        agent_file(PAIR.resolve(), 1, 24540, "tls/127.0.0.1:24547", plan.key_path,
                   tmp_path, tls=plan.certs.vehicle(1))  # fmt: skip
    )
    zenoh = load_agent_config(path).zenoh
    assert zenoh.connect == ("tls/127.0.0.1:24547",)
    assert zenoh.tls is not None and zenoh.tls.certificate.endswith("vehicle-1.pem")
    assert zenoh.tls.root_ca == str(plan.certs.ca)
    # --plain-tcp: no certificates are made
    plain = prepare(_args(plain_tcp=True), mission, tmp_path / "plain")
    assert plain.certs is None and not (tmp_path / "plain" / "tls").exists()


def test_without_openssl_the_fleet_refuses_unless_told_plain_tcp(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no openssl on this PATH
    proc = cpf_here("fleet", str(PAIR), "--sim", "--out", str(tmp_path / "out"))
    assert proc.returncode == 2
    assert "openssl" in proc.stderr and "--plain-tcp" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_previous_run_is_refused_without_force(tmp_path):
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / "flight-1.csv").write_text("t_s\n")
    with pytest.raises(ConfigError, match="holds a previous run.*--force"):
        prepare(_args(), load_mission(PAIR), tmp_path)
    assert (tmp_path / "summary.json").read_text() == "{}"  # untouched


def test_force_moves_the_previous_run_aside_and_keeps_unrelated_files(tmp_path, capsys):
    (tmp_path / "summary.json").write_text('{"old": true}')
    (tmp_path / "trajectories.png").write_bytes(b"png")
    (tmp_path / "notes.txt").write_text("mine")
    prepare(_args(force=True), load_mission(PAIR), tmp_path)
    (aside,) = tmp_path.glob("previous-*")
    assert json.loads((aside / "summary.json").read_text()) == {"old": True}
    assert (aside / "trajectories.png").read_bytes() == b"png"
    assert not (tmp_path / "summary.json").exists()
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert f"moved the previous run in {tmp_path}" in capsys.readouterr().out
    # A second forced run moves the new leftovers aside again, beside the first.
    (tmp_path / "summary.json").write_text("{}")
    prepare(_args(force=True), load_mission(PAIR), tmp_path)
    assert len(list(tmp_path.glob("previous-*"))) == 2


def test_progress_prints_on_phase_changes_and_periodically_only_while_coordinating():
    p = Progress(every_s=3.0)
    land = {1: Phase.LAND, 2: Phase.LAND}
    assert p.due(land, 0.0)
    assert not any(p.due(land, t) for t in (1.0, 5.0, 30.0))  # everyone sits in LAND
    assert p.due({1: Phase.LAND, 2: Phase.DONE}, 31.0)
    coord = {1: Phase.COORDINATING, 2: Phase.COORDINATING}
    assert p.due(coord, 40.0)
    assert not p.due(coord, 41.0)
    assert p.due(coord, 43.5)


@pytest.mark.parametrize("lead", ["-100", "0", "61", "nan"])
def test_bad_start_lead_is_one_line(tmp_path, lead):
    proc = cpf_here("fleet", str(PAIR), "--sim", "--out", str(tmp_path),
                    f"--start-in-s={lead}")  # fmt: skip
    assert proc.returncode == 2
    assert "--start-in-s" in proc.stderr and "at most 60" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())  # nothing started, nothing written


def test_a_start_lead_shorter_than_the_run_ups_is_warned_about_with_the_lead_to_give():
    # The paper's flying starts take up to 1.9 s: START 1 s ahead and its agents skip them
    # (run_up_skipped) and start from the hover, arriving ~0.6 s late.
    from agent.fleetopts import start_lead_warning

    paper = load_mission(Path(__file__).parents[1] / "configs" / "missions" / "paper.toml")
    warning = start_lead_warning(paper, 1.0)
    assert warning is not None and "vehicles 1, 2, 3, 4, 5" in warning
    assert "start from the hover" in warning
    advised = float(warning.rsplit("--start-in-s ", 1)[1].split()[0])
    assert start_lead_warning(paper, advised) is None  # the advice is enough
    assert start_lead_warning(paper, 3.0) is None  # the default lead
    assert start_lead_warning(load_mission(PAIR), 1.0) is None  # the test flights' lead


def _transitions(out: Path, vid: int) -> list[str]:
    path = out / f"events-{vid}.jsonl"
    if not path.exists():
        return []
    events = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [e["to"] for e in events if e["event"] == "transition"]


def _start_fleet(out: Path, *extra: str, mission: Path = PAIR):
    proc = subprocess.Popen(
        [*CPF, "fleet", str(mission), "--sim", "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    pids: list[int] = []
    for line in proc.stdout:
        if "agents (pids" in line:
            pids = [int(p) for p in line.split("pids", 1)[1].strip(" )\n").split(", ")]
            break
    return proc, pids


def _stop(proc) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    proc.stdout.close()


@pytest.mark.e2e
def test_one_agent_stopped_and_one_killed_mid_flight_each_vehicle_lands_and_the_fleet_fails(
    tmp_path,
):
    """The trio (vehicles 2 and 3 each hear only vehicle 1), one second into the mission:
    SIGTERM to agent 2 (it holds, lands its vehicle and exits 0) and kill -9 to agent 3 (its
    orphaned vehicle is landed by the fleet over its ground-station link, within 60 s).
    Vehicle 1 flies on to the end. The last lines and summary.json say per vehicle what
    telemetry showed, never "the others landed"; the fleet exits 1. (What the report says of
    a run in which every agent exited 0 but one vehicle stopped early:
    tests/test_fleet_report.py.)"""
    out = tmp_path / "fleet"
    proc, pids = _start_fleet(out, *QUICK, mission=TRIO)
    try:
        assert len(pids) == 3
        deadline = time.monotonic() + 150
        log = out / "flight-1.csv"  # one second into the mission
        while not (log.exists() and len(log.read_text().splitlines()) > 20):  # 20 Hz
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.1)
        os.kill(pids[1], signal.SIGTERM)
        victim = pids[2]  # agent-3, still running: the fleet reaps it only after this
        os.kill(victim, signal.SIGKILL)
        rest = proc.stdout.read()
        assert proc.wait(120) == 1
    finally:
        _stop(proc)
    assert "Traceback" not in rest
    # The stopped agent held and landed its own vehicle, and exited 0.
    assert "vehicle 2: aborted; landed and disarmed per telemetry" in rest
    assert _transitions(out, 2)[-3:] == ["ABORT", "LAND", "DONE"]
    (abort,) = [e for e in read_events(out / "events-2.jsonl")
                if e["event"] == "transition" and e["to"] == "ABORT"]  # fmt: skip
    assert abort["kind"] == "shutdown" and abort["why"] == "SIGTERM received"
    # The killed one: no fleet ABORT (the others decide by the mission's [faults] policy),
    # and the orphan was landed by the fleet.
    assert f"agent-3 (pid {victim}) exited with -9" in rest
    assert "ABORT sent" not in rest
    assert "the others follow on_vehicle_lost = continue" in rest
    assert "vehicle 3: its agent died (exit code -9); LAND over its ground-station link" in rest
    assert ("vehicle 3: not completed; landed and disarmed per telemetry (landed by cpf fleet "
            "after its agent died (exit code -9))") in rest  # fmt: skip
    assert "vehicle 1: completed; landed and disarmed per telemetry" in rest
    summary = json.loads((out / "summary.json").read_text())  # always written, and says so
    assert summary["ok"] is False and "agent-3" in summary["failure"]
    assert summary["completed"] == [1] and "arrival_mean_s" not in summary
    assert summary["agent_exit_codes"] == [0, 0, -9]
    three = summary["outcomes"]["3"]
    assert three["on_ground"] is True and three["landed_by_fleet"] is True
    print(f"vehicle 3 landed and disarmed {three['landed_after_s']} s after its agent died")
    assert three["landed_after_s"] <= 60.0
    assert summary["outcomes"]["1"]["on_ground"] is summary["outcomes"]["2"]["on_ground"] is True
    with (out / "sim-truth.csv").open() as f:
        truth = list(csv.DictReader(f))
    last = [r for r in truth if r["sysid"] == "3"][-1]  # the simulator agrees, to the end
    assert last["armed"] == "0" and float(last["down_m"]) > -0.5
    assert all(gone(pid) for pid in pids)
    # Vehicle 1 heard neither: it flew on, and both are lost to it, how each was.
    events = read_events(out / "events-1.jsonl")
    lost = {e["peer"]: e for e in events if e["event"] == "vehicle_lost"}
    assert set(lost) == {2, 3} and lost[2]["how"] == "aborted"
    assert _transitions(out, 1)[-4:] == ["COORDINATING", "ARRIVED", "LAND", "DONE"]


@pytest.mark.e2e
def test_second_ctrl_c_stops_everything_without_a_traceback(tmp_path):
    out = tmp_path / "fleet"
    proc, pids = _start_fleet(out)
    try:
        assert len(pids) == 2
        deadline = time.monotonic() + 150
        # Armed and taking off (tests/test_fleet_e2e.py interrupts a fleet staging in the air
        # and follows it down): the first Ctrl-C, then a second while the agents abort.
        while not all("TAKEOFF" in _transitions(out, v) for v in (1, 2)):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        time.sleep(1.0)  # the agents are now holding and landing
        proc.send_signal(signal.SIGINT)
        rest = proc.stdout.read()
        assert proc.wait(60) == 1
    finally:
        _stop(proc)
    assert "second interrupt" in rest
    assert "Traceback" not in rest
    assert "every process it started is stopped" in rest
    assert all(gone(pid) for pid in pids)


@pytest.mark.e2e
def test_simulator_killed_mid_flight_no_vehicle_is_claimed_landed(tmp_path):
    """kill -9 `cpf sim` mid-flight: every agent loses its flight-controller link, nothing can
    be seen landing any more, and the fleet says so: exit 1, no traceback, one line per vehicle
    that never claims it landed, a summary.json naming the simulator, every process gone. The
    pair: several agents lose the simulator at once, and the fleet's LANDs over every dead
    link end within its bounds."""
    out = tmp_path / "fleet"
    proc, pids = _start_fleet(out, "--quiet", *QUICK, "--plain-tcp")
    try:
        assert len(pids) == 2
        deadline = time.monotonic() + 150
        log = out / "flight-1.csv"  # one second into the mission
        while not (log.exists() and len(log.read_text().splitlines()) > 20):  # 20 Hz
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.1)
        kids = children(proc.pid)
        (sim,) = [pid for pid, cmd in kids.items() if " sim " in cmd]
        os.kill(sim, signal.SIGKILL)
        rest = proc.stdout.read()
        assert proc.wait(120) == 1
    finally:
        _stop(proc)
    assert "Traceback" not in rest
    assert f"sim (pid {sim}) exited with -9" in rest
    for vid in (1, 2):
        # The agent holds on the fleet's ABORT (or on its own link watchdog): nothing answers.
        events = read_events(out / f"events-{vid}.jsonl")
        (abort,) = [e for e in events if e["event"] == "transition" and e["to"] == "ABORT"]
        assert abort["kind"] in ("operator", "link")
        names = {e["event"] for e in events}
        assert "hold_failed" in names and names & {"land_failed", "link_lost"}
        # Its own autopilot went quiet; MAVSDK had heard no other system on its link.
        assert all(e["mavlink_systems"] == 1 for e in events if e["event"] == "link_lost")
        assert "DONE" not in [e["to"] for e in events if e["event"] == "transition"]
        finished = [e for e in events if e["event"] == "agent_finished"]
        assert all(e["on_ground"] is False for e in finished)
        # The fleet's LAND over the dead link is not acknowledged; its last line says it was
        # not seen down, and no line ever says it landed.
        lines = [x for x in rest.splitlines() if f"vehicle {vid}: " in x]
        assert any("not acknowledged" in x for x in lines[:-1])
        line = lines[-1]
        assert "NOT seen landed and disarmed" in line or "NOT KNOWN to be on the ground" in line
        assert not any("landed and disarmed per telemetry" in x for x in lines)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] is False and f"sim (pid {sim}) exited with -9" in summary["failure"]
    assert summary["completed"] == []
    assert all(o["on_ground"] is not True for o in summary["outcomes"].values())
    assert all(gone(pid) for pid in kids)
