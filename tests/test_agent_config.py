"""Agent files: a good one loads into frozen dataclasses; every mistake is one line naming
the file and the key."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest
from agent_util import cpf_here

from agent.runtime.config import (
    FlightTuning,
    add_override_options,
    apply_overrides,
    load_agent_config,
)
from protocol.errors import ConfigError

GOOD = """
[agent]
vehicle_id = 3
mission = "mission.toml"
mavsdk_url = "udpin://127.0.0.1:14542"
key_file = "fleet.key"
log_dir = "logs"

[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:7448"]
connect = ["tcp/127.0.0.1:7447"]

[safety]
max_e_pf_m = 6.0
link_loss_timeout_s = 1.0
"""


@pytest.fixture
def agent_dir(tmp_path: Path) -> Path:
    (tmp_path / "mission.toml").write_text('[mission]\nname = "t"\n')
    (tmp_path / "fleet.key").write_text("00" * 16)
    (tmp_path / "agent.toml").write_text(GOOD)
    return tmp_path


def test_good_file_loads_with_paths_relative_to_it(agent_dir):
    cfg = load_agent_config(agent_dir / "agent.toml")
    assert cfg.vehicle_id == 3
    assert cfg.mission == str(agent_dir / "mission.toml")
    assert cfg.key_file == str(agent_dir / "fleet.key")
    assert cfg.log_dir == str(agent_dir / "logs")
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7448",)
    assert cfg.safety.max_e_pf_m == 6.0 and cfg.safety.link_loss_timeout_s == 1.0
    least = agent_dir / "least.toml"  # the bound is inclusive
    least.write_text(GOOD.replace("link_loss_timeout_s = 1.0", "link_loss_timeout_s = 0.1"))
    assert load_agent_config(least).safety.link_loss_timeout_s == 0.1
    assert cfg.own_system_id == 203
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.vehicle_id = 4  # type: ignore[misc]


@pytest.mark.parametrize(
    "edit, message",
    [
        (("vehicle_id = 3", "vehicle_id = 3\ncolour = 1"), r"agent\.colour: unknown key"),
        (("vehicle_id = 3", 'vehicle_id = "3"'), r"agent\.vehicle_id: expected a whole number"),
        (("vehicle_id = 3", "vehicle_id = 0"), r"agent\.vehicle_id: must be within \[1, 250\]"),
        (('"mission.toml"', '"nope.toml"'), r"agent\.mission: no such file"),
        (("udpin://127.0.0.1:14542", "127.0.0.1:14542"), r"agent\.mavsdk_url: .* not a MAVSDK"),
        (('mode = "peer"', 'mode = "router"'), r"zenoh\.mode: must be 'peer' or 'client'"),
        (('"tcp/127.0.0.1:7448"', '"127.0.0.1:7448"'), r"zenoh\.listen: .*must look like"),
        (("max_e_pf_m = 6.0", "max_e_pf_m = -1"), r"safety\.max_e_pf_m: must be more than 0"),
        (("max_e_pf_m = 6.0", "max_epf = 1.0"), r"safety\.max_epf: unknown key"),
        (("[safety]", "[safty]"), r"agent\.toml: safty: unknown key"),
        (("vehicle_id = 3\n", ""), r"agent\.vehicle_id: missing"),
        (("[agent]", "[agent"), r"not valid TOML"),
        (("max_e_pf_m = 6.0", "max_e_pf_m = 1000.0"), r"max_e_pf_m: must be .* at most 100,"),
        (("max_e_pf_m = 6.0", "watchdog_s = 5.0"), r"safety\.watchdog_s: .* at most 1,"),
        (("link_loss_timeout_s = 1.0", "link_loss_timeout_s = 60"), r"_timeout_s: .*at most 3,"),
        (("link_loss_timeout_s = 1.0", "link_loss_timeout_s = 0.05"), r"_s: .*at least 0\.1"),
        (("max_e_pf_m = 6.0", "geofence_radius_m = 1e9"), r"geofence_radius_m: .*at most"),
        (
            ("max_e_pf_m = 6.0", "min_altitude_m = 8.0\ntakeoff_altitude_m = 5.0"),
            r"safety\.takeoff_altitude_m: 5 m is below safety\.min_altitude_m = 8 m",
        ),
        (
            ("[safety]", "[flight]\npf_integral_band_m = 7.0\n[safety]"),
            r"flight\.pf_integral_band_m: 7 m must be below safety\.max_e_pf_m = 6 m",
        ),
        (("[safety]", "[flight]\nyaw_deg = nan\n[safety]"), r"flight\.yaw_deg: .*finite"),
    ],
)
def test_each_mistake_names_file_and_key(agent_dir, edit, message):
    path = agent_dir / "agent.toml"
    path.write_text(GOOD.replace(*edit))
    with pytest.raises(ConfigError, match=message) as info:
        load_agent_config(path)
    assert str(info.value).startswith(str(path))
    assert "\n" not in str(info.value)


def test_every_problem_of_a_file_is_reported_one_line_each(agent_dir):
    path = agent_dir / "agent.toml"
    text = (
        GOOD.replace("vehicle_id = 3", "vehicle_id = 300")
        .replace('"mission.toml"', '"../missions/nope.toml"')
        .replace("[safety]", '[flight]\nyaw_deg = "north"\nstaging_sped_m_s = 2.0\n[safety]')
        .replace("max_e_pf_m = 6.0", "max_e_pf_m = 0\nwatchdog_s = 2.0")
        .replace('mode = "peer"', 'mode = "peer"\ntls = { certificate = "x" }')
    )
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_agent_config(path)
    lines = str(info.value).splitlines()
    nope = (agent_dir / ".." / "missions" / "nope.toml").resolve()
    assert lines == [
        f"{path}: agent.vehicle_id: must be within [1, 250], got 300",
        f"{path}: agent.mission: no such file {str(nope)!r}",
        f"{path}: zenoh.tls.root_ca: missing",
        f"{path}: zenoh.tls: give both certificate and private_key, or neither",
        f"{path}: zenoh.tls.certificate: no such file {str(agent_dir / 'x')!r}",
        f"{path}: safety.max_e_pf_m: must be more than 0 and at most 100, got 0.0",
        f"{path}: safety.watchdog_s: must be more than 0 and at most 1, got 2.0",
        f"{path}: flight.staging_sped_m_s: unknown key (allowed: "
        + ", ".join(f.name for f in dataclasses.fields(FlightTuning))
        + ")",
        f"{path}: flight.yaw_deg: expected a number, got str 'north'",
    ]


@pytest.mark.parametrize("yaw, expected", [(-90, -90.0), (270.0, -90.0), (180, -180.0), (0, 0.0)])
def test_any_finite_yaw_is_accepted_and_normalised(agent_dir, yaw, expected):
    path = agent_dir / "agent.toml"
    path.write_text(GOOD.replace("[safety]", f"[flight]\nyaw_deg = {yaw}\n[safety]"))
    assert load_agent_config(path).flight.yaw_deg == expected


def test_limits_at_their_bounds_are_accepted(agent_dir):
    path = agent_dir / "agent.toml"
    path.write_text(
        GOOD.replace("max_e_pf_m = 6.0", "max_e_pf_m = 100.0\nwatchdog_s = 1.0")
        + "min_altitude_m = 5.0\ntakeoff_altitude_m = 5.0\n"
    )
    safety = load_agent_config(path).safety
    assert (safety.max_e_pf_m, safety.watchdog_s, safety.takeoff_altitude_m) == (100, 1, 5)


def test_command_line_overrides(agent_dir):
    parser = argparse.ArgumentParser()
    add_override_options(parser)
    args = parser.parse_args(
        [
            "--vehicle-id",
            "5",
            "--mavsdk-url",
            "udpin://127.0.0.1:20001",
            "--connect",
            "tcp/127.0.0.1:9000",
            "--zenoh-mode",
            "client",
        ]
    )
    cfg = apply_overrides(load_agent_config(agent_dir / "agent.toml"), args)
    assert cfg.vehicle_id == 5 and cfg.mavsdk_url == "udpin://127.0.0.1:20001"
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:9000",) and cfg.zenoh.mode == "client"
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7448",)
    bad = parser.parse_args(["--mavsdk-url", "nonsense"])
    with pytest.raises(ConfigError, match="command line: --mavsdk-url"):
        apply_overrides(cfg, bad)


def test_a_client_without_a_router_is_refused_on_the_command_line_too(agent_dir):
    path = agent_dir / "agent.toml"
    path.write_text(GOOD.replace('connect = ["tcp/127.0.0.1:7447"]\n', ""))
    parser = argparse.ArgumentParser()
    add_override_options(parser)
    cfg = load_agent_config(path)
    with pytest.raises(ConfigError) as info:
        apply_overrides(cfg, parser.parse_args(["--zenoh-mode", "client"]))
    assert str(info.value) == (
        "command line: --zenoh-mode: a client needs at least one router endpoint: give "
        f"--connect ENDPOINT (or zenoh.connect in {path})"
    )
    args = parser.parse_args(["--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:9"])
    assert apply_overrides(cfg, args).zenoh.connect == ("tcp/127.0.0.1:9",)
    both = parser.parse_args(["--vehicle-id", "0", "--mavsdk-url", "x", "--listen", "y"])
    with pytest.raises(ConfigError) as info:
        apply_overrides(cfg, both)
    assert [line.split(":")[1] for line in str(info.value).splitlines()] == [
        " --vehicle-id",
        " --mavsdk-url",
        " --listen",
    ]


def test_missing_file_is_one_line_and_exit_code_2(tmp_path):
    proc = cpf_here("mission", "start", str(tmp_path / "none.toml"), "--connect",
                    "tcp/127.0.0.1:1")  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert "none.toml: cannot read mission file" in proc.stderr


@pytest.mark.parametrize("steps", ["20", "-1", "ten"])
def test_a_priority_out_of_range_says_the_range_before_anything_starts(tmp_path, steps):
    proc = cpf_here("agent", "--config", str(tmp_path / "none.toml"), "--nice", steps)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == (
        f"cpf agent: error: argument --nice: expected a whole number from 0 to 19, got {steps!r}"
    )


CONFIGS = Path(__file__).parents[1] / "configs"


@pytest.mark.parametrize("path", sorted((CONFIGS / "sim").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_simulator_agent_files_load(path):
    cfg = load_agent_config(path)
    assert cfg.mavsdk_url == f"udpin://127.0.0.1:{14539 + cfg.vehicle_id}"
    assert Path(cfg.mission).name == "paper.toml"


@pytest.mark.parametrize("name", ["vehicle.toml", "vehicle-udp.toml"])
def test_field_templates_want_the_key_where_a_vehicle_keeps_it(name):
    # The templates name files that exist only on a vehicle (never the repo's demo key).
    text = (CONFIGS / "field" / name).read_text()
    assert 'key_file = "/etc/cpf/mission.key"' in text and "DEMO" not in text
    with pytest.raises(ConfigError, match=r"agent\.key_file: no such file '/etc/cpf/mission\.key'"):
        load_agent_config(CONFIGS / "field" / name)


def test_every_safety_and_flight_number_has_bounds():
    from agent.runtime.config import FLIGHT_BOUNDS, SAFETY_BOUNDS, SafetyLimits

    safety = {f.name for f in dataclasses.fields(SafetyLimits)}
    assert set(SAFETY_BOUNDS) | {"offboard_loss"} == safety  # a choice of words, not a number
    assert set(FLIGHT_BOUNDS) | {"yaw_deg"} == {f.name for f in dataclasses.fields(FlightTuning)}
