"""The headless fleet stepped all at once flies what the vehicle-by-vehicle reference flies."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from headless_reference import run_fleet_per_vehicle

from agent.commands.simulate import apply_overrides
from agent.core.keepalive import DEFAULT_KEEPALIVE, KEEPALIVE_OFF, KeepaliveSchedule
from agent.headless import run_fleet
from protocol.mission import load_mission

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"


def _columns(path: Path) -> tuple[str, np.ndarray]:
    """A complete flight log's header line and its rows as floats (numpy's C parser: a paper
    run's log, 1000 rows of 40 columns, costs half what `read_flight_log`'s float() per cell
    does, and this file compares 90 of them)."""
    text = path.read_text()
    return text.split("\n", 1)[0], np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def assert_same_logs(mission, a: Path, b: Path) -> None:
    """Every vehicle's flight log in `a` is the one in `b`: the same header, the same number
    of rows (over 100), every column equal to 1e-9. Files with the same bytes are that at
    once (a batch's runs and the same runs alone write the same bytes); others are read."""
    for i in mission.ids:
        path_a, path_b = a / f"flight-{i}.csv", b / f"flight-{i}.csv"
        if path_a.read_bytes() == path_b.read_bytes():
            assert path_a.read_text().count("\n") - 1 > 100  # rows after the header
            continue
        (head_a, la), (head_b, lb) = _columns(path_a), _columns(path_b)
        assert head_a == head_b
        assert la.shape == lb.shape and la.shape[0] > 100
        for k, c in enumerate(head_a.split(",")):
            np.testing.assert_allclose(la[:, k], lb[:, k], rtol=0, atol=1e-9,
                                       err_msg=f"{i} {c}")  # fmt: skip


def assert_identical_logs(a: dict, b: dict) -> None:
    """Flight logs in memory ({id: FlightLog}) alike bit for bit: the same vehicles, columns,
    dtypes and values, each over 100 rows (what `write_flight_logs` writes in the same bytes,
    a function of these alone; tests/test_headless_logtext.py holds it to the writer)."""
    assert list(a) == list(b)
    for vid, log in a.items():
        cols, other = log.columns, b[vid].columns
        assert list(cols) == list(other), vid
        for c, x in cols.items():
            x, y = np.asarray(x), np.asarray(other[c])
            assert x.dtype == y.dtype and x.shape == y.shape and x.shape[0] > 100, (vid, c)
            assert x.tobytes() == y.tobytes(), (vid, c)


@pytest.mark.parametrize(
    ("trigger", "loss", "delay_s", "rest"),
    [("event", 0.0, 0.0, False), ("event", 0.3, 0.06, False), ("periodic", 0.1, 0.0, True)],
)
def test_vectorised_fleet_writes_the_per_vehicle_logs(tmp_path, trigger, loss, delay_s, rest):
    from agent.runtime.config import FlightTuning

    mission = apply_overrides(load_mission(PAPER), trigger, None)
    if rest:  # start from the hover, with uneven offsets
        mission = dataclasses.replace(mission, vehicles=tuple(
            dataclasses.replace(v, initial_offset_enu_m=(0.0, 2.0 * v.id - 5.0, 0.0))
            for v in mission.vehicles))  # fmt: skip
    tuning = FlightTuning(run_up_accel_m_s2=0.0) if rest else FlightTuning()
    kw = dict(loss=loss, delay_s=delay_s, seed=7, tuning=tuning)
    vec = run_fleet(mission, tmp_path / "vec", **kw)
    ref = run_fleet_per_vehicle(mission, tmp_path / "ref", **kw)
    assert (vec.messages_sent, vec.messages_lost) == (ref.messages_sent, ref.messages_lost)
    assert vec.keepalives_sent == ref.keepalives_sent
    assert (vec.keepalives_sent > 0) == (trigger == "event")  # a broadcast repeats nothing
    assert vec.sim_time_s == ref.sim_time_s
    if loss:
        assert vec.messages_lost > 0
    assert_same_logs(mission, tmp_path / "vec", tmp_path / "ref")


@pytest.mark.parametrize(("loss", "keepalive"), [(0.6, None), (0.3, KEEPALIVE_OFF)])
def test_vectorised_fleet_repeats_and_repairs_as_the_per_vehicle_fleet(tmp_path, loss, keepalive):
    """At 60 % loss the receivers see losses and repeat densely: the same keepalives, the same
    repairs, the same logs; with keepalives off neither sends any."""
    mission = load_mission(PAPER)
    kw = dict(loss=loss, seed=3)
    if keepalive is not None:
        kw["keepalive"] = keepalive
    vec = run_fleet(mission, tmp_path / "vec", **kw)
    ref = run_fleet_per_vehicle(mission, tmp_path / "ref", **kw)
    assert (vec.messages_sent, vec.messages_lost, vec.keepalives_sent) == (
        ref.messages_sent, ref.messages_lost, ref.keepalives_sent)  # fmt: skip
    if keepalive is None:  # far more than the sparse schedule's 22 without loss
        assert vec.keepalives_sent > 100
    else:
        assert vec.keepalives_sent == 0
    assert_same_logs(mission, tmp_path / "vec", tmp_path / "ref")


def test_a_batch_of_fleets_flies_each_exactly_as_alone():
    """Different thresholds, trigger kinds, gains, offsets and buses side by side in one
    vectorised fleet: every run's logs, messages and end are those of the run alone (the
    logs compared in memory, bit for bit: the same logs are written in the same bytes)."""
    from agent.headless import run_batch

    base = load_mission(PAPER)
    trig = base.trigger
    missions = [
        base,
        dataclasses.replace(base, trigger=dataclasses.replace(trig, kind="periodic")),
        dataclasses.replace(base, trigger=dataclasses.replace(trig, c1=0.1, c2=0.2, c3=0.5),
                            gains=dataclasses.replace(base.gains, a=2.0, b=6.0, k_pf=0.8)),
        dataclasses.replace(base, vehicles=tuple(
            dataclasses.replace(v, initial_offset_enu_m=(1.0, -3.0 * v.id + 8.0, 0.0))
            for v in base.vehicles)),
    ]  # fmt: skip
    buses = [(0.0, 0.0, 0), (0.2, 0.0, 3), (0.3, 0.06, 4), (0.1, 0.02, 9)]
    kas = [DEFAULT_KEEPALIVE, KEEPALIVE_OFF, KeepaliveSchedule.fixed(0.5, 2.0),
           DEFAULT_KEEPALIVE]  # fmt: skip
    batch = run_batch(missions, buses, keepalives=kas)
    for r, (m, (loss, delay, seed)) in enumerate(zip(missions, buses, strict=True)):
        alone = run_fleet(m, None, loss=loss, delay_s=delay, seed=seed, keepalive=kas[r],
                          keep_logs=True)  # fmt: skip
        assert (batch[r].messages_sent, batch[r].messages_lost, batch[r].sim_time_s,
                batch[r].keepalives_sent) == (alone.messages_sent, alone.messages_lost,
                                              alone.sim_time_s, alone.keepalives_sent)  # fmt: skip
        assert batch[r].logs is not None and alone.logs is not None
        assert list(batch[r].logs) == list(m.ids)
        assert_identical_logs(batch[r].logs, alone.logs)
    assert len({b.messages_sent for b in batch}) == 4
    assert batch[1].keepalives_sent == 0 and len({b.keepalives_sent for b in batch}) == 4
