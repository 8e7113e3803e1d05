"""`pip install cpf` without extras: the companion computer's commands work without scipy,
matplotlib and pymavlink, and the commands that need them name the extra to install.

The blocked imports stand in for a lean install (scripts/bench-install measures a real one)."""

import json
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


# Several commands, one after the other, in one lean interpreter (each as its own `cpf` run
# would give its exit code and output): an interpreter start each cost more than the commands.
# An argv ["import", MODULE, ...] imports those modules instead (exit code 1 and the error if
# one cannot be).
MANY = BLOCK.split("sys.exit(")[0] + """
import contextlib, importlib, io, json, traceback
done = []
for argv in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            if argv[0] == "import":
                code = 0
                try:
                    for name in argv[1:]:
                        importlib.import_module(name)
                except ImportError:
                    code = 1
                    traceback.print_exc()
            else:
                code = main(argv)
        except SystemExit as exc:
            code = exc.code
    done.append([code, out.getvalue(), err.getvalue()])
print(json.dumps(done))
"""


def lean_each(argvs: list[list[str]]) -> list[subprocess.CompletedProcess]:
    """`cpf ARGV` for each of `argvs` in turn, in one interpreter with the extras blocked."""
    proc = subprocess.run([sys.executable, "-c", MANY, json.dumps(argvs)], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout)
    return [subprocess.CompletedProcess(argv, code, out, err)
            for argv, (code, out, err) in zip(argvs, results, strict=True)]  # fmt: skip


FIELD_COMMANDS = ["agent", "router", "mission", "check", "report"]
NEEDS_AN_EXTRA = [
    (["sim", "--help"], "sim"),
    (["plan", "configs/plans/paper.toml", "--out", "{tmp}/x.toml"], "plan"),
]
FIVE = str(ROOT / "tests" / "missions" / "five.toml")


@pytest.fixture(scope="module")
def lean(tmp_path_factory) -> dict[str, list[subprocess.CompletedProcess]]:
    """Every command of this file's tests in one lean interpreter (one start, not four), in
    the order the tests read them; {test: its commands' results}."""
    tmp = tmp_path_factory.mktemp("lean")
    groups = {  # the imports first, as in an interpreter of their own
        "runtime": [["import", "agent.runtime.agent", "agent.runtime.bus", "agent.runtime.vehicle",
                     "agent.runtime.cli"]],  # fmt: skip
        "field": [[c, "--help"] for c in FIELD_COMMANDS]
        + [["check", "configs/missions/paper.toml"]],
        "extra": [[a.replace("{tmp}", str(tmp)) for a in args] for args, _ in NEEDS_AN_EXTRA],
        "report": [["simulate", FIVE, "--out", str(tmp / "run"), "--no-figures"],
                   ["report", FIVE, str(tmp / "run"), "--no-figures"],
                   ["report", FIVE, str(tmp / "run")]],  # fmt: skip
    }
    done = iter(lean_each([argv for argvs in groups.values() for argv in argvs]))
    return {name: [next(done) for _ in argvs] for name, argvs in groups.items()}


def test_field_commands_need_no_extra_and_check_validates_a_mission(lean):
    *helps, check = lean["field"]
    for command, done in zip(FIELD_COMMANDS, helps, strict=True):
        assert done.returncode == 0, (command, done.stderr)
        assert "usage: cpf" in done.stdout, command
    assert check.returncode == 0, check.stderr


def test_the_agent_runtime_imports_without_extras(lean):
    (done,) = lean["runtime"]
    assert done.returncode == 0, done.stderr


def test_a_command_that_needs_an_extra_says_which(lean):
    for (args, extra), done in zip(NEEDS_AN_EXTRA, lean["extra"], strict=True):
        assert done.returncode == 2, args
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and f"pip install 'cpf[{extra}]'" in lines[0], done.stderr
        assert "Traceback" not in done.stderr


def test_the_base_install_is_the_companion_computers_set():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {d.split(">")[0].split("<")[0].split("=")[0] for d in project["dependencies"]}
    assert names == {"numpy", "mavsdk", "eclipse-zenoh", "tomli-w"}
    extras = project["optional-dependencies"]
    assert {"sim", "plan", "report", "all"} <= set(extras)


def test_simulate_and_report_without_figures_on_a_lean_install(lean):
    simulated, reported, figures = lean["report"]
    assert simulated.returncode == 0, simulated.stderr
    assert reported.returncode == 0, reported.stderr
    assert "arrival mean" in reported.stdout
    assert figures.returncode == 2 and "pip install 'cpf[report]'" in figures.stderr
