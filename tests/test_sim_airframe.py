"""Named airframes and PX4's parameters: chosen by name, they change what the vehicle does."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from protocol.errors import ConfigError
from sim.airframe import AIRFRAMES, DEFAULT_AIRFRAME, airframe
from sim.config import fleet_from_doc
from sim.model import Setpoint
from sim.params import PX4_DEFAULTS, default_params, is_int
from sim.vehicle import LANDED_ON_GROUND, MAV_RESULT_ACCEPTED, Mode, Vehicle

DT = 1.0 / 250.0
REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "px4-reference"


def run(v: Vehicle, t: float, seconds: float, sp: Setpoint | None = None) -> float:
    for _ in range(int(round(seconds / DT))):
        if sp is not None:
            v.offboard_setpoint(t, sp)
        v.tick(t, DT)
        t += DT
    return t


def hovering(airframe_name: str | None = None, alt: float = 10.0) -> tuple[Vehicle, float]:
    v = Vehicle(airframe=airframe_name)
    v.arm(0.0)
    t = run(v, 0.0, 1.2)
    hold = Setpoint(pos_ned_m=(0.0, 0.0, -alt), yaw_rad=0.0)
    v.offboard_setpoint(t, hold)
    assert v.request_mode(Mode.OFFBOARD, t) == MAV_RESULT_ACCEPTED
    return v, run(v, t, 20.0, hold)


def top_speed(v: Vehicle, t: float, cmd_m_s: float = 12.0, seconds: float = 12.0) -> float:
    best = 0.0
    for _ in range(int(seconds / 0.1)):
        t = run(v, t, 0.1, Setpoint(vel_ned_m_s=(cmd_m_s, 0.0, 0.0), yaw_rad=0.0))
        best = max(best, v.state.vel_ned_m_s[0])
    return best


def test_every_parameter_px4_reported_is_served_with_its_type():
    if not (REFERENCE / "params.json").is_file():
        pytest.fail(f"PX4 reference recordings missing: expected {REFERENCE}/params.json")
    ref = json.loads((REFERENCE / "params.json").read_text())
    served = Vehicle().params
    for name, value in {**ref["params"], **ref["related"]}.items():
        assert name in served, name
        assert is_int(name) == isinstance(value, int), name
    assert "SYS_FAILURE_EN" in served and is_int("SYS_FAILURE_EN")
    assert Vehicle(sysid=7).params["MAV_SYS_ID"] == 7
    assert len(PX4_DEFAULTS) > 390


def test_the_default_airframe_is_px4s_sih_quad_and_unknown_names_are_one_line():
    assert DEFAULT_AIRFRAME == "px4-sih-quad" and Vehicle().airframe.name == DEFAULT_AIRFRAME
    assert default_params()["SIH_KDV"] == PX4_DEFAULTS["SIH_KDV"]
    with pytest.raises(ConfigError) as err:
        airframe("iris")
    assert "\n" not in str(err.value) and all(n in str(err.value) for n in AIRFRAMES)


def test_airframes_fly_differently():
    speeds = {name: top_speed(*hovering(name)) for name in AIRFRAMES}
    assert speeds["px4-sih-quad"] == pytest.approx(9.8, rel=0.05)  # PX4: drag vs 45° tilt
    assert speeds["lowdrag"] > 11.5  # the old airframe outruns PX4
    assert speeds["large-quad"] < speeds["px4-sih-quad"] - 1.0  # more drag per kg


def test_px4_parameters_set_at_run_time_change_the_flight():
    v, t = hovering()
    assert v.set_param("MPC_XY_VEL_MAX", 3.0)
    assert top_speed(v, t, 8.0, 6.0) <= 3.1
    v, t = hovering()
    assert v.set_param("SIH_KDV", 0.2)  # PX4's drag set low: the airframe runs away
    assert top_speed(v, t, 12.0, 12.0) > 11.0
    assert not v.set_param("NO_SUCH_PARAM", 1.0) and not v.set_param("SIH_KDV", math.nan)
    assert is_int("COM_OBL_RC_ACT") and not is_int("MPC_XY_P")


def test_a_descending_offboard_setpoint_lands_detects_and_disarms():
    v, t = hovering(alt=3.0)
    v.set_param("COM_DISARM_LAND", 1.0)
    t = run(v, t, 20.0, Setpoint(pos_ned_m=(0.0, 0.0, 0.5), yaw_rad=0.0))  # below the ground
    assert v.landed_state == LANDED_ON_GROUND and not v.armed
    assert any(s.text == "Landing detected" for s in v.status)


@pytest.mark.parametrize(
    ("doc", "want"),
    [
        ({"sim": {"airframe": "lowdrag"}, "vehicles": [{}, {"airframe": "large-quad"}]},
         ["lowdrag", "large-quad"]),
        ({"vehicles": [{}]}, ["px4-sih-quad"]),
    ],
)  # fmt: skip
def test_fleet_files_name_the_airframe_for_the_fleet_or_one_vehicle(doc, want):
    cfg = fleet_from_doc(doc, "f.toml")
    assert [cfg.airframe_of(v) for v in cfg.vehicles] == want


def test_an_unknown_airframe_in_a_fleet_file_is_one_line_naming_the_key():
    with pytest.raises(ConfigError) as err:
        fleet_from_doc({"vehicles": [{"airframe": "iris"}]}, "f.toml")
    assert str(err.value).startswith("f.toml: vehicles[0].airframe: unknown airframe 'iris'")


@pytest.fixture(scope="module")
def hovering_3m():
    return hovering(alt=3.0)


@pytest.mark.parametrize("value", [0.0, -5.0, 1e6])
def test_no_model_parameter_value_breaks_the_simulation(hovering_3m, value):
    import copy

    from sim.params import MODEL_PARAMS

    for name in sorted(MODEL_PARAMS):
        v, t = copy.deepcopy(hovering_3m)
        v.set_param(name, value)
        v.set_param("MPC_USE_HTE", 0)
        t = run(v, t, 1.0, Setpoint(pos_ned_m=(5.0, 0.0, -3.0)))
        s = v.state
        assert all(math.isfinite(c) for c in (*s.pos_ned_m, *s.vel_ned_m_s, *s.q)), name


def _cli(*argv: str):
    import argparse

    from sim import cli as sim_cli

    parser = argparse.ArgumentParser()
    sim_cli.configure(parser)
    return sim_cli.build_config(parser.parse_args(argv))


def test_cpf_sim_airframe_option_sets_every_vehicle_that_names_none(tmp_path):
    assert _cli("--vehicles", "2").airframe == "px4-sih-quad"
    cfg = _cli("--vehicles", "2", "--airframe", "large-quad")
    assert [cfg.airframe_of(v) for v in cfg.vehicles] == ["large-quad", "large-quad"]
    fleet = tmp_path / "f.toml"
    fleet.write_text('[[vehicles]]\n[[vehicles]]\nairframe = "lowdrag"\n')
    cfg = _cli("--fleet", str(fleet), "--airframe", "large-quad")
    assert [cfg.airframe_of(v) for v in cfg.vehicles] == ["large-quad", "lowdrag"]
    with pytest.raises(ConfigError) as err:
        _cli("--vehicles", "1", "--airframe", "iris")
    assert "\n" not in str(err.value) and "px4-sih-quad" in str(err.value)
