"""Keepalives: a vehicle repeats its last event sample so that a receiver that lost it is
repaired, cheaply (agent.core.keepalive, coordinator_step, `cpf simulate`)."""

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import line_mission

from agent.commands.simulate import parse_keepalive, simulate_batch_in_memory
from agent.core.coordination import Sample, VehicleCoordinator, vehicle_trajectory
from agent.core.keepalive import (
    DEFAULT_KEEPALIVE,
    KEEPALIVE_OFF,
    KeepaliveSchedule,
    schedule_for,
)
from protocol.errors import ConfigError
from protocol.mission import load_mission
from sim.pointmass import PointMass

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"
DT = 0.02


def due_times(schedule, t_event, until, loss_seen=-math.inf):
    """The ticks at which `schedule` sends a keepalive after an event at `t_event`."""
    out, last = [], -math.inf
    for k in range(int(round(t_event / DT)), int(round(until / DT)) + 1):
        t = k * DT
        if schedule.due(t, t_event, last, loss_seen):
            out.append(round(t, 6))
            last = t
    return out


def test_repeats_back_off_after_an_event_and_densely_while_loss_is_seen():
    quiet = due_times(DEFAULT_KEEPALIVE, 1.0, 40.0)
    assert quiet == [3.0, 5.0, 9.0, 17.0, 25.0, 33.0]  # 2 s, doubling, capped at 8 s
    lossy = due_times(DEFAULT_KEEPALIVE, 1.0, 4.0, loss_seen=1.0)
    assert lossy == [1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
    # A loss seen long ago (beyond the hold) no longer counts.
    assert due_times(DEFAULT_KEEPALIVE, 20.0, 30.0, loss_seen=1.0) == [22.0, 24.0, 28.0]
    assert due_times(KEEPALIVE_OFF, 1.0, 60.0, loss_seen=1.0) == []
    fixed = KeepaliveSchedule.fixed(0.5, 2.0)
    assert due_times(fixed, 0.0, 6.0) == due_times(fixed, 0.0, 6.0, loss_seen=0.0)
    assert due_times(fixed, 0.0, 6.0) == [0.5, 1.0, 2.0, 4.0, 6.0]


def test_the_schedule_over_arrays_is_the_schedule_of_each_element():
    rng = np.random.default_rng(4)
    t = 30.0
    ev = rng.uniform(0.0, 30.0, 200)
    ka = np.where(rng.random(200) < 0.5, -math.inf, ev + rng.uniform(0.0, 10.0, 200))
    ka = np.minimum(ka, t)
    seen = np.where(rng.random(200) < 0.5, -math.inf, rng.uniform(0.0, 30.0, 200))
    vec = DEFAULT_KEEPALIVE.due(t, ev, ka, seen)
    assert vec.shape == (200,) and 0 < vec.sum() < 200
    assert [DEFAULT_KEEPALIVE.due(t, e, k, s) for e, k, s in zip(ev, ka, seen, strict=True)] == (
        vec.tolist())  # fmt: skip


def _pair(schedule=DEFAULT_KEEPALIVE):
    """Vehicles 1 and 2 of a line mission, each hearing the other; 2 starts 4 m ahead."""
    m = line_mission(2, offsets={2: (0.0, 4.0, 0.0)})
    coords = {i: VehicleCoordinator(m, i, schedule) for i in m.ids}
    model = PointMass()
    states = {}
    for i, c in coords.items():
        p = c.params.trajectory
        off = np.array(m.vehicle(i).initial_offset_enu_m)
        states[i] = model.initial_state(p.position(0.0) + off, p.velocity(0.0))
    return m, coords, model, states


def test_a_lost_event_is_repaired_by_a_keepalive():
    """Every EVENT of vehicle 2 after t = 1 s is lost; its keepalives get through. Vehicle 1's
    estimate of 2 drifts past h while 2 is believed silent, and comes back within h at the
    keepalive: the receiver is repaired."""
    m, coords, model, states = _pair()
    outbox = {1: [coords[1].start(0.0)], 2: [coords[2].start(0.0)]}
    h = m.trigger.c1
    rows, repairs, lost = [], [], 0
    for k in range(int(10.0 / DT)):
        t = k * DT
        ticks = {}
        for i, c in coords.items():
            ticks[i] = c.step(t, model.position_enu_m(states[i]), outbox[3 - i])
        outbox = {1: [], 2: []}
        for i, tick in ticks.items():
            if tick.event is not None:
                if i == 2 and t > 1.0:
                    lost += 1
                else:
                    outbox[i].append(tick.event)
            if tick.keepalive is not None:
                assert tick.event is None
                outbox[i].append(tick.keepalive)
                repairs += [t] if i == 2 else []
            states[i] = model.step(states[i], tick.setpoint, DT)
        err = abs(ticks[1].neighbours[0].gamma_hat - ticks[2].gamma)
        rows.append((t, err, ticks[2].self_error, ticks[2].event is not None))
    assert lost >= 2 and repairs
    # Lost events leave the receiver wrong by more than h until the first keepalive arrives.
    assert max(e for t, e, _, _ in rows if 1.0 < t <= repairs[0] + 1e-9) > h
    by_tick = {round(t / DT): r for t, *r in rows}
    checked = 0
    for t_rep in repairs:
        nxt = by_tick.get(round(t_rep / DT) + 1)
        if nxt is None or nxt[2]:  # the run ended, or 2 fired again at once
            continue
        err, self_err, _ = nxt
        # Repaired: vehicle 1 now believes what vehicle 2 believes of itself, within h.
        assert err == pytest.approx(self_err, abs=1e-12) and err <= h, t_rep
        checked += 1
    assert checked >= 1


def test_a_keepalive_of_a_sample_already_held_changes_nothing():
    m = line_mission(2)
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    pos = vehicle_trajectory(m, 1).position(0.0)
    event = Sample(2, 3, 0.5, 0.52, 1.04)
    c.step(0.5, pos, [event])
    held = c.state
    again = c.step(0.6, pos, [event._replace(seq=999)])  # the keepalive: same sample, new seq
    alone = VehicleCoordinator(m, 1)
    alone.state = held
    ref = alone.step(0.6, pos, [])
    assert again.neighbours == ref.neighbours and again.gamma == ref.gamma
    assert c.state.held == held.held and again.ignored_stale == held.ignored_stale + 1
    assert again.misses_seen == 0


def test_an_older_sample_never_replaces_a_newer_one():
    m = line_mission(2)
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    pos = vehicle_trajectory(m, 1).position(0.0)
    newer, older = Sample(2, 5, 1.0, 1.05, 1.1), Sample(2, 4, 0.8, 0.8, 1.0)
    c.step(1.0, pos, [newer])
    # A late keepalive of the older sample, with a larger sequence number than the newer.
    tick = c.step(1.1, pos, [older._replace(seq=10**12)])
    assert tick.neighbours[0].sample_t_s == 1.0 and c.state.held[0] == newer
    assert tick.ignored_stale == 1


def test_an_estimate_jump_beyond_twice_h_counts_as_a_loss_and_densifies_repeats():
    m = line_mission(2)
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    pos = vehicle_trajectory(m, 1).position(0.0)
    tick = c.step(0.5, pos, [Sample(2, 1, 0.5, 0.5 + 0.02, 1.0)])  # a jump < h: an event
    assert tick.misses_seen == 0 and c.state.loss_seen_t_s == -math.inf
    tick = c.step(0.6, pos, [Sample(2, 2, 0.6, 0.62 + 0.1, 1.0)])  # ≫ 2h: something was lost
    assert tick.misses_seen == 1 and c.state.loss_seen_t_s == 0.6


def test_the_missions_trigger_gives_the_schedule_where_it_names_one():
    from types import SimpleNamespace

    paper = load_mission(PAPER)
    assert schedule_for(paper.trigger) is DEFAULT_KEEPALIVE  # the [trigger] defaults
    assert schedule_for(SimpleNamespace(keepalive_first_s=0.0)) == KEEPALIVE_OFF
    mine = schedule_for(SimpleNamespace(keepalive_first_s=1.0, keepalive_lossy_hold_s=3.0))
    assert (mine.first_s, mine.max_interval_s, mine.lossy_hold_s) == (1.0, 8.0, 3.0)
    assert VehicleCoordinator(paper, 1).params.keepalive is DEFAULT_KEEPALIVE


def test_the_mission_file_sets_or_switches_off_keepalives_and_checks_the_intervals(tmp_path):
    text = PAPER.read_text()
    assert "[trigger]" in text
    off = tmp_path / "off.toml"
    off.write_text(text.replace("[trigger]", "[trigger]\nkeepalive_first_s = 0", 1))
    assert schedule_for(load_mission(off).trigger) == KEEPALIVE_OFF
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[trigger]", "[trigger]\nkeepalive_first_s = 4\n"
                                "keepalive_max_interval_s = 3", 1))  # fmt: skip
    with pytest.raises(ConfigError) as err:
        load_mission(bad)
    (line,) = str(err.value).splitlines()
    assert "trigger.keepalive_max_interval_s" in line and "keepalive_first_s = 4" in line


