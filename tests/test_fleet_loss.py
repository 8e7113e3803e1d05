"""`cpf fleet --sim` under injected loss: every agent drops 30 % of what it receives (seeded,
at its receiving side), the fleet still flies the paper mission to arrival together (the
keepalives repair the lost events), and summary.json says the run was lossy. The pair
mission keeps it cheap (the paper mission's figure under loss is `scripts/bench-fleet`'s and
the closing note's: spread 0.031 s at --loss 0.3)."""

from __future__ import annotations

import json
import subprocess
import tomllib
from pathlib import Path

import pytest

from agent.fleet import CPF

PAIR = Path(__file__).parent / "missions" / "pair.toml"


def events(out: Path, vid: int, name: str) -> list[dict]:
    lines = (out / f"events-{vid}.jsonl").read_text().splitlines()
    return [e for e in map(json.loads, lines) if e["event"] == name]


@pytest.mark.e2e
def test_the_fleet_flies_under_30_percent_loss_and_says_so(tmp_path):
    out = tmp_path / "fleet"
    proc = subprocess.run(
        [*CPF, "fleet", str(PAIR), "--sim", "--out", str(out), "--quiet", "--no-figures",
         "--plain-tcp", "--loss", "0.3", "--seed", "1"],
        capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["loss"] == 0.3 and summary["delay_s"] == 0.0 and summary["seed"] == 1
    assert summary["agent_exit_codes"] == [0, 0]
    assert None not in summary["arrival_s"]
    assert summary["arrival_spread_s"] <= 0.1  # issue 10's figure for the real-process fleet
    for vid in summary["vehicles"]:
        faults = tomllib.loads((out / "agents" / f"agent-{vid}.toml").read_text())["bus_faults"]
        assert faults == {"loss": 0.3, "seed": 1 + vid}  # each receiver its own draws
        (lost,) = events(out, vid, "bus_faults_lost")
        assert lost["lost"] > 0  # the loss really was applied
