"""Authenticated by default: an agent without a key refuses to start unless --insecure, which
is for a simulator on loopback only; the shipped SITL agent files name the demo key that
`cpf mission start --key-file configs/keys/...` signs with (that they agree out of the box, in
a real flight, is tests/test_agent_e2e.py::test_shipped_sitl_agent_file_takes_the_readme_start)."""

from __future__ import annotations

import subprocess
from dataclasses import replace
from pathlib import Path

import pytest
from agent_util import cpf_here

from agent.fleet import agent_file
from agent.runtime.bus import ZenohSettings
from agent.runtime.cli import check_authentication
from agent.runtime.config import load_agent_config
from protocol.errors import ConfigError

ROOT = Path(__file__).parents[1]
PAIR = Path(__file__).parent / "missions" / "pair.toml"
DEMO_KEY = ROOT / "configs" / "keys" / "DEMO-INSECURE-sim-only.key"
SHIPPED = sorted((ROOT / "configs" / "sim").glob("*.toml"))


def _agent_file(tmp_path: Path, url: str = "udpin://127.0.0.1:1", extra: str = "") -> Path:
    path = tmp_path / "agent.toml"
    path.write_text(
        f'[agent]\nvehicle_id = 1\nmission = "{PAIR}"\nmavsdk_url = "{url}"\n'
        f'log_dir = "{tmp_path}"\n{extra}'
    )
    return path


def _agent(*args: str) -> subprocess.CompletedProcess:
    """`cpf agent ARGS`, refused before it connects: run in this process."""
    return cpf_here("agent", *args)


def test_an_agent_without_a_key_refuses_to_start(tmp_path):
    proc = _agent("--config", str(_agent_file(tmp_path)))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "agent.key_file: missing" in lines[0] and "--insecure" in lines[0]
    assert not list(tmp_path.glob("events-*.jsonl"))  # it never got as far as connecting


@pytest.mark.parametrize(
    ("url", "zenoh", "needle"),
    [
        ("serial:///dev/ttyACM0:921600", "", "not a loopback UDP address"),
        ("udpin://0.0.0.0:14540", "", "not a loopback UDP address"),
        ("udp://:14540", "", "not a loopback UDP address"),
        ("udpin://127.0.0.1:14540", '[zenoh]\nconnect = ["tcp/192.168.10.1:7447"]\n', "192.168"),
        ("udpin://127.0.0.1:14540", "[zenoh]\nmulticast_scouting = true\n", "scouting"),
    ],
)
def test_insecure_is_refused_unless_everything_is_on_loopback(tmp_path, url, zenoh, needle):
    proc = _agent("--config", str(_agent_file(tmp_path, url, zenoh)), "--insecure")
    assert proc.returncode == 2
    assert needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_insecure_is_accepted_for_a_loopback_simulator_and_refused_beside_a_key(tmp_path):
    cfg = load_agent_config(_agent_file(tmp_path, "udpin://127.0.0.1:24540"))
    local = ZenohSettings("client", (), ("tcp/127.0.0.1:7447",))
    check_authentication(replace(cfg, zenoh=local), insecure=True)  # no error
    check_authentication(replace(cfg, key_file=str(DEMO_KEY)), insecure=False)
    with pytest.raises(ConfigError, match="drop --insecure"):
        check_authentication(replace(cfg, key_file=str(DEMO_KEY)), insecure=True)


@pytest.mark.parametrize("path", SHIPPED + sorted((ROOT / "configs" / "field").glob("*.toml")),
                         ids=lambda p: p.name)  # fmt: skip
def test_every_shipped_agent_file_names_a_key(path):
    text = path.read_text()
    assert "\nkey_file = " in text
    if path.parent.name == "sim":
        assert Path(load_agent_config(path).key_file) == DEMO_KEY.resolve()


def test_agent_help_explains_insecure():
    # the refusal's advice can be followed: `cpf agent --help` lists --insecure and its limit
    proc = _agent("--help")
    assert "--insecure" in proc.stdout and "loopback" in proc.stdout


def test_the_agent_files_cpf_fleet_writes_pass_the_check_with_and_without_a_key(tmp_path):
    # --no-auth: no key_file, and `cpf fleet` adds --insecure, which its loopback setup allows
    for key, insecure in ((None, True), (DEMO_KEY, False)):
        path = tmp_path / f"agent-{insecure}.toml"
        path.write_text(agent_file(PAIR, 1, 24540, "tcp/127.0.0.1:24547", key, tmp_path))
        check_authentication(load_agent_config(path), insecure=insecure)
    with pytest.raises(ConfigError, match="agent.key_file: missing"):
        check_authentication(load_agent_config(tmp_path / "agent-True.toml"), insecure=False)
