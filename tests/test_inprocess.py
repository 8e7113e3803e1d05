"""The whole fleet in one process on virtual time (`cpf fleet --in-process`): the paper mission
lands every vehicle with the figures of `cpf fleet --sim`, a seed gives the same flight twice,
and the memory bus's loss and delay are seeded."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from inprocess_util import shortest_lead_s, soon

from agent.cli import main as cpf
from agent.headless import InMemoryBus
from agent.inprocess.fleet import fly
from agent.inprocess.loop import run_virtual
from agent.runtime.events import read_events
from agent.runtime.membus import Delivery, MemoryNetwork
from protocol.mission import load_mission

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "missions" / "paper.toml"
PAIR = ROOT / "tests" / "missions" / "pair.toml"
# `cpf fleet configs/missions/paper.toml --sim` (README): arrival mean and message ratio.
FLEET_SIM_ARRIVAL_S, FLEET_SIM_MESSAGE_RATIO = 18.62, 0.0155


def test_paper_mission_in_process_lands_every_vehicle_with_the_fleet_sim_figures(tmp_path):
    out = tmp_path / "run"
    lead = ["--start-in-s", str(shortest_lead_s(PAPER))]  # the figures are timed from START
    assert cpf(["fleet", str(PAPER), "--in-process", "--out", str(out), "--no-figures", *lead]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["runner"] == "cpf fleet --in-process" and s["agent_exit_codes"] == [0] * 5
    assert abs(s["arrival_mean_s"] - FLEET_SIM_ARRIVAL_S) <= 0.05
    assert abs(s["message_ratio"] / FLEET_SIM_MESSAGE_RATIO - 1.0) <= 0.10
    assert s["arrival_spread_s"] <= 0.1 and s["min_separation_m"] > 10.0
    assert s["virtual_time_s"] > s["sim_time_s"]  # the whole lifecycle, not just the mission
    # The agents repeat their last event sample (keepalives), cheaply.
    assert s["keepalives_sent"] > 0 and s["messages_total_ratio"] <= 0.02
    for vid in range(1, 6):  # what cpf fleet --sim writes, and every vehicle down
        assert (out / "agents" / f"agent-{vid}.toml").is_file()
        (finished,) = [e for e in read_events(out / f"events-{vid}.jsonl")
                       if e["event"] == "agent_finished"]  # fmt: skip
        assert finished["on_ground"] and finished["exit_code"] == 0, finished
    assert (out / "sim-truth.csv").is_file() and (out / "agents" / "mission.key").is_file()
    assert "min_separation_all_phases_m" in s  # the report read the simulator's truth
    # No callback blocked the loop (computing or waiting); summary.json names the worst one.
    assert s["loop_blocked_worst_ms"] <= 50, s["loop_blocked_by"]


def test_one_seed_gives_the_same_flight_twice_and_another_seed_another(tmp_path):
    mission = load_mission(PAIR)

    def flight(name: str, seed: int) -> dict[str, bytes]:
        out = tmp_path / name
        out.mkdir()
        result = fly(mission, PAIR, out, soon(PAIR, seed=seed, loss=0.3, delay_s=0.02))
        assert result.exit_codes == {1: 0, 2: 0}
        assert result.blocked_worst_s <= 0.05, result.blocked_by  # the loop never blocked
        return {p.name: p.read_bytes() for p in sorted(out.glob("*-*.*"))}

    first, again, other = flight("a", 3), flight("b", 3), flight("c", 4)
    assert sorted(first) == ["events-1.jsonl", "events-2.jsonl", "flight-1.csv",
                             "flight-2.csv", "sim-truth.csv"]  # fmt: skip
    assert first == again
    assert first["flight-1.csv"] != other["flight-1.csv"]
    period_s = 1.0 / mission.rate_hz
    for vid, turn in ((1, 0.0), (2, 0.5)):  # each ticks on its own turn (`clock.slot`)
        rows = first[f"flight-{vid}.csv"].splitlines()[1:]
        phases = {round((float(r.split(b",")[0]) / period_s - turn) % 1.0, 6) for r in rows}
        assert {p % 1.0 for p in phases} == {0.0}, (vid, sorted(phases)[:5])
        # Coordinating from t = 0, where the run-up put it, whatever its turn: γ already
        # moved at its first tick (t = turn·period), as far as its pace took it meanwhile.
        t0, gamma0, gamma_dot0 = (float(x) for x in rows[0].split(b",")[:3])
        assert t0 == pytest.approx(turn * period_s, abs=1e-6)
        assert gamma0 == pytest.approx(t0 * gamma_dot0, rel=0.05) if turn else gamma0 == 0.0
    for flown in (first, other):  # START came in time: every vehicle flew its whole run-up
        assert all(b"run_up_skipped" not in flown[f"events-{v}.jsonl"] for v in (1, 2))


def test_memory_bus_loss_and_delay_are_seeded_and_commands_are_never_lost():
    def deliveries(seed: int):
        async def main(loop):
            net = MemoryNetwork(loss=0.3, delay_s=0.05, seed=seed)
            src, *rx = (net.bus(loop) for _ in range(3))
            got: list[tuple[int, float, str, bytes]] = []
            for n, bus in enumerate(rx):
                bus.subscribe("cpf/m/**", lambda k, p, n=n: got.append((n, loop.time(), k, p)))
            for i in range(200):
                src.publish("cpf/m/1/state", i.to_bytes(2, "little"))
                src.publish("cpf/m/cmd", i.to_bytes(2, "little"))
                await asyncio.sleep(0.1)
            await asyncio.sleep(1.0)
            return got, net.delivery.lost

        return run_virtual(main)[0]

    (got, lost), (again, _), (other, _) = deliveries(7), deliveries(7), deliveries(8)
    assert got == again and got != other
    states = [g for g in got if g[2].endswith("state")]
    commands = [g for g in got if g[2].endswith("cmd")]
    assert len(commands) == 400 and len(states) == 400 - lost and 80 <= lost <= 160
    for _, t_s, _, payload in got:  # published at i·0.1 s, delivered 0.05 s later
        assert abs(t_s - 0.1 * int.from_bytes(payload, "little") - 0.05) < 1e-9
    # The receivers' draws are Delivery's: one per receiver and publication, in order.
    kept = Delivery(0.3, 0.0, 7).kept(400).reshape(200, 2)
    heard = {(n, int.from_bytes(p, "little")) for n, _, _, p in states}
    assert heard == {(n, i) for i in range(200) for n in range(2) if kept[i, n]}


def test_cpf_simulate_buses_draw_the_same_losses_from_the_same_seed():
    mission = load_mission(PAPER)
    from agent.core.coordination import Sample

    bus = InMemoryBus(mission, loss=0.4, seed=11)
    receivers = mission.out_neighbours(1)
    for k in range(100):
        bus.publish(Sample(1, k, 0.02 * k, 0.0, 1.0), 0.02 * k)
    got = {(i, s.seq) for i in receivers for s in bus.deliver(i, 10.0)}
    kept = Delivery(0.4, 0.0, 11).kept(100 * len(receivers)).reshape(100, len(receivers))
    assert got == {(i, k) for k in range(100) for n, i in enumerate(receivers) if kept[k, n]}
    assert bus.lost == int(np.sum(~kept))


def test_in_process_options_are_checked_with_one_line_each(tmp_path, capsys):
    out = str(tmp_path / "run")
    assert cpf(["fleet", str(PAIR), "--in-process", "--out", out, "--loss", "1.5"]) == 2
    assert cpf(["fleet", str(PAIR), "--sim", "--out", out, "--delay-s", "11"]) == 2
    assert cpf(["fleet", str(PAIR), "--sim", "--out", out, "--start-at-once", "0"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[-3:] == [
        "cpf fleet: error: --loss 1.5: give a probability, from 0 to 1",
        "cpf fleet: error: --delay-s 11: give seconds, from 0 to 10",
        "cpf fleet: error: --start-at-once 0: give how many agents may start at a time, 1 or "
        "more",
    ]
    assert not (tmp_path / "run").exists()
