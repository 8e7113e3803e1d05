"""`pip install cpf` without extras: the companion computer's commands work without scipy,
matplotlib and pymavlink, and the commands that need them name the extra to install.

The blocked imports stand in for a lean install (scripts/bench-install measures a real one)."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCK = """
import importlib.abc, sys
class Lean(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('scipy', 'matplotlib', 'pymavlink'):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, Lean())
from agent.cli import main
sys.exit(main(sys.argv[1:]))
"""


def lean(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", BLOCK, *args], capture_output=True, text=True, cwd=ROOT, timeout=60
    )


@pytest.mark.parametrize("command", ["agent", "router", "mission", "check", "report"])
def test_field_commands_need_no_extra(command):
    done = lean(command, "--help")
    assert done.returncode == 0, done.stderr
    assert "usage: cpf" in done.stdout


def test_check_validates_a_mission_on_a_lean_install():
    done = lean("check", "configs/missions/paper.toml")
    assert done.returncode == 0, done.stderr


def test_the_agent_runtime_imports_without_extras():
    code = BLOCK.split("from agent.cli")[0] + (
        "import agent.runtime.agent, agent.runtime.bus, agent.runtime.vehicle, agent.runtime.cli"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize(
    ("args", "extra"),
    [
        (["sim", "--help"], "sim"),
        (["plan", "configs/plans/paper.toml", "--out", "{tmp}/x.toml"], "plan"),
    ],
)
def test_a_command_that_needs_an_extra_says_which(args, extra, tmp_path):
    done = lean(*(a.format(tmp=tmp_path) for a in args))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"pip install 'cpf[{extra}]'" in lines[0], done.stderr
    assert "Traceback" not in done.stderr


def test_the_base_install_is_the_companion_computers_set():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {d.split(">")[0].split("<")[0].split("=")[0] for d in project["dependencies"]}
    assert names == {"numpy", "mavsdk", "eclipse-zenoh", "tomli-w"}
    extras = project["optional-dependencies"]
    assert {"sim", "plan", "report", "all"} <= set(extras)


def test_simulate_and_report_without_figures_on_a_lean_install(tmp_path):
    mission = str(ROOT / "tests" / "missions" / "five.toml")
    done = lean("simulate", mission, "--out", str(tmp_path), "--no-figures")
    assert done.returncode == 0, done.stderr
    done = lean("report", mission, str(tmp_path), "--no-figures")
    assert done.returncode == 0, done.stderr
    assert "arrival mean" in done.stdout
    figures = lean("report", mission, str(tmp_path))
    assert figures.returncode == 2 and "pip install 'cpf[report]'" in figures.stderr
