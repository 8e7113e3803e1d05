"""`cpf simulate` on the paper's mission: what the paper's figures show, from the flight logs."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from agent.cli import main
from agent.commands.simulate import apply_overrides, simulate
from agent.flightlog import read_flight_log
from agent.headless import InMemoryBus
from agent.report import write_report
from protocol.mission import load_mission

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"
ORIGINAL = PAPER.with_name("paper-original.toml")  # the paper's own geometry (150 m paths)

REQUIRED_KEYS = {
    "mission", "trigger", "vehicles", "arrival_s", "arrival_mean_s", "arrival_spread_s",
    "coordination_error_at_arrival_s", "settle_band_s", "settle_s", "events", "events_first_5s",
    "min_inter_event_s", "messages_sent", "periodic_messages", "message_ratio",
    "max_path_following_error_m", "min_separation_m", "sim_time_s", "wall_time_s", "seed",
    "keepalives", "keepalives_sent", "keepalive_ratio", "messages_total", "messages_total_ratio",
}


@pytest.fixture(scope="module")
def paper():
    return load_mission(PAPER)


@pytest.fixture(scope="module")
def event_run(paper, tmp_path_factory):
    out = tmp_path_factory.mktemp("event")
    assert main(["simulate", str(PAPER), "--out", str(out)]) == 0
    return out, json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def periodic_run(paper, tmp_path_factory):
    out = tmp_path_factory.mktemp("periodic")
    return simulate(apply_overrides(paper, "periodic", None), out, figures=False)


def test_writes_summary_logs_and_figures(event_run, paper):
    out, s = event_run
    assert REQUIRED_KEYS <= set(s)
    assert s["mission"] == "paper" and s["trigger"] == "event" and s["vehicles"] == [1, 2, 3, 4, 5]
    for i in paper.ids:
        log = read_flight_log(out / f"flight-{i}.csv")
        assert len(log) == s["periodic_messages"] // 5
    for name in ("trajectories", "coordination_error", "gamma_dot", "path_following_error",
                 "events"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_fleet_arrives_together_earlier_than_planned(event_run):
    _, s = event_run
    assert 18.0 <= s["arrival_mean_s"] <= 18.8  # the paper: 18.38 s
    assert s["arrival_spread_s"] <= 0.1
    assert s["coordination_error_at_arrival_s"] <= 0.05


def test_coordination_recovers_within_8_s(event_run):
    _, s = event_run
    assert s["settle_band_s"] == 0.1
    assert s["settle_s"] is not None and s["settle_s"] <= 8.0
    assert s["max_coordination_error_s"] > 0.1  # the disturbance did discoordinate the fleet


def test_few_messages_and_no_zeno(event_run):
    _, s = event_run
    assert s["message_ratio"] <= 0.02
    assert s["messages_total_ratio"] <= 0.02 and s["keepalives_sent"] > 0  # with keepalives
    assert all(gap is not None and gap > 0.05 for gap in s["min_inter_event_s"])


def test_disturbed_vehicles_talk_more_at_the_start(paper, tmp_path):
    """The paper's event-count figure is a property of the law with vehicles that track their
    virtual target, so it is checked on an airframe that does (lowdrag). On PX4's SIH quad the
    undisturbed vehicles' own tracking lag after the run-up (1.7 m for vehicle 1 at t = 0)
    disturbs them too: the real fleet counts [7, 8, 11, 6, 9] events in the first 5 s."""
    s = simulate(paper, tmp_path, airframe="lowdrag", figures=False)
    first5 = dict(zip(s["vehicles"], s["events_first_5s"], strict=True))
    assert min(first5[3], first5[4], first5[5]) > max(first5[1], first5[2])


def test_flown_separation_and_path_following_are_reported(event_run):
    _, s = event_run
    assert s["min_separation_m"] >= 9.0  # planned ≥ 10 m
    per = s["max_path_following_error_per_vehicle_m"]
    assert per[2] > per[0] and per[3] > per[1]  # the offsets of 3, 4 show as errors


def test_the_papers_own_geometry_still_reproduces_its_figures_headless(tmp_path):
    """configs/missions/paper-original.toml: 150 m paths the SIH quad cannot fly after the pace
    step (11.2 m/s against its 9.8), kept for the paper's figures on an airframe that can."""
    s = simulate(load_mission(ORIGINAL), tmp_path, airframe="lowdrag", figures=False)
    assert 18.0 <= s["arrival_mean_s"] <= 18.8  # the paper: 18.38 s
    assert s["arrival_spread_s"] <= 0.1 and s["coordination_error_at_arrival_s"] <= 0.05
    assert s["message_ratio"] <= 0.02 and s["min_separation_m"] >= 10.0


