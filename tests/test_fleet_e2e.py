"""End to end: `cpf fleet` flies the paper's mission with real processes (router, simulator,
five agents), real UDP MAVLink and real Zenoh, and reports like `cpf simulate`."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
import tomllib
from pathlib import Path

import pytest
from agent_util import cpf_here, gone

from agent.figures import FIGURES
from agent.fleet import AGENT_NICE, CPF

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"


@pytest.mark.e2e
def test_fleet_flies_the_paper_mission(tmp_path):
    out = tmp_path / "fleet"
    proc = subprocess.run(
        [*CPF, "fleet", str(PAPER), "--sim", "--out", str(out), "--quiet", "--start-at-once",
         "2"],
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"report in {out}" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    # Over mutual TLS with the run's throw-away certificates, by default.
    assert summary["tls"] is True
    router_log = (out / "logs" / "router.log").read_text()
    assert "cpf router: listening on tls/127.0.0.1:" in router_log
    assert "router tls/127.0.0.1:" in proc.stdout
    for vid in (1, 2, 3, 4, 5):
        zenoh = tomllib.loads((out / "agents" / f"agent-{vid}.toml").read_text())["zenoh"]
        assert [c.split(":")[0] for c in zenoh["connect"]] == ["tls/127.0.0.1"]
        assert zenoh["tls"]["certificate"] == str(out / "tls" / f"vehicle-{vid}.pem")
    # Its log as JSON lines beside the processes' logs.
    records = [json.loads(x) for x in (out / "logs" / "fleet.jsonl").read_text().splitlines()]
    assert records[-1]["message"] == f"report in {out}" and records[-1]["logger"] == "cpf.fleet"
    assert summary["vehicles"] == [1, 2, 3, 4, 5]
    assert None not in summary["arrival_s"]  # every vehicle arrived
    # The paper mission on PX4's SIH quad (the simulator's default airframe): what the paper
    # promises, within the airframe's envelope.
    assert 18.0 <= summary["arrival_mean_s"] <= 18.8
    assert summary["arrival_spread_s"] <= 0.1
    assert summary["coordination_error_at_arrival_s"] <= 0.05
    assert summary["message_ratio"] <= 0.02
    assert summary["min_separation_m"] >= 9.0
    assert summary["min_separation_all_phases_m"] >= 9.0  # run-up and braking included
    assert summary["agent_exit_codes"] == [0, 0, 0, 0, 0]
    assert summary["figures"]
    for name in summary["figures"]:
        assert (out / name).stat().st_size > 10_000
    for vid in summary["vehicles"]:
        events = [json.loads(x) for x in (out / f"events-{vid}.jsonl").read_text().splitlines()]
        assert [e["to"] for e in events if e["event"] == "transition"][-1] == "DONE"
        # The agents yield the CPU to the simulator and the router (agent.fleet's docstring).
        (process,) = [e for e in events if e["event"] == "agent_process"]
        assert process["nice"] == min(19, os.nice(0) + AGENT_NICE)
        # and so does its scheduling group, where the kernel groups by session (autogroup)
        autogroup = Path("/proc/self/autogroup").exists()
        assert process["group_nice"] == (process["nice"] if autogroup else None)
        assert process["pid"] in summary["pids"]
    # At most two agents starting at any time: from its process's first record until it left
    # CONNECT (the fleet starts the next one only after hearing that, later still).
    spans = []
    for vid in summary["vehicles"]:
        events = [json.loads(x) for x in (out / f"events-{vid}.jsonl").read_text().splitlines()]
        began = next(e["wall_s"] for e in events if e["event"] == "agent_process")
        left = next(e["wall_s"] for e in events
                    if e["event"] == "transition" and e["from"] == "CONNECT")  # fmt: skip
        spans.append((began, left))
    assert max(sum(b <= t < e for b, e in spans) for t, _ in spans) <= 2
    assert "starting 5 agents, 2 at a time" in proc.stdout
    assert len(summary["pids"]) == 7  # router, simulator, five agents: all stopped
    assert all(gone(pid) for pid in summary["pids"])
    assert summary["figures"] == [f"{name}.png" for name in FIGURES]  # all five
    # `cpf report` on the agents' logs alone, one folder per vehicle, gives the same figures
    # (in this process: its own process is not what is tested; the figures it would draw from
    # one folder per vehicle are tests/test_report_cmd.py's, these logs' are drawn above).
    gathered = tmp_path / "gathered"
    for vid in summary["vehicles"]:
        (gathered / str(vid)).mkdir(parents=True)
        for name in (f"flight-{vid}.csv", f"events-{vid}.jsonl"):
            (gathered / str(vid) / name).write_bytes((out / name).read_bytes())
    again = cpf_here("report", str(PAPER), str(gathered), "--out", str(tmp_path / "report"),
                     "--no-figures")  # fmt: skip
    assert again.returncode == 0, again.stderr
    redo = json.loads((tmp_path / "report" / "summary.json").read_text())
    for key in ("arrival_s", "arrival_mean_s", "messages_sent", "events", "min_separation_m"):
        assert redo[key] == summary[key], key


def _reached(out: Path, vid: int, phase: str) -> bool:
    path = out / f"events-{vid}.jsonl"
    return path.exists() and f'"to": "{phase}"' in path.read_text()


@pytest.mark.e2e
def test_interrupted_fleet_lands_and_stops_everything(tmp_path):
    # One vehicle (vehicle 1 of the pair alone): holding and landing on the interrupt is each
    # agent's own; the pair interrupted, both agents stopped and waited for:
    # tests/test_fleet_run.py::test_second_ctrl_c_stops_everything_without_a_traceback.
    solo = Path(__file__).parent / "missions" / "solo.toml"
    out = tmp_path / "fleet"
    proc = subprocess.Popen(
        [*CPF, "fleet", str(solo), "--sim", "--out", str(out), "--plain-tcp"],  # the opt-out
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        pids: list[int] = []
        for line in proc.stdout:
            if "agents (pids" in line:
                pids = [int(p) for p in line.split("pids", 1)[1].strip(" )\n").split(", ")]
                assert "router tcp/127.0.0.1:" in line  # --plain-tcp: no TLS
                break
        assert len(pids) == 1
        deadline = time.monotonic() + 120
        while not _reached(out, 1, "STAGING"):  # in the air
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.2)
        # The simulator's default remote for the vehicle (where it sends until the agent
        # speaks) stays the fleet's in flight: no other program's socket can be given it.
        fleet = tomllib.loads((out / "agents" / "fleet.toml").read_text())
        base = fleet["sim"]["offboard_base_port"]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            with pytest.raises(OSError, match="in use"):
                sock.bind(("127.0.0.1", base))
        proc.send_signal(signal.SIGINT)
        rest = proc.stdout.read()
        assert proc.wait(120) == 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert "failed: interrupted before START" in rest
    assert all(gone(pid) for pid in pids)
    # vehicle 1, the solo mission's one
    events = [json.loads(x) for x in (out / "events-1.jsonl").read_text().splitlines()]
    transitions = [e["to"] for e in events if e["event"] == "transition"]
    assert transitions[-1] == "DONE"
    assert transitions[-3:] == ["ABORT", "LAND", "DONE"]  # SIGTERM from the fleet: hold, land