def test_keepalive_option_parses_and_refuses_nonsense():
    assert parse_keepalive(None) is None  # the mission's
    assert parse_keepalive("off") == KEEPALIVE_OFF and not KEEPALIVE_OFF.enabled
    assert parse_keepalive("1:4") == KeepaliveSchedule.fixed(1.0, 4.0)
    assert parse_keepalive("2:8/0.25:1").lossy_first_s == 0.25
    for bad in ("", "x", "4:1", "0:1", "1:1000", "1:2/3", "1:2/1:2/1:2", "nan:1"):
        with pytest.raises(ConfigError, match="--keepalive"):
            parse_keepalive(bad)


@pytest.fixture(scope="module")
def paper_runs():
    """The paper mission without loss and at 60 % loss (seeds 1-5), keepalives on and off, and
    without loss on the sparse schedule alone: one vectorised batch of 13 runs (a batch flies
    each run as it flies alone, tests/test_headless_vector.py; one batch costs 0.6 s of CPU,
    the three it was 1.0 s)."""
    m = load_mission(PAPER)
    buses = [(0.0, 0.0, 0)] + [(0.6, 0.0, s) for s in range(1, 6)]
    runs = simulate_batch_in_memory(
        [m] * 13,
        buses * 2 + [(0.0, 0.0, 0)],
        [DEFAULT_KEEPALIVE] * 6 + [KEEPALIVE_OFF] * 6 + [KeepaliveSchedule.fixed(2.0, 8.0)],
    )
    return runs[:6], runs[6:12], runs[12]