def test_flies_the_agents_run_up_integral_and_braking(event_run, paper):
    """What `cpf agent` flies: a run-up onto p_d(0) + offset (arriving with the tracking lag the
    autopilot leaves, not placed there), the e_PF integral against that lag, and the braking
    beyond p_d(t_f) along the path's tangent; logs from t = 0 with the agent's columns."""
    from agent.core.coordination import CoordinatorParams
    from agent.runtime.agent import EXTRA_COLUMNS
    from agent.runtime.config import FlightTuning
    from agent.runtime.guidance import arrival_brake

    out, s = event_run
    for i in paper.ids:
        log = read_flight_log(out / f"flight-{i}.csv")
        assert log["t_s"][0] == 0.0 and set(EXTRA_COLUMNS) <= set(log.columns)
        params = CoordinatorParams.from_mission(paper, i)
        traj = params.trajectory
        staging = traj.position(0.0) + np.array(paper.vehicle(i).initial_offset_enu_m)
        assert 0.1 < np.linalg.norm(log.pos_enu_m()[0] - staging) < 3.0
        pf = np.column_stack([log[f"pf_int_{c}_m"] for c in "enu"])
        norms = np.linalg.norm(pf, axis=1)
        assert 0.2 < norms.max() <= FlightTuning().pf_integral_max_m + 1e-9
        seg = arrival_brake(traj, params.pace.rate(paper.duration_s), paper.envelope)
        beyond = (log.pos_enu_m()[-1] - traj.position(traj.t_f_s)) @ seg.v0_enu_m_s
        assert beyond / np.linalg.norm(seg.v0_enu_m_s) > 0.5 * seg.distance_m > 1.0
        assert np.linalg.norm(log.pos_enu_m()[-1] - seg.end_enu_m) < 3.0


def test_periodic_baseline_sends_at_the_control_rate(periodic_run, event_run):
    s = periodic_run
    assert s["trigger"] == "periodic" and s["message_ratio"] == 1.0
    assert s["arrival_spread_s"] <= 0.1
    assert event_run[1]["messages_sent"] * 30 < s["messages_sent"]


def test_thirty_percent_loss_still_arrives_together_and_one_seed_is_one_flight(paper, tmp_path):
    a = simulate(paper, tmp_path / "a", loss=0.3, seed=11, figures=False)
    assert a["loss"] == 0.3 and a["seed"] == 11 and a["messages_lost"] > 0
    assert a["arrival_spread_s"] < 0.2
    # The same seed flies the same flight, another seed loses other messages.
    b = simulate(paper, tmp_path / "b", loss=0.3, seed=11, figures=False)
    c = simulate(paper, tmp_path / "c", loss=0.3, seed=12, figures=False)
    assert (tmp_path / "a" / "flight-4.csv").read_bytes() == (
        tmp_path / "b" / "flight-4.csv"
    ).read_bytes()
    assert a["arrival_s"] == b["arrival_s"]
    assert (a["messages_lost"], a["arrival_s"]) != (c["messages_lost"], c["arrival_s"])


def test_report_needs_only_the_log_files(event_run, paper, tmp_path):
    out, s = event_run
    for f in out.glob("flight-*.csv"):
        shutil.copy(f, tmp_path / f.name)
    again = write_report(paper, tmp_path, figures=False)
    for key in REQUIRED_KEYS - {"wall_time_s", "seed"}:
        assert again[key] == s[key], key


def test_report_on_unaligned_logs_of_separate_processes(event_run, paper, tmp_path):
    """Agents on different machines tick at different instants; the figures barely move."""
    out, s = event_run
    for f in out.glob("flight-*.csv"):
        lines = f.read_text().splitlines()
        keep = lines[:2] + lines[2::3] if f.name == "flight-2.csv" else lines
        (tmp_path / f.name).write_text("\n".join(keep) + "\n")
    again = write_report(paper, tmp_path, figures=False)
    assert np.allclose(again["arrival_s"], s["arrival_s"], atol=0.02)
    assert abs(again["settle_s"] - s["settle_s"]) < 0.2


def test_command_line_overrides_are_recorded(tmp_path):
    out = tmp_path / "run"
    rc = main(["simulate", str(PAPER), "--out", str(out), "--threshold-s", "0.05",
               "--delay-s", "0.1", "--loss", "0.1", "--seed", "3", "--no-figures"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["h"] == {"c1": 0.05, "c2": 0.0, "c3": 0.0}
    assert (s["delay_s"], s["loss"], s["seed"]) == (0.1, 0.1, 3)
    assert s["arrival_spread_s"] <= 0.1


@pytest.mark.parametrize(
    "flag,value",
    [("--loss", "1.5"), ("--threshold-s", "-1"), ("--delay-s", "nan"), ("--airframe", "x"),
     ("--keepalive", "8:2")],
)
def test_bad_overrides_are_one_line_errors(tmp_path, capsys, flag, value):
    assert main(["simulate", str(PAPER), "--out", str(tmp_path), flag, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0]


def test_keepalive_off_is_the_flight_without_repeats(tmp_path, event_run):
    out = tmp_path / "run"
    rc = main(["simulate", str(PAPER), "--out", str(out), "--keepalive", "off", "--no-figures"])
    assert rc == 0
    s, on = json.loads((out / "summary.json").read_text()), event_run[1]
    assert s["keepalive"] is None and on["keepalive"]["first_s"] == 2.0
    assert s["keepalives_sent"] == 0 and s["messages_total"] == s["messages_sent"]
    assert s["events"] == on["events"]  # without loss the repeats change nothing
    assert s["arrival_s"] == on["arrival_s"]


def test_bus_loses_the_asked_fraction_and_delays_delivery(paper):
    from agent.core.coordination import Sample

    bus = InMemoryBus(paper, loss=0.3, delay_s=0.25, seed=1)
    for k in range(2000):
        bus.publish(Sample(1, k, 0.0, 0.0, 1.0), 0.0)
    receivers = paper.out_neighbours(1)
    assert abs(bus.lost / (2000 * len(receivers)) - 0.3) < 0.03
    assert all(bus.deliver(i, 0.2) == [] for i in paper.ids)
    got = sum(len(bus.deliver(i, 0.25)) for i in paper.ids)
    assert got == 2000 * len(receivers) - bus.lost
