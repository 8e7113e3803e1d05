"""`cpf sweep`: its table's rows are the `cpf simulate` runs with the same parameters."""

import csv
import json
from pathlib import Path

import pytest

from agent.cli import main

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"
FIGURES = ("arrival_mean_s", "arrival_spread_s", "coordination_error_at_arrival_s",
           "settle_s", "messages_sent", "messages_lost", "max_path_following_error_m",
           "min_separation_m", "sim_time_s")  # fmt: skip


def test_rows_equal_individual_simulate_runs(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text('[sweep]\nseeds = [0, 5]\ntrigger = ["event", "periodic"]\n'
                    "c1 = [0.02, 0.08]\nloss = [0.3]\ndelay_s = [0.04]\n")  # fmt: skip
    out = tmp_path / "sweep"
    assert main(["sweep", str(PAPER), str(spec), "--out", str(out), "--workers", "2"]) == 0
    rows = list(csv.DictReader((out / "sweep.csv").read_text().splitlines()))
    # event: 2 thresholds x 2 seeds; periodic ignores h: 2 seeds
    assert [(r["trigger"], r["c1"], r["seed"]) for r in rows] == [
        ("event", "0.02", "0"), ("event", "0.02", "5"), ("event", "0.08", "0"),
        ("event", "0.08", "5"), ("periodic", "0.03", "0"), ("periodic", "0.03", "5")]  # fmt: skip
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["runs"] == 6 and meta["seeds"] == [0, 5]
    assert (out / "tradeoff.png").read_bytes()[:4] == b"\x89PNG"
    for r in (rows[1], rows[2], rows[5]):
        one = tmp_path / f"one-{r['run']}"
        args = [
            "simulate",
            str(PAPER),
            "--out",
            str(one),
            "--no-figures",
            "--trigger",
            r["trigger"],
            "--loss",
            r["loss"],
            "--delay-s",
            r["delay_s"],
            "--seed",
            r["seed"],
        ]
        if r["trigger"] == "event":
            args += ["--threshold-s", r["c1"]]
        assert main(args) == 0
        s = json.loads((one / "summary.json").read_text())
        for k in FIGURES:
            assert r[k] == ("" if s[k] is None else str(s[k])), k
    assert len({r["messages_lost"] for r in rows}) > 1  # the seeds change the losses


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("[sweep]\nloss = [0.5, 1.0]\n", "loss = [0.5, 1.0] out of range"),
        ("[sweep]\nh = [0.1]\n", "unknown key 'h' in [sweep]"),
        ("[sweep]\nseeds = 0\n", "seeds must be a count"),
        ('[sweep]\ntrigger = "often"\n', "trigger must be"),
        ("[sweep]\nc1 = []\n", "c1 must be a number or a non-empty list"),
        ("[sweep]\nc1 = [0.0]\n", "c1 must be positive"),
        ("[sweeps]\n", "needs exactly one [sweep] table"),
        ("[sweep\n", "not valid TOML"),
    ],
)
def test_bad_sweep_specs_are_one_line_errors(tmp_path, capsys, body, message):
    spec = tmp_path / "spec.toml"
    spec.write_text(body)
    assert main(["sweep", str(PAPER), str(spec), "--out", str(tmp_path / "o")]) != 0
    err = capsys.readouterr().err.strip()
    assert message in err and str(spec) in err and "\n" not in err and "Traceback" not in err
