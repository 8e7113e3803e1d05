"""`pip install cpf` without extras: the companion computer's commands work without scipy,
matplotlib and pymavlink, and the commands that need them name the extra to install.

The blocked imports stand in for a lean install (scripts/bench-install measures a real one)."""

import json
import subprocess
import sys
import tomllib
from pathlib import Path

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
MANY = BLOCK.split("sys.exit(")[0] + """
import contextlib, io, json
done = []
for argv in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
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


def test_field_commands_need_no_extra_and_check_validates_a_mission():
    commands = ["agent", "router", "mission", "check", "report"]
    *helps, check = lean_each([[c, "--help"] for c in commands]
                              + [["check", "configs/missions/paper.toml"]])  # fmt: skip
    for command, done in zip(commands, helps, strict=True):
        assert done.returncode == 0, (command, done.stderr)
        assert "usage: cpf" in done.stdout, command
    assert check.returncode == 0, check.stderr


def test_the_agent_runtime_imports_without_extras():
    code = BLOCK.split("from agent.cli")[0] + (
        "import agent.runtime.agent, agent.runtime.bus, agent.runtime.vehicle, agent.runtime.cli"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr


def test_a_command_that_needs_an_extra_says_which(tmp_path):
    cases = [(["sim", "--help"], "sim"),
             (["plan", "configs/plans/paper.toml", "--out", f"{tmp_path}/x.toml"], "plan")]
    for (args, extra), done in zip(cases, lean_each([a for a, _ in cases]), strict=True):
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


def test_simulate_and_report_without_figures_on_a_lean_install(tmp_path):
    mission = str(ROOT / "tests" / "missions" / "five.toml")
    simulated, reported, figures = lean_each([
        ["simulate", mission, "--out", str(tmp_path), "--no-figures"],
        ["report", mission, str(tmp_path), "--no-figures"],
        ["report", mission, str(tmp_path)],
    ])  # fmt: skip
    assert simulated.returncode == 0, simulated.stderr
    assert reported.returncode == 0, reported.stderr
    assert "arrival mean" in reported.stdout
    assert figures.returncode == 2 and "pip install 'cpf[report]'" in figures.stderr
