"""`cpf report`: the report of a flight from the agents' logs alone, wherever they were copied."""

import json
import shutil

import pytest

from agent.cli import main
from agent.figures import FIGURES
from tests.conftest import MISSIONS

FIVE = MISSIONS / "five.toml"


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    out = tmp_path_factory.mktemp("flown")
    assert main(["simulate", str(FIVE), "--out", str(out), "--no-figures"]) == 0
    return out, json.loads((out / "summary.json").read_text())


def _per_vehicle_copy(src, dst):
    """What an operator gathers after a field flight: one folder per companion computer."""
    for log in sorted(src.glob("flight-*.csv")):
        vid = log.stem.split("-")[1]
        (dst / f"vehicle-{vid}").mkdir(parents=True)
        shutil.copy(log, dst / f"vehicle-{vid}" / log.name)
    return sorted(p for p in dst.iterdir())


def test_report_from_per_vehicle_folders_matches_the_flight(flown, tmp_path, capsys):
    src, original = flown
    folders = _per_vehicle_copy(src, tmp_path / "gathered")
    out = tmp_path / "report"
    assert main(["report", str(FIVE), *map(str, folders), "--out", str(out)]) == 0
    again = json.loads((out / "summary.json").read_text())
    for key in ("arrival_s", "arrival_mean_s", "arrival_spread_s", "events", "messages_sent",
                "message_ratio", "coordination_error_at_arrival_s", "min_separation_m"):
        assert again[key] == original[key], key
    assert again["runner"] == "cpf report"
    # every figure cpf simulate and cpf fleet draw (tests/test_fleet_e2e.py: the same figures
    # from a real-process fleet's logs gathered like these)
    assert again["figures"] == [f"{name}.png" for name in FIGURES]
    assert all((out / name).stat().st_size > 10_000 for name in again["figures"])
    assert "report in" in capsys.readouterr().out


def test_missing_vehicle_is_one_line(flown, tmp_path, capsys):
    src, _ = flown
    folders = _per_vehicle_copy(src, tmp_path / "gathered")
    shutil.rmtree(folders[-1])
    code = main(["report", str(FIVE), str(tmp_path / "gathered")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "no flight-<id>.csv of vehicles [5]" in err[0]


def test_two_logs_of_one_vehicle_are_refused(flown, tmp_path, capsys):
    src, _ = flown
    gathered = tmp_path / "gathered"
    _per_vehicle_copy(src, gathered)
    shutil.copy(src / "flight-2.csv", gathered / "vehicle-1" / "flight-2.csv")
    assert main(["report", str(FIVE), str(gathered)]) == 2
    assert "two flight logs of vehicle 2" in capsys.readouterr().err


def test_logs_of_another_mission_are_refused(flown, tmp_path, capsys):
    src, _ = flown
    gathered = tmp_path / "gathered"
    _per_vehicle_copy(src, gathered)
    (gathered / "vehicle-3" / "events-3.jsonl").write_text(
        json.dumps({"event": "agent_started", "vehicle": 3, "mission_id": "00000000deadbeef"})
        + "\n"
    )
    assert main(["report", str(FIVE), str(gathered)]) == 2
    err = capsys.readouterr().err
    assert "vehicle 3 flew mission id 00000000deadbeef" in err and "events-3.jsonl" in err