def test_without_loss_events_and_keepalives_stay_within_2_percent_of_a_broadcast(paper_runs):
    on, off, sparse = paper_runs
    s = on[0]
    assert s["keepalives_sent"] == sum(s["keepalives"]) > 0
    assert s["messages_total"] == s["messages_sent"] + s["keepalives_sent"]
    assert s["messages_total_ratio"] <= 0.02
    # Keepalives are not events: the event figures are those of the flight without them.
    assert (s["events"], s["messages_sent"]) == (off[0]["events"], off[0]["messages_sent"])
    assert off[0]["keepalives_sent"] == 0 and off[0]["keepalive"] is None
    # No loss, no loss seen: only the sparse schedule's repeats.
    assert sparse["keepalives"] == s["keepalives"]


def test_at_60_percent_loss_keepalives_keep_the_fleet_coordinated(paper_runs):
    on, off, _ = paper_runs
    for s_on in on[1:]:
        assert s_on["coordination_error_at_arrival_s"] <= 0.05, s_on["seed"]
        assert s_on["arrival_spread_s"] <= 0.05
    worst_off = max(s["coordination_error_at_arrival_s"] for s in off[1:])
    assert worst_off > 0.05  # without repair, losses do show at arrival


def test_the_sweep_compares_repair_with_none(tmp_path):
    """`cpf sweep` with a keepalive axis: one row per schedule and seed (the periodic baseline
    has nothing to repeat), keepalives apart from events in the table."""
    import csv

    from agent.cli import main

    spec = tmp_path / "spec.toml"
    spec.write_text('[sweep]\nseeds = [1, 2]\nloss = [0.6]\nkeepalive = ["default", "off"]\n'
                    'trigger = ["event", "periodic"]\n')  # fmt: skip
    out = tmp_path / "sweep"
    assert main(["sweep", str(PAPER), str(spec), "--out", str(out), "--workers", "1"]) == 0
    rows = list(csv.DictReader((out / "sweep.csv").read_text().splitlines()))
    assert [(r["trigger"], r["keepalive"], r["seed"]) for r in rows] == [
        ("event", "default", "1"), ("event", "default", "2"), ("event", "off", "1"),
        ("event", "off", "2"), ("periodic", "default", "1"),
        ("periodic", "default", "2")]  # fmt: skip
    on, off = rows[:2], rows[2:4]
    assert all(int(r["keepalives_sent"]) > 0 for r in on)
    assert all(r["keepalives_sent"] == "0" and r["messages_total"] == r["messages_sent"]
               for r in off + rows[4:])  # fmt: skip
    err = [max(float(r["coordination_error_at_arrival_s"]) for r in g) for g in (on, off)]
    assert err[0] < err[1]  # seeds 1, 2 at 60 % loss: 0.040 s repaired, 0.094 s without


@pytest.mark.parametrize(
    ("body", "message"),
    [('[sweep]\nkeepalive = ["often"]\n', "keepalive 'often': --keepalive: off,"),
     ("[sweep]\nkeepalive = [1]\n", "keepalive must be a string")],
)
def test_bad_keepalive_axes_are_one_line_errors(tmp_path, capsys, body, message):
    from agent.cli import main

    spec = tmp_path / "spec.toml"
    spec.write_text(body)
    assert main(["sweep", str(PAPER), str(spec), "--out", str(tmp_path / "o")]) != 0
    err = capsys.readouterr().err.strip()
    assert message in err and str(spec) in err and "\n" not in err
