"""Agent files: a good one loads into frozen dataclasses; every mistake is one line naming
the file and the key."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from agent.runtime.config import add_override_options, apply_overrides, load_agent_config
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
    assert cfg.own_system_id == 203
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.vehicle_id = 4  # type: ignore[misc]


@pytest.mark.parametrize(
    "edit, message",
    [
        (("vehicle_id = 3", "vehicle_id = 3\ncolour = 1"), r"agent\.colour: unknown key"),
        (("vehicle_id = 3", 'vehicle_id = "3"'), r"agent\.vehicle_id: must be an integer"),
        (("vehicle_id = 3", "vehicle_id = 0"), r"agent\.vehicle_id: must be an integer"),
        (('"mission.toml"', '"nope.toml"'), r"agent\.mission: no such file"),
        (("udpin://127.0.0.1:14542", "127.0.0.1:14542"), r"agent\.mavsdk_url: .* not a MAVSDK"),
        (('mode = "peer"', 'mode = "router"'), r"zenoh\.mode: must be 'peer' or 'client'"),
        (('"tcp/127.0.0.1:7448"', '"127.0.0.1:7448"'), r"zenoh\.listen: .*must look like"),
        (("max_e_pf_m = 6.0", "max_e_pf_m = -1"), r"safety\.max_e_pf_m: must be a positive"),
        (("max_e_pf_m = 6.0", "max_epf = 1.0"), r"safety\.max_epf: unknown key"),
        (("[safety]", "[safty]"), r"\.safty: unknown key"),
        (("vehicle_id = 3\n", ""), r"agent\.vehicle_id: missing"),
        (
            ('mode = "peer"', 'mode = "peer"\ntls = { certificate = "x" }'),
            r"zenoh\.tls\.root_ca: missing",
        ),
        (("[agent]", "[agent"), r"not valid TOML"),
    ],
)
def test_each_mistake_names_file_and_key(agent_dir, edit, message):
    path = agent_dir / "agent.toml"
    path.write_text(GOOD.replace(*edit))
    with pytest.raises(ConfigError, match=message) as info:
        load_agent_config(path)
    assert str(info.value).startswith(str(path))
    assert "\n" not in str(info.value)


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


def test_missing_file_is_one_line_and_exit_code_2(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "agent.cli",
            "mission",
            "start",
            str(tmp_path / "none.toml"),
            "--connect",
            "tcp/127.0.0.1:1",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert "none.toml: cannot read mission file" in proc.stderr


CONFIGS = Path(__file__).parents[1] / "configs"


@pytest.mark.parametrize("path", sorted((CONFIGS / "sim").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_simulator_agent_files_load(path):
    cfg = load_agent_config(path)
    assert cfg.mavsdk_url == f"udpin://127.0.0.1:{14539 + cfg.vehicle_id}"
    assert Path(cfg.mission).name == "paper.toml"


@pytest.mark.parametrize("name", ["vehicle-udp.toml"])
def test_field_templates_want_the_key_where_a_vehicle_keeps_it(name):
    # The templates name files that exist only on a vehicle (never the repo's demo key).
    text = (CONFIGS / "field" / name).read_text()
    assert 'key_file = "/etc/cpf/mission.key"' in text and "DEMO" not in text
    with pytest.raises(ConfigError, match=r"agent\.key_file: no such file '/etc/cpf/mission\.key'"):
        load_agent_config(CONFIGS / "field" / name)
