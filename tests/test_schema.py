"""The one schema loader (protocol.schema) and the writers built on it: a file kind declared on
its dataclass reads with one line per problem, and what cpf writes loads back equal."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.runtime.bus import TlsFiles, ZenohSettings
from agent.runtime.config import AgentConfig, SafetyLimits, format_agent_config, load_agent_config
from protocol.checks import ListOf, Number, OneOf, Table, Vector3
from protocol.errors import ConfigError
from protocol.frames import Geodetic, enu_to_geodetic
from protocol.homes import home_enu_m
from protocol.mission import load_mission
from protocol.schema import key, read_file, read_table, to_doc
from protocol.validate import Problems
from sim.config import (
    Fault,
    FleetConfig,
    VehicleSpec,
    Wind,
    format_fleet,
    load_fleet,
    mission_fleet,
)

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "missions" / "paper.toml"


@dataclass(frozen=True)
class Leg:
    speed_m_s: float = key(Number(0.0, 15.0, "m/s", open_lo=True))
    to_enu_m: tuple[float, float, float] = key(Vector3(1000.0), (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class Route:
    name: str = key(OneOf(("north", "south")), table="route")
    legs: tuple[Leg, ...] = key(ListOf(Leg, 1, 3, "1..3 [[legs]] tables"))
    first: Leg = key(Table(Leg), absent={"speed_m_s": 1.0})
    climb_m_s: float | None = key(Number(0.0, 3.0, "m/s"), None, table="route")


def read(doc: dict) -> tuple[Route | None, list[str]]:
    p = Problems("r.toml")
    values, ok = read_file(p, doc, Route)
    return (Route(**values) if ok else None), p.lines


def test_a_good_document_reads_with_its_defaults():
    route, lines = read({"route": {"name": "north"}, "legs": [{"speed_m_s": 2}]})
    assert lines == []
    assert route == Route("north", (Leg(2.0),), Leg(1.0), None)  # `absent` read as written


def test_every_problem_is_one_line_naming_file_and_key():
    route, lines = read({
        "route": {"name": "west", "climb": 1.0},
        "legs": [{"speed_m_s": 0}, {"speed_m_s": 3, "to_enu_m": [1, 2]}],
        "weather": {},
    })  # fmt: skip
    assert route is None
    assert lines == [
        "r.toml: weather: unknown table (allowed: route, legs, first)",
        "r.toml: route.climb: unknown key (allowed: name, climb_m_s)",
        "r.toml: route.name: expected one of north, south, got 'west'",
        "r.toml: legs[0].speed_m_s: must be within (0, 15] m/s, got 0.0",
        "r.toml: legs[1].to_enu_m: expected [x, y, z] in metres, got [1, 2]",
    ]


def test_missing_tables_and_keys_are_named():
    _, lines = read({"route": {}})
    assert lines == ["r.toml: route.name: missing", "r.toml: [[legs]]: missing table"]
    _, lines = read({"legs": [{}] * 4})
    assert lines == [
        "r.toml: [route]: missing table",
        "r.toml: legs: expected 1..3 [[legs]] tables, got 4 items",
    ]


def test_a_default_of_none_is_a_value_and_is_not_written():
    p = Problems("x.toml")
    values = read_table(p, "route", {"name": "south"}, Route, table="route")
    assert values == ({"name": "south", "climb_m_s": None}, True) and p.lines == []
    route = Route("south", (Leg(1.0),), Leg(1.0), None)
    zero = [0.0, 0.0, 0.0]
    assert to_doc(route) == {
        "route": {"name": "south"}, "legs": [{"speed_m_s": 1.0, "to_enu_m": zero}],
        "first": {"speed_m_s": 1.0, "to_enu_m": zero},
    }  # fmt: skip
    assert read(to_doc(route)) == (route, [])


def test_the_bounds_are_declared_on_the_fields():
    limit = {f.name: f.metadata["cpf"].check for f in dataclasses.fields(SafetyLimits)}
    assert (limit["watchdog_s"].hi, limit["max_e_pf_m"].hi) == (1.0, 100.0)  # PX4 COM_OF_LOSS_T
    gains = load_mission(PAPER).gains
    gains = {f.name: f.metadata["cpf"].check.hi for f in dataclasses.fields(gains)}
    assert gains == {"a": 100.0, "b": 100.0, "k_pf": 100.0, "eta": 1000.0}


def test_the_fleet_file_cpf_writes_loads_back_equal(tmp_path):
    mission = load_mission(PAPER)
    cfg = FleetConfig(
        mission_fleet(mission, (2, 4)), origin=mission.origin, seed=9, offboard_base_port=15000,
        gcs_port=15990,
        faults=(Fault("push", 2, 3.0, 0.5, force_ned_n=(1.0, 0.0, 0.0)),
                Fault("motor_failure", 4, 5.0)),
    )  # fmt: skip
    path = tmp_path / "fleet.toml"
    path.write_text(format_fleet(cfg, "written by a test"))
    assert load_fleet(path) == cfg
    # each vehicle stands where an offset from the origin to its home puts it, to the bit
    for v in load_fleet(path).vehicles:
        assert v.home == enu_to_geodetic(home_enu_m(mission, v.sysid), mission.origin)


def test_the_agent_file_cpf_writes_loads_back_equal(tmp_path):
    for name in ("m.toml", "k.key", "ca.pem", "v.pem", "v-key.pem"):
        (tmp_path / name).write_text("x")
    cfg = AgentConfig(
        path="agent.toml", vehicle_id=3, mission=str(tmp_path / "m.toml"),
        mavsdk_url="udpin://127.0.0.1:14542", log_dir=str(tmp_path / "out"),
        key_file=str(tmp_path / "k.key"),
        zenoh=ZenohSettings("client", connect=("tls/127.0.0.1:7447",), tls=TlsFiles(
            str(tmp_path / "ca.pem"), str(tmp_path / "v.pem"), str(tmp_path / "v-key.pem"))),
        safety=SafetyLimits(max_e_pf_m=6.0),
    )  # fmt: skip
    path = tmp_path / "agent.toml"
    text = format_agent_config(cfg, 'Written by "a test"')
    assert text.startswith('# Written by "a test"\n') and "[flight]" not in text  # defaults
    path.write_text(text)
    assert dataclasses.replace(load_agent_config(path), path="agent.toml") == cfg
    path.write_text(text + "[flight]\nyaw_deg = 90\n")  # what a run appends stays valid TOML
    assert load_agent_config(path).flight.yaw_deg == 90.0


def test_a_bad_default_file_value_is_still_reported(tmp_path):
    path = tmp_path / "f.toml"
    path.write_text("[sim]\nwind = { gust_tau_s = 0.0 }\n[[vehicles]]\n")
    with pytest.raises(ConfigError) as info:
        load_fleet(path)
    assert str(info.value) == f"{path}: sim.wind.gust_tau_s: must be within [0.05, 600] s, got 0.0"


coord = st.floats(-1e3, 1e3)


def vec(limit: float):
    c = st.floats(-limit, limit)
    return st.tuples(c, c, c)


@st.composite
def fleets(draw):
    sysids = draw(st.lists(st.integers(1, 254), min_size=1, max_size=5, unique=True))
    origin = Geodetic(draw(st.floats(-89, 89)), draw(st.floats(-179, 179)),
                      draw(st.floats(-400, 8000)))  # fmt: skip
    vehicles = tuple(
        VehicleSpec(s, enu_to_geodetic(np.array([draw(coord), draw(coord), 0.0]), origin),
                    draw(st.floats(-360, 360)), draw(st.none() | st.sampled_from(["lowdrag"])))
        for s in sysids
    )  # fmt: skip
    faults = tuple(
        draw(st.sampled_from([
            Fault("push", s, draw(st.floats(0, 100)), 0.5, force_ned_n=draw(vec(200))),
            Fault("gps_noise", s, draw(st.floats(0, 100)), 2.0, sigma_m=draw(st.floats(0, 50))),
            Fault("motor_failure", s, draw(st.floats(0, 100)), motor=draw(st.integers(0, 4))),
        ]))
        for s in draw(st.lists(st.sampled_from(sysids), max_size=3))
    )  # fmt: skip
    return FleetConfig(
        vehicles, origin=origin, seed=draw(st.integers(0, 2**31 - 1)),
        physics_rate_hz=draw(st.floats(50, 2000)), send_to=draw(st.none() | st.just("10.0.0.7")),
        gcs_local_base_port=draw(st.none() | st.integers(1, 60000)), faults=faults,
        wind=Wind(draw(vec(30)), draw(st.floats(0, 20))),
    )  # fmt: skip


@settings(max_examples=60, deadline=None, derandomize=True)
@given(fleets())
def test_any_fleet_written_loads_back_equal(tmp_path_factory, cfg):
    path = tmp_path_factory.mktemp("fleet") / "fleet.toml"
    path.write_text(format_fleet(cfg))
    assert load_fleet(path) == cfg
